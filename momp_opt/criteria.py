"""Stopping test, indicator and constraints of the MOMP strategy (Section IV-C to IV-E).

- :func:`stopping_bound` — the certificate 1 - F(d^2/lambda_max; n, sum b^2) of eq. (42),
  Theorem IV.2;
- :func:`eta_alpha`, :func:`indicator_condition`, :func:`indicator` — Lemma IV.2, eqs. (48), (53);
- :func:`speed_cap` — the adaptive velocity limit v'_max of eq. (41);
- :func:`next_speed`, :func:`open_loop_velocities`, :func:`satisfies_constraints`,
  :func:`violation_per_step`, :func:`constraint_violation` — the acceleration/speed constraints
  (7)/(8), for one step or along an
  open-loop N-step plan: the one implementation of (8) that every planner's feasibility check calls
  (grid mask, NLP/SCP plan checks, move-blocking hold checks);
- :func:`braking_input` — what the planner applies when no input satisfies (8).

Constraint (8) in the form used throughout: with the acceleration magnitude a = e^T u and the
velocity estimate v,

    (e^T u)^2 <= a_max^2   and   ||g_r(u) + v / T||^2 <= (v_limit / T)^2
    <=>   0 <= a <= a_max    and   ||v + T g_r(u)|| <= v_limit    (a >= 0 a magnitude),

v_limit = v_max of (7) or v'_max of (41). Along an N-step plan u_0 .. u_{N-1} it holds at every step
j with v_j the open-loop velocity of (3), v_{j+1} = v_j + T g_r(u_j), v_0 = v.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy import special, stats

POSITION_DIM = 2


@functools.lru_cache(maxsize=64)
def eta_alpha(alpha: float, n: int = POSITION_DIM) -> float:
    """eta_alpha = F^-1(1 - alpha; n, 0), the central chi-square quantile of Lemma IV.2.

    Cached: it is asked for every step with the same (alpha, n), and scipy's ppf costs ~0.25 ms.
    """
    return float(stats.chi2.ppf(1.0 - alpha, n))


def lambda_max(Sigma_r: np.ndarray) -> float | np.ndarray:
    """Largest eigenvalue of a symmetric matrix, or of each in a stack ``(..., n, n)``.

    Closed form for the planar 2 x 2 case: 0.5 (a + c) + hypot(0.5 (a - c), b).
    """
    S = np.asarray(Sigma_r, dtype=float)
    if S.shape[-2:] == (2, 2):
        a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
        lam = 0.5 * (a + c) + np.hypot(0.5 * (a - c), b)
    else:
        lam = np.linalg.eigvalsh(S)[..., -1]
    return float(lam) if lam.ndim == 0 else lam


def noncentrality(r_hat: np.ndarray, Sigma_r: np.ndarray, r_t: np.ndarray) -> float | np.ndarray:
    """sum_i b_i^2 of Theorem IV.2, with b = Lambda^-1/2 U^T (r_hat - r_t): equals e^T Sigma^-1 e.

    ``r_hat`` (..., n) and ``Sigma_r`` (..., n, n) may be stacks; the result has shape (...).
    """
    e = np.asarray(r_hat, dtype=float) - r_t
    S = np.asarray(Sigma_r, dtype=float)
    if S.ndim == 2:
        return float(e @ np.linalg.solve(S, e))
    return np.einsum("...i,...i->...", e, np.linalg.solve(S, e[..., None])[..., 0])


def stopping_bound(r_hat: np.ndarray, Sigma_r: np.ndarray, r_t: np.ndarray, d: float) -> float | np.ndarray:
    """Upper bound on Pr(||r - r_t|| >= d) of eq. (47): 1 - F(d^2/lambda_max; n, sum b^2).

    The certificate of Theorem IV.2: the mission may be declared complete when it is <= alpha,
    eq. (42). The one implementation, used online by the strategies and offline for records.

    Parameters
    ----------
    r_hat : (..., 2) UAV position estimate(s)
    Sigma_r : (..., 2, 2) covariance(s)
    r_t : (2,) waypoint
    d : float distance tolerance

    Returns
    -------
    float in [0, 1] for one estimate, else an array of shape (...).
    """
    lam_max = lambda_max(Sigma_r)
    nc = np.maximum(noncentrality(r_hat, Sigma_r, r_t), 0.0)
    x = d**2 / lam_max
    n = np.shape(Sigma_r)[-1]
    # scipy.special.chndtr is the ufunc behind stats.ncx2.cdf without the distribution-object
    # overhead (about 60x faster); for tiny tails 1 - cdf loses relative accuracy, so those take
    # the survival function.
    bound = 1.0 - special.chndtr(x, n, nc)
    tiny = bound < 1e-6
    if np.any(tiny):
        bound = np.where(tiny, _tail(np.broadcast_to(x, np.shape(bound)), n, np.broadcast_to(nc, np.shape(bound)),
                                     tiny), bound)
    return float(bound) if np.ndim(bound) == 0 else bound


def _tail(x: np.ndarray, n: int, nc: np.ndarray, where: np.ndarray) -> np.ndarray:
    """Survival function of the noncentral chi-square where ``where`` holds (central where nc = 0)."""
    out = np.zeros(np.shape(x))
    central = where & (nc <= 0.0)
    noncentral = where & (nc > 0.0)
    if np.any(central):
        out[central] = stats.chi2.sf(x[central], n)
    if np.any(noncentral):
        out[noncentral] = stats.ncx2.sf(x[noncentral], n, nc[noncentral])
    return out


def indicator_condition(Sigma_r: np.ndarray, d: float, alpha: float, kappa: float = 1.0) -> float | np.ndarray:
    """eta_alpha kappa lambda_max - d^2 of eq. (48) (kappa = 1 in the paper); <= 0 is necessary for
    (42) on kappa Sigma_r (Lemma IV.2). Stacks ``(..., 2, 2)`` give shape (...)."""
    return eta_alpha(alpha, np.shape(Sigma_r)[-1]) * kappa * lambda_max(Sigma_r) - d**2


def indicator_weight(condition: float | np.ndarray) -> float | np.ndarray:
    """The weight w = 1(Sigma_r, d, alpha) of eq. (53) from the value of the condition (48): 1 if it holds."""
    w = (np.asarray(condition) <= 0.0).astype(float)
    return float(w) if w.ndim == 0 else w


def indicator(Sigma_r: np.ndarray, d: float, alpha: float, kappa: float = 1.0) -> int | np.ndarray:
    """The indicator 1(Sigma_r, d, alpha) of eq. (53): 1 if (48) holds, else 0."""
    w = np.asarray(indicator_weight(indicator_condition(Sigma_r, d, alpha, kappa))).astype(int)
    return int(w) if w.ndim == 0 else w


def speed_cap(r_hat: np.ndarray, r_t: np.ndarray, a_max: float, v_max: float) -> float:
    """Adaptive velocity limit v'_max = min(sqrt(||r_hat - r_t|| a_max), v_max), eq. (41)."""
    dist = float(np.linalg.norm(np.asarray(r_hat, dtype=float) - r_t))
    return min(np.sqrt(dist * a_max), v_max)


