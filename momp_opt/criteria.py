"""Stopping test, indicator and constraints of the MOMP strategy (Section IV-C to IV-E).

- :func:`stopping_bound` — the certificate 1 - F(d^2/lambda_max; n, sum b^2) of eq. (42),
  Theorem IV.2;
- :func:`eta_alpha`, :func:`indicator_condition`, :func:`indicator` — Lemma IV.2, eqs. (48), (53);
- :func:`mixture_stopping_bound`, :func:`mixture_indicator_condition`, :func:`certified_radius` — the
  certificate (42)/(47) and the condition (48) for a Gaussian-mixture belief (a plain Gaussian is the
  one-component case), and the smallest distance d*(k) the certificate holds for;
- :func:`particle_miss_bound`, :func:`particle_certified_radius` — the certificate (42) and d*(k) for a
  particle belief (point masses), an exact upper confidence bound on the miss probability;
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

from momp_opt._criteria_kernels import mixture_indicator_rows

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


# ---------------------------------------------------------------------------------------------------
# Gaussian-mixture beliefs: the certificate (42)/(47), the condition (48) and the certified radius.
#
# A belief sum_i w_i N(r_hat_i, Sigma_i) over the UAV position (a plain Gaussian is C = 1). Theorem
# IV.2 applied to component i gives F_i = F(d^2/lambda_max,i; 2, ||b_i||^2) <= P_i(||r - r_t|| <= d),
# so sum_i w_i F_i <= P(||r - r_t|| <= d) under the mixture, and 1 - sum_i w_i F_i bounds the miss
# probability from above. Components of weight 0 (padding slots) are ignored, whatever their arrays.


def _mixture_arrays(
    weights: np.ndarray, r_hat: np.ndarray, Sigma_r: np.ndarray, r_t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Normalised weights (..., C), means (..., C, n), covariances (..., C, n, n) and the mask w > 0.

    Zero-weight components get the mean r_t and the identity covariance, so that garbage in a padding
    slot (NaN, a zero matrix) cannot reach a solve; their weight keeps them out of every sum.
    """
    w = np.asarray(weights, dtype=float)
    m = np.asarray(r_hat, dtype=float)
    S = np.asarray(Sigma_r, dtype=float)
    if w.ndim < 1 or m.ndim < 2 or S.ndim < 3 or m.shape[:-1] != w.shape or S.shape[:-2] != w.shape \
            or S.shape[-1] != S.shape[-2] or m.shape[-1] != S.shape[-1]:
        raise ValueError(f"mixture components: weights (..., C), r_hat (..., C, n) and Sigma_r (..., C, n, n) "
                         f"expected, got shapes {w.shape}, {m.shape} and {S.shape}")
    present = w > 0.0
    if not present.all():
        n = S.shape[-1]
        S = np.where(present[..., None, None], S, np.eye(n))
        m = np.where(present[..., None], m, np.asarray(r_t, dtype=float))
    with np.errstate(invalid="ignore", divide="ignore"):
        w = w / w.sum(axis=-1, keepdims=True)  # a row of zero weights gives NaN: no belief
    return w, m, S, present


def _component_tails(x: np.ndarray, n: int, nc: np.ndarray) -> np.ndarray:
    """1 - F(x; n, nc) elementwise, computed as :func:`stopping_bound` does (its tiny tails by the sf)."""
    bound = 1.0 - special.chndtr(x, n, nc)
    tiny = bound < 1e-6
    if np.any(tiny):
        bound = np.where(tiny, _tail(np.broadcast_to(x, np.shape(bound)), n, np.broadcast_to(nc, np.shape(bound)),
                                     tiny), bound)
    return bound


