"""Stopping test, indicator and constraints of the MOMP strategy (Section IV-C to IV-E).

- :func:`stopping_bound` — the certificate 1 - F(d^2/lambda_max; n, sum b^2) of eq. (42),
  Theorem IV.2;
- :func:`eta_alpha`, :func:`indicator_condition`, :func:`indicator` — Lemma IV.2, eqs. (48), (53);
- :func:`speed_cap` — the adaptive velocity limit v'_max of eq. (41);
- :func:`satisfies_constraints` — the acceleration/speed constraints (7)/(8);
- :func:`braking_input` — what the planner applies when no input satisfies (8).
"""

from __future__ import annotations

import functools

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


def next_speed(v_hat: np.ndarray, accel: np.ndarray, T: float) -> np.ndarray:
    """||v + T g_r(u)||, the left side of the speed constraint in (8) times T. Shape (...,)."""
    return np.linalg.norm(v_hat + T * np.asarray(accel), axis=-1)


def satisfies_constraints(
    a: np.ndarray | float,
    accel: np.ndarray,
    v_hat: np.ndarray,
    T: float,
    a_max: float,
    v_limit: float,
    tol: float = 0.0,
) -> np.ndarray:
    """Whether inputs satisfy (8): 0 <= a <= a_max and ||g_r(u) + v/T|| <= v_limit/T.

    Parameters
    ----------
    a : (...,) acceleration magnitudes
    accel : (..., 2) g_r(u)
    v_hat : (2,) current velocity estimate
    T, a_max, v_limit : floats; v_limit is v_max or v'_max of (41)
    tol : float slack allowed on both constraints
    """
    a = np.asarray(a)
    return (a >= -tol) & (a <= a_max + tol) & (next_speed(v_hat, accel, T) <= v_limit + tol)


def braking_input(v_hat: np.ndarray, T: float, a_max: float) -> tuple[float, float]:
    """The input minimising the next speed: brake along -v with min(a_max, ||v||/T).

    Used when no input satisfies (8) (the estimate jumped and v'_max fell faster than a_max T can
    brake). Returns (a, theta).
    """
    speed = float(np.linalg.norm(v_hat))
    if speed == 0.0:
        return 0.0, 0.0
    return min(a_max, speed / T), float(np.arctan2(-v_hat[1], -v_hat[0]))
