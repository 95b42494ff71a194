"""Multi-start step logic shared by the local-solver planners of (40): the NLP and SCP planners.

:class:`MultiStartPlanner` is the public base of the planners that solve (40) by a *local* method
from a few starts. A local solver is one subclass implementing two methods with one signature,

- :meth:`MultiStartPlanner.solve_local` ``(problem, start) -> plan or None``: one local solve of
  (40) from block inputs ``start`` (IPOPT / SQP in :mod:`momp_opt.solvers.nlp`, trust-region SCP in
  :mod:`momp_opt.solvers.scp`), and
- :meth:`MultiStartPlanner.horizon_costs` ``(problem, plans) -> costs``: the weighted cost (39)
  summed over the horizon, used for N > 1 (for N = 1 the base evaluates the greedy cost with the
  batched numpy belief of :mod:`momp_opt.belief`, the same code as the grid, so comparisons are exact),

and everything else is here. Each step (:meth:`MultiStartPlanner.plan`):

1. evaluates a coarse input grid (:class:`momp_opt.solvers.grid.GridPlanner`, default 5 x 24);
2. starts the local solver from the previous step's solution (shifted by one block) if there is
   one, else from the best few feasible grid candidates (for N > 1 each is held over the horizon
   while (8) allows it, then the UAV coasts);
3. projects each solution, and each grid candidate held over its first block, onto (8) at every
   horizon step, block by block (:meth:`MultiStartPlanner._project`), and rejects it if a violation
   above :data:`EQ8_TOL` (rounding) remains, so the stored open-loop plan satisfies (8) at every
   step as it is held and applied (a solver's own feasibility tolerance is no such guarantee);
4. returns the best surviving solution unless the best grid candidate is at least as good, so the
   planner never does worse than the coarse grid (the safety net).

If every start fails (an exception, a non-finite output, or :meth:`solve_local` returning None),
the step falls back to the grid (the scenario's GridPlanner, or the coarse grid if better) and the
result carries ``fallback=True``. If no grid candidate satisfies (8), the local solver is started
from the braking input of :func:`momp_opt.criteria.braking_input` (the input of least next speed);
if that does not give a feasible solution either, the braking input is returned, with ``feasible``
telling whether it satisfies (8) (it does not when no input can, as in GridPlanner).

Every feasibility check of (8) here calls :mod:`momp_opt.criteria`
(:func:`~momp_opt.criteria.constraint_violation` along a plan, :func:`~momp_opt.criteria.next_speed`
for a held input, :func:`~momp_opt.criteria.satisfies_constraints` for the brake).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from momp_opt import belief, criteria
from momp_opt.config import Scenario
from momp_opt.models import POS, VEL, SystemModel
from momp_opt.objectives import J1, weighted_cost
from momp_opt.solvers.base import Planner, PlanningProblem, PlanResult
from momp_opt.solvers.grid import GridPlanner
from momp_opt.symbolic import planning_parameters

#: Tolerance to which external checks (tests, the solver-comparison study) compare (8); the planner's
#: own guarantee on every plan it stores and returns is the tighter :data:`EQ8_TOL`.
FEAS_TOL = 1e-6
#: Every stored plan (``MultiStartPlanner._prev``, expanded over the horizon, as applied in (a, theta))
#: satisfies (8) at every horizon step to within this (m/s, m/s^2): float rounding of the rollout.
#: A solver's own feasibility tolerance (IPOPT's relaxed bounds, constr_viol_tol 1e-4; SQP's
#: tol_pr; an iterate stopped by a real-time budget; Clarabel's tolerances) is no such guarantee,
#: hence the projection.
EQ8_TOL = 1e-12
#: Relative margin by which the projection tightens the discs of (8) (a_max and v_limit scaled by
#: 1 - margin), so that a projected input satisfies (8) after rounding.
PROJECTION_MARGIN = 1e-9
#: Rounding of the speeds in the plan checks of (8) (:data:`momp_opt.criteria.NORMS`): math.hypot,
#: as these checks have always been made. "sqrt" (the grid mask's rounding) differs by at most an ulp
#: but flips the projection of solver outputs that sit on the speed limit, so it
#: changes NLP results (measured: the inputs of 4 adaptive N = 3 SQP missions of paper_sim depart at
#: step 122 of 1200).
PLAN_NORM = "hypot"


def as_applied(u: np.ndarray) -> np.ndarray:
    """The acceleration vector the UAV applies for the input u: g_r(a, theta) of (1) at a = |u|, theta = atan2."""
    a, th = math.hypot(u[0], u[1]), math.atan2(u[1], u[0])
    return np.array([a * math.cos(th), a * math.sin(th)])


def magnitudes(U: np.ndarray) -> np.ndarray:
    """a_j = |u_j| of the per-step inputs U (2, N), as :class:`PlanResult` reports them (:func:`math.hypot`)."""
    ux, uy = U.tolist()
    return np.array([math.hypot(x, y) for x, y in zip(ux, uy, strict=True)])


def project_onto_discs(u: np.ndarray, centres: list[np.ndarray], radii: list[float]) -> np.ndarray | None:
    """Euclidean projection of a point of the plane onto an intersection of closed discs.

    Used for the input constraints (8) of one (block of) step(s), each of which is a disc in the
    acceleration plane: |u| <= a_max and ||v + m T u|| <= v_limit, i.e. ||u + v / (m T)|| <=
    v_limit / (m T). The projection p of u onto the (convex) intersection C is u itself if u is
    in C; otherwise p lies on the boundary of C, where either one constraint is active (p is the
    projection of u onto that disc) or at least two are (p is an intersection point of two of the
    circles). The nearest of those candidates that lies in every disc is therefore p.

    Parameters
    ----------
    u : (2,) ndarray
    centres : list of (2,) ndarray
    radii : list of float
        Non-negative.

    Returns
    -------
    (2,) ndarray or None
        The projection, None if the discs have no common point. "In a disc" is decided to the
        rounding of the arithmetic, ||p - c|| <= r + 1e-12 (r + |p| + |c|); callers that need a
        strict guarantee shrink the radii (:data:`PROJECTION_MARGIN`) and check the result.
    """
    u = np.asarray(u, dtype=float)
    cs = [np.asarray(c, dtype=float) for c in centres]
    rs = [float(r) for r in radii]

    def inside(p: np.ndarray) -> bool:  # to the rounding of p - c (relative to the magnitudes involved)
        s = math.hypot(p[0], p[1])
        return all(math.hypot(*(p - c)) <= r + 1e-12 * (r + s + math.hypot(c[0], c[1]))
                   for c, r in zip(cs, rs, strict=True))

    if inside(u):
        return u.copy()
    cands: list[np.ndarray] = []
    for c, r in zip(cs, rs, strict=True):
        d = u - c
        n = math.hypot(d[0], d[1])
        cands.append(c + (r / n) * d if n > 0.0 else c.copy())
    for i in range(len(cs)):
        for j in range(i + 1, len(cs)):
            e = cs[j] - cs[i]
            d = math.hypot(e[0], e[1])
            if d == 0.0 or d > rs[i] + rs[j] or d < abs(rs[i] - rs[j]):
                continue  # concentric, disjoint or nested circles: no intersection point
            a = (d * d + rs[i] ** 2 - rs[j] ** 2) / (2.0 * d)
            h = math.sqrt(max(rs[i] ** 2 - a * a, 0.0))
            m, perp = cs[i] + (a / d) * e, np.array([-e[1], e[0]]) / d
            cands += [m + h * perp, m - h * perp]
    feasible = [p for p in cands if inside(p)]
    if not feasible:
        return None
    return min(feasible, key=lambda p: math.hypot(*(p - u)))


def _first_positive(x: np.ndarray, start: int) -> int:
    """The first index i >= start with x[i] > 0, else len(x) (a short vector: a plain scan)."""
    for i, xi in enumerate(x[start:].tolist(), start):
        if xi > 0.0:
            return i
    return len(x)


def _positive_int(n: object) -> bool:
    return isinstance(n, (int, np.integer)) and not isinstance(n, (bool, np.bool_)) and n >= 1


@dataclass
class StepStats:
    """Counters of a :class:`MultiStartPlanner` over its lifetime.

    Attributes
    ----------
    steps : planning calls
    solves : local solves started
    failures : solves that raised, returned non-finite values or reported failure (None)
    capped : solves stopped by an iteration budget whose iterate was used (NLP ``accept_capped``;
        not failures)
    rejected : successful solves whose projected solution still violated (8) by more than EQ8_TOL
    grid_wins : steps where the coarse-grid candidate was returned because no solution beat it
    fallbacks : steps where every solve failed and the grid planned (``fallback=True``)
    """

    steps: int = 0
    solves: int = 0
    failures: int = 0
    capped: int = 0
    rejected: int = 0
    grid_wins: int = 0
    fallbacks: int = 0


class MultiStartPlanner:
    """Base of the local-solver planners of (40): starts, projection onto (8), safety net, fallback.

    Subclasses implement :meth:`solve_local` and :meth:`horizon_costs` (module docstring) and set
    ``name``; they must not override the step logic.

    Parameters
    ----------
    scenario : Scenario
    horizon : int
        N; 1 is the paper's greedy problem, N > 1 sums (39) over the horizon and returns u_0.
    move_block : int
        K >= 1: plans are piecewise constant over blocks of K steps (ceil(N / K) block inputs).
    n_starts : int
        Best feasible coarse-grid candidates started from when there is no previous solution.
    warm_grid_starts : int
        Grid candidates started from besides the shifted previous solution when there is one.
    coarse_grid : (int, int)
        (n_accel, n_heading) of the coarse grid of the starts and of the safety net.
    warm_start : bool
        Also start from the previous step's solution (shifted by one block for N > 1).
    fallback : Planner, optional
        Plans when every start fails; default GridPlanner(scenario).
    model : SystemModel, optional
        The scenario's model (13), shared with the grids; built from ``scenario`` when not given.

    Attributes
    ----------
    name : str
    stats : StepStats
    coarse : GridPlanner
        The coarse grid.
    fallback : Planner
    model : SystemModel
    R : (m+1, m+1) measurement noise covariance (12)
    n_blocks : int
        ceil(N / K).
    """

    name: str = "multistart"

    def _params(self, problem: PlanningProblem) -> np.ndarray:
        """The parameter vector of the CasADi functions of (39)-(40) for ``problem``
        (:func:`momp_opt.symbolic.planning_parameters`).

        Kept for the last problem (by identity: a step's solves and cost evaluations share it).
        """
        last = getattr(self, "_last_params", None)
        if last is not None and last[0] is problem:
            return last[1]
        params = planning_parameters(problem.mean, problem.cov, problem.anchor_state, problem.w1, problem.w2,
                                     problem.v_limit)
        self._last_params = (problem, params)
        return params

    def __init__(
        self,
        scenario: Scenario,
        horizon: int = 1,
        *,
        move_block: int = 1,
        n_starts: int = 2,
        warm_grid_starts: int = 0,
        coarse_grid: tuple[int, int] = (5, 24),
        warm_start: bool = True,
        fallback: Planner | None = None,
        model: SystemModel | None = None,
    ):
        if not _positive_int(horizon):
            raise ValueError(f"horizon: must be a positive integer, got {horizon!r}")
        if not _positive_int(move_block):
            raise ValueError(f"move_block must be a positive integer (got {move_block!r})")
        self.scenario = scenario
        self.horizon = int(horizon)
        self.move_block = int(move_block)
        self.n_blocks = -(-self.horizon // self.move_block)
        self.n_starts = int(n_starts)
        self.warm_grid_starts = int(warm_grid_starts)
        self.warm_start = bool(warm_start)
        self.model = model if model is not None else SystemModel.from_scenario(scenario)
        self.R = np.diag(scenario.measurement_variances)
        self.coarse = GridPlanner(scenario, n_accel=coarse_grid[0], n_heading=coarse_grid[1], model=self.model)
        self.fallback = fallback if fallback is not None else GridPlanner(scenario, model=self.model)
        self.stats = StepStats()
        self._prev: np.ndarray | None = None

    # ------------------------------------------------------------------ the local solver's part

    def solve_local(self, problem: PlanningProblem, start: np.ndarray) -> np.ndarray | None:
        """One local solve of (40) from the block inputs ``start`` (2, n_blocks).

        Parameters
        ----------
        problem : PlanningProblem
        start : (2, n_blocks) ndarray
            Block inputs (acceleration vectors), moved off u = 0 already.

        Returns
        -------
        (2, N) ndarray or None
            The per-step plan (block structured, finite, before the projection onto (8)), or None
            when the solve failed (including a non-finite result). An exception also counts as a
            failure.
        """
        raise NotImplementedError

    def horizon_costs(self, problem: PlanningProblem, plans: list[np.ndarray]) -> np.ndarray:
        """w1 J1 + w2 J2 of (39) summed over the horizon for each per-step plan (2, N) (used for N > 1)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ shared machinery

    def reset(self) -> None:
        """Forget the warm start (e.g. between missions)."""
        self._prev = None

    def costs(self, problem: PlanningProblem, plans: list[np.ndarray]) -> np.ndarray:
        """Objective (39) of per-step plans (2, N): numpy greedy cost for N = 1, :meth:`horizon_costs` for N > 1."""
        if not plans:
            return np.empty(0)
        if self.horizon == 1:
            return np.asarray(self._step_costs(problem, np.stack([s[:, 0] for s in plans])), dtype=float)
        return np.asarray(self.horizon_costs(problem, plans), dtype=float)

    def _expand(self, Ub: np.ndarray) -> np.ndarray:
        """(2, N) per-step inputs of block inputs (2, n_blocks)."""
        return np.repeat(Ub, self.move_block, axis=1)[:, : self.horizon]

    def _blocks(self, U: np.ndarray) -> np.ndarray:
        """Block inputs (2, n_blocks) of a per-step sequence (2, N): the input at each block's first step."""
        return U[:, :: self.move_block].copy()

    def _project(self, U: np.ndarray, v0: np.ndarray, v_limit: float) -> tuple[np.ndarray, float]:
        """Project a block-structured plan onto (8) at every horizon step, block by block.

        Block b (steps j0..j0+L-1, L <= K) holds one input u along the open-loop velocity of (3),
        v_{j+1} = v_j + T u, from the block's start velocity v. Constraint (8) over the block,
        |u| <= a_max and ||v + m T u|| <= v_limit for m = 1..L, is the intersection of three discs
        in the u plane (the speed discs of m = 1 and m = L imply those of 1 < m < L by convexity,
        v + m T u being a convex combination of v + T u and v + L T u). An input violating it at all
        (even by rounding: a held input at |u| = a_max (1 + 1e-16) would fail the exact check of
        :class:`momp_opt.solvers.blocking.MoveBlocking`) is replaced by its Euclidean projection
        (:func:`project_onto_discs`) onto those discs tightened by the relative margin
        :data:`PROJECTION_MARGIN` (so that rounding cannot push it back out), stored as the UAV
        applies it, g_r(a, theta) of (1) with a = |u|, theta = atan2(u_y, u_x); an input that
        satisfies (8) is kept bit for bit. (8) is then re-evaluated on the rollout of the stored
        plan (the (a, theta) round trip moves an input by a few ulp, far below :data:`EQ8_TOL`).
        (8) is :func:`momp_opt.criteria.constraint_violation` along the whole plan (a plan that
        satisfies it is returned as it is), then :func:`momp_opt.criteria.violation_per_step` along
        the velocities of :func:`momp_opt.criteria.open_loop_velocities`, evaluated again from each
        block that moves.

        Parameters
        ----------
        U : (2, N) ndarray
            Per-step inputs, constant over each block of ``move_block`` steps (block b's input is
            taken at its first step).
        v0 : (2,) ndarray
            Velocity estimate at step k.
        v_limit : float
            v_max or v'_max of (41).

        Returns
        -------
        U : (2, N) ndarray
            The projected plan, block structured (``_expand(_blocks(U)) == U``).
        worst : float
            Largest violation of (8) along the projected plan's rollout (m/s or m/s^2, 0 if none);
            beyond :data:`EQ8_TOL` only when the block's discs do not intersect (no held input
            satisfies (8), e.g. a first block starting above the speed limit).
        """
        sc = self.scenario
        T, a_max, K, N = sc.T, sc.a_max, self.move_block, self.horizon
        U = np.asarray(U, dtype=float)
        out = U.copy() if K == 1 else self._expand(self._blocks(U))
        v0 = np.asarray(v0, dtype=float)
        a = magnitudes(out)
        worst = criteria.constraint_violation(a, out.T, v0, T, a_max, v_limit, PLAN_NORM)
        if worst <= 0.0:
            return out, 0.0  # (8) holds along the whole plan: nothing to project
        vel = criteria.open_loop_velocities(v0, out.T, T)
        viol = criteria.violation_per_step(a, vel, a_max, v_limit, PLAN_NORM)
        shrink = 1.0 - PROJECTION_MARGIN
        j = _first_positive(viol, 0)  # the first step violating (8); the blocks before it are kept
        while j < N:
            j0 = j - j % K
            L = min(K, N - j0)
            v = v0 if j0 == 0 else vel[j0 - 1]
            centres = [np.zeros(2), -v / T, -v / (L * T)]
            radii = [shrink * a_max, shrink * v_limit / T, shrink * v_limit / (L * T)]
            p = project_onto_discs(out[:, j0], centres[: 3 if L > 1 else 2], radii[: 3 if L > 1 else 2])
            if p is not None:  # the block moves, and with it the rest of the rollout
                u = as_applied(p)
                out[:, j0 : j0 + L] = u[:, None]
                a[j0 : j0 + L] = math.hypot(u[0], u[1])
                vel[j0:] = criteria.open_loop_velocities(v, out[:, j0:].T, T)
                viol[j0:] = criteria.violation_per_step(a[j0:], vel[j0:], a_max, v_limit, PLAN_NORM)
            j = _first_positive(viol, j0 + L)
        return out, max(0.0, float(viol.max()))

    def _hold_sequence(self, u0: np.ndarray, v0: np.ndarray, v_limit: float) -> np.ndarray:
        """u0 held over the horizon while ||v + T u0|| <= v_limit, coasting afterwards.

        With move blocking the sequence switches to coasting at a block boundary, so it is block
        structured too: block b >= 1 holds u0 only if (8)'s speed limit holds at each of its steps,
        ||v_b + m T u0|| <= v_limit for m = 1..L (v_b the open-loop velocity at the block's start;
        :func:`momp_opt.criteria.next_speed` with the step m T). The first block always holds u0:
        for K = 1 the sequence satisfies (8) if u0 does at the first step; for K > 1 u0 may violate
        (8) within the first block, and :meth:`plan` projects the sequence (:meth:`_project`)
        before using it.
        """
        N, K, T = self.horizon, self.move_block, self.scenario.T
        U = np.zeros((2, N))
        v = np.asarray(v0, dtype=float).copy()
        for b in range(self.n_blocks):
            steps = range(b * K, min((b + 1) * K, N))
            if b > 0 and any(criteria.next_speed(v, u0, (i + 1) * T) > v_limit for i in range(len(steps))):
                break
            for j in steps:
                U[:, j] = u0
                v = v + T * u0
        return U

    def _off_zero(self, U: np.ndarray, problem: PlanningProblem) -> np.ndarray:
        """Move start inputs with |u| < 1e-3 to |u| = 1e-2 towards the waypoint.

        Inside |u| < eps the smoothed Q_c of :mod:`momp_opt.symbolic` has curvature ~ q_a / eps^2,
        so a solver started at u = 0 (the grid's coasting candidate) would crawl.
        """
        small = np.hypot(U[0], U[1]) < 1e-3
        if not small.any():
            return U
        d = self.scenario.waypoint - (problem.mean[POS] + self.scenario.T * problem.mean[VEL])
        nd = float(np.linalg.norm(d))
        e = d / nd if nd > 0.0 else np.array([1.0, 0.0])
        U = U.copy()
        U[:, small] = 1e-2 * e[:, None]
        return U

    def _braking_sequence(self, v0: np.ndarray) -> np.ndarray:
        """Brake with min(a_max, |v|/T) against the velocity at every step (least next speeds)."""
        sc = self.scenario
        U = np.zeros((2, self.horizon))
        v = np.asarray(v0, dtype=float).copy()
        for j in range(self.horizon):
            a, th = criteria.braking_input(v, sc.T, sc.a_max)
            U[:, j] = a * math.cos(th), a * math.sin(th)
            v = v + sc.T * U[:, j]
        return U

    def _step_costs(self, problem: PlanningProblem, accel: np.ndarray) -> np.ndarray:
        """Greedy cost w1 J1 + w2 J2 (39) of candidate accelerations (C, 2), numpy path as GridPlanner."""
        sc = self.scenario
        j1 = J1(belief.predicted_positions(problem.mean, accel, sc.T), sc.waypoint)
        j2 = None
        if problem.w2 != 0.0:
            a = np.hypot(accel[:, 0], accel[:, 1])
            th = np.arctan2(accel[:, 1], accel[:, 0])
            Q = self.model.Q_pv(a, th)
            xx, _, yy = belief.posterior_position_terms(
                self.model, problem.mean, problem.cov, accel, Q[:, 0, 0], Q[:, 0, 1], Q[:, 1, 1],
                problem.anchor_state, self.R,
            )
            j2 = xx + yy
        return weighted_cost(problem.w1, j1, problem.w2, j2)

    def _solve_counted(self, problem: PlanningProblem, start: np.ndarray) -> np.ndarray | None:
        """:meth:`solve_local`, counted in ``stats``; None or an exception is a failure (None)."""
        self.stats.solves += 1
        try:
            U = self.solve_local(problem, start)
        except Exception:  # noqa: BLE001 - any solver failure falls back to the grid
            U = None
        if U is None:
            self.stats.failures += 1
        return U

    # ------------------------------------------------------------------ planning

    def plan(self, problem: PlanningProblem) -> PlanResult:
        """Solve (40) for this step from several starts; never worse than the coarse grid (module docstring)."""
        self.stats.steps += 1
        v0 = problem.mean[VEL]

        # 1. coarse grid: starts and safety net
        idx = np.flatnonzero(self.coarse.feasible(problem))
        grid_seqs: list[np.ndarray] = []
        grid_costs = np.empty(0)
        if idx.size:
            greedy = self.coarse.costs(problem, idx)
            order = np.argsort(greedy, kind="stable")[: max(self.n_starts, 1)]
            # each candidate held over its first block (and further blocks while (8) allows): with
            # K > 1 the hold of the first block is projected onto (8) at each of its K steps
            held = [self._project(self._hold_sequence(self.coarse.accel[idx[i]], v0, problem.v_limit), v0,
                                  problem.v_limit) for i in order]
            keep = [i for i, (_, viol) in enumerate(held) if viol <= EQ8_TOL]
            grid_seqs = [held[i][0] for i in keep]
            if self.horizon == 1:  # the greedy costs hold for the inputs the projection kept bit for bit
                moved = [i for i, k in enumerate(keep) if not np.array_equal(grid_seqs[i][:, 0],
                                                                              self.coarse.accel[idx[order[k]]])]
                grid_costs = greedy[order][keep]
                if moved:
                    grid_costs[moved] = self.costs(problem, [grid_seqs[i] for i in moved])
            else:
                grid_costs = self.costs(problem, grid_seqs)

        # 2. starts: the previous solution (shifted by one block) and the best grid candidates (or the brake)
        if not grid_seqs and not self._brake_feasible(problem):
            return self._brake(problem, failed=False)  # no input satisfies (8): nothing to solve
        starts: list[np.ndarray] = []
        n_grid = self.n_starts
        if self.warm_start and self._prev is not None:
            starts.append(np.hstack([self._prev[:, 1:], self._prev[:, -1:]]))
            n_grid = self.warm_grid_starts
        starts += [self._blocks(s) for s in grid_seqs[:n_grid]] if grid_seqs else [
            self._blocks(self._braking_sequence(v0))]

        # 3. solve, project onto (8), keep the feasible solutions
        sols: list[np.ndarray] = []
        n_ok = 0
        for s in starts:
            U = self._solve_counted(problem, self._off_zero(s, problem))
            if U is None:
                continue
            n_ok += 1
            U, viol = self._project(U, v0, problem.v_limit)
            if viol > EQ8_TOL:
                self.stats.rejected += 1
                continue
            sols.append(U)
        failed = bool(starts) and n_ok == 0
        if failed:  # every start failed: the grid planner plans this step
            self.stats.fallbacks += 1
            fb = self.fallback.plan(problem)
            if fb.feasible:
                u = np.array([fb.a * math.cos(fb.theta), fb.a * math.sin(fb.theta)])
                U, viol = self._project(self._hold_sequence(u, v0, problem.v_limit), v0, problem.v_limit)
                if viol <= EQ8_TOL:
                    sols.append(U)
        costs = self.costs(problem, sols)

        # 4. the best solution unless the best grid candidate is at least as good
        cand_costs = list(costs)
        if grid_seqs:
            g = int(np.argmin(grid_costs))
            if not (cand_costs and min(cand_costs) < grid_costs[g]):
                self.stats.grid_wins += not failed
                return self._result(grid_seqs[g], float(grid_costs[g]), failed)
        if cand_costs:
            b = int(np.argmin(cand_costs))
            return self._result(sols[b], float(cand_costs[b]), failed)

        # 5. nothing feasible found: brake
        return self._brake(problem, failed)

    def _brake_feasible(self, problem: PlanningProblem) -> bool:
        """Whether the braking input (least next speed) satisfies (8), i.e. whether any input does."""
        sc = self.scenario
        a, theta = criteria.braking_input(problem.mean[VEL], sc.T, sc.a_max)
        g = np.array([a * math.cos(theta), a * math.sin(theta)])
        return bool(criteria.satisfies_constraints(a, g, problem.mean[VEL], sc.T, sc.a_max, problem.v_limit))

    def _brake(self, problem: PlanningProblem, failed: bool) -> PlanResult:
        """The braking input of :func:`criteria.braking_input`; feasible iff it satisfies (8)."""
        self._prev = None
        v0 = problem.mean[VEL]
        a, theta = criteria.braking_input(v0, self.scenario.T, self.scenario.a_max)
        ok = self._brake_feasible(problem)
        cost = float(self.costs(problem, [self._braking_sequence(v0)])[0]) if ok else float("nan")
        return PlanResult(a, theta, cost, feasible=ok, fallback=failed)

    def _result(self, U: np.ndarray, cost: float, fallback: bool) -> PlanResult:
        """Store the plan U (2, N), projected onto (8) by :meth:`_project`, and return its u_0.

        U is block structured, so the stored block inputs expand back to exactly U: the plan
        that was checked against (8) is the one held, shifted into the next warm start and applied.
        """
        self._prev = self._blocks(U)
        ux, uy = float(U[0, 0]), float(U[1, 0])
        return PlanResult(math.hypot(ux, uy), math.atan2(uy, ux), cost, feasible=True, fallback=fallback)


__all__ = [
    "EQ8_TOL", "FEAS_TOL", "PROJECTION_MARGIN", "MultiStartPlanner", "StepStats", "as_applied", "magnitudes",
    "project_onto_discs",
]