def _lam_nc(m: np.ndarray, S: np.ndarray, r_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """lambda_max and sum b^2 of Theorem IV.2 per component, as :func:`stopping_bound` computes them."""
    return np.asarray(lambda_max(S)), np.maximum(np.asarray(noncentrality(m, S, r_t)), 0.0)


def mixture_stopping_bound(
    weights: np.ndarray, r_hat: np.ndarray, Sigma_r: np.ndarray, r_t: np.ndarray, d: float
) -> float | np.ndarray:
    """Upper bound on Pr(||r - r_t|| >= d) for a Gaussian mixture: 1 - sum_i w_i F_i, eqs. (42)/(47).

    F_i = F(d^2/lambda_max,i; n, sum b_i^2) is the bound of Theorem IV.2 for component i,
    N(r_hat_i, Sigma_i): by (47), F_i <= P_i(||r - r_t|| <= d), hence sum_i w_i F_i <= P(||r - r_t|| <= d)
    under the mixture, and the value returned is an upper bound on the mixture's miss probability. The
    mission may be declared complete when it is <= alpha, the mixture form of (42).

    Computed as sum_i w_i (1 - F_i) (the same number for weights summing to 1), each 1 - F_i exactly as
    :func:`stopping_bound` computes it, its tiny tails (< 1e-6) by the survival function, so small
    bounds keep their relative accuracy. One component (C = 1) gives :func:`stopping_bound`'s value,
    bit for bit.

    Parameters
    ----------
    weights : (..., C) ndarray
        Component weights, non-negative; normalised here to sum to 1 over the last axis. Components
        of weight 0 are ignored (their means and covariances are not read).
    r_hat : (..., C, n) ndarray
        Component means of the UAV position.
    Sigma_r : (..., C, n, n) ndarray
        Component covariances.
    r_t : (n,) ndarray
        Waypoint.
    d : float
        Distance tolerance of (15).

    Returns
    -------
    float in [0, 1] for one mixture (``weights`` of shape (C,)), else an array of shape (...); NaN for a
    mixture whose weights are all 0.
    """
    w, m, S, present = _mixture_arrays(weights, r_hat, Sigma_r, r_t)
    if w.shape == (1,):  # one Gaussian: (42) itself, bit for bit (stacks of one component agree anyway)
        return stopping_bound(m[0], S[0], r_t, d) if present[0] else float("nan")
    lam, nc = _lam_nc(m, S, r_t)
    tails = _component_tails(d**2 / lam, S.shape[-1], nc)
    bound = np.minimum(np.sum(np.where(present, w * tails, 0.0), axis=-1), 1.0)
    return float(bound) if np.ndim(bound) == 0 else bound


def mixture_indicator_condition(
    weights: np.ndarray, Sigma_r: np.ndarray, d: float, alpha: float, kappa: float = 1.0
) -> float | np.ndarray:
    """The necessary condition (48) for the mixture certificate, in the units of (48): s <= 0 is necessary.

    Since F(x; 2, nc) <= F(x; 2, 0) = 1 - exp(-x/2) (the noncentral chi-square grows stochastically
    with nc, as in the proof of Lemma IV.2, (49)-(52)), the mixture certificate (42) on kappa Sigma_i,
    1 - sum_i w_i F(d^2/(kappa lambda_i); 2, nc_i) <= alpha, implies

        M = sum_i w_i exp(-d^2 / (2 kappa lambda_i)) <= alpha,     lambda_i = lambda_max(Sigma_i).

    The value returned is that condition written as (48) for the one Gaussian with the same central
    bound: lambda_eff with exp(-d^2 / (2 kappa lambda_eff)) = M, i.e.

        kappa lambda_eff = d^2 / (2 L),   L = -log M   (a logsumexp of log w_i - d^2/(2 kappa lambda_i)),
        s = eta_alpha kappa lambda_eff - d^2 = d^2 (eta_alpha / (2 L) - 1).

    With eta_alpha = F^-1(1 - alpha; 2, 0) = -2 log alpha, s <= 0 <=> L >= -log alpha <=> M <= alpha:
    exactly the necessary condition. lambda_eff is a quasi-arithmetic mean of the lambda_i (between
    their smallest and largest), so s keeps the meaning and the metres^2 of (48) and a strategy's
    weights (53) or sigmoid read it unchanged. One component (C = 1) returns
    :func:`indicator_condition` itself (the formula gives lambda_eff = lambda_max up to rounding);
    at d = 0 (L = 0) lambda_eff is the limit 1 / sum_i (w_i / lambda_i).

    Parameters
    ----------
    weights : (..., C) ndarray
        Component weights, non-negative (normalised here; weight-0 components are ignored).
    Sigma_r : (..., C, 2, 2) ndarray
        Component covariances of the UAV position.
    d, alpha : float
        Tolerance and miss probability of (15).
    kappa : float
        The stop inflation (``planner.stop_inflation``); 1 is the paper's (48).

    Returns
    -------
    float (m^2) for one mixture, else an array of shape (...).
    """
    S = np.asarray(Sigma_r, dtype=float)
    raw = np.asarray(weights, dtype=float)
    if raw.ndim < 1 or S.shape[:-2] != raw.shape or S.shape[-2:] != (POSITION_DIM, POSITION_DIM):
        raise ValueError(f"mixture_indicator_condition: weights (..., C) and planar Sigma_r (..., C, 2, 2) "
                         f"expected, got shapes {raw.shape} and {S.shape}")
    if raw.shape[-1] == 1:  # one Gaussian: (48) itself, bit for bit
        _, _, S, _ = _mixture_arrays(weights, np.zeros(S.shape[:-1]), S, np.zeros(S.shape[-1]))
        return indicator_condition(S[..., 0, :, :], d, alpha, kappa)
    # The sums run one present (w > 0) component after another (compiled), so padding slots change no
    # bit; lambda_max of an absent slot (whatever it holds) is never read.
    with np.errstate(invalid="ignore", over="ignore"):
        lam = np.asarray(lambda_max(S))
    C = raw.shape[-1]
    s = mixture_indicator_rows(np.ascontiguousarray(raw.reshape(-1, C)), np.ascontiguousarray(lam.reshape(-1, C)),
                               float(d) ** 2, float(kappa), eta_alpha(alpha, POSITION_DIM)).reshape(raw.shape[:-1])
    return float(s) if np.ndim(s) == 0 else s


def certified_radius(
    weights: np.ndarray,
    r_hat: np.ndarray,
    Sigma_r: np.ndarray,
    r_t: np.ndarray,
    alpha: float,
    kappa: float = 1.0,
    *,
    rtol: float = 1e-10,
    max_iter: int = 100,
) -> float | np.ndarray:
    """d*(k): the smallest distance d for which the (mixture) certificate (42) holds at 1 - alpha.

    The root of h(d) = alpha, with h(d) = :func:`mixture_stopping_bound` (d) (for a plain Gaussian,
    C = 1, :func:`stopping_bound`). With ``kappa`` != 1 the test must hold on Sigma_i and on
    kappa Sigma_i, as :meth:`momp_opt.strategies.Strategy.stop` requires, so h is the larger of the two
    bounds. So the certificate at tolerance d holds iff d*(k) <= d: d*(k) says how close the belief
    can certify the UAV to be, whatever d was asked for.

    h is continuous and strictly decreasing in d (each F_i is a CDF of d^2), from h(0) = 1 to 0, so
    the root is unique. It lies in [d_lo, d_hi], for each of the tests on Sigma_i and kappa Sigma_i
    (lambda_i = lambda_max, nc_i = sum b_i^2 of that test; the bracket is the larger of the two
    tests' brackets, since both must hold):

    * lower: F(x; 2, nc) <= F(x; 2, 0) = 1 - exp(-x/2) gives h(d) >= sum_i w_i exp(-d^2/(2 lambda_i)),
      which is >= exp(-d^2/(2 min_i lambda_i)) and >= w_j exp(-d^2/(2 lambda_j)) for every j; both
      exceed alpha below d_lo^2 = max(eta_alpha min_i lambda_i, max_j 2 lambda_j log(w_j / alpha));
    * upper: F_i(x; 2, ||b_i||^2) is the CDF of ||b_i + z||^2 at x, z ~ N(0, I_2), and
      ||b_i + z|| <= ||b_i|| + ||z||, so F_i >= P(||z||^2 <= eta_alpha) = 1 - alpha once
      sqrt(x) >= ||b_i|| + sqrt(eta_alpha), i.e. d >= sqrt(lambda_i) (||b_i|| + sqrt(eta_alpha)); at
      d_hi = max_i sqrt(lambda_i) (||b_i|| + sqrt(eta_alpha)) every F_i >= 1 - alpha, so h <= alpha.
      (||r_hat_i - r_t|| + sqrt(eta_alpha lambda_i) is not an upper bound for the bound (42): its
      noncentrality is e^T Sigma^-1 e, up to ||e||^2 / lambda_min, not ||e||^2 / lambda_max.)

    Solved by a safeguarded Newton iteration on log h - log alpha as a function of t = d^2 (nearly
    linear in t: exactly so for one central component), vectorised over the stack, started at the
    geometric mean of the bracket: h'(d) = -sum_i w_i f(d^2/lambda_i; 2, nc_i) 2 d / lambda_i with f
    the noncentral chi-square density; a step leaving the current bracket (which every evaluation
    narrows) is replaced by bisection. Converged when a Newton step inside the bracket is below
    ``rtol`` d (convergence is quadratic there, so the point it leads to is far closer) or the bracket
    is narrower than ``rtol`` d; about 7 evaluations for a mixture, 3-5 for one Gaussian. The
    tests check d* against scipy.optimize.brentq on scipy.stats.ncx2 to 1e-12 relative (1e-10 for alpha
    below 1e-4, where 1 - chndtr just above the switch to the survival function limits it). One Gaussian
    (``weights`` of shape (1,)) runs the same iteration in float arithmetic.

    Parameters
    ----------
    weights : (..., C) ndarray
        Component weights (normalised here; weight-0 components ignored).
    r_hat : (..., C, 2) ndarray
        Component means of the UAV position.
    Sigma_r : (..., C, 2, 2) ndarray
        Component covariances.
    r_t : (2,) ndarray
        Waypoint.
    alpha : float
        Miss probability of (15), in (0, 1).
    kappa : float
        The stop inflation kappa >= 1 (``planner.stop_inflation``); 1 is the paper's rule.
    rtol : float
        Relative tolerance on d*.
    max_iter : int
        Iteration cap (reached only for pathological inputs; the current estimate is returned).

    Returns
    -------
    float (m) for one mixture, else an array of shape (...); NaN where a component in use has a
    non-finite mean or covariance (or every weight is 0).
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"certified_radius: alpha must lie in (0, 1), got {alpha}")
    w, m, S, present = _mixture_arrays(weights, r_hat, Sigma_r, r_t)
    if S.shape[-1] != POSITION_DIM:
        raise ValueError(f"certified_radius: planar positions expected, got Sigma_r {S.shape}")
    shape = w.shape[:-1]
    C = w.shape[-1]
    w = w.reshape(-1, C)
    present = present.reshape(-1, C)
    m = m.reshape(-1, C, 2)
    S = S.reshape(-1, C, 2, 2)
    ok = (np.isfinite(S).all(axis=(-1, -2)).all(axis=-1) & np.isfinite(m).all(axis=-1).all(axis=-1)
          & np.isfinite(w).all(axis=-1))  # absent components were made finite by _mixture_arrays
    if not ok.all():
        S = np.where(ok[:, None, None, None], S, np.eye(2))
        m = np.where(ok[:, None, None], m, np.asarray(r_t, dtype=float))
        w = np.where(ok[:, None], w, 1.0 / C)
    tests = [_lam_nc(m, S, r_t)]
    if kappa != 1.0:
        tests.append(_lam_nc(m, kappa * S, r_t))
    eta = eta_alpha(alpha, POSITION_DIM)
    if C == 1 and len(ok) == 1:  # one Gaussian: the same iteration in float arithmetic (no array overhead)
        if not ok[0]:
            return float("nan")
        d1 = _radius_of_one([(float(lam[0, 0]), float(nc[0, 0])) for lam, nc in tests], alpha, eta, rtol, max_iter)
        return d1 if not shape else np.full(shape, d1)
    lo2 = np.zeros(w.shape[0])
    hi = np.zeros(w.shape[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        for lam, nc in tests:
            lam_min = np.min(np.where(present, lam, np.inf), axis=-1)
            by_weight = np.max(np.where(present & (w > alpha), 2.0 * lam * np.log(w / alpha), 0.0), axis=-1)
            lo2 = np.maximum(lo2, np.maximum(eta * lam_min, by_weight))
            hi = np.maximum(hi, np.max(np.where(present, np.sqrt(lam) * (np.sqrt(nc) + math.sqrt(eta)), 0.0),
                                       axis=-1))
    lo = np.minimum(np.sqrt(lo2), hi)
    log_alpha = math.log(alpha)
    d = np.sqrt(lo * hi)  # the geometric mean of the bracket: fewer steps than either end
    active = ok & (hi > lo)
    accurate = alpha < _ACCURATE_BELOW
    parts = [(1.0 / lam, nc, np.sqrt(nc)) for lam, nc in tests]  # per test: 1/lambda_i, nc_i, sqrt(nc_i)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for _ in range(max_iter):
            rows = np.flatnonzero(active)
            if not rows.size:
                break
            if rows.size == active.size:  # a single mixture, or every row still iterating: no copies
                idx, dk, w_k, parts_k = slice(None), d, w, parts
            else:
                idx = rows
                dk, w_k, parts_k = d[idx], w[idx], [tuple(a[idx] for a in part) for part in parts]
            log_h, slope = _log_bound_and_slope(dk, w_k, parts_k, accurate)
            phi = log_h - log_alpha
            above = phi > 0.0  # the certificate fails at dk: d* > dk
            lo_k = np.where(above, dk, lo[idx])
            hi_k = np.where(above, hi[idx], dk)
            # Newton on log h - log alpha as a function of t = d^2 (nearly linear there: exactly so for
            # one central component), mapped back to d
            newton = np.sqrt(dk * dk - phi * (2.0 * dk) / slope)
            step = dk - newton
            inside = np.isfinite(newton) & (newton >= lo_k) & (newton <= hi_k)
            exact = phi == 0.0
            nxt = np.where(exact, dk, np.where(inside, newton, 0.5 * (lo_k + hi_k)))
            converged = (inside & (np.abs(step) <= rtol * dk)) | exact | (hi_k - lo_k <= rtol * hi_k)
            lo[idx], hi[idx], d[idx] = lo_k, hi_k, nxt
            active[rows[converged]] = False
    d = np.where(ok, np.where(hi > lo, d, hi), np.nan).reshape(shape)
    return float(d) if d.ndim == 0 else d


#: For alpha below this, :func:`certified_radius` recomputes a bound below it with the accurate tails of
#: :func:`_component_tails` (the survival function for tails < 1e-6). For larger alpha it takes
#: 1 - chndtr per component throughout: its absolute error (~1e-16 each, weighted by w_i summing to 1) is
#: ~1e-12 relative near the root, where h ~ alpha, and far below the root it cannot flip h - alpha's
#: sign, which is all the bracket needs there; this skips the survival function's cost (~0.1 ms a call)
#: at iterates in the far tails.
_ACCURATE_BELOW = 1e-4


def _log_bound_and_slope(
    d: np.ndarray, w: np.ndarray, parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], accurate: bool
) -> tuple[np.ndarray, np.ndarray]:
    """log h(d) and d log h / dd for rows of mixtures, h the larger bound over the tests (Sigma, kappa Sigma).

    ``d`` (B,), ``w`` (B, C) (absent components have weight 0 and finite harmless arrays), each test a
    (1 / lambda_max, sum b^2, sqrt(sum b^2)) triple of (B, C) arrays; ``accurate``: recompute bounds
    below :data:`_ACCURATE_BELOW` with the survival function's tails. Call under ``np.errstate``
    ignoring divide / invalid / overflow (a far iterate's h may be 0).
    """
    best = slope = None
    for inv_lam, nc, sqrt_nc in parts:
        x = (d * d)[:, None] * inv_lam
        h = np.sum(w * (1.0 - special.chndtr(x, POSITION_DIM, nc)), axis=-1)
        if accurate:
            small = h < _ACCURATE_BELOW
            if small.any():
                h[small] = np.sum(w[small] * _component_tails(x[small], POSITION_DIM, nc[small]), axis=-1)
        sqrt_x = np.sqrt(x)
        # the noncentral chi-square density (2 dof) 1/2 e^{-(x + nc)/2} I_0(sqrt(nc x)), written with the
        # scaled Bessel function i0e(z) = e^{-z} I_0(z) so that it neither overflows nor underflows early
        pdf = 0.5 * np.exp(-0.5 * (sqrt_x - sqrt_nc) ** 2) * special.i0e(sqrt_nc * sqrt_x)
        log_h = np.log(h)
        s = -(2.0 * d) * np.sum(w * pdf * inv_lam, axis=-1) / h
        if best is None:
            best, slope = log_h, s
        else:
            take = log_h > best
            best, slope = np.where(take, log_h, best), np.where(take, s, slope)
    return best, slope


def _radius_of_one(tests: list[tuple[float, float]], alpha: float, eta: float, rtol: float, max_iter: int) -> float:
    """:func:`certified_radius` of one Gaussian in float arithmetic: the same bracket and iteration.

    ``tests`` holds (lambda_max, sum b^2) of Sigma (and of kappa Sigma).
    """
    lo = max(math.sqrt(max(eta * lam, 2.0 * lam * math.log(1.0 / alpha))) for lam, _ in tests)
    hi = max(math.sqrt(lam) * (math.sqrt(nc) + math.sqrt(eta)) for lam, nc in tests)
    lo = min(lo, hi)
    if not hi > lo:
        return hi
    log_alpha = math.log(alpha)
    d = math.sqrt(lo * hi)
    for _ in range(max_iter):
        log_h, slope = -math.inf, 0.0
        for lam, nc in tests:
            x = d * d / lam
            tail = 1.0 - float(special.chndtr(x, POSITION_DIM, nc))
            if tail < 1e-6 and alpha < _ACCURATE_BELOW:  # as _component_tails, as the array path
                tail = float(stats.chi2.sf(x, POSITION_DIM) if nc <= 0.0 else stats.ncx2.sf(x, POSITION_DIM, nc))
            if tail <= 0.0:
                lh, s = -math.inf, math.nan
            else:
                pdf = 0.5 * math.exp(-0.5 * (math.sqrt(x) - math.sqrt(nc)) ** 2) * float(special.i0e(math.sqrt(nc * x)))
                lh, s = math.log(tail), -pdf * (2.0 * d / lam) / tail
            if lh > log_h:
                log_h, slope = lh, s
        phi = log_h - log_alpha
        if phi > 0.0:
            lo = d
        else:
            hi = d
        t_new = d * d - phi * (2.0 * d) / slope if slope != 0.0 and math.isfinite(slope) else math.nan
        newton = math.sqrt(t_new) if t_new >= 0.0 else math.nan  # Newton in t = d^2, as the array path
        step = d - newton
        inside = math.isfinite(newton) and lo <= newton <= hi
        if phi == 0.0:
            return d
        nxt = newton if inside else 0.5 * (lo + hi)
        if (inside and abs(step) <= rtol * d) or hi - lo <= rtol * hi:
            return nxt
        d = nxt
    return d


def is_particle_set(Sigma_r: np.ndarray) -> bool:
    """True when a mixture's position components are point masses (every Sigma_r,i exactly zero): particles.

    The certificate (42) needs Sigma_r,i > 0; the Dirac mixture of a particle filter
    (:class:`momp_opt.estimation.rbpf.ParticleBelief`) is certified by :func:`particle_miss_bound`.
    """
    S = np.asarray(Sigma_r)
    return S.ndim == 3 and S.shape[0] >= 1 and not np.any(S)


def _cloud(weights: np.ndarray, r: np.ndarray, kappa: float) -> tuple[np.ndarray, np.ndarray]:
    """Normalised weights and the positions, their spread about the weighted mean scaled by sqrt(kappa)."""
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    r = np.asarray(r, dtype=float)
    if kappa != 1.0:
        mu = w @ r
        r = mu + math.sqrt(kappa) * (r - mu)
    return w, r


def clopper_pearson_upper(misses: float, n: float, confidence: float) -> float:
    """The exact (Clopper-Pearson) upper confidence bound on a binomial share: misses out of n trials.

    The p with P(Bin(n, p) <= misses) = 1 - confidence, i.e. the ``confidence`` quantile of
    Beta(misses + 1, n - misses); 1 when misses >= n. Real ``misses`` and ``n`` (a weighted share and
    an effective sample size) are read through the same Beta quantile.
    """
    if misses >= n:
        return 1.0
    return float(special.betaincinv(misses + 1.0, n - misses, confidence))


def particle_miss_bound(
    weights: np.ndarray, r: np.ndarray, r_t: np.ndarray, d: float, confidence: float, kappa: float = 1.0
) -> float:
    """Upper bound on Pr(||r - r_t|| > d) for a particle belief: the certificate (42) over particles.

    The particles' weighted miss share p = sum_i w_i 1(||r_i - r_t|| > d) estimates the miss
    probability with a Monte Carlo error; with the effective sample size n = 1 / sum_i w_i^2 as the
    count, the bound is :func:`clopper_pearson_upper` (n p, n, confidence). For independent draws
    from the posterior (equal weights) it exceeds the true miss probability with probability at
    least ``confidence``, so the Monte Carlo error cannot be what declares a mission; the mission may
    be declared when it is <= alpha. With ``kappa`` != 1 the particles' spread about their weighted
    mean is also scaled by sqrt(kappa) (the point-mass form of the test on kappa Sigma_r) and the
    larger bound is returned.

    Parameters
    ----------
    weights : (N,) non-negative
    r : (N, 2) particle positions
    r_t : (2,) waypoint
    d : float
    confidence : float in [0.5, 1)
    kappa : float >= 1

    Returns
    -------
    float in [0, 1]
    """
    bounds = []
    for k in (1.0, kappa) if kappa != 1.0 else (1.0,):
        w, rk = _cloud(weights, r, k)
        n = 1.0 / float(np.sum(w * w))
        miss = float(np.sum(w[np.linalg.norm(rk - np.asarray(r_t, dtype=float), axis=-1) > d]))
        bounds.append(clopper_pearson_upper(n * miss, n, confidence))
    return max(bounds)


def _largest_passing_share(n: float, alpha: float, confidence: float) -> float:
    """The largest miss share q with clopper_pearson_upper(n q, n) <= alpha; -1 when even q = 0 fails."""
    if clopper_pearson_upper(0.0, n, confidence) > alpha:
        return -1.0
    from scipy.optimize import brentq

    x = brentq(lambda m: clopper_pearson_upper(m, n, confidence) - alpha, 0.0, n * alpha, xtol=1e-12 * n,
               rtol=1e-14)
    while clopper_pearson_upper(x, n, confidence) > alpha:  # the root's side where the test passes
        x = np.nextafter(x, -np.inf)
    return x / n


def particle_certified_radius(
    weights: np.ndarray, r: np.ndarray, r_t: np.ndarray, alpha: float, confidence: float, kappa: float = 1.0
) -> float:
    """d*(k) of a particle belief: the smallest d with :func:`particle_miss_bound` (d) <= alpha.

    The bound grows with the miss share, which falls in steps as d passes each particle's distance
    rho_i = ||r_i - r_t||; so d* is the smallest rho_i at which the weight of the particles beyond it
    is at most the largest passing share q (:func:`clopper_pearson_upper` (n q, n) = alpha). inf
    when no d passes (the effective sample size is too small for the confidence: q < 0).

    Returns
    -------
    float (m), inf if the certificate cannot hold at any d, NaN for non-finite particles.
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"particle_certified_radius: alpha must lie in (0, 1), got {alpha}")
    radii = []
    for k in (1.0, kappa) if kappa != 1.0 else (1.0,):
        w, rk = _cloud(weights, r, k)
        if not (np.all(np.isfinite(rk)) and np.all(np.isfinite(w))):
            return float("nan")
        q = _largest_passing_share(1.0 / float(np.sum(w * w)), alpha, confidence)
        if q < 0.0:
            return float("inf")
        rho = np.linalg.norm(rk - np.asarray(r_t, dtype=float), axis=-1)
        order = np.argsort(rho, kind="stable")
        rho_s, beyond = rho[order], 1.0 - np.cumsum(w[order])
        # ties: the miss share at rho_j counts only the particles strictly beyond it
        last_of_tie = np.r_[rho_s[1:] != rho_s[:-1], True]
        ok = np.flatnonzero(last_of_tie & (beyond <= q + 1e-12))
        j = ok[0] if ok.size else rho_s.size - 1
        d = float(rho_s[j])
        # the step's own rounding: move to the first d at which particle_miss_bound passes
        while particle_miss_bound(w, rk, r_t, d, confidence) > alpha and j + 1 < rho_s.size:
            j += 1
            d = float(rho_s[j])
        radii.append(d)
    return max(radii)


def distance_to(r_hat: np.ndarray, r_t: np.ndarray) -> float | np.ndarray:
    """||r_hat - r_t|| as sqrt(e_x^2 + e_y^2) elementwise: (2,) gives a float, (B, 2) an array (B,)."""
    e = np.asarray(r_hat, dtype=float) - r_t
    dist = np.sqrt(e[..., 0] * e[..., 0] + e[..., 1] * e[..., 1])
    return float(dist) if dist.ndim == 0 else dist


def speed_cap(r_hat: np.ndarray, r_t: np.ndarray, a_max: float, v_max: float) -> float | np.ndarray:
    """Adaptive velocity limit v'_max = min(sqrt(||r_hat - r_t|| a_max), v_max), eq. (41).

    ``r_hat`` (2,) gives a float, a stack (B, 2) an array (B,), with the same bits row by row:
    ||e|| is sqrt(e_x^2 + e_y^2) elementwise, IEEE arithmetic with no BLAS, so its bits do not depend on
    the CPU (``np.linalg.norm`` of one vector, used before, is a BLAS dot whose last bit does: it
    agreed on 200,000 random vectors on one machine and differed by an ulp in 7.7 % on another).
    """
    cap = np.minimum(np.sqrt(np.asarray(distance_to(r_hat, r_t)) * a_max), v_max)
    return float(cap) if cap.ndim == 0 else cap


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

