"""Continuous NLP planner: the problem (40) solved by IPOPT or SQP over a receding horizon.

Decision variables are the acceleration vectors u_j = g_r(a_j, theta_j) = [a_x, a_y] of (1),
j = 0..N-1. The cost is the weighted sum (39) over the horizon,

    w1 sum_j ||r_hat(k+j+1|k) - r_t||^2 + w2 sum_j tr Sigma_r(k+j+1|k+j+1),

with the open-loop mean and the predict + update covariance of :mod:`momp_opt.symbolic`
(eqs. (3)-(5), (13)-(14)); N = 1 is the paper's greedy problem. The constraints (8) at every
horizon step are written smoothly as squared norms,

    |u_j|^2 <= a_max^2,   ||v_j + T u_j||^2 <= v_limit^2,   v_{j+1} = v_j + T u_j  (open loop),

with v_limit = v_max or v'_max of (41). The nlpsol is built once per planner, with the belief
(mean, lower triangle of the covariance, anchor position), the weights and v_limit as parameters.
Two solvers are built: the general one and one for w2 = 0 (the J1 phase of adaptive MOMP (40) and
naive), whose objective is the open-loop mean only, a convex quadratic without the covariance
rollout. With move blocking K (``move_block``) the decision variables are ceil(N / K) inputs, each
held over K consecutive steps of the horizon.

Speed (measured in studies/nlp_timing.py): for N > 1 the solves are real-time iterations by
default, at most :data:`RTI_MAX_ITER` SQP / IPOPT iterations warm-started from the shifted previous
plan, whose iterate is used even when the budget stops it (counted in ``NLPStats.capped``; it is
still projected onto (8) and compared with the coarse grid); SQP uses the dense active-set QP
solver daqp; and ``jit=True`` (``planner.nlp.jit``, or ``MOMP_NLP_JIT=1``) evaluates the objective
and its derivatives as C compiled once per scenario shape and cached on disk
(:func:`momp_opt.solvers.jit.compiled_function`).

The step logic around the solves (starts from the coarse grid or the shifted previous plan,
projection of every plan onto (8), the coarse grid as safety net, grid fallback, braking) is that of
:class:`momp_opt.solvers.multistart.MultiStartPlanner`, whose local solve (:meth:`NLPPlanner.solve_local`)
is here; :mod:`momp_opt.solvers.scp` is its peer with an SCP local solve. :func:`make` builds the
planner from ``[planner.nlp]`` (:class:`momp_opt.config.NLPSettings`) for :func:`momp_opt.solvers.base.make_planner`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import casadi as ca
import numpy as np

from momp_opt.config import NLP_HESSIANS, Scenario
from momp_opt.models import SystemModel
from momp_opt.solvers.base import Planner, PlanningProblem
from momp_opt.solvers.blocking import with_move_blocking
from momp_opt.solvers.jit import JIT_ENV, compiled_function, jit_cache_dir, jit_enabled
from momp_opt.solvers.multistart import (
    EQ8_TOL,
    FEAS_TOL,
    PROJECTION_MARGIN,
    MultiStartPlanner,
    StepStats,
    project_onto_discs,
)
from momp_opt.symbolic import SMOOTH_EPS, belief_cache_key, build_belief_function

SOLVERS = ("ipopt", "sqp")
#: Default iteration budget of the N > 1 solves (a real-time iteration scheme: the solve is warm
#: started from the shifted previous plan, so a few iterations per step track the optimum;
#: studies/nlp_timing.py measures the cost it leaves on the table).
RTI_MAX_ITER = 10


def _ipopt_options(hessian: str, horizon: int, max_iter: int) -> dict:
    opts = {
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.print_timing_statistics": "no",
        "ipopt.hessian_approximation": hessian,
        "ipopt.max_iter": max_iter,
    }
    if horizon > 1:
        # measured (studies/nlp_timing.py): same cost to ~1e-15 relative at half the iterations
        opts.update({"ipopt.tol": 1e-6, "ipopt.limited_memory_max_history": 20})
    return opts


def _sqp_options(hessian: str, max_iter: int) -> dict:
    return {
        "qpsol": "daqp",
        "qpsol_options": {"error_on_fail": False},
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "hessian_approximation": hessian,
        "convexify_strategy": "regularize",
        "max_iter": max_iter,
        "tol_pr": 1e-9,
        "tol_du": 1e-9,
        "min_step_size": 1e-12,
    }


@dataclass
class NLPStats(StepStats):
    """The counters of :class:`momp_opt.solvers.multistart.StepStats` for an NLP planner.

    ``capped`` counts the solves stopped by the iteration budget ``max_iter`` whose iterate was used
    (only with ``accept_capped=True``; not failures).
    """


class NLPPlanner(MultiStartPlanner):
    """Gradient-based planner of (40) with IPOPT or CasADi's SQP method (daqp QPs).

    Parameters
    ----------
    scenario : Scenario
    solver : {"ipopt", "sqp"}
    horizon : int
        N; 1 is the paper's greedy problem, N > 1 sums (39) over the horizon and returns u_0.
    n_starts : int
        Number of best feasible coarse-grid candidates the NLP is started from when there is no
        previous solution (cold start).
    warm_grid_starts : int, optional
        Number of grid candidates started from *besides* the shifted previous solution when there
        is one. Default 0: on recorded closed-loop beliefs the warm start alone reached the same
        cost as warm start + 2 grid starts (greedy SQP: relative difference <= 4e-16 over 120
        snapshots of both adaptive phases and MOMP) at 60 % of the time; the grid candidates are
        still evaluated as the safety net, so the result is never worse than the coarse grid.
    coarse_grid : (int, int)
        (n_accel, n_heading) of the coarse grid used for the starts and as the safety net.
    hessian : {"exact", "limited-memory", "auto"}, optional
        Hessian of the Lagrangian. Default (None or "auto"): "exact" for greedy IPOPT,
        "limited-memory" (BFGS) otherwise, the faster choice at the same cost in
        studies/nlp_timing.py (the exact Hessian of the N-step rollout costs about 4 N objective
        evaluations; IPOPT's fixed per-iteration overhead favours the exact Hessian's fewer
        iterations at N = 1).
    warm_start : bool
        Also start from the previous step's solution (shifted by one block for N > 1).
    move_block : int
        K >= 1: the inputs are piecewise constant over blocks of K steps (ceil(N / K) decision
        inputs), i.e. the plan holds each input K steps. The hold itself (apply u_0 for K steps,
        re-plan every K steps) is done by :class:`momp_opt.solvers.blocking.MoveBlocking`
        (:func:`make` wraps the planner when ``planner.move_block`` > 1); here K only shapes the
        decision variables and the warm start.
    max_iter : int, optional
        Iteration cap of the solver. Default: 200 (IPOPT) / 100 (SQP) for N = 1, which converge
        well within it; :data:`RTI_MAX_ITER` for N > 1.
    accept_capped : bool, optional
        Use the iterate of a solve stopped by ``max_iter`` (a real-time iteration budget) instead
        of counting it as a failure. It is still projected onto (8) and compared with the coarse
        grid, so the planner's guarantees hold. Counted in ``stats.capped``. Default: True for
        N > 1, False for N = 1.
    jit : bool, optional
        Evaluate the objective (and its gradient; with ``hessian="exact"`` also its second
        derivatives, forward-over-reverse, for the Hessian of the Lagrangian) of the general
        solver as compiled C (:func:`momp_opt.solvers.jit.compiled_function`, cached on disk; the
        first build per scenario shape, N, K and derivative order compiles for minutes, much longer
        with the second derivatives: 85 s at N = 3 on a loaded 2-core machine). Same mathematics,
        4-5 times less time per SQP iteration at N = 10 (studies/nlp_timing.py). Default (None):
        the environment variable ``MOMP_NLP_JIT`` (``1`` = on), else off
        (:func:`momp_opt.solvers.jit.jit_enabled`). The w2 = 0 solver is not compiled (its
        objective is a small quadratic).
    fallback : Planner, optional
        Used when every solve fails; default GridPlanner(scenario).
    solver_options : mapping, optional
        Extra options merged into the nlpsol options.
    model : SystemModel, optional
        The scenario's model (13), shared with the grids and the belief rollout; built from
        ``scenario`` when not given.

    Attributes
    ----------
    name : str
        ``ipopt`` / ``sqp``, with ``-N<horizon>`` appended when N > 1.
    stats : NLPStats
    """

    def __init__(
        self,
        scenario: Scenario,
        solver: str = "ipopt",
        horizon: int = 1,
        *,
        n_starts: int = 2,
        warm_grid_starts: int | None = None,
        coarse_grid: tuple[int, int] = (5, 24),
        hessian: str | None = None,
        warm_start: bool = True,
        move_block: int = 1,
        max_iter: int | None = None,
        accept_capped: bool | None = None,
        jit: bool | None = None,
        fallback: Planner | None = None,
        solver_options: Mapping | None = None,
        model: SystemModel | None = None,
    ):
        if solver not in SOLVERS:
            raise ValueError(f"solver: unknown NLP solver {solver!r} (available: {', '.join(SOLVERS)})")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1 (got {horizon})")
        if max_iter is not None and max_iter < 1:
            raise ValueError(f"max_iter must be >= 1 (got {max_iter})")
        if hessian not in (None, *NLP_HESSIANS):
            raise ValueError(f"hessian: must be one of {list(NLP_HESSIANS)} (got {hessian!r})")
        super().__init__(
            scenario, int(horizon), move_block=move_block, n_starts=n_starts,
            warm_grid_starts=int(warm_grid_starts) if warm_grid_starts is not None else 0,
            coarse_grid=coarse_grid, warm_start=warm_start, fallback=fallback, model=model,
        )
        self.solver = solver
        self.accept_capped = bool(accept_capped) if accept_capped is not None else self.horizon > 1
        if max_iter is None:
            max_iter = RTI_MAX_ITER if self.horizon > 1 else (200 if solver == "ipopt" else 100)
        self.max_iter = int(max_iter)
        self.jit = bool(jit) if jit is not None else jit_enabled(False)
        self.name = solver if self.horizon == 1 else f"{solver}-N{self.horizon}"
        if hessian in (None, "auto"):
            hessian = "exact" if solver == "ipopt" and self.horizon == 1 else "limited-memory"
        self.hessian = hessian
        self.stats = NLPStats()
        self._last_params: tuple[PlanningProblem, np.ndarray] | None = None
        self._build(solver_options or {})

    # ------------------------------------------------------------------ construction

    def _expand_sx(self, w: ca.SX) -> ca.SX:
        """(2, N) per-step inputs from the 2 * n_blocks decision variables (block j // K at step j)."""
        Ub = ca.reshape(w, 2, self.n_blocks)
        return ca.horzcat(*[Ub[:, j // self.move_block] for j in range(self.horizon)])

    def _build(self, extra: Mapping) -> None:
        """The nlpsols (general and w2 = 0) and the horizon cost function, with the parameters of
        :func:`momp_opt.symbolic.planning_parameters`; (8) at every horizon step as squared norms."""
        sc, model, N = self.scenario, self.model, self.horizon
        n = model.dim
        lower = ca.Sparsity.lower(n)
        x = ca.SX.sym("x", n)
        p_nz = ca.SX.sym("P", lower.nnz())
        anchor = ca.SX.sym("anchor", 2)
        w1, w2, vlim = ca.SX.sym("w1"), ca.SX.sym("w2"), ca.SX.sym("v_limit")
        u_full = ca.SX.sym("u", 2 * N)
        U = ca.reshape(u_full, 2, N)
        # the one cached symbolic belief model, inlined (SX call on SX arguments)
        mean, cov = build_belief_function(sc, N, model=model)(x, ca.SX(lower, p_nz), anchor, U)
        rt = ca.DM(sc.waypoint)
        j1 = sum(ca.sumsqr(mean[0:2, j] - rt) for j in range(N))
        j2 = sum(cov[0, j] + cov[2, j] for j in range(N))
        f_full = w1 * j1 + w2 * j2
        params = ca.vertcat(x, p_nz, anchor, w1, w2, vlim)
        # cost of a per-step sequence (2N,), used to compare candidates
        self._cost_fn = ca.Function("horizon_cost", [params, u_full], [f_full])
        w = ca.SX.sym("w", 2 * self.n_blocks)
        Uw = self._expand_sx(w)
        g = []
        v = x[2:4]
        for j in range(N):
            u = Uw[:, j]
            v = v + sc.T * u
            g += [ca.sumsqr(u), ca.sumsqr(v) - vlim * vlim]
        g = ca.vertcat(*g)
        full = ca.Function("f", [params, u_full], [f_full, w1 * j1])
        f_w, f_j1 = full(params, ca.reshape(Uw, 2 * N, 1))
        opts = {"expand": True, "print_time": False, "calc_lam_p": False, "error_on_fail": False}
        if self.solver == "ipopt":
            opts.update(_ipopt_options(self.hessian, N, self.max_iter))
        else:
            opts.update(_sqp_options(self.hessian, self.max_iter))
        opts.update(dict(extra))
        plugin = "ipopt" if self.solver == "ipopt" else "sqpmethod"
        base = f"momp_{self.name.replace('-', '_')}"
        if self.jit:
            name = f"momp_cost_m{model.n_sops}_N{N}_K{self.move_block}"
            key = repr((belief_cache_key(model, self.R, N, SMOOTH_EPS), self.move_block, tuple(sc.waypoint)))
            cost = compiled_function(ca.Function(name, [w, params], [f_w]), key, second_order=self.hessian == "exact")
            gfun = ca.Function("g", [w, params], [g])
            wm, pm = ca.MX.sym("w", w.numel()), ca.MX.sym("p", params.numel())
            self._solver = ca.nlpsol(base, plugin, {"x": wm, "p": pm, "f": cost(wm, pm), "g": gfun(wm, pm)},
                                     {**opts, "expand": False})
        else:
            self._solver = ca.nlpsol(base, plugin, {"x": w, "p": params, "f": f_w, "g": g}, opts)
        # w2 = 0 (the J1 phase of adaptive MOMP, naive): the cost is the open-loop mean only, a
        # convex quadratic of the inputs; a separate solver without the covariance rollout.
        self._solver_j1 = ca.nlpsol(base + "_j1", plugin, {"x": w, "p": params, "f": f_j1, "g": g}, opts)
        self._ubg = np.tile([sc.a_max**2, 0.0], N)
        self._lbg = np.full(2 * N, -np.inf)
        self._lbx = np.full(2 * self.n_blocks, -sc.a_max)
        self._ubx = np.full(2 * self.n_blocks, sc.a_max)

    # ------------------------------------------------------------------ the local solve

    def solve_local(self, problem: PlanningProblem, start: np.ndarray) -> np.ndarray | None:
        """One IPOPT / SQP solve of (40) from the block inputs ``start`` (2, n_blocks).

        The w2 = 0 problem (J1 only) goes to the separate J1 solver. Returns the per-step plan
        (2, N), or None when the solver did not report success (a solve stopped by ``max_iter`` is
        accepted, and counted in ``stats.capped``, when ``accept_capped``) or returned non-finite
        values.
        """
        return self._nlp_solve(np.asarray(start, dtype=float).ravel(order="F"), self._params(problem),
                               j1_only=problem.w2 == 0.0)

    def _nlp_solve(self, x0: np.ndarray, params: np.ndarray, j1_only: bool) -> np.ndarray | None:
        """One nlpsol call from stacked block inputs x0 (2 n_blocks,); per-step (2, N) inputs or None."""
        solver = self._solver_j1 if j1_only else self._solver
        sol = solver(x0=x0, p=params, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg)
        w = np.asarray(sol["x"], dtype=float).ravel()
        if w.shape != (2 * self.n_blocks,) or not np.all(np.isfinite(w)) or not np.isfinite(float(sol["f"])):
            return None
        st = solver.stats()
        if not st.get("success", False):
            if not (self.accept_capped and st.get("return_status") == "Maximum_Iterations_Exceeded"):
                return None
            self.stats.capped += 1
        return self._expand(w.reshape(2, self.n_blocks, order="F"))

    def horizon_costs(self, problem: PlanningProblem, plans: list[np.ndarray]) -> np.ndarray:
        """w1 J1 + w2 J2 of (39) summed over the horizon, from the symbolic rollout (3)-(5), (13)-(14)."""
        params = self._params(problem)
        return np.array([float(self._cost_fn(params, s.ravel(order="F"))) for s in plans])


def make(name: str, scenario: Scenario, horizon: int = 1, model: SystemModel | None = None) -> Planner:
    """The registry factory of ``ipopt`` / ``sqp``: :class:`NLPPlanner` from ``[planner.nlp]``.

    Settings from :class:`momp_opt.config.NLPSettings` (``planner.nlp.jit`` overridden by
    ``MOMP_NLP_JIT`` when set); wrapped in :class:`momp_opt.solvers.blocking.MoveBlocking` when
    ``planner.move_block`` > 1.

    Parameters
    ----------
    name : {"ipopt", "sqp"}
    scenario : Scenario
    horizon : int
        N >= 1.
    model : SystemModel, optional
        The scenario's model (13), if already built.
    """
    s = scenario.planner.nlp
    planner = NLPPlanner(
        scenario, name, horizon, n_starts=s.n_starts, warm_grid_starts=s.warm_grid_starts,
        coarse_grid=s.coarse_grid, hessian=s.hessian, warm_start=s.warm_start,
        move_block=scenario.planner.move_block, max_iter=s.max_iter, accept_capped=s.accept_capped,
        jit=jit_enabled(s.jit), model=model,
    )
    return with_move_blocking(planner, scenario)


__all__ = [
    "EQ8_TOL", "FEAS_TOL", "JIT_ENV", "NLPPlanner", "NLPStats", "PROJECTION_MARGIN", "RTI_MAX_ITER", "SOLVERS",
    "compiled_function", "jit_cache_dir", "make", "project_onto_discs",
]