#: How :func:`next_speed` and friends round ||v||: ``"sqrt"`` is sqrt(v_x^2 + v_y^2) (the bits of
#: ``np.linalg.norm(..., axis=-1)``), ``"hypot"`` is :func:`math.hypot` (correctly rounded in nearly all
#: cases). The two differ by at most an ulp, so (8) decided by one or the other differs only for a
#: speed within an ulp of v_limit — which does happen for a local solver's output on an active speed
#: constraint. The grid mask has always used "sqrt" and the NLP / SCP plan checks "hypot"; each keeps
#: its rounding, so no result changes. (MoveBlocking's hold test and the multi-start hold sequence
#: took ``np.linalg.norm`` of a 1-D vector, a BLAS dot that may round the last bit otherwise, and
#: now use "sqrt": they check a fresh velocity estimate or a grid candidate, never a solver output
#: on the limit, so an ulp tie is not met there in practice.)
NORMS = ("sqrt", "hypot")
_HYPOT = np.frompyfunc(math.hypot, 2, 1)


def _sqrt_norm(vx: float, vy: float) -> float:
    return math.sqrt(vx * vx + vy * vy)


_NORM1 = {"sqrt": _sqrt_norm, "hypot": math.hypot}


def _norm1(norm: str):
    """The float function (v_x, v_y) -> ||v|| with the bits of :func:`_norm` (IEEE sqrt, the same hypot)."""
    try:
        return _NORM1[norm]
    except KeyError:
        raise ValueError(f"norm: must be one of {list(NORMS)}, got {norm!r}") from None


