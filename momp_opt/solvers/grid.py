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
from momp_opt.estimation.ekf import ekf_predict_stacked
from momp_opt.models import (
    SystemModel,
    accel_vector,
    jacobian_stacked,
    pseudorange_stacked,
    sop_positions_stacked,
    transition_cov_stacked,
)
from momp_opt.objectives import J1, weighted_cost
from momp_opt.solvers._grid_kernels import j2_argmin_rows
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


@dataclass(frozen=True)
class PruningBounds:
    """Per J2 row of :meth:`GridPlanner.plan_stacked`: which candidates provably cannot win.

    Where ``active``, a candidate c other than ``least_j1`` is skipped when
    w1 J1(c) + ``w2_lower`` > ``upper`` (:meth:`GridPlanner._pruning_bounds`); ``least_j1`` is
    always evaluated.
    """

    active: np.ndarray
    w2_lower: np.ndarray
    upper: np.ndarray
    least_j1: np.ndarray

    @classmethod
    def none(cls, rows: int) -> PruningBounds:
        """Bounds that skip nothing, for ``rows`` rows (filled in where pruning applies)."""
        return cls(np.zeros(rows, dtype=bool), np.zeros(rows), np.zeros(rows), np.zeros(rows, dtype=np.int64))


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
        J1 and (8) are evaluated for every candidate. J2 (only for rows with w2 != 0) is evaluated
        on each row's feasible candidates, one candidate at a time, by the compiled
        :func:`momp_opt.solvers._grid_kernels.j2_argmin_rows`: the operations of
        :func:`momp_opt.belief.posterior_position_terms_stacked` (the same bits), so a row's costs do
        not depend on the other rows. The minimiser is the first feasible candidate of least cost
        (as ``np.argmin`` over the feasible subset). When w1 > 0 (MOMP) and ``self.prune``,
        candidates that provably cost more than the least-J1 candidate are skipped
        (:meth:`_pruning_bounds`); this never changes the answer, only the work.
        """
        sc = self.scenario
        B = mean.shape[0]
        T = sc.T
        r0 = mean[:, 0:2] + T * mean[:, 2:4]
        rx = r0[:, 0:1] + self._half_g[0]
        ry = r0[:, 1:2] + self._half_g[1]
        feasible = self._feasible_stacked(mean, v_limit)
        ex = rx - sc.waypoint[0]
        ey = ry - sc.waypoint[1]
        j1 = ex * ex + ey * ey
        best = np.zeros(B, dtype=np.int64)
        cost = np.full(B, np.nan)
        any_feasible = feasible.any(axis=1)
        j1_rows = np.flatnonzero(any_feasible & (w2 == 0.0))
        if j1_rows.size:
            f = feasible[j1_rows]
            c = np.where(f, w1[j1_rows, None] * j1[j1_rows], np.inf)
            pick = np.argmin(c, axis=1)
            lost = ~f[np.arange(pick.size), pick]  # every feasible cost infinite: the first feasible one
            pick[lost] = np.argmax(f[lost], axis=1)
            best[j1_rows] = pick
            cost[j1_rows] = c[np.arange(pick.size), pick]
        j2_rows = np.flatnonzero(any_feasible & (w2 != 0.0))
        if j2_rows.size:
            bounds = PruningBounds.none(j2_rows.size)
            prune = j2_rows[(w1[j2_rows] > 0.0) & np.isfinite(w1[j2_rows]) & np.isfinite(w2[j2_rows])]
            if self.prune and prune.size:
                at = np.searchsorted(j2_rows, prune)
                w2lb, upper, c1, usable = self._pruning_bounds(prune, mean, cov, anchor_state, w1, w2, j1, feasible,
                                                               rx, ry)
                bounds.active[at], bounds.w2_lower[at], bounds.upper[at], bounds.least_j1[at] = usable, w2lb, upper, c1
            self._minimise_j2(j2_rows, feasible[j2_rows], bounds, mean, cov, anchor_state, w1, w2, j1, rx, ry,
                              best, cost)
        a = self.a[best]
        theta = self.theta[best]
        cos_t, sin_t = self._cos[best], self._sin[best]
        for b in np.flatnonzero(~any_feasible):
            a[b], theta[b] = criteria.braking_input(mean[b, 2:4], T, sc.a_max)
            cos_t[b], sin_t[b] = math.cos(theta[b]), math.sin(theta[b])
        return StackedPlan(a, theta, cos_t, sin_t, cost, any_feasible, best)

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

    def _minimise_j2(self, rows, candidates, bounds, mean, cov, anchor_state, w1, w2, j1, rx, ry, best, cost) -> None:
        """First least-cost candidate among ``candidates`` (rows, C) bool for each row of ``rows``.

        The compiled :func:`momp_opt.solvers._grid_kernels.j2_argmin_rows` evaluates w1 J1 + w2 J2 with
        the operations of :func:`momp_opt.belief.posterior_position_terms_stacked` (the same bits) and
        keeps ``np.argmin``'s choice, skipping the candidates ``bounds`` rules out; the per-row blocks
        below are that function's first lines.
        """
        m = self.model.n_sops
        P0 = transition_cov_stacked(self.model, cov[rows]) + self.model.Q_fixed
        G, V = belief.relative_blocks_stacked(P0, m)
        sx, sy, _ = sop_positions_stacked(mean[rows], anchor_state[rows], m)
        pick, c = j2_argmin_rows(
            np.ascontiguousarray(candidates), G, V, P0[:, 0, 0].copy(), P0[:, 1, 1].copy(), sx, sy,
            np.ascontiguousarray(np.diag(self.R)), rx[rows], ry[rows], j1[rows], *self._q_rr,
            np.ascontiguousarray(w1[rows]), np.ascontiguousarray(w2[rows]),
            bounds.active, bounds.w2_lower, bounds.upper, bounds.least_j1,
        )
        best[rows] = pick
        cost[rows] = c

    def _pruning_bounds(self, rows, mean, cov, anchor_state, w1, w2, j1, feasible, rx, ry):
        """What rules candidates of ``rows`` (w1 > 0) out of minimising w1 J1 + w2 J2: see :class:`PruningBounds`.

        With L <= J2(u) for every u (:func:`momp_opt.belief.j2_lower_bound_stacked`) and U the exact
        cost of the feasible candidate of least J1, a candidate with w1 J1 + w2 L > U costs more than
        U (rounding is monotone), so it is neither the minimiser nor tied with it: skipping it
        leaves the first least-cost candidate, hence the plan, unchanged (bit for bit).

        Returns
        -------
        w2_lower, upper : (rows,) w2 L and U
        least_j1 : (rows,) int64, the candidate of least w1 J1 (always evaluated)
        usable : (rows,) bool, False where L or U is not finite (nothing is skipped)
        """
        f = feasible[rows]
        M, P, A = mean[rows], cov[rows], anchor_state[rows]
        lb = belief.j2_lower_bound_stacked(self.model, M, P, A, self.R, self._max_offset)
        c1 = np.argmin(np.where(f, w1[rows, None] * j1[rows], np.inf), axis=1)
        # U: the cost of candidate c1 by the dense predict + update (one small stacked EKF step), raised
        # by a relative 1e-7 so that it is >= the elementwise kernel's value of the same cost (they
        # agree to ~1e-14), hence >= the least cost the search will find.
        _, P1 = ekf_predict_stacked(self.model, M, P, self.a[c1], self._cos[c1], self._sin[c1])
        j2 = self._posterior_trace(P1, M, A, rx[rows, c1], ry[rows, c1])
        upper = w1[rows] * j1[rows, c1] + w2[rows] * j2
        upper = upper + 1e-7 * np.abs(upper)
        return w2[rows] * lb, upper, c1.astype(np.int64), np.isfinite(lb) & np.isfinite(upper)

    def _posterior_trace(
        self, P_pred: np.ndarray, mean: np.ndarray, anchor_state: np.ndarray, rx: np.ndarray, ry: np.ndarray
    ) -> np.ndarray:
        """tr Sigma_r(k+1|k+1) of predicted covariances P_pred (B, n, n), the Jacobian (14) at UAV position (rx, ry)."""
        x = mean.copy()
        x[:, 0], x[:, 1] = rx, ry
        _, ux, uy = pseudorange_stacked(x, anchor_state, self.model.n_sops)
        H = jacobian_stacked(ux, uy, self.model.dim)
        PHt = P_pred @ np.swapaxes(H, -1, -2)
        S = H @ PHt + self.R
        C = PHt[:, 0:2, :]
        sol = np.linalg.solve(S, np.swapaxes(C, -1, -2))
        gain = (C[:, 0:1] @ sol[:, :, 0:1]) + (C[:, 1:2] @ sol[:, :, 1:2])
        return (P_pred[:, 0, 0] + P_pred[:, 1, 1]) - gain[:, 0, 0]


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
