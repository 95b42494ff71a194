"""Planned arrival: the rest of the mission planned for its final information, re-planned on the belief.

Where no certificate (42) can hold before the timeout, what a user reads at the end is the
certified radius d* of the final belief, and the true distance to the waypoint follows it: a
mission whose consistent estimate ends on the waypoint ends a median of about d*/3 from it
(docs/results/arrival.md § (f)). The greedy planners of (40) look 0.1 s ahead and tour for
information the UAV loses again on its way back. :class:`PlannedArrivalPlanner` instead asks, on
the mission's own belief x_hat(k|k), Sigma(k|k) (never the truth), for the path that *arrives at
the waypoint at the timeout* with the smallest d* of (42), and flies it:

1. **Search** (:func:`search_arrival`, the method of ``momp study reachability``): the route
   family of :func:`route_family` (direct, loiter, via each unknown SOP, via points on circles
   around the waypoint), ranked by the block rollout of the long-horizon planner; the best
   ``starts`` of them, and the remaining part of the stored plan, start the arrival NLP of
   :meth:`~momp_opt.solvers.long_horizon.LongHorizonPlanner.solve_arrival` (minimise
   eta_alpha lambda_max(Sigma_r) at the last block, arrive within 1 m, (8)/(41) at every T-step);
   every candidate is scored by d* of (42) at its end under the per-step recursion (13)-(14)
   (:func:`exact_rollout`), those violating (8)/(41) excluded; the smallest is kept. With
   ``tours`` > 0 the first search also starts the NLP from that many greedy information tours
   (adaptive MOMP flown in simulation from the belief, supplied by the mission layer:
   :func:`momp_opt.mission.tours.greedy_tours`), block-averaged by :func:`block_average`.
2. **Re-plan** the same way every ``replan`` seconds, the arrival still at the timeout. The
   first search waits until the estimated speed is within (8)'s limit (no path satisfies (8)
   from above it; the UAV brakes meanwhile); a search whose every candidate violates (8)/(41)
   keeps the stored plan and is tried again 1 s later.
3. **Track** the stored plan between searches with the estimate, a critically damped law
   u = u_ff + omega^2 (r_ref - r_hat') + 2 omega (v_ref - v_hat') on the one-step prediction
   (r_hat', v_hat') under the plan's input u_ff, projected onto (8)/(41): |u| <= a_max, then
   ||v_hat + T u|| <= v_limit along the wanted velocity; the braking input where that is out of
   reach.

The certificate is still the only declaration: the mission loop's stopping rule declares whenever
(42) holds, whatever the planner flies. Each search records what it predicts in
:attr:`PlannedArrivalPlanner.reachability` (the record's ``reach_*`` columns): the plan's
lambda_max at the timeout and sqrt(eta_alpha lambda_max), the radius it could certify there.

Settings: ``[planner.planned_arrival]`` (:class:`momp_opt.config.PlannedArrivalSettings`).
Measured on Table III in docs/results/arrival.md § (i).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from momp_opt import criteria
from momp_opt.config import PlannedArrivalSettings, Scenario
from momp_opt.models import POS, VEL, SystemModel
from momp_opt.solvers.base import PlanningProblem, PlanResult
from momp_opt.solvers.block_belief import BlockModel, rollout_numpy
from momp_opt.solvers.long_horizon import LongHorizonPlanner, LongHorizonStats, Reachability
from momp_opt.solvers.long_horizon import _steps as _multiple  # the same check of (seconds / T)

#: Radii of the circles of via points around the waypoint, m.
ROUTE_RADII = (100.0, 200.0, 350.0, 500.0)
#: Bearings per circle.
ROUTE_ANGLES = 12
#: A search whose every candidate violates (8)/(41) is tried again this much later, s.
RETRY_S = 1.0

TourSource = Callable[[PlanningProblem, float, int], Sequence[np.ndarray]]
"""``tours(problem, seconds, n)``: n per-step input paths (steps, 2), m/s^2, flown from the belief for
``seconds`` (:func:`momp_opt.mission.tours.greedy_tours`)."""


def block_average(path: np.ndarray, K: int, M: int) -> np.ndarray:
    """Per-step inputs (steps, 2) averaged over blocks of K steps, cut or padded (no acceleration) to M blocks."""
    steps = np.zeros((M * K, 2))
    n = min(M * K, path.shape[0])
    steps[:n] = path[:n]
    return steps.reshape(M, K, 2).mean(axis=1)


def route_family(planner: LongHorizonPlanner, problem: PlanningProblem) -> np.ndarray:
    """Block inputs (S, M, 2) of the searched routes (module docstring), all within (8)/(41).

    Route 0 flies to the waypoint and stops there, route 1 loiters around it, then one route via
    each unknown SOP's estimate and one via each point of ``ROUTE_ANGLES`` bearings on the circles
    of ``ROUTE_RADII`` around the waypoint.
    """
    sc = planner.scenario
    x = problem.mean
    rt = np.asarray(sc.waypoint, dtype=float)
    first = [rt, rt, *planner.sop_vias(x)]
    bearings = np.arange(ROUTE_ANGLES) * (2.0 * math.pi / ROUTE_ANGLES)
    circle = np.stack([np.cos(bearings), np.sin(bearings)], axis=1)
    first += [p for radius in ROUTE_RADII for p in rt + radius * circle]
    loiter = np.zeros(len(first), dtype=bool)
    loiter[1] = True
    return planner.track(problem, np.array(first), loiter, capped=True)


def exact_rollout(planner: LongHorizonPlanner, problem: PlanningProblem, U: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Block-end positions (S, M + 1, 2) and Sigma_r (S, M, 2, 2) of plans U by the per-step EKF recursion.

    One-step sub-blocks of :func:`~momp_opt.solvers.block_belief.rollout_numpy`: (13) then (14) at
    every T-step, H at that step's planned position (tested equal to the per-step recursion).
    """
    one_step = BlockModel.from_model(planner.model, 1)
    r, _, Sig, _ = rollout_numpy(one_step, planner.model, planner.R, problem.mean, problem.cov,
                                 problem.anchor_state[:2], U, sub=planner.K)
    return r, Sig


