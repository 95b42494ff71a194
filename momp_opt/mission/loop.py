"""The closed loop of Fig. 4, once: stop test -> weights -> next anchor -> plan -> truth -> estimator.

:func:`run_mission` flies one mission. Studies that need what happens inside the loop (the
beliefs, the planning problems posed, the plans) subscribe with ``on_step`` and receive a
:class:`StepEvent` per planning step instead of copying the loop.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from momp_opt.config import Scenario
from momp_opt.estimation import make_estimator
from momp_opt.estimation.ekf import Gaussian, covariance_is_valid
from momp_opt.estimation.mixture import GaussianMixture, position_components
from momp_opt.estimation.smoother import wants_restart
from momp_opt.mission.record import (
    STATUS_DECLARED,
    STATUS_DIVERGED,
    STATUS_TIMEOUT,
    MissionResult,
    allocate_record,
    fill_stopping_bounds,
    mission_result,
    nees_stacked,
    sop_position_index,
    store_step,
    trim_record,
)
from momp_opt.mission.step import StoppingRule, next_anchor_state, planning_terms, stop_test
from momp_opt.mission.truth import MissionNoise, TruthSimulator, initial_belief
from momp_opt.models import POS, SystemModel
from momp_opt.solvers.base import Planner, PlanningProblem, PlanResult, make_planner
from momp_opt.strategies import StopDecision, Strategy


@dataclass(frozen=True, slots=True)
class StepEvent:
    """One planning step k of the closed loop (Fig. 4), from t = k T to (k + 1) T.

    Passed to the ``on_step`` observer of :func:`run_mission` after the input has been applied to
    the truth and the next pseudoranges drawn, before the estimator's prediction and update. The
    arrays are the loop's own (never modified afterwards); copy them to change them.

    Attributes
    ----------
    k : int
        Step index, 0 .. steps - 1.
    t : float
        k T, s.
    truth : (n,) ndarray
        True joint state x(k) of (13) at t.
    belief : Gaussian
        The posterior x_hat(k|k), Sigma(k|k) the step planned from (the estimator, (13)-(14)).
    indicator : float
        s = eta_alpha kappa lambda_max(Sigma_r) - d^2 of (48).
    stop : StopDecision
        The stopping test at this step (not ``done``: a step that stops plans nothing); its ``bound``
        is the certificate of (42) where evaluated, else NaN.
    problem : PlanningProblem
        The problem posed, eq. (40): belief, next anchor state, weights (w1, w2), speed limit (8)/(41).
    plan : PlanResult
        The planner's answer; (plan.a, plan.theta) is the input u(k) applied.
    next_measurement : (m + 1,) ndarray
        The pseudoranges (12) z(k + 1) drawn after the step, anchor first.
    next_anchor : (4,) ndarray
        The true anchor state at k + 1, used by the update with z(k + 1).
    """

    k: int
    t: float
    truth: np.ndarray
    belief: Gaussian
    indicator: float
    stop: StopDecision
    problem: PlanningProblem
    plan: PlanResult
    next_measurement: np.ndarray
    next_anchor: np.ndarray

    @property
    def weights(self) -> tuple[float, float]:
        """(w1, w2) of the cost w1 J1 + w2 J2 of (40) at this step."""
        return self.problem.w1, self.problem.w2


StepObserver = Callable[[StepEvent], object]


def run_mission(
    scenario: Scenario,
    strategy: str,
    seed: int,
    planner: Planner | None = None,
    record: bool = True,
    on_step: StepObserver | None = None,
    model: SystemModel | None = None,
) -> MissionResult:
    """Fly one mission in closed loop (Fig. 4).

    At each step k, on the posterior x_hat(k|k), Sigma(k|k): stop if the filter diverged; run the
    strategy's stopping test ((48) then the certificate (42); naive: the declare radius); stop at
    the timeout; else pose the planning problem (40) with the strategy's weights, the speed limit
    (8)/(41) and the anchor's next state, plan u(k), move the truth (1)-(11), draw the pseudoranges
    (12) and run the estimator's prediction (13) and update (14).

    Parameters
    ----------
    scenario : Scenario
    strategy : str
        ``naive``, ``momp`` or ``adaptive``.
    seed : int
        Fixes the prior draw, process noise and measurement noise (common random numbers).
    planner : Planner, optional
        Defaults to the grid planner of the scenario.
    record : bool
        Keep the per-step history (its certified radius d*(k), a diagnostic, is computed when first
        read: :meth:`momp_opt.mission.record.StepRecord.defer_certified_radius`).
    on_step : callable, optional
        Called once per planning step, in order k = 0 .. steps - 1, with a :class:`StepEvent`
        (its return value is ignored; an exception it raises ends the mission and propagates).
    model : SystemModel, optional
        ``SystemModel.from_scenario(scenario)``, for callers that already have one (built here
        otherwise); the estimator and the truth use it.

    Returns
    -------
    MissionResult
    """
    started = time.perf_counter()
    sc = scenario
    strat = Strategy.from_name(strategy, sc)
    if model is None:
        model = SystemModel.from_scenario(sc)
    elif model.n_sops != sc.n_sops or model.T != sc.T:
        raise ValueError(f"run_mission: model has n_sops={model.n_sops}, T={model.T}; "
                         f"the scenario has n_sops={sc.n_sops}, T={sc.T}")
    planner = planner if planner is not None else make_planner("grid", sc, model=model)
    ekf = make_estimator(sc.estimator, model, sc.measurement_variances)
    noise = MissionNoise.from_seed(seed, sc)
    truth = TruthSimulator(sc, model, noise)

    K = sc.n_steps
    T = sc.T
    sop_pos_idx = sop_position_index(sc.n_sops)
    rec = allocate_record(K + 1, sc.n_sops) if record else None
    nees_pos = np.full(K + 1, np.nan)
    nees_full = np.full(K + 1, np.nan)
    nis_series = np.full(K + 1, np.nan)
    comp_series = np.full(K + 1, np.nan)  # live components after each update (1: a Gaussian belief)

    attach_truth = getattr(ekf, "attach_truth", None)  # a diagnostic oracle reads the simulated truth
    if attach_truth is not None:
        attach_truth(truth)
    seed_filter = getattr(ekf, "seed", None)  # a particle filter draws its own stream, from the mission seed
    if seed_filter is not None:
        seed_filter(seed)
    bel = initial_belief(sc, noise)
    initialize = getattr(ekf, "initialize", None)  # a Gaussian-sum filter splits the prior
    if initialize is not None:
        bel = initialize(bel)
    bel, nis = ekf.update(bel, truth.measure(), truth.anchor)
    schedule = getattr(ekf, "schedule", None)  # an estimator that re-linearises its history says when
    status = STATUS_TIMEOUT
    rule = StoppingRule(sc.stopping, sc.alpha, K)
    infeasible = fallback = 0
    k = 0
    while True:
        if not (covariance_is_valid(bel.cov) and np.all(np.isfinite(bel.mean))):
            status = STATUS_DIVERGED
            break
        components = position_components(bel) if isinstance(bel, GaussianMixture) else None
        ind, decision = stop_test(strat, bel.mean[POS], bel.cov[POS, POS], components)
        if schedule is not None and schedule.due(k, ind, decision):  # re-linearise the history (ieks)
            bel = ekf.relinearise(bel)
            ind, decision = stop_test(strat, bel.mean[POS], bel.cov[POS, POS], components)
            if wants_restart(ekf.settings, schedule, k, decision):  # a declaration is near: the second start
                restarted = ekf.restart(bel)
                if restarted is not bel:
                    bel = restarted
                    ind, decision = stop_test(strat, bel.mean[POS], bel.cov[POS, POS], components)
        Sigma_r = bel.cov[POS, POS]
        r_hat = bel.mean[POS]
        err = (truth.x - bel.mean)[None]
        nees_full[k] = nees_stacked(err, bel.cov[None])[0]
        nees_pos[k] = nees_stacked(err[:, POS], Sigma_r[None])[0]
        nis_series[k] = nis
        comp_series[k] = bel.n_components if isinstance(bel, GaussianMixture) else 1
        declare = rule.declare(k, decision) and (schedule is None or schedule.allows(k, decision))
        if rec is not None:
            store_step(rec, k, T * k, truth.x, bel, ind, decision.bound, nis, sop_pos_idx, scenario=sc)
        if declare:
            status = STATUS_DECLARED
            break
        if k >= K:
            break
        # The anchor is known at all times: the planner uses its (deterministic) next clock state.
        problem = PlanningProblem(bel.mean, bel.cov, next_anchor_state(truth.anchor, T),
                                  *planning_terms(strat, r_hat, ind), speed_capped=getattr(strat, "speed_capped", None),
                                  certify=getattr(strat, "name", "") != "naive", k=k, strategy=strat, belief=bel,
                                  seed=seed)
        plan = planner.plan(problem)
        infeasible += not plan.feasible
        fallback += plan.fallback
        if rec is not None:
            rec.input[k] = (plan.a, plan.theta)
            rec.feasible[k] = plan.feasible
        x_k = truth.x
        truth.step(plan.a, plan.theta)
        z = truth.measure()
        if on_step is not None:
            on_step(StepEvent(k, T * k, x_k, bel, ind, decision, problem, plan, z, truth.anchor))
        bel = ekf.predict(bel, plan.a, plan.theta)
        try:
            bel, nis = ekf.update(bel, z, truth.anchor)
        except np.linalg.LinAlgError:
            k += 1
            status = STATUS_DIVERGED
            break
        k += 1

    if (schedule is not None and status != STATUS_DIVERGED and schedule.settings.at_end
            and not schedule.fresh(k)):  # the final belief, re-linearised: the record's d* is of it
        bel = ekf.relinearise(bel)
        err = (truth.x - bel.mean)[None]
        nees_full[k] = nees_stacked(err, bel.cov[None])[0]
        nees_pos[k] = nees_stacked(err[:, POS], bel.cov[None, POS, POS])[0]
        if rec is not None:
            store_step(rec, k, T * k, truth.x, bel, rec.indicator[k], rec.stopping_bound[k], nis, sop_pos_idx,
                       scenario=sc)
    if rec is not None:
        rec = trim_record(rec, k + 1 if status != STATUS_DIVERGED else k)
        if rec.t.size and np.isnan(rec.stopping_bound).any():
            fill_stopping_bounds(rec, sc)
    return mission_result(
        sc, strategy, seed, getattr(planner, "name", type(planner).__name__), status, k, truth.x, bel.mean,
        bel.cov, infeasible, fallback, time.perf_counter() - started, nees_pos, nees_full, nis_series, rec,
        final_components=position_components(bel), planner=planner, components_series=comp_series,
        estimator=ekf,
    )