def _ndim(x: object) -> int:
    """``np.ndim(x)``, quick for arrays and Python floats (the dispatch of the one-plan paths)."""
    if type(x) is np.ndarray:
        return x.ndim
    return 0 if isinstance(x, float) else np.ndim(x)  # np.float64 is a float


def _norm(vx: np.ndarray, vy: np.ndarray, norm: str) -> np.ndarray:
    """||(v_x, v_y)|| elementwise, rounded as :data:`NORMS` says."""
    if norm == "sqrt":
        return np.sqrt(vx * vx + vy * vy)
    if norm == "hypot":
        return _HYPOT(vx, vy).astype(float) if np.ndim(vx) else np.float64(math.hypot(vx, vy))
    raise ValueError(f"norm: must be one of {list(NORMS)}, got {norm!r}")


def next_speed(v_hat: np.ndarray, accel: np.ndarray, T: float | np.ndarray, norm: str = "sqrt") -> np.ndarray:
    """||v + T g_r(u)||, the left side of the speed constraint in (8) times T.

    Parameters
    ----------
    v_hat : (..., 2) velocity estimate(s)
    accel : (..., 2) acceleration vector(s) g_r(u)
    T : float, or an array broadcasting against the leading dimensions of ``accel`` (e.g. m T for an
        input held m steps)
    norm : {"sqrt", "hypot"}
        Rounding of the norm (:data:`NORMS`); "sqrt" gives the bits of
        ``np.linalg.norm(v_hat + T * accel, axis=-1)``.

    Returns
    -------
    ndarray of the broadcast leading shape (...,); a float for one vector and one T

    Computed per component, v = v_hat + T g_r(u), without interleaved (..., 2) temporaries; one
    vector is computed in float arithmetic (the same bits, without the array overhead).
    """
    if _ndim(accel) == 1 and _ndim(v_hat) == 1 and _ndim(T) == 0:
        return _norm1(norm)(float(v_hat[0]) + T * float(accel[0]), float(v_hat[1]) + T * float(accel[1]))
    v = np.asarray(v_hat, dtype=float)
    g = np.asarray(accel, dtype=float)
    return _norm(v[..., 0] + T * g[..., 0], v[..., 1] + T * g[..., 1], norm)


def open_loop_velocities(v_hat: np.ndarray, accel: np.ndarray, T: float) -> np.ndarray:
    """Open-loop velocities of (3) along plans: v_{j+1} = v_j + T g_r(u_j), v_0 = ``v_hat``.

    Accumulated step by step, in the order the plan is applied (so the rounding is that of the
    rollout v <- v + T u, not of v + T sum_i u_i).

    Parameters
    ----------
    v_hat : (..., 2) velocity estimate(s) at step k
    accel : (..., N, 2) the plans' acceleration vectors g_r(u_j), j = 0..N-1
    T : float sampling interval

    Returns
    -------
    (..., N, 2) ndarray
        v_1 .. v_N.

    One plan (``accel`` (N, 2), ``v_hat`` (2,)) is rolled out in float arithmetic (the same bits as
    the array path, without its overhead: the planners check a few short plans per step).
    """
    if _ndim(accel) == 2 and _ndim(v_hat) == 1:  # one plan: float arithmetic, the same bits
        return np.array(_rollout_of_one_plan(accel, v_hat, T)).reshape(-1, 2)
    v = np.asarray(v_hat, dtype=float)
    steps = T * np.asarray(accel, dtype=float)  # a new array: accumulated in place below
    if v.shape[:-1] != steps.shape[:-2]:
        shape = np.broadcast_shapes(v.shape[:-1], steps.shape[:-2])
        steps = np.broadcast_to(steps, (*shape, *steps.shape[-2:])).copy()
    steps[..., 0, :] += v
    return np.cumsum(steps, axis=-2, out=steps)