@dataclass(frozen=True)
class ArrivalSearch:
    """The candidates of one :func:`search_arrival` and their scores.

    Attributes
    ----------
    inputs : (S, M, 2) block accelerations, m/s^2
    origin : tuple of str, per candidate: ``route``, a label of the ``extra`` starts, or ``nlp``
    d_star : (S,) d* of (42) at the last block, m (inf where (8)/(41) is violated)
    ends : (S, 2) planned positions at the end, m
    covs : (S, 2, 2) Sigma_r at the end, m^2
    violation : (S,) largest violation of (8)/(41) over the T-steps (<= 0: satisfied)
    nlp_solves, nlp_failures : int
    """

    inputs: np.ndarray
    origin: tuple[str, ...]
    d_star: np.ndarray
    ends: np.ndarray
    covs: np.ndarray
    violation: np.ndarray
    nlp_solves: int
    nlp_failures: int

    @property
    def best(self) -> int:
        """Index of the smallest d* (the first of equals)."""
        return int(np.argmin(self.d_star))

    @property
    def feasible(self) -> bool:
        """Whether any candidate satisfies (8)/(41)."""
        return bool(np.isfinite(self.d_star).any())


def search_arrival(planner: LongHorizonPlanner, problem: PlanningProblem, starts: int, iterations: int,
                   extra: Sequence[tuple[str, np.ndarray]] = ()) -> ArrivalSearch:
    """The most certifiable arrival at the planner's last block from ``problem`` (module docstring, 1).

    Parameters
    ----------
    planner : LongHorizonPlanner
        Its horizon is the time to the arrival (M blocks of K steps).
    problem : PlanningProblem
        The belief the search starts from (mean, covariance, next anchor state, speed limit).
    starts : int
        How many of the best routes by the block rollout start the arrival NLP.
    iterations : int
        SQP iterations per solve.
    extra : sequence of (label, (M, 2) inputs)
        Further candidates, each also a start of the NLP (after the routes), e.g. the stored plan.

    Returns
    -------
    ArrivalSearch
    """
    sc = planner.scenario
    eta = criteria.eta_alpha(sc.alpha)
    routes = route_family(planner, problem)
    r, Sig = planner.rollout(problem, routes)
    proxy = np.sum((r[:, -1] - sc.waypoint) ** 2, axis=-1) + eta * criteria.lambda_max(Sig[:, -1])
    cands, origin, failures = [routes], ["route"] * routes.shape[0], 0
    seeds = [routes[i] for i in np.argsort(proxy)[:starts]]
    if extra:
        cands.append(np.array([u for _, u in extra]))
        origin += [label for label, _ in extra]
        seeds += [u for _, u in extra]
    for start in seeds:
        U = planner.solve_arrival(problem, start, planner.M - 1, capped=True, max_iter=iterations)
        if U is None:
            failures += 1
            continue
        cands.append(U[None])
        origin.append("nlp")
    cands = np.concatenate(cands)
    viol = planner.violation(problem, cands, capped=True)
    r, Sig = exact_rollout(planner, problem, cands)
    ends, covs = r[:, -1], Sig[:, -1]
    dstar = np.asarray(criteria.certified_radius(np.ones((len(cands), 1)), ends[:, None], covs[:, None],
                                                 sc.waypoint, sc.alpha))
    dstar = np.where(viol <= 0.0, dstar, np.inf)
    return ArrivalSearch(cands, tuple(origin), dstar, ends, covs, viol, len(seeds), failures)


