"""Exhaustive gridded search of the greedy problem (40), as in the paper (Section IV-C).

The candidate set is a in [0, a_max] (n_accel levels, a = 0 once) x theta in [-pi, pi)
(n_heading levels). Everything that depends only on the candidate (g_r(u), Q_pv(u)) is computed
once at construction; each step evaluates J1 for the candidates satisfying (8) and, only when
w2 > 0, their J2 through the batched belief update of :mod:`momp_opt.belief`.
"""

from __future__ import annotations

import numpy as np

from momp_opt import belief, criteria
from momp_opt.config import Scenario
from momp_opt.models import SystemModel, accel_vector
from momp_opt.objectives import J1, weighted_cost
from momp_opt.solvers.base import PlanningProblem, PlanResult


def input_grid(a_max: float, n_accel: int, n_heading: int) -> tuple[np.ndarray, np.ndarray]:
    """Candidate (a, theta) pairs: a = 0 once, then (n_accel - 1) levels in (0, a_max] x headings.

    Returns two arrays of shape (1 + (n_accel - 1) n_heading,).
    """
    levels = np.linspace(0.0, a_max, n_accel)[1:]
    headings = -np.pi + 2.0 * np.pi * np.arange(n_heading) / n_heading
    aa, tt = np.meshgrid(levels, headings, indexing="ij")
    return np.concatenate([[0.0], aa.ravel()]), np.concatenate([[0.0], tt.ravel()])


class GridPlanner:
    """The paper's exhaustive search over a fixed input grid.

    Parameters
    ----------
    scenario : Scenario
        Supplies T, a_max, the grid resolution and R.
    n_accel, n_heading : int, optional
        Override the scenario's grid resolution.
    """

    name = "grid"

    def __init__(self, scenario: Scenario, n_accel: int | None = None, n_heading: int | None = None):
        self.scenario = scenario
        self.model = SystemModel.from_scenario(scenario)
        self.R = np.diag(scenario.measurement_variances)
        self.a, self.theta = input_grid(
            scenario.a_max,
            n_accel or scenario.planner.n_accel,
            n_heading or scenario.planner.n_heading,
        )
        self.accel = accel_vector(self.a, self.theta)
        self.Q_pv = self.model.Q_pv(self.a, self.theta)
        self._q_rr = tuple(np.ascontiguousarray(self.Q_pv[:, i, j]) for i, j in ((0, 0), (0, 1), (1, 1)))

    @property
    def n_candidates(self) -> int:
        """Number of grid candidates."""
        return self.a.size

    def costs(self, problem: PlanningProblem, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        """w1 J1 + w2 J2 for the candidates ``idx`` (vectorised); J2 only evaluated when w2 != 0."""
        sc = self.scenario
        accel = self.accel[idx]
        j1 = J1(belief.predicted_positions(problem.mean, accel, sc.T), sc.waypoint)
        j2 = None
        if problem.w2 != 0.0:
            xx, _, yy = belief.posterior_position_terms(
                self.model, problem.mean, problem.cov, accel, *(q[idx] for q in self._q_rr),
                problem.anchor_state, self.R,
            )
            j2 = xx + yy  # J2 = tr Sigma_r(k+1|k+1)
        return weighted_cost(problem.w1, j1, problem.w2, j2)

    def feasible(self, problem: PlanningProblem) -> np.ndarray:
        """Boolean mask of the candidates satisfying (8) with the problem's speed limit."""
        return criteria.next_speed(problem.mean[2:4], self.accel, self.scenario.T) <= problem.v_limit

    def plan(self, problem: PlanningProblem) -> PlanResult:
        """Minimise the weighted cost over the feasible grid; brake if nothing is feasible."""
        mask = self.feasible(problem)
        idx = slice(None) if mask.all() else np.flatnonzero(mask)
        if not isinstance(idx, slice) and idx.size == 0:
            a, theta = criteria.braking_input(problem.mean[2:4], self.scenario.T, self.scenario.a_max)
            return PlanResult(a, theta, float("nan"), feasible=False)
        cost = self.costs(problem, idx)
        best = int(np.argmin(cost))
        i = best if isinstance(idx, slice) else int(idx[best])
        return PlanResult(float(self.a[i]), float(self.theta[i]), float(cost[best]))