def violation_per_step(
    a: np.ndarray, velocities: np.ndarray, a_max: float, v_limit: float, norm: str = "sqrt"
) -> np.ndarray:
    """Violation of (8) at each step of open-loop plans: max(a_j - a_max, -a_j, ||v_{j+1}|| - v_limit).

    (8) holds at step j iff the value is <= 0.

    Parameters
    ----------
    a : (..., N) acceleration magnitudes of the plans' inputs, as applied
    velocities : (..., N, 2) the velocities they lead to, :func:`open_loop_velocities`
    a_max : float
    v_limit : float v_max or v'_max of (41)
    norm : {"sqrt", "hypot"} rounding of the speeds (:data:`NORMS`)

    Returns
    -------
    (..., N) ndarray (m/s or m/s^2)
    """
    if _ndim(velocities) == 2 and _ndim(a) == 1 and _ndim(v_limit) == 0:  # one plan, as floats
        f = _norm1(norm)
        return np.array([max(aj - a_max, -aj, f(vx, vy) - v_limit)
                         for aj, (vx, vy) in zip(np.asarray(a, dtype=float).tolist(), np.asarray(velocities).tolist(),
                                                 strict=True)])
    a = np.asarray(a, dtype=float)
    speed = _norm(velocities[..., 0], velocities[..., 1], norm)
    return np.maximum(np.maximum(a - a_max, -a), speed - v_limit)


def satisfies_constraints(
    a: np.ndarray | float,
    accel: np.ndarray,
    v_hat: np.ndarray,
    T: float,
    a_max: float,
    v_limit: float | np.ndarray,
    tol: float = 0.0,
    norm: str = "sqrt",
) -> np.ndarray:
    """Whether inputs satisfy (8) at the next step: 0 <= a <= a_max and ||v + T g_r(u)|| <= v_limit.

    Vectorised over candidates and beliefs: the arguments broadcast (e.g. ``a`` (C,), ``accel``
    (C, 2), ``v_hat`` (B, 1, 2) and ``v_limit`` (B, 1) give the (B, C) feasibility mask of the grid
    search).

    Parameters
    ----------
    a : (...,) acceleration magnitudes e^T u
    accel : (..., 2) g_r(u)
    v_hat : (..., 2) current velocity estimate(s)
    T, a_max : floats
    v_limit : float or array broadcasting against the result: v_max or v'_max of (41)
    tol : float slack allowed on both constraints
    norm : {"sqrt", "hypot"} rounding of the speed (:data:`NORMS`)

    Returns
    -------
    bool ndarray of the broadcast shape (...,)
    """
    a = np.asarray(a, dtype=float)
    return (a >= -tol) & (a <= a_max + tol) & (next_speed(v_hat, accel, T, norm) <= v_limit + tol)