class PlannedArrivalPlanner:
    """The arrival at the timeout planned on the belief, re-planned and tracked (module docstring).

    Parameters
    ----------
    scenario : Scenario
    settings : PlannedArrivalSettings, optional
        Default: ``scenario.planner.planned_arrival``.
    model : SystemModel, optional
    name : str
        Reported name.
    tours : callable, optional
        The source of the greedy tours (:data:`TourSource`); needed when ``settings.tours`` > 0.

    Attributes
    ----------
    stats : LongHorizonStats
        ``replans`` counts the searches, ``plan_seconds`` their wall times (the record's ``replans``,
        ``replan_median_ms``), ``solves`` / ``solver_failures`` the arrival NLP solves, ``primitive_wins``
        the searches a route won, ``fallbacks`` the searches with no candidate within (8)/(41).
    reachability : Reachability
        What the last search predicts at the timeout.
    """

    def __init__(self, scenario: Scenario, settings: PlannedArrivalSettings | None = None,
                 model: SystemModel | None = None, name: str = "planned-arrival", tours: TourSource | None = None):
        s = settings if settings is not None else scenario.planner.planned_arrival
        self.scenario, self.settings, self.name = scenario, s, name
        if s.tours > 0 and tours is None:
            raise ValueError(f"planner.planned_arrival.tours = {s.tours}: the tours are flown by the mission layer; "
                             "build the planner with momp_opt.mission.tours.make (the registry's planned-arrival)")
        self.tours = tours
        self.model = model if model is not None else SystemModel.from_scenario(scenario)
        T = scenario.T
        _multiple(s.block, T, "planner.planned_arrival.block")
        if s.replan > 0:
            _multiple(s.replan, T, "planner.planned_arrival.replan")
        blocks = int(math.floor(scenario.timeout / s.block + 1e-9))
        if blocks > 400:
            raise ValueError(f"planner.planned_arrival.block: {s.block} s gives {blocks} blocks to the timeout "
                             f"{scenario.timeout} s; at most 400")
        self.eta = criteria.eta_alpha(scenario.alpha)
        self._planners: dict[int, LongHorizonPlanner] = {}
        self.stats = LongHorizonStats()
        self.reset()

    def reset(self) -> None:
        """Forget the stored plan and the mission's predictions (between missions)."""
        self._r_ref: np.ndarray | None = None  # (steps, 2) planned positions, step 0 at the search
        self._v_ref: np.ndarray | None = None  # (steps, 2) planned velocities
        self._u_ref: np.ndarray | None = None  # (steps, 2) planned accelerations
        self._k0 = 0  # the step of the stored plan's search
        self._searched = False
        self._next_search = math.inf
        self.reachability = Reachability()

    def long_horizon(self, blocks: int) -> LongHorizonPlanner:
        """The long-horizon planner of ``blocks`` blocks (its arrival NLP built once, cached)."""
        lh = self._planners.get(blocks)
        if lh is None:
            s = self.settings
            sc = self.scenario.with_planner(long_horizon={"horizon": blocks * s.block, "block": s.block,
                                                          "replan": s.block})
            lh = self._planners[blocks] = LongHorizonPlanner(sc, model=self.model)
        return lh

    def blocks_left(self, k: int) -> int:
        """Whole blocks from step k to the timeout."""
        sc = self.scenario
        return int(math.floor((sc.timeout - k * sc.T) / self.settings.block + 1e-9))

    def search(self, problem: PlanningProblem, k: int) -> ArrivalSearch | None:
        """Search from this belief at step k and store the best plan (module docstring, 1-2).

        Returns the search, or None when less than two blocks remain (the stored plan is kept).
        """
        s, sc = self.settings, self.scenario
        blocks = self.blocks_left(k)
        if blocks < 2:
            self._next_search = math.inf
            return None
        started = time.perf_counter()
        lh = self.long_horizon(blocks)
        extra = []
        if self._u_ref is not None:  # the rest of the stored plan, block-averaged and made feasible
            rest = self._u_ref[k - self._k0:k - self._k0 + blocks * lh.K]
            if rest.shape[0] == blocks * lh.K:
                extra.append(("stored", lh.repair(problem, block_average(rest, lh.K, blocks), capped=True)))
        if s.tours > 0 and not self._searched:
            extra += [("tour", lh.repair(problem, block_average(path, lh.K, blocks), capped=True))
                      for path in self.tours(problem, blocks * s.block, s.tours)]
        found = search_arrival(lh, problem, s.starts, s.iterations, extra)
        st = self.stats
        st.replans += 1
        st.solves += found.nlp_solves
        st.solver_failures += found.nlp_failures
        if not found.feasible:
            st.fallbacks += 1
            self._next_search = k * sc.T + RETRY_S
        else:
            b = found.best
            st.primitive_wins += found.origin[b] == "route"
            U = found.inputs[b]
            steps = np.repeat(U, lh.K, axis=0)  # (blocks K, 2) per-step accelerations
            self._r_ref = lh.step_positions(problem.mean, U)
            self._v_ref = problem.mean[VEL] + sc.T * np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)[:-1]])
            self._u_ref, self._k0 = steps, k
            self._next_search = k * sc.T + s.replan if s.replan > 0 else math.inf
            self.reachability.record(float(criteria.lambda_max(found.covs[b])), self.eta, sc.d, k * sc.T)
        self._searched = True
        st.plan_seconds.append(time.perf_counter() - started)
        return found

    @property
    def has_plan(self) -> bool:
        """Whether a search has stored a plan."""
        return self._r_ref is not None

    def search_due(self, problem: PlanningProblem, k: int) -> bool:
        """Whether step k searches (module docstring, 2): the first search once the estimated speed is
        within (8)'s limit, then every ``replan`` seconds (``RETRY_S`` after an infeasible one)."""
        if not self._searched:
            return float(np.hypot(*problem.mean[VEL])) <= problem.v_limit
        return k * self.scenario.T >= self._next_search - 1e-9

    def plan(self, problem: PlanningProblem) -> PlanResult:
        """u(k): track the stored plan, searching when due (module docstring)."""
        sc = self.scenario
        k = int(problem.k or 0)
        if k == 0:
            self.reset()
        v = problem.mean[VEL]
        speed_ok = float(np.hypot(*v)) <= problem.v_limit
        if self.search_due(problem, k):
            self.search(problem, k)
        if not self.has_plan:  # no plan yet: the loop's own rule where (8) cannot hold
            a, th = criteria.braking_input(v, sc.T, sc.a_max)
            return PlanResult(float(a), float(th), math.nan, feasible=speed_ok)
        return self.track(problem, k)

    def reference(self, k: int, n: int, stride: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The stored plan seen from step k at the interval ``stride`` T, for n such steps (module docstring, 3).

        Returns
        -------
        r_ref, v_ref : (n, 2) ndarray
            The planned position and velocity at the end of step j (mission step k + (j + 1) stride);
            the waypoint and rest past the plan's end.
        u_ff : (n, 2) ndarray
            The plan's mean acceleration over step j (zero past its end), m/s^2.
        """
        sc = self.scenario
        if not self.has_plan:
            raise ValueError("no stored plan: search first")
        end = (k - self._k0) + stride * (np.arange(n) + 1)  # indices into the plan at the steps' ends
        inside = end < self._r_ref.shape[0]
        idx = np.minimum(end, self._r_ref.shape[0] - 1)
        r_ref = np.where(inside[:, None], self._r_ref[idx], np.asarray(sc.waypoint, dtype=float))
        v_ref = np.where(inside[:, None], self._v_ref[idx], 0.0)
        start = k - self._k0
        u_ff = block_average(self._u_ref[start:start + stride * n], stride, n)  # zero past the plan's end
        return r_ref, v_ref, u_ff

    def track(self, problem: PlanningProblem, k: int) -> PlanResult:
        """The tracking law of the module docstring (3) at step k, within (8)/(41)."""
        sc = self.scenario
        r_ref, v_ref, u_ff = self.reference(k, 1)
        u, feasible = track_stacked(problem.mean[None, POS], problem.mean[None, VEL], np.array([problem.v_limit]),
                                    r_ref, v_ref, u_ff, sc.T, sc.a_max, self.settings.omega)
        a = float(np.hypot(*u[0]))
        return PlanResult(a, float(math.atan2(u[0, 1], u[0, 0])) if a > 0 else 0.0, math.nan,
                          feasible=bool(feasible[0]))


def track_stacked(r: np.ndarray, v: np.ndarray, v_limit: np.ndarray, r_ref: np.ndarray, v_ref: np.ndarray,
                  u_ff: np.ndarray, T: float, a_max: float, omega: float) -> tuple[np.ndarray, np.ndarray]:
    """The tracking law of the module docstring (3) for B rows at once, within (8)/(41).

    Parameters
    ----------
    r, v : (B, 2) ndarray
        The estimated position and velocity, m, m/s.
    v_limit : (B,) ndarray
        The speed limit of (8) (v'_max of (41) where capped), m/s.
    r_ref, v_ref, u_ff : (2,) or (B, 2) ndarray
        The plan at the end of the step and its acceleration over it.
    T : float
        The step, s.
    a_max, omega : float
        The acceleration bound, m/s^2, and the law's natural frequency, rad/s.

    Returns
    -------
    u : (B, 2) ndarray
        The acceleration, m/s^2: u_ff + omega^2 (r_ref - r') + 2 omega (v_ref - v') on the one-step
        prediction (r', v') under u_ff, scaled to |u| <= a_max, then to ||v + T u|| <= v_limit along
        the wanted velocity; the braking input of :func:`momp_opt.criteria.braking_input` where that
        needs more than a_max.
    feasible : (B,) bool
        Whether ||v + T u|| <= v_limit holds (false only where even braking cannot reach it).
    """
    r1 = r + T * v + 0.5 * T ** 2 * u_ff
    v1 = v + T * u_ff
    u = u_ff + omega ** 2 * (r_ref - r1) + 2.0 * omega * (v_ref - v1)
    n = np.hypot(u[:, 0], u[:, 1])
    u = np.where((n > a_max)[:, None], u * (a_max * (1 - 1e-12) / np.where(n > 0, n, 1.0))[:, None], u)
    vn = v + T * u
    speed = np.hypot(vn[:, 0], vn[:, 1])
    limit = v_limit * (1 - 1e-12)
    over = speed > limit
    feasible = np.ones(r.shape[0], dtype=bool)
    if over.any():  # the largest speed within (8) along the wanted velocity
        u2 = (vn * (limit / np.where(over, speed, 1.0))[:, None] - v) / T
        fits = np.hypot(u2[:, 0], u2[:, 1]) <= a_max
        sp = np.hypot(v[:, 0], v[:, 1])
        th = np.arctan2(-v[:, 1], -v[:, 0])  # criteria.braking_input, row by row
        brake = np.where((sp > 0)[:, None], np.minimum(a_max, sp / T)[:, None] * np.stack([np.cos(th), np.sin(th)], 1),
                         0.0)
        u = np.where((over & fits)[:, None], u2, np.where(over[:, None], brake, u))
        vb = v + T * u
        feasible = ~over | fits | (np.hypot(vb[:, 0], vb[:, 1]) <= v_limit)
    return u, feasible
