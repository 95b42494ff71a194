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
solver daqp; and ``jit=True`` (or ``MOMP_NLP_JIT=1``) evaluates the objective and its derivatives
as C compiled once per scenario shape and cached on disk (:func:`compiled_function`).

Each step (:meth:`NLPPlanner.plan`):

1. evaluates a coarse input grid (:func:`momp_opt.solvers.grid.input_grid`, default 5 x 24) with the
   batched numpy belief of :mod:`momp_opt.belief`;
2. starts the NLP from the previous step's solution (shifted by one block) if there is one, else
   from the best few feasible grid candidates (for N > 1 each is held over the horizon while (8)
   allows it, then the UAV coasts);
3. projects each solution, and each grid candidate held over its first block, onto (8) at every
   horizon step, block by block (:meth:`NLPPlanner._project`), and rejects it if a violation
   above :data:`EQ8_TOL` (rounding) remains, so the stored open-loop plan satisfies (8) at every
   step as it is held and applied (a solver's own feasibility tolerance is no such guarantee);
4. returns the best surviving solution unless the best grid candidate is at least as good, so the
   planner never does worse than the coarse grid (for N = 1 both costs are evaluated by the same
   numpy code, so the comparison is exact).

If every NLP start fails (exception, non-finite output, or the solver not reporting success), the
step falls back to the grid (the scenario's GridPlanner, or the coarse grid if better) and the
result carries ``fallback=True``. If no grid candidate satisfies (8), the NLP is started from the
braking input of :func:`momp_opt.criteria.braking_input` (the input of least next speed); if that
does not give a feasible solution either, the braking input is returned, with ``feasible`` telling
whether it satisfies (8) (it does not when no input can, as in GridPlanner).
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import subprocess
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from momp_opt import belief, criteria
from momp_opt.config import Scenario
from momp_opt.models import POS, VEL, SystemModel
from momp_opt.objectives import J1, weighted_cost
from momp_opt.solvers.base import PlanningProblem, PlanResult
from momp_opt.solvers.grid import GridPlanner
from momp_opt.symbolic import SMOOTH_EPS, _cache_key, build_belief_function

SOLVERS = ("ipopt", "sqp")
#: Tolerance to which external checks (tests, studies/solver_comparison.py) compare (8); the planner's
#: own guarantee on every plan it stores and returns is the tighter :data:`EQ8_TOL`.
FEAS_TOL = 1e-6
#: Every stored plan (``NLPPlanner._prev``, expanded over the horizon, as applied in (a, theta))
#: satisfies (8) at every horizon step to within this (m/s, m/s^2): float rounding of the rollout.
#: A solver's own feasibility tolerance (IPOPT's relaxed bounds, constr_viol_tol 1e-4; SQP's
#: tol_pr; an iterate stopped by the real-time budget) is no such guarantee, hence the projection.
EQ8_TOL = 1e-12
#: Relative margin by which the projection tightens the discs of (8) (a_max and v_limit scaled by
#: 1 - margin), so that a projected input satisfies (8) after rounding.
PROJECTION_MARGIN = 1e-9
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


#: Environment variable that turns on compiled (C) objective functions by default (``1``/``0``).
JIT_ENV = "MOMP_NLP_JIT"
#: Environment variable naming the cache directory of the compiled objectives.
JIT_CACHE_ENV = "MOMP_JIT_CACHE"
#: Compiler flags of the compiled objective (gcc); part of the cache key.
JIT_FLAGS = ("-O1", "-fPIC", "-shared")
#: Bump when the generated objective changes shape, to invalidate cached libraries.
_JIT_VERSION = "1"
_EXTERNALS: dict[str, ca.Function] = {}


def jit_cache_dir() -> Path:
    """Directory of the compiled objectives: ``$MOMP_JIT_CACHE`` or ``~/.cache/momp_opt/jit``."""
    return Path(os.environ.get(JIT_CACHE_ENV, Path.home() / ".cache" / "momp_opt" / "jit"))


def compiled_function(fn: ca.Function, key: str, second_order: bool = False) -> ca.Function:
    """``fn`` (SX, scalar output) as compiled C with its Jacobian and reverse derivative, cached on disk.

    The library is ``jit_cache_dir() / <name>_<hash>.so`` with the hash of ``key`` (which must
    identify the function's mathematics: scenario model, horizon, blocking, code version), the
    CasADi version and :data:`JIT_FLAGS`; it is compiled once with gcc (minutes for N = 10) and
    loaded with :func:`casadi.external` afterwards, also by other processes. Compiling writes to a
    temporary directory and renames atomically, so concurrent processes do not see partial files.

    A :func:`casadi.external` function has only the derivatives compiled into its library. With
    ``second_order`` the library also holds the forward derivative of the reverse derivative
    (``fwd1_adj1_<name>``, forward-over-reverse), which CasADi differentiates the gradient with to
    build the exact Hessian of the Lagrangian (IPOPT / SQP with ``hessian="exact"``); a separate
    library (its own hash), so first-order users do not compile it.

    Parameters
    ----------
    fn : casadi.Function
    key : str
    second_order : bool, optional
        Also compile the second derivatives (default False).

    Returns
    -------
    casadi.Function (external)
    """
    parts = [key, ca.__version__, " ".join(JIT_FLAGS), _JIT_VERSION] + (["fwd1_adj1"] if second_order else [])
    h = hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]
    name = fn.name()
    lib = jit_cache_dir() / f"{name}_{h}.so"
    if str(lib) in _EXTERNALS:
        return _EXTERNALS[str(lib)]
    if not lib.is_file():
        lib.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
            cg = ca.CodeGenerator(f"{name}.c")
            cg.add(fn)
            cg.add(fn.jacobian())
            adj = fn.reverse(1)
            cg.add(adj)
            if second_order:
                cg.add(adj.forward(1))
            cg.generate(tmp + os.sep)
            out = Path(tmp) / f"{name}.so"
            gcc = shutil.which("gcc") or "gcc"
            subprocess.run([gcc, *JIT_FLAGS, str(Path(tmp) / f"{name}.c"), "-o", str(out), "-lm"], check=True)
            os.replace(out, lib)
    ext = ca.external(name, str(lib))
    _EXTERNALS[str(lib)] = ext
    return ext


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


def _as_applied(u: np.ndarray) -> np.ndarray:
    """The acceleration vector the UAV applies for the input u: g_r(a, theta) of (1) at a = |u|, theta = atan2."""
    a, th = math.hypot(u[0], u[1]), math.atan2(u[1], u[0])
    return np.array([a * math.cos(th), a * math.sin(th)])


def _block_violation(u: np.ndarray, v: np.ndarray, T: float, steps: int, a_max: float, v_limit: float) -> float:
    """Largest violation of (8) when u is held ``steps`` steps from velocity v (open loop, (3)).

    max(|u| - a_max, max_m ||v + m T u|| - v_limit), m = 1..steps, with the velocity rolled out
    step by step (v <- v + T u) as the plan is applied; <= 0 when (8) holds at every step.
    """
    worst = math.hypot(u[0], u[1]) - a_max
    for _ in range(steps):
        v = v + T * u
        worst = max(worst, math.hypot(v[0], v[1]) - v_limit)
    return worst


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


@dataclass
class NLPStats:
    """Counters over the planner's lifetime.

    Attributes
    ----------
    steps : planning calls
    solves : NLP solves started
    failures : solves that raised, returned non-finite values or did not report success
    capped : solves stopped by the iteration budget ``max_iter`` whose iterate was used (only with
        ``accept_capped=True``; not failures)
    rejected : successful solves whose projected solution still violated (8) by more than EQ8_TOL
    grid_wins : steps where the coarse-grid candidate was returned because no NLP solution beat it
    fallbacks : steps where every solve failed and the grid planned (``fallback=True``)
    """

    steps: int = 0
    solves: int = 0
    failures: int = 0
    capped: int = 0
    rejected: int = 0
    grid_wins: int = 0
    fallbacks: int = 0


class NLPPlanner:
    """Gradient-based planner of (40) with IPOPT or CasADi's SQP method (qrqp QPs).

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
    hessian : {"exact", "limited-memory"}, optional
        Hessian of the Lagrangian. Default: "exact" for greedy IPOPT, "limited-memory" (BFGS)
        otherwise, the faster choice at the same cost in studies/nlp_timing.py (the exact Hessian
        of the N-step rollout costs about 4 N objective evaluations; IPOPT's fixed per-iteration
        overhead favours the exact Hessian's fewer iterations at N = 1).
    warm_start : bool
        Also start from the previous step's solution (shifted by one block for N > 1).
    move_block : int
        K >= 1: the inputs are piecewise constant over blocks of K steps (ceil(N / K) decision
        inputs), i.e. the plan holds each input K steps. The hold itself (apply u_0 for K steps,
        re-plan every K steps) is done by :class:`momp_opt.solvers.blocking.MoveBlocking`
        (:func:`momp_opt.solvers.base.make_planner` wraps the planner when
        ``planner.move_block`` > 1); here K only shapes the decision variables and the warm start.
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
        solver as compiled C (:func:`compiled_function`, cached on disk; the first build per
        scenario shape, N, K and derivative order compiles for minutes, much longer with the
        second derivatives: 85 s at N = 3 on a loaded 2-core machine). Same mathematics, 4-5 times
        less time per SQP iteration at N = 10 (studies/nlp_timing.py). Default: the environment
        variable ``MOMP_NLP_JIT`` (``1`` = on), else off. The w2 = 0 solver is not compiled (its
        objective is a small quadratic).
    fallback : Planner, optional
        Used when every solve fails; default GridPlanner(scenario).
    solver_options : mapping, optional
        Extra options merged into the nlpsol options.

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
        fallback=None,
        solver_options: Mapping | None = None,
    ):
        if solver not in SOLVERS:
            raise ValueError(f"solver: unknown NLP solver {solver!r} (available: {', '.join(SOLVERS)})")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1 (got {horizon})")
        if not isinstance(move_block, int) or move_block < 1:
            raise ValueError(f"move_block must be a positive integer (got {move_block!r})")
        if max_iter is not None and max_iter < 1:
            raise ValueError(f"max_iter must be >= 1 (got {max_iter})")
        self.scenario = scenario
        self.solver = solver
        self.horizon = int(horizon)
        self.move_block = int(move_block)
        self.n_blocks = -(-self.horizon // self.move_block)
        self.n_starts = int(n_starts)
        self.warm_grid_starts = (
            int(warm_grid_starts) if warm_grid_starts is not None else 0
        )
        self.warm_start = warm_start
        self.accept_capped = bool(accept_capped) if accept_capped is not None else horizon > 1
        if max_iter is None:
            max_iter = RTI_MAX_ITER if horizon > 1 else (200 if solver == "ipopt" else 100)
        self.max_iter = int(max_iter)
        self.jit = bool(jit) if jit is not None else os.environ.get(JIT_ENV, "0") == "1"
        self.name = solver if horizon == 1 else f"{solver}-N{horizon}"
        self.model = SystemModel.from_scenario(scenario)
        self.R = np.diag(scenario.measurement_variances)
        self.coarse = GridPlanner(scenario, n_accel=coarse_grid[0], n_heading=coarse_grid[1])
        self.fallback = fallback if fallback is not None else GridPlanner(scenario)
        self.hessian = hessian or ("exact" if solver == "ipopt" and horizon == 1 else "limited-memory")
        self.stats = NLPStats()
        self._prev: np.ndarray | None = None
        self._build(solver_options or {})

    # ------------------------------------------------------------------ construction

    def _expand_sx(self, w: ca.SX) -> ca.SX:
        """(2, N) per-step inputs from the 2 * n_blocks decision variables (block j // K at step j)."""
        Ub = ca.reshape(w, 2, self.n_blocks)
        return ca.horzcat(*[Ub[:, j // self.move_block] for j in range(self.horizon)])

    def _build(self, extra: Mapping) -> None:
        sc, model, N = self.scenario, self.model, self.horizon
        n = model.dim
        lower = ca.Sparsity.lower(n)
        rows, cols = lower.get_triplet()
        self._tril = (np.asarray(rows), np.asarray(cols))
        x = ca.SX.sym("x", n)
        p_nz = ca.SX.sym("P", lower.nnz())
        anchor = ca.SX.sym("anchor", 2)
        w1, w2, vlim = ca.SX.sym("w1"), ca.SX.sym("w2"), ca.SX.sym("v_limit")
        u_full = ca.SX.sym("u", 2 * N)
        U = ca.reshape(u_full, 2, N)
        # the one cached symbolic belief model, inlined (SX call on SX arguments)
        mean, cov = build_belief_function(sc, N)(x, ca.SX(lower, p_nz), anchor, U)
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
            key = repr((_cache_key(model, self.R, N, SMOOTH_EPS), self.move_block, tuple(sc.waypoint)))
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

    def reset(self) -> None:
        """Forget the warm start (e.g. between missions)."""
        self._prev = None

    # ------------------------------------------------------------------ helpers

    def _params(self, problem: PlanningProblem) -> np.ndarray:
        return np.concatenate([
            problem.mean, problem.cov[self._tril], problem.anchor_state[:2],
            [problem.w1, problem.w2, problem.v_limit],
        ])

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
        T, a_max, K = sc.T, sc.a_max, self.move_block
        U = np.asarray(U, dtype=float)
        out = np.empty_like(U)
        v = np.asarray(v0, dtype=float).copy()
        worst = 0.0
        shrink = 1.0 - PROJECTION_MARGIN
        for j0 in range(0, U.shape[1], K):
            L = min(K, U.shape[1] - j0)
            u = U[:, j0].copy()
            if _block_violation(u, v, T, L, a_max, v_limit) > 0.0:
                centres = [np.zeros(2), -v / T, -v / (L * T)]
                radii = [shrink * a_max, shrink * v_limit / T, shrink * v_limit / (L * T)]
                p = project_onto_discs(u, centres[: 3 if L > 1 else 2], radii[: 3 if L > 1 else 2])
                if p is not None:
                    u = _as_applied(p)
            worst = max(worst, _block_violation(u, v, T, L, a_max, v_limit))
            for j in range(j0, j0 + L):
                out[:, j] = u
                v = v + T * u
        return out, float(worst)

    def _hold_sequence(self, u0: np.ndarray, v0: np.ndarray, v_limit: float) -> np.ndarray:
        """u0 held over the horizon while ||v + T u0|| <= v_limit, coasting afterwards.

        With move blocking the sequence switches to coasting at a block boundary, so it is block
        structured too. The first block always holds u0: for K = 1 the sequence satisfies (8) if
        u0 does at the first step; for K > 1 u0 may violate (8) within the first block, and
        :meth:`plan` projects the sequence (:meth:`_project`) before using it.
        """
        N, K, T = self.horizon, self.move_block, self.scenario.T
        U = np.zeros((2, N))
        v = np.asarray(v0, dtype=float).copy()
        for b in range(self.n_blocks):
            steps = range(b * K, min((b + 1) * K, N))
            if b > 0 and any(np.linalg.norm(v + (i + 1) * T * u0) > v_limit for i in range(len(steps))):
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

    def _costs(self, problem: PlanningProblem, params: np.ndarray, seqs: list[np.ndarray]) -> np.ndarray:
        """Objective of per-step input sequences (2, N): numpy for N = 1, the symbolic rollout for N > 1."""
        if not seqs:
            return np.empty(0)
        if self.horizon == 1:
            return np.asarray(self._step_costs(problem, np.stack([s[:, 0] for s in seqs])), dtype=float)
        return np.array([float(self._cost_fn(params, s.ravel(order="F"))) for s in seqs])

    def _solve(self, x0: np.ndarray, params: np.ndarray, j1_only: bool = False) -> np.ndarray | None:
        """One NLP solve from block inputs x0 (2 n_blocks,); per-step (2, N) inputs, None on any failure.

        A failure is an exception, a non-finite output or the solver not reporting success (a solve
        stopped by ``max_iter`` is accepted when ``accept_capped``).
        """
        self.stats.solves += 1
        solver = self._solver_j1 if j1_only else self._solver
        try:
            sol = solver(x0=x0, p=params, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg)
            w = np.asarray(sol["x"], dtype=float).ravel()
            if w.shape != (2 * self.n_blocks,) or not np.all(np.isfinite(w)) or not np.isfinite(float(sol["f"])):
                raise FloatingPointError("non-finite NLP solution")
            st = solver.stats()
            if not st.get("success", False):
                if not (self.accept_capped and st.get("return_status") == "Maximum_Iterations_Exceeded"):
                    raise RuntimeError("NLP solver did not report success")
                self.stats.capped += 1
        except Exception:  # noqa: BLE001 - any solver failure falls back to the grid
            self.stats.failures += 1
            return None
        return self._expand(w.reshape(2, self.n_blocks, order="F"))

    # ------------------------------------------------------------------ planning

    def plan(self, problem: PlanningProblem) -> PlanResult:
        """Solve (40) for this step; never worse than the coarse grid (module docstring)."""
        self.stats.steps += 1
        v0 = problem.mean[VEL]
        params = self._params(problem)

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
                    grid_costs[moved] = self._costs(problem, params, [grid_seqs[i] for i in moved])
            else:
                grid_costs = self._costs(problem, params, grid_seqs)

        # 2. starts: the previous solution (shifted by one block) and the best grid candidates (or the brake)
        if not grid_seqs and not self._brake_feasible(problem):
            return self._brake(problem, params, failed=False)  # no input satisfies (8): nothing to solve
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
        j1_only = problem.w2 == 0.0
        for s in starts:
            U = self._solve(self._off_zero(s, problem).ravel(order="F"), params, j1_only)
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
        costs = self._costs(problem, params, sols)

        # 4. the best solution unless the best grid candidate is at least as good
        cands, cand_costs = sols, list(costs)
        if grid_seqs:
            g = int(np.argmin(grid_costs))
            if not (cand_costs and min(cand_costs) < grid_costs[g]):
                self.stats.grid_wins += not failed
                return self._result(grid_seqs[g], float(grid_costs[g]), failed)
        if cand_costs:
            b = int(np.argmin(cand_costs))
            return self._result(cands[b], float(cand_costs[b]), failed)

        # 5. nothing feasible found: brake
        return self._brake(problem, params, failed)

    def _brake_feasible(self, problem: PlanningProblem) -> bool:
        """Whether the braking input (least next speed) satisfies (8), i.e. whether any input does."""
        a, theta = criteria.braking_input(problem.mean[VEL], self.scenario.T, self.scenario.a_max)
        g = np.array([a * math.cos(theta), a * math.sin(theta)])
        return bool(criteria.next_speed(problem.mean[VEL], g, self.scenario.T) <= problem.v_limit)

    def _brake(self, problem: PlanningProblem, params: np.ndarray, failed: bool) -> PlanResult:
        """The braking input of :func:`criteria.braking_input`; feasible iff it satisfies (8)."""
        self._prev = None
        v0 = problem.mean[VEL]
        a, theta = criteria.braking_input(v0, self.scenario.T, self.scenario.a_max)
        ok = self._brake_feasible(problem)
        cost = float(self._costs(problem, params, [self._braking_sequence(v0)])[0]) if ok else float("nan")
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
    "EQ8_TOL", "FEAS_TOL", "JIT_ENV", "NLPPlanner", "NLPStats", "PROJECTION_MARGIN", "RTI_MAX_ITER", "SOLVERS",
    "compiled_function", "jit_cache_dir", "project_onto_discs",
]
