"""Safeguarded rollout over the greedy planner, scored on truths sampled from the posterior (issue 25).

One step of policy improvement (Bertsekas, Tsitsiklis & Wu 1997) on the paper's greedy grid search
of (40) (Section IV-C, :class:`~momp_opt.solvers.grid.GridPlanner`). Every ``epoch_steps`` steps
the planner scores a few candidate *policies* — the greedy's own (always), "direct" (J1 only under
the strategy's speed limit (8)/(41)), "inform" (J2 only), w1 J1 + w2 J2 at other w2 — each held
until the next decision and followed by the greedy, in closed loop, on K truths drawn from the
current posterior (the full joint state (13); a mixture's draws come from the mixture), each with
its own process and measurement noise, the same K for every candidate (common random numbers).
A rollout ends at the certificate (42) (Theorem IV.2) of its own on-board EKF (13)-(14), at the
mission's timeout, or at a truncation depth with a terminal cost. Its cost is the time to the
declaration, plus a penalty when the declaration is wrong (the scenario's truth is farther than
d from the waypoint: the planner must not learn to declare early) or the timeout is reached.

Safeguard: the planner leaves the greedy only when the paired mean improvement over the K
scenarios exceeds ``safeguard_z`` standard errors. Arrival: when no scenario of any candidate
declares before the timeout, it flies to the waypoint (J1 under the cap (41)) so that a timeout
ends there, not on an information tour. With ``arrival_mode = "terminal"`` (issue 35) arrival is a
terminal problem instead: policies "follow the greedy for tau, then approach" are scored on the
same K scenarios by the *true* distance to the waypoint at the end of the mission, and the
planner keeps touring only while that beats approaching now by the safeguard's margin
(:meth:`RolloutPlanner.terminal_arrival`).

The rollouts are one stacked batch (candidates x scenarios rows) through the kernels of the
lockstep engine: :func:`~momp_opt.estimation.ekf.ekf_predict_stacked` /
:func:`~momp_opt.estimation.ekf.ekf_update_stacked`, :meth:`GridPlanner.plan_stacked` on a coarse
grid, :meth:`~momp_opt.mission.truth.TruthSimulator.step_stacked` / ``measure_stacked``. They run at
the interval ``stride`` T with the pseudorange variances of (12) divided by ``stride``: one update
carries the information of ``stride`` epochs, ``stride`` times fewer kernel calls.

The draws are seeded from ``planner.rollout.seed``, the step index and, by ``planner.rollout.draws``,
the mission's seed (``"mission"``, the default since issue 35: a last-bit difference in the
filter's arithmetic draws the same scenarios) or the belief's bytes (``"belief"``), so a mission's
result depends on nothing but the mission (not on ``--jobs``). :func:`make` is the
registry factory of ``rollout``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from dataclasses import dataclass, field

import numpy as np

from momp_opt import criteria
from momp_opt.config import Scenario
from momp_opt.estimation.ekf import ekf_predict_stacked, ekf_update_stacked
from momp_opt.estimation.mixture import GaussianMixture
from momp_opt.mission.step import certificate_level, next_anchor_state
from momp_opt.mission.tours import tour_source
from momp_opt.mission.truth import MissionNoise, TruthSimulator
from momp_opt.models import POS, SOP_DIM, UAV_DIM, VEL, SystemModel
from momp_opt.solvers.base import Planner, PlanningProblem, PlanResult
from momp_opt.solvers.grid import GridPlanner
from momp_opt.solvers.planned_arrival import PlannedArrivalPlanner, track_stacked
from momp_opt.strategies import Strategy, make_strategy

GREEDY = "greedy"
ARRIVAL = "arrival"
TOUR = "tour"  # terminal arrival chose to tour on (the greedy's plan) before approaching
DETOUR = "detour"  # terminal arrival chose a detour heading (``arrival_detours``) before approaching
PLANNED = "planned"  # terminal arrival chose to track the planned arrival path (``arrival_planned``)


@dataclass(frozen=True)
class Candidate:
    """A candidate policy: the weights of w1 J1 + w2 J2 of (40) it plans with, each step, on the grid.

    ``w1``/``w2`` None: the strategy's own weights (the greedy). The speed limit is always the
    strategy's (8)/(41), so every candidate satisfies the same constraints as the greedy.
    """

    name: str
    w1: float | None = None
    w2: float | None = None


@dataclass
class RolloutStats:
    """What the planner did in one mission.

    Attributes
    ----------
    plan_seconds : list of float
        Wall time of each decision that ran rollouts, s — the ``replans`` / ``replan_median_ms`` columns.
    decision_times : list of float
        t = k T of each decision, s.
    chosen : list of str
        The candidate flown after each decision.
    predicted : list of float
        Each decision's predicted declaration time of the chosen candidate: t plus the mean over
        the K scenarios of its rollout time (the terminal estimate where truncated, the timeout
        where undeclared), s; NaN where nothing was to choose and no rollout ran.
    declared_share : list of float
        Share of the chosen candidate's scenarios that declared within the rollout.
    search_seconds : list of float
        Wall time of each search for the planned arrival path (``arrival_planned``), s; also inside
        the decision's ``plan_seconds``.
    """

    plan_seconds: list[float] = field(default_factory=list)
    decision_times: list[float] = field(default_factory=list)
    chosen: list[str] = field(default_factory=list)
    predicted: list[float] = field(default_factory=list)
    declared_share: list[float] = field(default_factory=list)
    search_seconds: list[float] = field(default_factory=list)

    def report(self, end_time: float = math.nan) -> dict:
        """The ``rollout_*`` keys of :data:`momp_opt.mission.record.PLANNER_REPORT_KEYS`, ending at ``end_time``."""
        n = len(self.chosen)
        if n == 0:
            return {}
        predicted = np.asarray(self.predicted)  # NaN at decisions with nothing to choose (no rollouts)
        first = predicted[np.isfinite(predicted)]
        return {
            "rollout_deviation_share": sum(c not in (GREEDY, ARRIVAL, TOUR, DETOUR, PLANNED) for c in self.chosen) / n,
            "rollout_arrival_share": sum(c == ARRIVAL for c in self.chosen) / n,
            "rollout_tour_share": sum(c == TOUR for c in self.chosen) / n,
            "rollout_detour_share": sum(c == DETOUR for c in self.chosen) / n,
            "rollout_planned_share": sum(c == PLANNED for c in self.chosen) / n,
            "rollout_predicted_time": float(first[0]) if first.size else math.nan,
            "rollout_prediction_error": float(np.mean(first - end_time)) if first.size else math.nan,
        }


@dataclass(frozen=True)
class Decision:
    """The outcome of one decision (:meth:`RolloutPlanner.decide`).

    Attributes
    ----------
    index : int
        Candidate flown (into :attr:`RolloutPlanner.candidates`), or -1 for arrival.
    costs : (C, K) ndarray
        Rollout cost of candidate c on scenario s, s.
    times : (C, K) ndarray
        Its time part (no penalties), s from the decision.
    declared : (C, K) bool
        Whether the rollout declared.
    wrong : (C, K) bool
        Whether it declared with its truth farther than d from the waypoint.
    truths : (C, K, n) ndarray
        The initial truths of the rows (the same K for every candidate).
    tour : bool
        Terminal arrival (``arrival_mode = "terminal"``) chose to tour on: ``index`` is 0 (the
        greedy's plan is flown), the planner approaches at a later decision.
    arrival_costs : (A + 1 + D H, K) ndarray or None
        Terminal arrival's costs: true final distance (m) plus the time cost, of policy a (the tour
        of length ``arrival_steps[a]``, then the detours) on scenario s; None where terminal
        arrival was not entered.
    arrival_steps : (A + 1 + D H,) ndarray or None
        The rollout step from which each of those policies approaches (0: at once; the last tour, never).
    detour : (2,) ndarray or None
        Terminal arrival chose a detour: the point whose J1 of (40) the mission flies toward
        (``index`` is 0 and ``tour`` False); None otherwise.
    arrival_targets : (A + 1 + D H, 2) ndarray or None
        The detour policies' points (NaN rows for the tours; with ``arrival_incumbent`` a last row,
        the incumbent's point or NaN, where it was scored).
    approach_step : float or None
        The mission step from which the chosen terminal policy approaches (inf: never; None where
        terminal arrival did not choose a tour or a detour): the incumbent of the next decision.
    planned : bool
        Terminal arrival chose to track the planned arrival path (``arrival_planned``, the last row
        of ``arrival_costs``): the mission flies :meth:`PlannedArrivalPlanner.track` until the next decision.
    """

    index: int
    costs: np.ndarray
    times: np.ndarray
    declared: np.ndarray
    wrong: np.ndarray
    truths: np.ndarray
    tour: bool = False
    arrival_costs: np.ndarray | None = None
    arrival_steps: np.ndarray | None = None
    detour: np.ndarray | None = None
    arrival_targets: np.ndarray | None = None
    approach_step: float | None = None
    planned: bool = False


def rollout_scenario(scenario: Scenario, stride: int) -> Scenario:
    """The scenario the rollouts simulate: interval stride T, pseudorange variances of (12) divided by stride.

    The averaged pseudorange of ``stride`` epochs has variance sigma^2 / stride (independent noise
    of (12)), so one update at stride T carries about the information of ``stride`` updates at T;
    the dynamics (1)-(11) are the continuous-time models sampled at stride T.
    """
    if stride == 1:
        return scenario
    scale = 1.0 / stride
    anchor = dataclasses.replace(scenario.anchor, measurement_variance=scenario.anchor.measurement_variance * scale)
    sops = tuple(dataclasses.replace(s, measurement_variance=s.measurement_variance * scale) for s in scenario.sops)
    return scenario.replace(T=scenario.T * stride, anchor=anchor, sops=sops)


class RolloutPlanner:
    """Safeguarded rollout of the greedy grid planner on K sampled truths (module docstring).

    Parameters
    ----------
    scenario : Scenario
        Its ``[planner.rollout]`` (:class:`momp_opt.config.RolloutSettings`) configures the planner.
    model : SystemModel, optional
        The scenario's model (13), if already built.
    """

    name = "rollout"

    def __init__(self, scenario: Scenario, model: SystemModel | None = None):
        sc = scenario
        s = sc.planner.rollout
        self.scenario = sc
        self.settings = s
        self.model = model if model is not None else SystemModel.from_scenario(sc)
        self.grid = GridPlanner(sc, model=self.model)  # the greedy as the mission flies it
        self.sc_r = rollout_scenario(sc, s.stride)
        self.model_r = self.model if s.stride == 1 else SystemModel.from_scenario(self.sc_r)
        self.grid_r = GridPlanner(self.sc_r, *s.coarse_grid, model=self.model_r)
        self.R_r = np.diag(self.sc_r.measurement_variances)
        # The truth simulator's constants only (step_stacked / measure_stacked take the noise as arguments).
        empty = MissionNoise(np.zeros(sc.state_dim), np.zeros((0, 6 + 2 * (sc.n_sops + 1))),
                             np.zeros((0, sc.n_sops + 1)))
        self.truth_r = TruthSimulator(self.sc_r, self.model_r, empty)
        cands = [Candidate(GREEDY)]
        for name in s.candidates:
            if name == "direct":
                cands.append(Candidate("direct", 1.0, 0.0))
            elif name == "inform":
                cands.append(Candidate("inform", 0.0, 1.0))
            else:  # "mix": one candidate per weight
                cands += [Candidate(f"mix{w:g}", 1.0, w) for w in s.mix_weights]
        self.candidates: tuple[Candidate, ...] = tuple(cands)
        # The planned arrival path of [planner.planned_arrival], a terminal policy (arrival_planned).
        self.planned = (PlannedArrivalPlanner(sc, model=self.model, tours=tour_source(sc, self.model))
                        if s.arrival_planned else None)
        self.reset()

    def reset(self) -> None:
        """Forget the mission: the decision clock, the chosen candidate, the statistics."""
        self._calls = 0
        self._next = 0
        self._active = 0
        # the last terminal choice (its detour point or None for a tour, the mission step it approaches from)
        self._incumbent: tuple[np.ndarray | None, float] | None = None
        self._tracking = False  # flying the planned arrival path (Decision.planned)
        if self.planned is not None:
            self.planned.reset()
        self.stats = RolloutStats()
        self.last_decision: Decision | None = None

    @property
    def reachability(self):
        """What the last search for the planned arrival path predicts at the timeout (``arrival_planned``; else
        None): the record's ``reach_*`` columns (:class:`~momp_opt.solvers.long_horizon.Reachability`)."""
        return None if self.planned is None else self.planned.reachability

    def rollout_report(self, end_time: float) -> dict:
        """The ``rollout_*`` report columns of this mission (:meth:`RolloutStats.report`)."""
        return self.stats.report(end_time)

    # -- the planner protocol ------------------------------------------------------------------

    def plan(self, problem: PlanningProblem) -> PlanResult:
        """u(k): at a decision epoch score the candidates by rollouts; fly the chosen one's grid plan.

        Every input is the full grid's plan of (40) under the problem's speed limit (8)/(41), so
        the constraints hold at every step; with the greedy chosen it is the grid planner's own
        input, bit for bit.
        """
        k = problem.k if problem.k is not None else self._calls
        self._calls += 1
        if k >= self._next and self._same_as_greedy(problem):
            # Nothing to choose: every candidate plans with the greedy's weights now (they could differ
            # only if the weights (53) switched before the next decision), and arrival would too.
            self._active = 0
            self._incumbent = None
            self._tracking = False
            self._next = k + self.settings.epoch_steps
            st = self.stats  # plan_seconds times the rollouts only
            st.decision_times.append(k * self.scenario.T)
            st.chosen.append(GREEDY)
            st.predicted.append(math.nan)
            st.declared_share.append(math.nan)
        elif k >= self._next:
            started = time.perf_counter()
            decision = self.decide(problem, k)
            self._active = decision.index
            self._incumbent = None if decision.approach_step is None else (decision.detour, decision.approach_step)
            self._tracking = decision.planned
            self._next = k + self.settings.epoch_steps
            st = self.stats
            st.plan_seconds.append(time.perf_counter() - started)
            st.decision_times.append(k * self.scenario.T)
            c = max(decision.index, 0)  # arrival's prediction: the direct candidate's, else the greedy's
            if decision.index < 0:
                c = next((i for i, cand in enumerate(self.candidates) if cand.name == "direct"), 0)
            st.chosen.append(ARRIVAL if decision.index < 0 else TOUR if decision.tour else PLANNED if decision.planned
                             else DETOUR if decision.detour is not None else self.candidates[decision.index].name)
            st.predicted.append(k * self.scenario.T + float(np.mean(decision.times[c])))
            st.declared_share.append(float(np.mean(decision.declared[c])))
        if self._incumbent is not None and self.settings.arrival_incumbent and k >= self._incumbent[1]:
            # the chosen terminal policy's approach starts now, between decisions
            self._active, self._incumbent = -1, None
        return self._act(problem)

    def _same_as_greedy(self, problem: PlanningProblem) -> bool:
        """Whether every candidate, and arrival where enabled, would fly the greedy's plan of this step."""
        if any(c.w1 is not None and (c.w1, c.w2) != (problem.w1, problem.w2) for c in self.candidates):
            return False
        s = self.settings
        if not s.arrival:
            return True
        if (s.arrival_detours or s.arrival_planned) and problem.k is not None and self._in_terminal_window(
                self.scenario.timeout - problem.k * self.scenario.T):
            return False  # a detour or the planned path flies another plan than the greedy's or the approach's
        cap = criteria.speed_cap(problem.mean[POS], self.scenario.waypoint, self.scenario.a_max, self.scenario.v_max)
        return (problem.w1, problem.w2) == (1.0, self.settings.arrival_w2) and problem.v_limit <= cap

    def _in_terminal_window(self, remaining: float) -> bool:
        """Whether terminal arrival may be entered with ``remaining`` seconds to the timeout."""
        s = self.settings
        return s.arrival and s.arrival_mode == "terminal" and remaining <= s.terminal_horizon + 1e-9

    def _act(self, problem: PlanningProblem) -> PlanResult:
        if self._tracking:  # the planned arrival path, tracked under (8)/(41)
            return self.planned.track(problem, problem.k if problem.k is not None else self._calls - 1)
        detour = None if self._incumbent is None else self._incumbent[0]
        if detour is not None:  # J1 of (40) toward the detour's point, under the strategy's limit
            return self.grid.plan(dataclasses.replace(problem, mean=_toward(problem.mean, detour,
                                                                           self.scenario.waypoint), w1=1.0, w2=0.0))
        if self._active < 0:  # arrival: to the waypoint under the cap (41), holding near it
            cap = criteria.speed_cap(problem.mean[POS], self.scenario.waypoint, self.scenario.a_max,
                                     self.scenario.v_max)
            # w2 = 1 is J_Markov (17), E||r - r_t||^2: the estimate's distance plus tr Sigma_r
            return self.grid.plan(dataclasses.replace(problem, w1=1.0, w2=self.settings.arrival_w2,
                                                      v_limit=min(problem.v_limit, cap)))
        cand = self.candidates[self._active]
        if cand.w1 is None:
            return self.grid.plan(problem)
        return self.grid.plan(dataclasses.replace(problem, w1=cand.w1, w2=cand.w2))

    # -- a decision ----------------------------------------------------------------------------

    def _strategy(self, problem: PlanningProblem) -> Strategy:
        if problem.strategy is not None:
            return problem.strategy
        # Outside run_mission: the strategy inferred from what the problem says of it.
        name = "naive" if not problem.certify else "adaptive" if problem.speed_capped else "momp"
        return make_strategy(name, self.scenario)

    def generator(self, problem: PlanningProblem, k: int) -> np.random.Generator:
        """The decision's generator, from ``planner.rollout.seed``, the step and (``draws``) the mission's seed
        or the belief's bytes; never from the process, so that ``--jobs`` changes nothing."""
        if self.settings.draws == "mission" and problem.seed is not None:
            # a leading 1 keeps these streams apart from the belief-seeded ones of the same seed and step
            return np.random.default_rng(np.random.SeedSequence([self.settings.seed, 1, int(problem.seed), int(k)]))
        h = hashlib.blake2b(digest_size=16)
        h.update(np.ascontiguousarray(problem.mean, dtype=float).tobytes())
        h.update(np.ascontiguousarray(problem.cov, dtype=float).tobytes())
        words = np.frombuffer(h.digest(), dtype=np.uint32).tolist()
        return np.random.default_rng(np.random.SeedSequence([self.settings.seed, int(k), *words]))

    def draw_truths(self, problem: PlanningProblem, rng: np.random.Generator, K: int) -> np.ndarray:
        """K joint states (13) drawn from the posterior: N(mean, cov), or from the mixture's components."""
        bel = problem.belief
        if isinstance(bel, GaussianMixture):
            comp = rng.choice(bel.weights.size, size=K, p=bel.weights / bel.weights.sum())
            xi = rng.standard_normal((K, problem.mean.size))
            return np.stack([bel.means[c] + _factor(bel.covs[c]) @ xi[i] for i, c in enumerate(comp)])
        xi = rng.standard_normal((K, problem.mean.size))
        return problem.mean + xi @ _factor(problem.cov).T

    def decide(self, problem: PlanningProblem, k: int) -> Decision:
        """Score every candidate on the same K sampled scenarios and apply the safeguard and arrival rules.

        Returns
        -------
        Decision
            ``index`` is the candidate whose paired mean cost beats the greedy's by more than
            ``safeguard_z`` standard errors (the best such), else 0 (the greedy); -1 (arrival) when
            ``arrival`` is on, the rollouts reach the timeout and none of them declared. With
            ``arrival_mode = "terminal"``, within ``terminal_horizon`` of the timeout, the tours of
            :meth:`terminal_arrival` are flown first; if none of them declares in any scenario, the
            decision is theirs (``tour``, or -1 to approach now) and the candidates are not scored.
        """
        s, sc = self.settings, self.scenario
        strat = self._strategy(problem)
        C, K = len(self.candidates), s.scenarios
        t0 = k * sc.T
        T_r = self.sc_r.T
        remaining = sc.timeout - t0
        # Within arrival_horizon of the timeout the rollouts run to it, so that "no rollout declares
        # before the timeout" (arrival) is simulated, not predicted by a terminal cost.
        depth = remaining if remaining <= max(s.horizon, s.arrival_horizon) else s.horizon
        n_roll = max(1, int(math.ceil(depth / T_r - 1e-9)))
        to_timeout = t0 + n_roll * T_r >= sc.timeout - 1e-9
        rng = self.generator(problem, k)
        truths = self.draw_truths(problem, rng, K)
        m = sc.n_sops
        # Common random numbers: the scenario s's noise is the same for every candidate (row c K + s).
        xi = rng.standard_normal((K, n_roll, 6 + 2 * (m + 1)))
        eps = rng.standard_normal((K, n_roll, m + 1))
        anchor0 = np.asarray(problem.anchor_state, dtype=float).copy()
        anchor0[2] -= sc.T * anchor0[3]  # the anchor at k (the problem gives its mean at k + 1)
        truths_ck = np.broadcast_to(truths, (C, K, truths.shape[1]))
        if self._in_terminal_window(remaining):
            n_end = max(1, int(math.ceil(remaining / T_r - 1e-9)))
            xi_end, eps_end = xi, eps
            if n_end > n_roll:  # the rest of the way to the timeout, drawn after the candidates' noise
                xi_end = np.concatenate([xi, rng.standard_normal((K, n_end - n_roll, xi.shape[2]))], axis=1)
                eps_end = np.concatenate([eps, rng.standard_normal((K, n_end - n_roll, eps.shape[2]))], axis=1)
            targets = self.detour_targets(problem.mean, anchor0, remaining)
            incumbent = None
            if s.arrival_incumbent and self._incumbent is not None:
                point, at = self._incumbent
                rel = n_end if math.isinf(at) else min(n_end, int(math.ceil((at - k) / s.stride - 1e-9)))
                if rel >= 1:  # not yet approaching (else it is the approach at once, row 0)
                    incumbent = (point, rel)
            reference = self.planned_reference(problem, k, n_end)
            a_costs, a_steps, a_declared = self.terminal_arrival(strat, problem.mean, problem.cov, anchor0, truths,
                                                                 xi_end[:, :n_end], eps_end[:, :n_end], remaining,
                                                                 targets, incumbent, reference)
            if not a_declared.any():
                # No scenario declares, whether the UAV approaches at once, later, after a detour or never
                # (the greedy to the timeout): the mission ends at the timeout, and the candidates'
                # rollouts are not flown.
                best = self._safeguard(a_costs)
                all_targets = _policy_points(s.arrival_tours + 1, targets, incumbent, reference is not None)
                planned = reference is not None and best == a_costs.shape[0] - 1
                detour = None if np.isnan(all_targets[best, 0]) else all_targets[best].copy()
                tour = best > 0 and detour is None and not planned
                approach_step = None
                if best > 0 and not planned:
                    never = a_steps[best] >= n_end
                    at_incumbent = incumbent is not None and best == s.arrival_tours + 1 + targets.shape[0]
                    approach_step = (self._incumbent[1] if at_incumbent
                                     else math.inf if never else float(k + a_steps[best] * s.stride))
                nan = np.full((C, K), np.nan)
                decision = Decision(0 if best > 0 else -1, nan, nan, np.zeros((C, K), dtype=bool),
                                    np.zeros((C, K), dtype=bool), truths_ck, tour=tour, arrival_costs=a_costs,
                                    arrival_steps=a_steps, detour=detour, arrival_targets=all_targets,
                                    approach_step=approach_step, planned=planned)
                self.last_decision = decision
                return decision
        times, declared, wrong, alive_left = self.simulate(strat, problem.mean, problem.cov, anchor0, truths, xi, eps,
                                                           remaining, to_timeout)
        times, declared, wrong = (a.reshape(C, K) for a in (times, declared, wrong))
        costs = times + s.wrong_penalty * wrong + s.timeout_penalty * alive_left.reshape(C, K)
        index = self._safeguard(costs)
        if s.arrival and to_timeout and not declared.any():
            index = -1
        decision = Decision(index, costs, times, declared, wrong, truths_ck)
        self.last_decision = decision
        return decision

    def _safeguard(self, costs: np.ndarray) -> int:
        """The best row if its paired mean improvement over row 0 (the greedy; for terminal arrival the
        approach at once) exceeds z standard errors, else 0."""
        z = self.settings.safeguard_z
        if costs.shape[0] == 1 or math.isinf(z):
            return 0
        diff = costs[1:] - costs[0]  # paired on the scenarios (common random numbers)
        mean = diff.mean(axis=1)
        se = diff.std(axis=1, ddof=1) / math.sqrt(costs.shape[1])
        best = int(np.argmin(mean))
        if mean[best] < 0.0 and -mean[best] > z * se[best]:
            return best + 1
        return 0

    def simulate(
        self, strat: Strategy, mean: np.ndarray, cov: np.ndarray, anchor0: np.ndarray, truths: np.ndarray,
        xi: np.ndarray, eps: np.ndarray, remaining: float, to_timeout: bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Fly all candidates x scenarios rollouts in one stacked batch (row c K + s).

        Each row's on-board EKF starts from the mission's belief (mean, cov), its truth from
        ``truths[s]``; candidate c's weights for the first ``ceil(epoch_steps / stride)`` steps, then
        the strategy's (53); the strategy's limit (8)/(41) throughout; the certificate (42) on its
        belief after each update.

        Returns
        -------
        times : (C K,) time to the declaration, or to the end of the rollout plus the terminal
            estimate, or to the timeout, s
        declared, wrong : (C K,) bool
        timed_out : (C K,) bool, reached the mission's timeout undeclared (or its filter failed)
        """
        s, sc = self.settings, self.scenario
        C, K = len(self.candidates), truths.shape[0]
        rows = np.arange(C * K)
        cw1 = np.array([np.nan if c.w1 is None else c.w1 for c in self.candidates])[rows // K]
        cw2 = np.array([np.nan if c.w2 is None else c.w2 for c in self.candidates])[rows // K]
        macro = int(math.ceil(s.epoch_steps / s.stride))
        f = self._fly(strat, mean, cov, anchor0, truths, xi, eps, remaining, cw1, cw2, macro)
        times, timed_out = f.times, f.failed.copy()
        ids = f.alive
        if ids.size:  # undeclared at the end of the rollout
            if to_timeout:
                err = f.final[ids] - sc.waypoint
                times[ids] = remaining + np.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2) / sc.v_max
                timed_out[ids] = True
            else:  # truncated: the terminal cost-to-go of the greedy from the rollout's last belief
                times[ids] = xi.shape[1] * self.sc_r.T + terminal_cost(f.mean, f.cov, sc, getattr(strat, "name", ""))
        return times, f.declared, f.wrong, timed_out

    def detour_targets(self, mean: np.ndarray, anchor0: np.ndarray, remaining: float) -> np.ndarray:
        """The points the detour policies of ``arrival_detours`` fly toward, (D H, 2), H = 2 (m + 1).

        For each fraction (outer) and emitter e (the anchor first, then the SOPs' estimates in
        ``mean``), the headings +-u_perp perpendicular to the line of sight from the estimated position
        to e, where the bearing to e turns fastest and a range to it adds most across its line of
        sight; the point is ``v_max * remaining`` plus 1 km along the heading, beyond reach, so that
        J1 of (40) toward it flies the heading.
        """
        sc = self.scenario
        fractions = self.settings.arrival_detours
        if not fractions:
            return np.zeros((0, 2))
        r = np.asarray(mean[POS], dtype=float)
        emitters = np.vstack([anchor0[None, :2], mean[UAV_DIM:].reshape(sc.n_sops, SOP_DIM)[:, :2]])
        los = emitters - r
        norm = np.hypot(los[:, 0], los[:, 1])
        los = np.where(norm[:, None] > 0.0, los / np.where(norm > 0.0, norm, 1.0)[:, None], [[1.0, 0.0]])
        perp = np.stack([-los[:, 1], los[:, 0]], axis=1)
        headings = np.stack([perp, -perp], axis=1).reshape(-1, 2)  # e0+, e0-, e1+, ...
        reach = sc.v_max * remaining + 1000.0
        return np.tile(r + reach * headings, (len(fractions), 1))

    def planned_reference(self, problem: PlanningProblem, k: int, n: int
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The planned arrival path as n rollout steps from step k (``arrival_planned``), searching when due.

        The search is :meth:`PlannedArrivalPlanner.search` on the mission's belief, on the planned-arrival
        planner's own schedule: the first once the estimated speed is within (8), then every
        ``planner.planned_arrival.replan`` seconds (1 s after a search with no feasible candidate).
        Returns :meth:`PlannedArrivalPlanner.reference` at the rollouts' interval, or None (off, or no
        plan yet).
        """
        pl = self.planned
        if pl is None:
            return None
        if pl.search_due(problem, k):
            started = time.perf_counter()
            pl.search(problem, k)
            self.stats.search_seconds.append(time.perf_counter() - started)
        if not pl.has_plan:
            return None
        return pl.reference(k, n, self.settings.stride)

    def terminal_arrival(
        self, strat: Strategy, mean: np.ndarray, cov: np.ndarray, anchor0: np.ndarray, truths: np.ndarray,
        xi: np.ndarray, eps: np.ndarray, remaining: float, targets: np.ndarray | None = None,
        incumbent: tuple[np.ndarray | None, int] | None = None,
        reference: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Score "follow the greedy for tau, then approach" on the K scenarios by the true final distance.

        Policy a (a = 0 .. ``arrival_tours``) flies the strategy's own weights (53) for the first
        ``round(a n / arrival_tours)`` of the n rollout steps to the timeout, then arrival's approach
        (the last policy never approaches: the greedy to the timeout):
        w = (1, ``arrival_w2``) of (40) under min(the strategy's limit (8), v'_max of (41)), holding at
        the estimated waypoint. Its cost on scenario s is the true distance ||r(T_end) - r_t|| at the
        end of the mission (a declaration (42) or the timeout), m, plus ``arrival_time_weight`` times
        the time to that end; the same truths and noise (common random numbers) as the candidates'.
        A rollout whose filter fails (rare) is scored by its truth's distance where it failed, at
        the timeout's time cost. After the tours come the detours of ``targets``
        (:meth:`detour_targets`, D H rows, the fractions of ``arrival_detours`` in order of H): J1 of
        (40) toward the target (w2 = 0) under the strategy's limit for round(f n) steps, then the approach.
        Last, ``incumbent`` (``arrival_incumbent``): the previous decision's choice with its approach
        step kept, (its detour point or None for a tour, the rollout step it approaches from).
        Last of all, ``reference`` (``arrival_planned``, :meth:`planned_reference`): the planned
        arrival path tracked by the law of :func:`~momp_opt.solvers.planned_arrival.track_stacked` on
        each row's estimate under the strategy's limit (8)/(41), to the timeout.

        Returns
        -------
        costs : (A + 1 + D H, K) ndarray
            m; row 0 approaches at once (today's ``direct`` arrival).
        steps : (A + 1 + D H,) ndarray of int
            The rollout step from which each policy approaches (n: never).
        declared : (A + 1 + D H, K) bool
            Whether the rollout declared (42) before the timeout.
        """
        s, sc = self.settings, self.scenario
        K, n_roll, A = truths.shape[0], xi.shape[1], s.arrival_tours
        steps = [int(round(a * n_roll / A)) for a in range(A + 1)]
        targets = np.zeros((0, 2)) if targets is None else np.asarray(targets, dtype=float)
        if targets.shape[0]:
            per = targets.shape[0] // len(s.arrival_detours)
            steps += [max(1, int(round(f * n_roll))) for f in s.arrival_detours for _ in range(per)]
        if incumbent is not None:
            steps.append(int(incumbent[1]))
        if reference is not None:
            steps.append(n_roll)  # never approaches: tracks the plan to the timeout
        steps = np.array(steps)
        points = _policy_points(A + 1, targets, incumbent, reference is not None)
        P = steps.size
        rows = np.arange(P * K)
        nan = np.full(rows.size, np.nan)
        track = None if reference is None else (rows // K == P - 1, *reference)
        f = self._fly(strat, mean, cov, anchor0, truths, xi, eps, remaining, nan, nan, 0, approach_at=steps[rows // K],
                      via=points[rows // K] if not np.isnan(points[:, 0]).all() else None, track=track)
        end = np.where(np.isnan(f.times), remaining, f.times)  # undeclared rows flew to the timeout
        err = f.final - sc.waypoint
        dist = np.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2)
        return (dist + s.arrival_time_weight * end).reshape(P, K), steps, f.declared.reshape(P, K)

    def _fly(
        self, strat: Strategy, mean: np.ndarray, cov: np.ndarray, anchor0: np.ndarray, truths: np.ndarray,
        xi: np.ndarray, eps: np.ndarray, remaining: float, cw1: np.ndarray, cw2: np.ndarray, macro: int,
        approach_at: np.ndarray | None = None, via: np.ndarray | None = None,
        track: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> _Flown:
        """The stacked closed loop of the rollouts: row r flies scenario r mod K.

        Row r plans with weights (cw1[r], cw2[r]) of (40) for its first ``macro`` steps where they
        are not NaN, else the strategy's (53); from step ``approach_at[r]`` on with arrival's
        (1, ``arrival_w2``) under the cap (41); before that step, where ``via[r]`` is not NaN, with
        J1 of (40) toward the point ``via[r]`` (w2 = 0) under the strategy's limit. The rows of
        ``track`` = (rows (B,) bool, r_ref, v_ref, u_ff (n, 2)) fly the tracking law of
        :func:`~momp_opt.solvers.planned_arrival.track_stacked` toward that reference under the
        strategy's limit instead. It ends at its certificate (42), at a filter failure (time
        ``remaining``), or after ``xi.shape[1]`` steps.
        """
        s, sc = self.settings, self.scenario
        K = truths.shape[0]
        B = cw1.size
        n_roll = xi.shape[1]
        T_r = self.sc_r.T
        ids = np.arange(B)
        scen = ids % K
        X = truths[scen].copy()
        A = np.tile(anchor0, (B, 1))
        M = np.tile(mean, (B, 1))
        P = np.tile(cov, (B, 1, 1))
        times = np.full(B, np.nan)
        declared = np.zeros(B, dtype=bool)
        wrong = np.zeros(B, dtype=bool)
        failed_rows = np.zeros(B, dtype=bool)
        final = np.empty((B, 2))
        wp = sc.waypoint
        for j in range(n_roll):
            ind = criteria.indicator_condition(P[:, POS, POS], sc.d, sc.alpha, sc.planner.stop_inflation)
            w1, w2 = _base_weights(strat, ind)
            if j < macro:  # the candidate's macro-action
                own = ~np.isnan(cw1[ids])
                w1 = np.where(own, cw1[ids], w1)
                w2 = np.where(own, cw2[ids], w2)
            v_limit = _velocity_limits(strat, M[:, POS], sc)
            if approach_at is not None:
                near = j >= approach_at[ids]
                if near.any():  # arrival's approach, as RolloutPlanner._act flies it
                    w1 = np.where(near, 1.0, w1)
                    w2 = np.where(near, s.arrival_w2, w2)
                    e = M[:, POS] - wp
                    cap = np.minimum(np.sqrt(np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2) * sc.a_max), sc.v_max)
                    v_limit = np.where(near, np.minimum(v_limit, cap), v_limit)
            M_plan = M
            if via is not None:
                out = ~np.isnan(via[ids, 0]) & (j < approach_at[ids])
                if out.any():  # the detour: J1 toward its point
                    w1 = np.where(out, 1.0, w1)
                    w2 = np.where(out, 0.0, w2)
                    M_plan = M.copy()
                    M_plan[out] = _toward(M[out], via[ids[out]], wp)
            plan = self.grid_r.plan_stacked(M_plan, P, next_anchor_state(A, T_r), w1, w2, v_limit)
            a_in, cos_in, sin_in = plan.a, plan.cos_t, plan.sin_t
            if track is not None and track[0][ids].any():  # the planned path's rows
                trk = track[0][ids]
                u, _ = track_stacked(M[trk][:, POS], M[trk][:, VEL], v_limit[trk], track[1][j], track[2][j],
                                     track[3][j], T_r, sc.a_max, self.planned.settings.omega)
                a_u = np.hypot(u[:, 0], u[:, 1])
                safe = np.where(a_u > 0.0, a_u, 1.0)
                a_in, cos_in, sin_in = (np.array(x, dtype=float) for x in (a_in, cos_in, sin_in))
                a_in[trk] = a_u
                cos_in[trk] = np.where(a_u > 0.0, u[:, 0] / safe, 1.0)
                sin_in[trk] = np.where(a_u > 0.0, u[:, 1] / safe, 0.0)
            X, A = self.truth_r.step_stacked(X, A, xi[scen[ids], j], a_in, cos_in, sin_in)
            M, P = ekf_predict_stacked(self.model_r, M, P, a_in, cos_in, sin_in)
            z = self.truth_r.measure_stacked(X, A, eps[scen[ids], j])
            M, P, failed = _update(self.model_r, self.R_r, M, P, z, A)
            t = (j + 1) * T_r
            done = _stops(strat, M, P, sc) & ~failed
            if done.any():
                r = ids[done]
                times[r] = t
                declared[r] = True
                err = X[done][:, POS] - wp
                wrong[r] = np.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2) > sc.d
            if failed.any():  # a rollout whose filter failed counts as a timeout
                r = ids[failed]
                times[r] = remaining
                failed_rows[r] = True
            keep = ~(done | failed)
            if not keep.all():
                final[ids[~keep]] = X[~keep][:, POS]
                ids, X, A, M, P = ids[keep], X[keep], A[keep], M[keep], P[keep]
            if not ids.size:
                break
        final[ids] = X[:, POS]
        return _Flown(times, declared, wrong, failed_rows, final, ids, M, P)


@dataclass(frozen=True)
class _Flown:
    """What :meth:`RolloutPlanner._fly` returns: per row (B,) its end; the rows still flying at the end.

    ``times`` is NaN for those rows, ``final`` (B, 2) the true position where each row ended, and
    ``mean`` / ``cov`` the beliefs of the rows ``alive`` (in that order).
    """

    times: np.ndarray
    declared: np.ndarray
    wrong: np.ndarray
    failed: np.ndarray
    final: np.ndarray
    alive: np.ndarray
    mean: np.ndarray
    cov: np.ndarray


TERMINAL_FEATURES = ("1", "distance / v_max", "info", "info / (1 + info)")
"""Names of the columns of :func:`terminal_features`, in order (``planner.rollout.terminal_cost``)."""


def terminal_features(mean: np.ndarray, cov: np.ndarray, scenario: Scenario, strategy: str = "adaptive") -> np.ndarray:
    """Features of a belief from which the terminal cost-to-go of a truncated rollout is predicted.

    Parameters
    ----------
    mean : (B, n) ndarray
        Beliefs' means x_hat (13).
    cov : (B, n, n) ndarray
        Their covariances Sigma.
    scenario : Scenario
    strategy : str
        ``naive`` has no information term (its stopping rule ignores Sigma).

    Returns
    -------
    (B, 4) ndarray
        Columns :data:`TERMINAL_FEATURES`: 1; ||r_hat - r_t|| / v_max (s); info = max(0, s) / d^2
        with s = eta_alpha kappa lambda_max(Sigma_r) - d^2 the condition (48); and
        info / (1 + info) = 1 - lambda* / lambda_max (lambda* = d^2 / (eta_alpha kappa)), the share of
        the position information still missing, which saturates where the posterior is far from
        (48) (the time to gather it grows like 1/lambda* - 1/lambda_max, not like lambda_max).
    """
    sc = scenario
    err = mean[:, POS] - sc.waypoint
    dist = np.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2) / sc.v_max
    if strategy == "naive":
        info = np.zeros(mean.shape[0])
    else:
        ind = criteria.indicator_condition(cov[:, POS, POS], sc.d, sc.alpha, sc.planner.stop_inflation)
        info = np.maximum(ind, 0.0) / sc.d**2
    return np.column_stack([np.ones(mean.shape[0]), dist, info, info / (1.0 + info)])


def terminal_cost(mean: np.ndarray, cov: np.ndarray, scenario: Scenario, strategy: str = "adaptive") -> np.ndarray:
    """Terminal cost-to-go of truncated rollouts: :func:`terminal_features` @ ``planner.rollout.terminal_cost``, s.

    The coefficients are fitted by least squares on the greedy's logged missions (``momp study
    rollout-terminal``, calibration seeds); ``[0, 1, 20, 0]`` is the hand-set cost of the first
    version (distance at v_max plus 20 s per unit of missing information). Returns shape (B,).
    """
    c = np.asarray(scenario.planner.rollout.terminal_cost, dtype=float)
    return terminal_features(mean, cov, scenario, strategy) @ c


def _policy_points(n_tours: int, targets: np.ndarray, incumbent: tuple[np.ndarray | None, int] | None,
                   planned: bool = False) -> np.ndarray:
    """The point each terminal policy detours toward, in :meth:`RolloutPlanner.terminal_arrival`'s row order
    (the tours, the detours, the incumbent, the planned path): (P, 2), NaN rows where a policy does not detour."""
    points = [np.full((n_tours, 2), np.nan), np.asarray(targets, dtype=float).reshape(-1, 2)]
    if incumbent is not None:
        points.append(np.full((1, 2), np.nan) if incumbent[0] is None else np.asarray(incumbent[0], dtype=float)[None])
    if planned:
        points.append(np.full((1, 2), np.nan))
    return np.vstack(points)


def _toward(mean: np.ndarray, point: np.ndarray, waypoint: np.ndarray) -> np.ndarray:
    """The belief mean(s) (n,) or (B, n) moved by ``waypoint - point``: the grid's J1 of (40) to the waypoint
    from it is J1 to ``point`` from ``mean`` (with w2 = 0 nothing else of the plan reads the position)."""
    moved = np.array(mean, dtype=float)
    moved[..., POS] += np.asarray(waypoint, dtype=float) - point
    return moved


def _factor(P: np.ndarray) -> np.ndarray:
    """L with L L^T = P (Cholesky, or an eigen-factor for a semidefinite P)."""
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(0.5 * (P + P.T))
        return V * np.sqrt(np.clip(w, 0.0, None))


def _base_weights(strat: Strategy, ind: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The strategy's (w1, w2) of (40)/(53) for each row's condition (48) value ``ind``."""
    if type(strat) is Strategy and not (strat.name == "adaptive" and strat.scenario.planner.weight_mode != "indicator"):
        if strat.name == "naive":
            return np.ones_like(ind), np.zeros_like(ind)
        if strat.name == "momp":
            return np.ones_like(ind), np.ones_like(ind)
        w1 = (ind <= 0.0).astype(float)  # adaptive MOMP, the indicator (53)
        return w1, 1.0 - w1
    w = np.array([strat.weights(float(v)) for v in ind]).reshape(-1, 2)  # a plugin's or the sigmoid's weights
    return w[:, 0].copy(), w[:, 1].copy()


def _velocity_limits(strat: Strategy, r_hat: np.ndarray, sc: Scenario) -> np.ndarray:
    """The strategy's speed limit of (8): v'_max of (41) per row where capped, else v_max."""
    if type(strat).velocity_limit is not Strategy.velocity_limit:
        return np.array([strat.velocity_limit(r) for r in r_hat])
    if not strat.speed_capped:
        return np.full(r_hat.shape[0], sc.v_max)
    e = r_hat - sc.waypoint
    return np.minimum(np.sqrt(np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2) * sc.a_max), sc.v_max)


