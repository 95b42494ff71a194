"""Sequential convex programming (SCP) planner of (40): a trust-region SCP on cvxpy + Clarabel.

In the acceleration-vector coordinates u_j = g_r(a_j, theta_j) = [a_x, a_y] of (1), j = 0..N-1,
the problem (40) summed over the horizon, min w1 J1 + w2 J2 s.t. (8), has

- J1 = sum_j ||r_hat(k+j+1|k) - r_t||^2 (39), a convex quadratic of U: the open-loop mean of (3)
  is affine in U, r_hat(k+j+1|k) = c_j(x_hat) + A_j U;
- the constraints (8) at every horizon step as second-order cones,
  ||u_j|| <= a_max and ||v_0 + T sum_{i<=j} u_i|| <= v_limit (open-loop velocity), with
  v_limit = v_max or v'_max of (41);
- only J2 = sum_j tr Sigma_r(k+j+1|k+j+1) (predict + update (13)-(14) with Q_pv(u) of (4)-(5))
  non-convex.

One SCP run (:meth:`SCPPlanner.solve_from`) from a start U^0 iterates

1. J2 and its gradient at U^k from one CasADi Function built on the shared symbolic belief model
   :func:`momp_opt.symbolic.build_belief_function` (built once per scenario shape, cached);
2. the convex subproblem  min w1 J1(U) + w2 [J2(U^k) + grad J2(U^k)^T (U - U^k)]  s.t. the SOCs of
   (8) at every step and the trust region ||U - U^k||_2 <= Delta (J1 exact);
3. acceptance by rho = actual / predicted decrease of w1 J1 + w2 J2 (accept if rho >= 0.1;
   Delta doubled when rho >= 0.75 and the step reached the trust region, cut to a quarter of the
   step when rho < 0.25), until the predicted decrease is below ``ftol_abs + ftol_rel |f|``, the
   iteration limit or Delta < ``min_radius``. With w2 = 0 the model is exact and one subproblem
   without trust region is the solution.

Accepted steps strictly decrease the cost, so a run never ends above its starting cost. The
subproblem is one cvxpy Problem per (N, T, a_max) with ``cp.Parameter``s (DPP, checked with
``problem.is_dpp()``), built once per process and shared by all planners of that shape. Two
back ends solve it:

- ``"direct"`` (default): cvxpy compiles the problem once; since DPP makes the conic data of Clarabel
  affine in the parameters (here c = c_0 + C theta, b = b_0 + B theta, P = w1 P_1; A is constant), the
  maps are read off once per shape by probing ``problem.get_problem_data`` with unit parameter
  vectors, and each iteration calls ``clarabel.DefaultSolver`` on those matrices directly — no cvxpy
  code per solve;
- ``"cvxpy"``: ``problem.solve(solver=cp.CLARABEL)`` with new parameter values (cvxpy's cached
  parametric program; no recompilation after the first solve).

Measured per subproblem (median, 60 random beliefs, 2-core machine shared with other jobs, so only
the ratios are meaningful): direct 0.35 / 0.9 / 1.7 ms at N = 1 / 5 / 10 against 7.4 / 7.9 / 8.7 ms
for ``problem.solve``, of which ``get_problem_data`` (the cached parameter application) alone is
about 1.9 ms. Probing costs 0.17 / 0.24 / 0.41 s once per process and shape.

A convex quadratic model of J2 (its Hessian with negative eigenvalues clipped, as a matrix parameter
L in ``sum_squares(L u)``) was tried and dropped: it saves ~20 % of the subproblems at N = 5 / 10 but
puts 4 N^2 parameters into the constraint matrix, which made each subproblem 4 times slower at
N = 10, for the same costs.

The planner (:class:`SCPPlanner`) is a peer of :class:`momp_opt.solvers.nlp.NLPPlanner`: both are
subclasses of :class:`momp_opt.solvers.multistart.MultiStartPlanner`, whose step logic they share — coarse-grid
candidates and the shifted previous solution as starts, projection onto (8) at every horizon step
(the stored plans satisfy (8) to :data:`momp_opt.solvers.multistart.EQ8_TOL`, float rounding,
whatever Clarabel's feasibility tolerance), never worse than the coarse grid, grid fallback (counted
in ``stats.fallbacks``) when every start fails, braking when no input satisfies (8) — and differ
only in the local solve (:meth:`SCPPlanner.solve_local`, one SCP run). A start *fails*
when a subproblem is not solved to optimality (Clarabel status not ``Solved`` at the tolerances of
:data:`CLARABEL_DEFAULTS`, nor with the :data:`RETRY_SETTINGS` after an "almost solved", or a non-finite
output) or when the run makes no progress (no step accepted before the trust region collapsed or the
iteration limit, without the convergence test having held).

N-step (60 recorded closed-loop beliefs of studies/solver_comparison.py, warm-started in order,
loaded machine): median 10 / 30 ms per step at N = 5 / 10 against 26 / 51 ms for IPOPT
(limited-memory), summed cost lower than IPOPT's by 4e-7 / 9e-6 relative, but with a heavy tail
(p95 0.1 / 0.6 s: runs that need up to ``max_iter`` = 30 linearisations, the first-order
convergence of a linear J2 model) and 1 / 2 grid fallbacks in the 60 steps.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import casadi as ca
import clarabel
import cvxpy as cp
import numpy as np
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones
from scipy import sparse

from momp_opt.config import SCP_BACKENDS, Scenario
from momp_opt.models import VEL, SystemModel
from momp_opt.solvers.base import Planner, PlanningProblem
from momp_opt.solvers.multistart import EQ8_TOL, MultiStartPlanner, StepStats
from momp_opt.symbolic import build_belief_function

BACKENDS = SCP_BACKENDS
#: Acceptance and trust-region update thresholds on rho = actual / predicted decrease.
ETA_ACCEPT, ETA_GOOD, ETA_BAD = 0.1, 0.75, 0.25
#: Clarabel tolerances of the subproblem (defaults 1e-8). Measured on 60 random beliefs against
#: greedy SQP: relative cost gap median 5e-14 / max 9e-13 at the defaults, 9e-16 / 1.5e-14 here at
#: the same time; at 1e-12 Clarabel sometimes stops short of the tolerance (a failed subproblem).
CLARABEL_DEFAULTS = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}
#: A subproblem that stops "almost solved" at those tolerances is solved again with each of these
#: settings in turn (counted in ``SCPStats.relaxed``): Clarabel's own default tolerances, then those
#: without equilibration. Both cases occur with the speed at the limit of (8) (|v| within 1.3 % of
#: v_max) and the cost gradient nearly normal to the speed cone (a flat optimal face). On the 240
#: recorded beliefs of studies/solver_comparison.py 18 cold starts needed the first retry; in the
#: 200-seed Monte Carlo, 67 steps (of ~230,000) failed even so, and all 3 of seed 52 are solved
#: without equilibration.
RETRY_SETTINGS = (
    {"tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8, "tol_feas": 1e-8},
    {"tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8, "tol_feas": 1e-8, "equilibrate_enable": False},
)
_ALMOST = ("AlmostSolved", cp.OPTIMAL_INACCURATE)

_SUBPROBLEMS: dict[tuple, ConvexSubproblem] = {}
_J2_FUNCTIONS: dict[tuple, tuple[ca.Function, ...]] = {}


# ---------------------------------------------------------------------------------------------- subproblem


class ConvexSubproblem:
    """The SCP subproblem as one DPP cvxpy Problem over the stacked inputs u = vec(U) (2N,).

    ``min  s1 ||A u||^2 + q^T u  s.t.  ||u_j|| <= a_max,  ||v0 + T sum_{i<=j} u_i|| <= v_limit  (j < N),
    ||u - center||_2 <= radius``, i.e. (8) at every horizon step plus a trust region; with
    s1 = w1 and q = 2 w1 A^T c + w2 grad J2 it is w1 J1 + w2 (linearised J2) up to a constant.

    Parameters
    ----------
    horizon : int
        N.
    T : float
        Sampling interval.
    a_max : float
        Acceleration bound of (8).
    A : (2N, 2N) ndarray
        Input-to-position map of the open-loop mean (positions r_hat(k+j+1|k) stacked).

    Attributes
    ----------
    problem : cvxpy.Problem
    u : cvxpy.Variable (2N,)
    builds : int
        Number of times the direct back end's conic data maps were computed (once).
    """

    def __init__(self, horizon: int, T: float, a_max: float, A: np.ndarray):
        N = int(horizon)
        self.horizon, self.T, self.a_max = N, float(T), float(a_max)
        self.u = cp.Variable(2 * N, name="u")
        self.q = cp.Parameter(2 * N, name="q")
        self.s1 = cp.Parameter(nonneg=True, name="s1")
        self.v0 = cp.Parameter(2, name="v0")
        self.v_limit = cp.Parameter(nonneg=True, name="v_limit")
        self.center = cp.Parameter(2 * N, name="center")
        self.radius = cp.Parameter(nonneg=True, name="radius")
        self._params = (self.q, self.s1, self.v0, self.v_limit, self.center, self.radius)
        U = cp.reshape(self.u, (2, N), order="F")
        cum = np.triu(np.ones((N, N)))  # (U @ cum)[:, j] = sum_{i<=j} u_i
        V = cp.reshape(self.v0, (2, 1), order="F") @ np.ones((1, N)) + self.T * (U @ cum)
        constraints = [
            cp.norm(U, 2, axis=0) <= self.a_max,
            cp.norm(V, 2, axis=0) <= self.v_limit,
            cp.norm(self.u - self.center, 2) <= self.radius,
        ]
        objective = cp.Minimize(self.s1 * cp.sum_squares(np.asarray(A, dtype=float) @ self.u) + self.q @ self.u)
        self.problem = cp.Problem(objective, constraints)
        if not self.problem.is_dpp():
            raise RuntimeError("SCP subproblem is not DPP")  # a programming error, not bad input
        self.builds = 0
        self._direct: dict | None = None

    # ------------------------------------------------------------------ parameter vector

    @property
    def n_theta(self) -> int:
        """Length of the stacked parameter vector theta = (q, s1, v0, v_limit, center, radius)."""
        return int(sum(p.size for p in self._params))

    def _set(self, theta: np.ndarray) -> None:
        k = 0
        for p in self._params:
            val = theta[k : k + p.size]
            p.value = float(val[0]) if p.shape == () else np.array(val, dtype=float).reshape(p.shape)
            k += p.size

    @staticmethod
    def theta(q, s1, v0, v_limit, center, radius) -> np.ndarray:
        """Stack the parameter values in the order of :attr:`n_theta`."""
        return np.concatenate([np.ravel(q), [s1], np.ravel(v0), [v_limit], np.ravel(center), [radius]])

    # ------------------------------------------------------------------ direct back end

    def _data(self, theta: np.ndarray) -> dict:
        self._set(theta)
        data, _, _ = self.problem.get_problem_data(cp.CLARABEL)
        return data

    def _build_direct(self) -> dict:
        """Read the affine maps theta -> (P, c, A, b) of the Clarabel data by probing unit vectors.

        DPP makes the conic data affine in the parameters, so d(theta) = d(0) + sum_i theta_i (d(e_i) - d(0)).
        The sparse matrices are kept on the union of the probes' sparsity patterns (P upper triangle).
        """
        n = self.n_theta
        base = self._data(np.zeros(n))
        nx = base["c"].size
        probes = [self._data(np.eye(n)[i]) for i in range(n)]
        c0 = np.asarray(base["c"], dtype=float)
        b0 = np.atleast_1d(np.asarray(base["b"], dtype=float))
        C = np.column_stack([np.asarray(d["c"], dtype=float) - c0 for d in probes])
        B = np.column_stack([np.atleast_1d(np.asarray(d["b"], dtype=float)) - b0 for d in probes])

        def as_csc(d, key, shape, upper):
            m = sparse.csc_array(d[key]) if key in d else sparse.csc_array(shape)
            return sparse.triu(m, format="csc") if upper else m

        maps = {}
        for key, shape, upper in (("A", (b0.size, nx), False), ("P", (nx, nx), True)):
            m0 = as_csc(base, key, shape, upper)
            diffs = [as_csc(d, key, shape, upper) - m0 for d in probes]
            pattern = abs(m0).astype(bool).astype(float)
            for dm in diffs:
                pattern = pattern + abs(dm).astype(bool).astype(float)
            tmpl = sparse.csc_array(pattern)
            tmpl.sort_indices()
            rows = tmpl.indices
            cols = np.repeat(np.arange(shape[1]), np.diff(tmpl.indptr))
            maps[key] = {
                "v0": _entries(m0, rows, cols),
                "map": sparse.csr_array(np.column_stack([_entries(dm, rows, cols) for dm in diffs])),
                "indices": tmpl.indices.copy(), "indptr": tmpl.indptr.copy(), "shape": shape,
            }
        col = int(base["param_prob"].var_id_to_col[self.u.id])
        self.builds += 1
        return {
            "b0": b0, "B": B, "c0": c0, "C": C, "A": maps["A"], "P": maps["P"],
            "cones": dims_to_solver_cones(base["dims"]), "u_cols": slice(col, col + 2 * self.horizon),
        }

    @staticmethod
    def _matrix(m: dict, theta: np.ndarray) -> sparse.csc_array:
        return sparse.csc_array((m["v0"] + m["map"] @ theta, m["indices"], m["indptr"]), shape=m["shape"])

    def solve(self, theta: np.ndarray, backend: str = "direct",
              settings: Mapping | None = None) -> tuple[np.ndarray | None, str]:
        """Solve for the stacked parameter vector ``theta``.

        Parameters
        ----------
        theta : (n_theta,) ndarray
            From :meth:`theta`.
        backend : {"direct", "cvxpy"}
        settings : mapping, optional
            Clarabel settings (``clarabel.DefaultSettings`` attribute names).

        Returns
        -------
        u : (2N,) ndarray or None
            The minimiser, None unless solved to optimality with a finite solution.
        status : str
            Clarabel's status (direct) or cvxpy's (cvxpy back end).
        """
        if backend == "cvxpy":
            self._set(theta)
            try:
                self.problem.solve(solver=cp.CLARABEL, **dict(settings or {}))
            except cp.error.SolverError as exc:
                return None, f"solver error: {exc}"
            status = str(self.problem.status)
            u = self.u.value
            ok = status == cp.OPTIMAL and u is not None and np.all(np.isfinite(u))
            return (np.array(u, dtype=float) if ok else None), status
        if backend != "direct":
            raise ValueError(f"backend: unknown SCP back end {backend!r} (available: {', '.join(BACKENDS)})")
        if self._direct is None:
            self._direct = self._build_direct()
        d = self._direct
        P, A = self._matrix(d["P"], theta), self._matrix(d["A"], theta)
        c = d["c0"] + d["C"] @ theta
        b = d["b0"] + d["B"] @ theta
        sol = clarabel.DefaultSolver(P, c, A, b, d["cones"], make_clarabel_settings(settings)).solve()
        status = str(sol.status)
        u = np.asarray(sol.x, dtype=float)[d["u_cols"]]
        ok = status == "Solved" and np.all(np.isfinite(u))
        return (u if ok else None), status


def _entries(m: sparse.csc_array, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """The entries m[rows[k], cols[k]] (zeros where m has none)."""
    return np.asarray(m.tocsr()[rows, cols], dtype=float).ravel()


def make_clarabel_settings(settings: Mapping | None = None) -> clarabel.DefaultSettings:
    """``clarabel.DefaultSettings`` with ``verbose = False`` and the given attributes set.

    Raises
    ------
    ValueError
        For an unknown setting name.
    """
    st = clarabel.DefaultSettings()
    st.verbose = False
    for k, v in dict(settings or {}).items():
        if not hasattr(st, k):
            raise ValueError(f"clarabel_settings: unknown Clarabel setting {k!r}")
        setattr(st, k, v)
    return st


def convex_subproblem(horizon: int, T: float, a_max: float, A: np.ndarray) -> ConvexSubproblem:
    """The cached :class:`ConvexSubproblem` for (N, T, a_max, A): built once per scenario shape."""
    key = (int(horizon), float(T), float(a_max), np.ascontiguousarray(A, dtype=float).tobytes())
    sub = _SUBPROBLEMS.get(key)
    if sub is None:
        sub = _SUBPROBLEMS[key] = ConvexSubproblem(horizon, T, a_max, A)
    return sub


# ---------------------------------------------------------------------------------------------- planner


@dataclass
class SCPStats(StepStats):
    """:class:`momp_opt.solvers.multistart.StepStats` (``solves`` = SCP runs, ``failures`` = failed
    runs; ``capped`` stays 0) plus SCP counters.

    Attributes
    ----------
    subproblems : convex subproblems solved (one per SCP iteration, plus restorations)
    accepted : steps accepted by the actual / predicted decrease test
    rejected_steps : steps rejected by that test (trust region shrunk)
    relaxed : subproblems solved only with one of the :data:`RETRY_SETTINGS`
    subproblem_failures : subproblems not solved to optimality (each fails its run)
    no_progress : runs that failed because no step was accepted and the convergence test never held
    """

    subproblems: int = 0
    relaxed: int = 0
    accepted: int = 0
    rejected_steps: int = 0
    subproblem_failures: int = 0
    no_progress: int = 0


@dataclass(frozen=True)
class SCPRun:
    """One SCP run from one start.

    Attributes
    ----------
    U : (2, N) ndarray or None
        The final iterate (None when the run failed).
    cost0 : float
        w1 J1 + w2 J2 (horizon sum) at the first feasible iterate (the projected start).
    cost : float
        w1 J1 + w2 J2 at U.
    iterations : int
        Subproblems solved.
    accepted : int
        Accepted steps.
    status : str
        ``converged``, ``max_iter``, ``small_radius``, ``subproblem_failed`` or ``no_progress``.
    """

    U: np.ndarray | None
    cost0: float
    cost: float
    iterations: int
    accepted: int
    status: str

    @property
    def ok(self) -> bool:
        """Whether the run produced a solution (not a failure)."""
        return self.U is not None


class SCPPlanner(MultiStartPlanner):
    """Trust-region SCP planner of (40) on cvxpy + Clarabel (module docstring).

    Parameters
    ----------
    scenario : Scenario
    horizon : int
        N; 1 is the paper's greedy problem, N > 1 sums (39) over the horizon and returns u_0.
    n_starts : int
        Best feasible coarse-grid candidates the SCP is started from (besides the previous solution).
    coarse_grid : (int, int)
        (n_accel, n_heading) of the coarse grid used for the starts and as the safety net.
    warm_start : bool
        Also start from the previous step's solution (shifted by one step for N > 1).
    fallback : Planner, optional
        Used when every start fails; default GridPlanner(scenario).
    backend : {"direct", "cvxpy"}
        How the subproblem is solved (module docstring).
    max_iter : int
        Subproblems per run.
    init_radius : float, optional
        Initial trust-region radius (2-norm over the stacked inputs, m/s^2); default a_max.
    min_radius : float
        A run stops when the radius falls below this.
    ftol_abs, ftol_rel : float
        Convergence when the predicted decrease is at most ftol_abs + ftol_rel |f|.
    clarabel_settings : mapping, optional
        Clarabel settings (``DefaultSettings`` attribute names) merged over
        :data:`CLARABEL_DEFAULTS`, e.g. ``{"max_iter": 50}``.
    model : SystemModel, optional
        The scenario's model (13), shared with the grids and the belief rollout; built from
        ``scenario`` when not given.

    Attributes
    ----------
    name : str
        ``scp``, with ``-N<horizon>`` appended when N > 1.
    stats : SCPStats
    subproblem : ConvexSubproblem
        The cached convex subproblem of this scenario shape.
    """

    def __init__(
        self,
        scenario: Scenario,
        horizon: int = 1,
        *,
        n_starts: int = 1,
        coarse_grid: tuple[int, int] = (5, 24),
        warm_start: bool = True,
        fallback: Planner | None = None,
        backend: str = "direct",
        max_iter: int = 30,
        init_radius: float | None = None,
        min_radius: float = 1e-9,
        ftol_abs: float = 1e-9,
        ftol_rel: float = 1e-13,
        clarabel_settings: Mapping | None = None,
        model: SystemModel | None = None,
    ):
        if backend not in BACKENDS:
            raise ValueError(f"backend: unknown SCP back end {backend!r} (available: {', '.join(BACKENDS)})")
        if not isinstance(max_iter, int) or max_iter < 1:
            raise ValueError(f"max_iter: must be a positive integer, got {max_iter!r}")
        for field, value in (("min_radius", min_radius), ("ftol_abs", ftol_abs), ("ftol_rel", ftol_rel)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{field}: must be finite and non-negative, got {value!r}")
        if init_radius is not None and not (math.isfinite(init_radius) and init_radius > 0.0):
            raise ValueError(f"init_radius: must be finite and positive, got {init_radius!r}")
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon: must be a positive integer, got {horizon!r}")
        move_block = getattr(scenario.planner, "move_block", 1)
        if move_block != 1:
            raise ValueError(f"planner.move_block: the SCP planner plans every step (1), got {move_block!r}")
        self.backend = backend
        self.min_radius = float(min_radius)
        self.ftol_abs, self.ftol_rel = float(ftol_abs), float(ftol_rel)
        self._init_radius = init_radius
        self.clarabel_settings = {**CLARABEL_DEFAULTS, **dict(clarabel_settings or {})}
        make_clarabel_settings(self.clarabel_settings)  # fail early on a bad name
        self._retry_settings = [{**self.clarabel_settings, **r} for r in RETRY_SETTINGS]
        super().__init__(scenario, horizon, n_starts=n_starts, coarse_grid=coarse_grid, warm_start=warm_start,
                         fallback=fallback, model=model)
        self.solver = "scp"
        self.name = "scp" if horizon == 1 else f"scp-N{horizon}"
        self.max_iter = max_iter
        self.stats = SCPStats()
        self._last_params: tuple[PlanningProblem, np.ndarray] | None = None
        self.init_radius = float(init_radius) if init_radius is not None else float(scenario.a_max)
        self.max_radius = 2.0 * scenario.a_max * math.sqrt(self.horizon)  # diameter of {|u_j| <= a_max}
        self._build()

    # ------------------------------------------------------------------ construction

    def _build(self) -> None:
        """The open-loop mean map of J1, the J2 functions and the (cached) convex subproblem."""
        sc, model, N = self.scenario, self.model, self.horizon
        n = model.dim
        # open-loop mean (3): r_hat(k+j+1|k) = [F^{j+1} x]_pos + sum_{i<=j} [F^{j-i} Gamma]_pos u_i
        F, G = np.asarray(model.F, dtype=float), np.asarray(model.Gamma, dtype=float)
        Fp = [np.eye(n)]
        for _ in range(N):
            Fp.append(F @ Fp[-1])
        self._Cx = np.vstack([Fp[j + 1][0:2] for j in range(N)])  # (2N, n)
        A = np.zeros((2 * N, 2 * N))
        for j in range(N):
            for i in range(j + 1):
                A[2 * j : 2 * j + 2, 2 * i : 2 * i + 2] = (Fp[j - i] @ G)[0:2]
        self._A = A
        self._rt = np.tile(np.asarray(sc.waypoint, dtype=float), N)
        self._j2_fn, self._j2_value = _j2_functions(sc, N, model)
        self.subproblem = convex_subproblem(N, sc.T, sc.a_max, A)

    # ------------------------------------------------------------------ objective pieces

    def _j1_residual(self, mean: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Stacked r_hat(k+j+1|k) - r_t, j = 0..N-1, for the stacked inputs w (2N,)."""
        return self._Cx @ mean + self._A @ w - self._rt

    def _horizon_cost(self, params: np.ndarray, w: np.ndarray) -> float:
        """w1 J1 + w2 J2 summed over the horizon (39) from the parameter vector and stacked inputs w (2N,)."""
        n = self.model.dim
        w = np.asarray(w, dtype=float).ravel()
        w1, w2 = float(params[-3]), float(params[-2])
        r = self._j1_residual(np.asarray(params[:n], dtype=float), w)
        f = w1 * float(r @ r)
        if w2 != 0.0:
            f += w2 * float(self._j2_value(params, w))
        return f

    def _merit(self, params: np.ndarray, w: np.ndarray, w1: float, w2: float, mean: np.ndarray):
        """(f, grad J2) at w: f = w1 J1 + w2 J2 and the gradient of J2 (zeros when w2 = 0)."""
        r = self._j1_residual(mean, w)
        f = w1 * float(r @ r)
        if w2 == 0.0:
            return f, np.zeros_like(w)
        j2, g = self._j2_fn(params, w)
        return f + w2 * float(j2), np.asarray(g, dtype=float).ravel()

    def _subproblem(self, theta: np.ndarray) -> tuple[np.ndarray | None, str]:
        """One convex subproblem solve, retried with :data:`RETRY_SETTINGS` while almost solved."""
        self.stats.subproblems += 1
        x, status = self.subproblem.solve(theta, self.backend, self.clarabel_settings)
        for retry in self._retry_settings:
            if x is not None or status not in _ALMOST:
                break
            x, status = self.subproblem.solve(theta, self.backend, retry)
            self.stats.relaxed += x is not None
        return x, status

    # ------------------------------------------------------------------ SCP

    def solve_from(self, problem: PlanningProblem, U0: np.ndarray) -> SCPRun:
        """One trust-region SCP run from the start U0 (2, N) on ``problem``.

        The start is first projected onto (8) (:meth:`MultiStartPlanner._project`); if it still violates
        (8) (a warm start under a new speed limit), one subproblem without trust region restores
        feasibility. Accepted steps decrease w1 J1 + w2 J2, so ``cost <= cost0`` for every run that
        did not fail.

        Parameters
        ----------
        problem : PlanningProblem
        U0 : (2, N) ndarray

        Returns
        -------
        SCPRun
        """
        N = self.horizon
        p = problem
        mean, v0 = np.asarray(p.mean, dtype=float), np.asarray(p.mean[VEL], dtype=float)
        w1, w2, vlim = float(p.w1), float(p.w2), float(p.v_limit)
        params = self._params(p)
        U, viol = self._project(np.asarray(U0, dtype=float).reshape(2, N), v0, vlim)
        w = U.ravel(order="F")
        f, g2 = self._merit(params, w, w1, w2, mean)
        lin1 = 2.0 * w1 * (self._A.T @ (self._Cx @ mean - self._rt))  # linear part of w1 J1 in w
        AtA = self._A.T @ self._A
        iters = accepted = 0

        def model_value(q: np.ndarray, x: np.ndarray) -> float:
            return w1 * float(x @ AtA @ x) + float(q @ x)

        def fail(status: str, cost0: float = float("nan")) -> SCPRun:
            return SCPRun(None, cost0, float("nan"), iters, accepted, status)

        if viol > EQ8_TOL:  # restoration: the subproblem over all of (8)
            q = lin1 + w2 * g2
            x, _ = self._subproblem(ConvexSubproblem.theta(q, w1, v0, vlim, w, self.max_radius))
            iters += 1
            if x is None:
                self.stats.subproblem_failures += 1
                return fail("subproblem_failed")
            w = x
            f, g2 = self._merit(params, w, w1, w2, mean)
        cost0 = f
        if not np.isfinite(f) or not np.all(np.isfinite(g2)):
            return fail("subproblem_failed", cost0)
        exact = w2 == 0.0  # the model is w1 J1 itself
        radius = self.max_radius if exact else min(self.init_radius, self.max_radius)
        status = "max_iter"
        while iters < self.max_iter:
            q = lin1 + w2 * g2
            x, _ = self._subproblem(ConvexSubproblem.theta(q, w1, v0, vlim, w, radius))
            iters += 1
            if x is None:
                self.stats.subproblem_failures += 1
                return fail("subproblem_failed", cost0)
            pred = model_value(q, w) - model_value(q, x)
            if pred <= self.ftol_abs + self.ftol_rel * abs(f):
                status = "converged"
                break
            f_new, g_new = self._merit(params, x, w1, w2, mean)
            if not np.isfinite(f_new):
                rho = -math.inf
            else:
                rho = (f - f_new) / pred
            step = float(np.linalg.norm(x - w))
            if rho >= ETA_ACCEPT and f_new < f:
                w, f, g2 = x, f_new, g_new
                accepted += 1
                self.stats.accepted += 1
                if exact:
                    status = "converged"
                    break
                if rho >= ETA_GOOD and step >= 0.9 * radius:
                    radius = min(2.0 * radius, self.max_radius)
            else:
                self.stats.rejected_steps += 1
            if rho < ETA_BAD:
                radius = ETA_BAD * step
            if radius < self.min_radius:
                status = "small_radius"
                break
        if accepted == 0 and status != "converged":
            self.stats.no_progress += 1
            return fail("no_progress", cost0)
        return SCPRun(w.reshape(2, N, order="F"), cost0, f, iters, accepted, status)

    # ------------------------------------------------------------------ MultiStartPlanner's local solve

    def solve_local(self, problem: PlanningProblem, start: np.ndarray) -> np.ndarray | None:
        """One SCP run (:meth:`solve_from`) from the inputs ``start`` (2, N); its plan, None if it failed.

        w2 = 0 needs no separate solver: :meth:`solve_from` treats it as the exact convex problem
        (one subproblem without trust region).
        """
        run = self.solve_from(problem, np.asarray(start, dtype=float).reshape(2, self.horizon))
        return run.U if run.ok else None

    def horizon_costs(self, problem: PlanningProblem, plans: list[np.ndarray]) -> np.ndarray:
        """w1 J1 + w2 J2 of (39) summed over the horizon: J1 from the affine open-loop mean, J2 from CasADi."""
        params = self._params(problem)
        return np.array([self._horizon_cost(params, s.ravel(order="F")) for s in plans])


