"""Greedy information tours flown from a belief: starts for the planned-arrival planner's search.

The arrival NLP of :mod:`momp_opt.solvers.planned_arrival` is strongly non-convex, and in the
simulated Table III its best starts are the paths greedy adaptive MOMP flies, the paper's
information tour, not the route family (docs/results/arrival.md § (k)). A planner cannot fly
the mission's own greedy tour without flying the mission, but it can fly tours in simulation
from its belief: :func:`greedy_tours` takes the belief's mean as the simulated truth and draws
each simulated estimate from the belief's UAV and SOP blocks (:func:`belief_scenario`), with the
simulation's seeds 0 .. n - 1, and flies adaptive MOMP (the grid search of (40), the EKF) for the
time left. Nothing of the mission's truth is used, and the tours are a function of the belief.

:func:`make` is the registry factory of ``planned-arrival``: it builds the planner with this
module's tours as its :data:`~momp_opt.solvers.planned_arrival.TourSource` (the tours simulate
missions, so they sit in the mission layer, above the planner).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from momp_opt.config import Scenario
from momp_opt.mission.loop import run_mission
from momp_opt.mission.record import StepRecord
from momp_opt.models import SOP_DIM, UAV_DIM, SystemModel
from momp_opt.solvers.base import PlanningProblem
from momp_opt.solvers.planned_arrival import PlannedArrivalPlanner, TourSource


def belief_scenario(scenario: Scenario, problem: PlanningProblem, seconds: float) -> Scenario:
    """The scenario of a simulated mission from this belief, ``seconds`` long (module docstring).

    The truth's initial UAV and SOP states are the belief's mean x_hat(k|k); the prior of the UAV
    is the belief's UAV block of Sigma(k|k) and that of SOP j its own 4 x 4 block (the cross terms
    are dropped); the anchor is at its state of step k (``problem.anchor_state`` is that of k + 1);
    the estimator is the EKF. Everything else is the scenario's.
    """
    sc = scenario
    x, P = problem.mean, problem.cov
    anchor = np.array(problem.anchor_state, dtype=float)
    anchor[2] -= sc.T * anchor[3]  # the inverse of next_anchor_state

    def block(j: int) -> slice:
        return slice(UAV_DIM + SOP_DIM * j, UAV_DIM + SOP_DIM * (j + 1))

    sops = tuple(dataclasses.replace(s, state=x[block(j)].copy(), prior_covariance=P[block(j), block(j)].copy())
                 for j, s in enumerate(sc.sops))
    return dataclasses.replace(sc, timeout=float(seconds), uav_state=x[:UAV_DIM].copy(),
                               uav_prior_covariance=P[:UAV_DIM, :UAV_DIM].copy(), sops=sops,
                               anchor=dataclasses.replace(sc.anchor, state=anchor),
                               estimator=dataclasses.replace(sc.estimator, kind="ekf"))


def greedy_tours(scenario: Scenario, problem: PlanningProblem, seconds: float, n: int,
                 model: SystemModel | None = None) -> list[np.ndarray]:
    """The inputs greedy adaptive MOMP flies on n simulated missions from this belief (module docstring).

    Returns
    -------
    list of (steps, 2) ndarray
        Per mission (seed 0 .. n - 1 of :func:`belief_scenario`'s scenario), the applied
        accelerations a (cos theta, sin theta), m/s^2, one row per T-step until it ends (the
        timeout ``seconds``, or a declaration).
    """
    sim = belief_scenario(scenario, problem, seconds)
    return [applied_accelerations(run_mission(sim, "adaptive", seed, model=model).record) for seed in range(n)]


def applied_accelerations(record: StepRecord) -> np.ndarray:
    """The accelerations a (cos theta, sin theta) a mission applied, (steps, 2) m/s^2 (the last row,
    the declaration or timeout step, applies none)."""
    a, th = record.input[:-1, 0], record.input[:-1, 1]
    return np.stack([a * np.cos(th), a * np.sin(th)], axis=1)


def make(name: str, scenario: Scenario, horizon: int = 1, model: SystemModel | None = None) -> PlannedArrivalPlanner:
    """Registry factory of ``planned-arrival`` (the horizon is the timeout: ``--horizon`` must stay 1)."""
    if horizon != 1:
        raise ValueError(f"--horizon: the planned-arrival planner plans to the timeout "
                         f"(planner.planned_arrival); got {horizon}")
    model = model if model is not None else SystemModel.from_scenario(scenario)
    return PlannedArrivalPlanner(scenario, model=model, name=name, tours=tour_source(scenario, model))


def tour_source(scenario: Scenario, model: SystemModel) -> TourSource:
    """:func:`greedy_tours` on this scenario and model, as a planner's ``tours`` argument."""
    def tours(problem: PlanningProblem, seconds: float, n: int) -> list[np.ndarray]:
        return greedy_tours(scenario, problem, seconds, n, model)
    return tours