def _stops(strat: Strategy, M: np.ndarray, P: np.ndarray, sc: Scenario) -> np.ndarray:
    """The strategy's stopping test per row: the certificate (42) (after (48)), or naive's radius.

    The paper's first-passage rule at the scenario's alpha (a ``confirm`` or ``spending`` rule of
    the mission is not simulated).
    """
    r_hat = M[:, POS]
    if getattr(strat, "name", "") == "naive":
        e = r_hat - sc.waypoint
        return np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2) <= sc.planner.naive_declare_radius
    S = P[:, POS, POS]
    kappa = sc.planner.stop_inflation
    ind = criteria.indicator_condition(S, sc.d, sc.alpha, kappa)
    out = np.zeros(M.shape[0], dtype=bool)
    rows = np.flatnonzero(ind <= 0.0)
    if rows.size:
        bound = np.asarray(criteria.stopping_bound(r_hat[rows], S[rows], sc.waypoint, sc.d))
        if kappa != 1.0:
            bound = np.maximum(bound, criteria.stopping_bound(r_hat[rows], kappa * S[rows], sc.waypoint, sc.d))
        out[rows] = bound <= certificate_level(sc)
    return out


def _update(model, R, M, P, z, A):
    """Stacked EKF update (14); rows whose innovation covariance is singular or that go non-finite are ``failed``."""
    try:
        M2, P2, _ = ekf_update_stacked(model, R, M, P, z, A)
        failed = ~(np.isfinite(M2).all(axis=1) & np.isfinite(P2).all(axis=(1, 2)))
        return M2, P2, failed
    except np.linalg.LinAlgError:
        pass
    M2, P2 = M.copy(), P.copy()
    failed = np.zeros(M.shape[0], dtype=bool)
    for r in range(M.shape[0]):
        try:
            m, c, _ = ekf_update_stacked(model, R, M[r:r + 1], P[r:r + 1], z[r:r + 1], A[r:r + 1])
        except np.linalg.LinAlgError:
            failed[r] = True
            continue
        M2[r], P2[r] = m[0], c[0]
        failed[r] = not (np.isfinite(m).all() and np.isfinite(c).all())
    return M2, P2, failed


def make(name: str, scenario: Scenario, horizon: int = 1, model: SystemModel | None = None) -> Planner:
    """The registry factory of ``rollout``: :class:`RolloutPlanner` with ``[planner.rollout]``.

    Raises
    ------
    ValueError
        For a horizon other than 1 (the look-ahead is ``planner.rollout.horizon``, in seconds).
    """
    if horizon != 1:
        raise ValueError(f"horizon: the rollout planner's look-ahead is planner.rollout.horizon (s); "
                         f"--horizon must be 1, got {horizon}")
    return RolloutPlanner(scenario, model=model)