def _j2_functions(
    scenario: Scenario, horizon: int, model: SystemModel | None = None
) -> tuple[ca.Function, ca.Function]:
    """CasADi Functions (params, w) -> (J2, grad J2) and (params, w) -> J2 over the horizon (cached).

    ``params`` has the layout of :func:`momp_opt.symbolic.planning_parameters` (mean, lower triangle
    of Sigma, anchor position, w1, w2, v_limit); J2 = sum_j tr Sigma_r(k+j+1|k+j+1) from
    :func:`momp_opt.symbolic.build_belief_function`.
    """
    belief_fn = build_belief_function(scenario, horizon, model=model)
    key = (id(belief_fn), int(horizon))
    fns = _J2_FUNCTIONS.get(key)
    if fns is None:
        n = belief_fn.size1_in(0)
        lower = ca.Sparsity.lower(n)
        x = ca.SX.sym("x", n)
        p_nz = ca.SX.sym("P", lower.nnz())
        anchor = ca.SX.sym("anchor", 2)
        extra = ca.SX.sym("w1_w2_vlim", 3)
        w = ca.SX.sym("u", 2 * horizon)
        _, cov = belief_fn(x, ca.SX(lower, p_nz), anchor, ca.reshape(w, 2, horizon))
        j2 = sum(cov[0, j] + cov[2, j] for j in range(horizon))
        params = ca.vertcat(x, p_nz, anchor, extra)
        # belief_fn is kept with its functions so that its id in the key stays valid
        fns = (belief_fn, ca.Function("scp_j2_grad", [params, w], [j2, ca.gradient(j2, w)]),
               ca.Function("scp_j2", [params, w], [j2]))
        _J2_FUNCTIONS[key] = fns
    return fns[1], fns[2]


def make(name: str, scenario: Scenario, horizon: int = 1, model: SystemModel | None = None) -> Planner:
    """The registry factory of ``scp``: :class:`SCPPlanner` from ``[planner.scp]``.

    Settings from :class:`momp_opt.config.SCPSettings`.

    Parameters
    ----------
    name : str
        ``scp``.
    scenario : Scenario
        ``planner.move_block`` must be 1 (the SCP planner plans every step).
    horizon : int
        N >= 1.
    model : SystemModel, optional
        The scenario's model (13), if already built.
    """
    s = scenario.planner.scp
    return SCPPlanner(
        scenario, horizon, n_starts=s.n_starts, coarse_grid=s.coarse_grid, warm_start=s.warm_start,
        backend=s.backend, max_iter=s.max_iter, init_radius=s.init_radius, min_radius=s.min_radius,
        ftol_abs=s.ftol_abs, ftol_rel=s.ftol_rel, model=model,
    )


__all__ = [
    "BACKENDS", "CLARABEL_DEFAULTS", "RETRY_SETTINGS", "ConvexSubproblem", "SCPPlanner", "SCPRun", "SCPStats",
    "convex_subproblem", "make", "make_clarabel_settings",
]