def constraint_violation(
    a: np.ndarray,
    accel: np.ndarray,
    v_hat: np.ndarray,
    T: float,
    a_max: float,
    v_limit: float,
    norm: str = "sqrt",
) -> np.ndarray | float:
    """Largest violation of (8) along open-loop plans: max_j max(a_j - a_max, -a_j, ||v_{j+1}|| - v_limit).

    (8) holds at every step of a plan iff its violation is <= 0: the largest of
    :func:`violation_per_step` along the velocities of :func:`open_loop_velocities` (the plan as applied).

    Parameters
    ----------
    a : (..., N) acceleration magnitudes of the plans' inputs, as applied
    accel : (..., N, 2) their acceleration vectors g_r(u_j)
    v_hat : (..., 2) velocity estimate(s) at step k
    T, a_max : floats
    v_limit : float v_max or v'_max of (41)
    norm : {"sqrt", "hypot"} rounding of the speeds (:data:`NORMS`)

    Returns
    -------
    float for one plan, else an array of shape (...,) (m/s or m/s^2).

    One plan (``a`` (N,), ``accel`` (N, 2), ``v_hat`` (2,)) is rolled out in float arithmetic,
    with the same bits as the array path (the planners check a few short plans per step).
    """
    if _ndim(accel) == 2 and _ndim(v_hat) == 1 and _ndim(a) == 1 and _ndim(v_limit) == 0:
        return _violation_of_one_plan(a, accel, v_hat, T, a_max, v_limit, norm)
    worst = violation_per_step(a, open_loop_velocities(v_hat, accel, T), a_max, v_limit, norm).max(axis=-1)
    return float(worst) if np.ndim(worst) == 0 else worst


def _rollout_of_one_plan(accel: np.ndarray, v_hat: np.ndarray, T: float) -> list[tuple[float, float]]:
    """v_1 .. v_N of one plan in float arithmetic: v <- v + T u per component, as the array path rounds."""
    vx, vy = float(v_hat[0]), float(v_hat[1])
    out = []
    for ux, uy in np.asarray(accel, dtype=float).tolist():
        vx = vx + T * ux
        vy = vy + T * uy
        out.append((vx, vy))
    return out


def _violation_of_one_plan(
    a: np.ndarray, accel: np.ndarray, v_hat: np.ndarray, T: float, a_max: float, v_limit: float, norm: str
) -> float:
    """:func:`constraint_violation` of one plan in float arithmetic (the bits of the array path)."""
    f = _norm1(norm)
    vx, vy = float(v_hat[0]), float(v_hat[1])
    worst = -math.inf
    for aj, (ux, uy) in zip(np.asarray(a, dtype=float).tolist(), np.asarray(accel, dtype=float).tolist(), strict=True):
        vx = vx + T * ux  # the rollout of _rollout_of_one_plan, inline
        vy = vy + T * uy
        worst = max(worst, aj - a_max, -aj, f(vx, vy) - v_limit)
    return worst


def braking_input(v_hat: np.ndarray, T: float, a_max: float) -> tuple[float, float]:
    """The input minimising the next speed: brake along -v with min(a_max, ||v||/T).

    Used when no input satisfies (8) (the estimate jumped and v'_max fell faster than a_max T can
    brake). Returns (a, theta).
    """
    speed = float(np.linalg.norm(v_hat))
    if speed == 0.0:
        return 0.0, 0.0
    return min(a_max, speed / T), float(np.arctan2(-v_hat[1], -v_hat[0]))


def mixture_stopping_bound(weights, r_hat, Sigma_r, r_t, d):  # provisional: replaced by the certificate branch
    w = np.asarray(weights, dtype=float)
    return 1.0 - np.sum(w * (1.0 - np.asarray(stopping_bound(r_hat, Sigma_r, r_t, d))), axis=-1)


def mixture_indicator_condition(weights, Sigma_r, d, alpha, kappa=1.0):  # provisional
    w = np.asarray(weights, dtype=float)
    lam = kappa * np.asarray(lambda_max(Sigma_r))
    x = -d**2 / (2.0 * lam)
    top = np.max(x, axis=-1, keepdims=True)
    lse = np.log(np.sum(w * np.exp(x - top), axis=-1)) + top[..., 0]
    lam_eff = -d**2 / (2.0 * lse)
    return eta_alpha(alpha, 2) * lam_eff - d**2
