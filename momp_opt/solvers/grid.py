"""Exhaustive gridded search of the greedy problem (40), as in the paper (Section IV-C).

The candidate set is a in [0, a_max] (n_accel levels, a = 0 once) x theta in [-pi, pi)
(n_heading levels). Everything that depends only on the candidate (g_r(u), Q_pv(u)) is computed
once at construction; each step evaluates J1 for the candidates satisfying (8) and, only when
w2 > 0, their J2 through the batched belief update of :mod:`momp_opt.belief`. The feasibility mask
of (8) is :func:`momp_opt.criteria.satisfies_constraints`. :func:`make` is the registry factory of
``grid`` (:func:`momp_opt.solvers.base.make_planner`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from momp_opt import belief, criteria
from momp_opt.config import Scenario
from momp_opt.models import SOP_DIM, UAV_DIM, SystemModel, accel_vector, transition_pairs
from momp_opt.objectives import J1, weighted_cost
from momp_opt.solvers._grid_kernels import plan_rows
from momp_opt.solvers.base import Planner, PlanningProblem, PlanResult
from momp_opt.solvers.blocking import with_move_blocking


def input_grid(a_max: float, n_accel: int, n_heading: int) -> tuple[np.ndarray, np.ndarray]:
    """Candidate (a, theta) pairs: a = 0 once, then (n_accel - 1) levels in (0, a_max] x headings.

    Returns two arrays of shape (1 + (n_accel - 1) n_heading,).
    """
    levels = np.linspace(0.0, a_max, n_accel)[1:]
    headings = -np.pi + 2.0 * np.pi * np.arange(n_heading) / n_heading
    aa, tt = np.meshgrid(levels, headings, indexing="ij")
    return np.concatenate([[0.0], aa.ravel()]), np.concatenate([[0.0], tt.ravel()])


@dataclass(frozen=True)
class StackedPlan:
    """Answers of :meth:`GridPlanner.plan_stacked`, one row per problem.

    Attributes
    ----------
    a, theta : (B,) the inputs u(k)
    cos_t, sin_t : (B,) cos/sin of theta (as :func:`math.cos` gives them)
    cost : (B,) w1 J1 + w2 J2 at the input (NaN where nothing was feasible)
    feasible : (B,) bool, False where no candidate satisfied (8) and the braking input was applied
    index : (B,) grid index of the chosen candidate (meaningless where not feasible)
    """

    a: np.ndarray
    theta: np.ndarray
    cos_t: np.ndarray
    sin_t: np.ndarray
    cost: np.ndarray
    feasible: np.ndarray
    index: np.ndarray


class GridPlanner:
    """The paper's exhaustive search over a fixed input grid.

    Parameters
    ----------
    scenario : Scenario
        Supplies T, a_max, the grid resolution and R.
    n_accel, n_heading : int, optional
        Override the scenario's grid resolution.
    model : SystemModel, optional
        The scenario's model (13), if already built (else built from ``scenario``).
    """

    name = "grid"

    def __init__(
        self,
        scenario: Scenario,
        n_accel: int | None = None,
        n_heading: int | None = None,
        model: SystemModel | None = None,
    ):
        self.scenario = scenario
        self.model = model if model is not None else SystemModel.from_scenario(scenario)
        self.R = np.diag(scenario.measurement_variances)
        self.a, self.theta = input_grid(
            scenario.a_max,
            n_accel or scenario.planner.n_accel,
            n_heading or scenario.planner.n_heading,
        )
        self.accel = accel_vector(self.a, self.theta)
        self.Q_pv = self.model.Q_pv(self.a, self.theta)
        self._q_rr = tuple(np.ascontiguousarray(self.Q_pv[:, i, j]) for i, j in ((0, 0), (0, 1), (1, 1)))
        T = scenario.T
        # Candidate constants of the stacked path: r_hat(k+1|k) = (r + T v) + T^2/2 g_r(u), v + T g_r(u).
        self._half_g = tuple(np.ascontiguousarray(0.5 * T**2 * self.accel[:, i]) for i in range(2))
        self._T_g = tuple(np.ascontiguousarray(T * self.accel[:, i]) for i in range(2))
        # cos/sin of each candidate heading as math.cos gives them (the filter and truth use these).
        self._cos = np.array([math.cos(t) for t in self.theta])
        self._sin = np.array([math.sin(t) for t in self.theta])
        self._max_offset = float(np.max(np.hypot(*self._half_g))) * (1.0 + 1e-9)
        self._T_amax = float(np.max(np.hypot(*self._T_g)))
        self._a = np.ascontiguousarray(self.a, dtype=float)
        self._Rd = np.ascontiguousarray(np.diag(self.R), dtype=float)
        self.prune = True  # skip candidates that provably cannot win (w1 > 0); False evaluates all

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
        sc = self.scenario
        return criteria.satisfies_constraints(self.a, self.accel, problem.mean[2:4], sc.T, sc.a_max, problem.v_limit)

    def plan(self, problem: PlanningProblem) -> PlanResult:
        """Minimise the weighted cost over the feasible grid; brake if nothing is feasible.

        The B = 1 case of :meth:`plan_stacked` (identical bits to the lockstep engine).
        """
        out = self.plan_stacked(
            problem.mean[None], problem.cov[None], np.asarray(problem.anchor_state, dtype=float)[None],
            np.array([problem.w1], dtype=float), np.array([problem.w2], dtype=float),
            np.array([problem.v_limit], dtype=float),
        )
        return PlanResult(float(out.a[0]), float(out.theta[0]), float(out.cost[0]), feasible=bool(out.feasible[0]))

    def plan_stacked(
        self,
        mean: np.ndarray,
        cov: np.ndarray,
        anchor_state: np.ndarray,
        w1: np.ndarray,
        w2: np.ndarray,
        v_limit: np.ndarray,
    ) -> StackedPlan:
        """Plan for B stacked problems at once; row b equals :meth:`plan` of problem b bit for bit.

        Parameters
        ----------
        mean : (B, n), cov : (B, n, n), anchor_state : (B, 4)
            The beliefs x(k|k), Sigma(k|k) and the anchor states at k+1.
        w1, w2 : (B,) cost weights of (39)
        v_limit : (B,) speed limits of (8)

        Returns
        -------
        StackedPlan
            Per row: the input (a, theta), cos/sin of theta, the cost and whether (8) was satisfiable.

        Notes
        -----
        One compiled call, :func:`momp_opt.solvers._grid_kernels.plan_rows`, does a row at a time:
        the mask of (8), J1 of every candidate, and where w2 != 0 J2 of the feasible candidates one
        candidate at a time with the operations of
        :func:`momp_opt.belief.posterior_position_terms_stacked` (the same bits), so a row's costs do
        not depend on the other rows. The minimiser is the first feasible candidate of least cost
        (as ``np.argmin`` over the feasible subset). When w1 > 0 and w2 > 0 (MOMP; adaptive MOMP's sigmoid weights)
        and ``self.prune``, candidates that provably cost more than the least-J1 candidate are
        skipped (the lower bound of :func:`momp_opt.belief.j2_lower_bound_stacked`); this never
        changes the answer, only the work.
        """
        sc = self.scenario
        T = sc.T
        best, cost, any_feasible, _ = self.search_rows(mean, cov, anchor_state, w1, w2, v_limit)
        a = self.a[best]
        theta = self.theta[best]
        cos_t, sin_t = self._cos[best], self._sin[best]
        for b in np.flatnonzero(~any_feasible):
            a[b], theta[b] = criteria.braking_input(mean[b, 2:4], T, sc.a_max)
            cos_t[b], sin_t[b] = math.cos(theta[b]), math.sin(theta[b])
        return StackedPlan(a, theta, cos_t, sin_t, cost, any_feasible, best)

    def search_rows(
        self, mean: np.ndarray, cov: np.ndarray, anchor_state: np.ndarray, w1: np.ndarray, w2: np.ndarray,
        v_limit: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The compiled search of :meth:`plan_stacked`: (best index, cost, any feasible, J2 evaluations) per row.

        :func:`momp_opt.solvers._grid_kernels.plan_rows` on this grid's constants; the fourth
        array counts the candidates whose J2 was evaluated (what pruning saved is visible there).
        """
        sc = self.scenario
        t_rows, t_cols, t_vals = transition_pairs(self.model)
        f = np.ascontiguousarray
        return plan_rows(
            f(mean, dtype=float), f(cov, dtype=float), f(anchor_state, dtype=float), f(w1, dtype=float),
            f(w2, dtype=float), f(v_limit, dtype=float),
            self._a, *self._half_g, *self._T_g, *self._q_rr, float(sc.T), float(sc.a_max), self._T_amax,
            float(sc.waypoint[0]), float(sc.waypoint[1]), self._Rd, t_rows, t_cols, t_vals, self.model.Q_fixed,
            UAV_DIM, SOP_DIM, self._max_offset, belief.BOUND_BALANCE, bool(self.prune),
        )

    def _feasible_stacked(self, mean: np.ndarray, v_limit: np.ndarray) -> np.ndarray:
        """(B, C) mask of (8), :func:`momp_opt.criteria.satisfies_constraints` as :meth:`feasible` calls it.

        Rows whose speed is clearly inside (||v|| + T a_max below v_limit by a relative 1e-9, far more
        than the round-off of the test) are all-feasible without evaluating it per candidate (every
        candidate has 0 <= a <= a_max).
        """
        sc = self.scenario
        v = mean[:, 2:4]
        speed = np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1])
        inside = (speed + self._T_amax) * (1.0 + 1e-9) < v_limit
        feasible = np.ones((mean.shape[0], self.n_candidates), dtype=bool)
        rows = np.flatnonzero(~inside)
        if rows.size:
            feasible[rows] = criteria.satisfies_constraints(self.a, self.accel, mean[rows, None, 2:4], sc.T, sc.a_max,
                                                            v_limit[rows, None])
        return feasible


def make(name: str, scenario: Scenario, horizon: int = 1, model: SystemModel | None = None) -> Planner:
    """The registry factory of ``grid``: :class:`GridPlanner` on the scenario's grid.

    Wrapped in :class:`momp_opt.solvers.blocking.MoveBlocking` when ``planner.move_block`` > 1.

    Parameters
    ----------
    name : str
        ``grid``.
    scenario : Scenario
    horizon : int
        Must be 1: the grid search is the paper's greedy planner.
    model : SystemModel, optional
        The scenario's model (13), if already built.

    Raises
    ------
    ValueError
        For a horizon other than 1.
    """
    if horizon != 1:
        raise ValueError(f"horizon: the grid solver is greedy (horizon 1), got {horizon}")
    return with_move_blocking(GridPlanner(scenario, model=model), scenario)
