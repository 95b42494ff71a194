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


def lambda_max(Sigma_r: np.ndarray) -> float:
    """Largest eigenvalue of a symmetric matrix (closed form for the planar 2 x 2 case)."""
    if Sigma_r.shape == (2, 2):
        a, b, c = float(Sigma_r[0, 0]), float(Sigma_r[0, 1]), float(Sigma_r[1, 1])
        return 0.5 * (a + c) + float(np.hypot(0.5 * (a - c), b))
    return float(np.linalg.eigvalsh(Sigma_r)[-1])


def noncentrality(r_hat: np.ndarray, Sigma_r: np.ndarray, r_t: np.ndarray) -> float:
    """sum_i b_i^2 of Theorem IV.2, with b = Lambda^-1/2 U^T (r_hat - r_t): equals e^T Sigma^-1 e."""
    e = np.asarray(r_hat, dtype=float) - r_t
    return float(e @ np.linalg.solve(Sigma_r, e))


def stopping_bound(r_hat: np.ndarray, Sigma_r: np.ndarray, r_t: np.ndarray, d: float) -> float:
    """Upper bound on Pr(||r - r_t|| >= d) of eq. (47): 1 - F(d^2/lambda_max; n, sum b^2).

    Parameters
    ----------
    r_hat : (2,) UAV position estimate
    Sigma_r : (2, 2) its covariance
    r_t : (2,) waypoint
    d : float distance tolerance

    Returns
    -------
    float in [0, 1]; the mission may be declared complete when it is <= alpha, eq. (42).
    """
    lam_max = lambda_max(Sigma_r)
    nc = max(noncentrality(r_hat, Sigma_r, r_t), 0.0)
    x = d**2 / lam_max
    n = Sigma_r.shape[0]
    # scipy.special.chndtr is the ufunc behind stats.ncx2.cdf without the distribution-object
    # overhead (about 60x faster); for tiny tails 1 - cdf loses relative accuracy, so those take
    # the survival function.
    bound = 1.0 - float(special.chndtr(x, n, nc))
    if bound < 1e-6:
        bound = float(stats.ncx2.sf(x, n, nc)) if nc > 0.0 else float(stats.chi2.sf(x, n))
    return bound


def indicator_condition(Sigma_r: np.ndarray, d: float, alpha: float) -> float:
    """eta_alpha lambda_max - d^2 of eq. (48); <= 0 is necessary for (42) (Lemma IV.2)."""
    return eta_alpha(alpha, Sigma_r.shape[0]) * lambda_max(Sigma_r) - d**2


def indicator(Sigma_r: np.ndarray, d: float, alpha: float) -> int:
    """The weight w = 1(Sigma_r, d, alpha) of eq. (53): 1 if (48) holds, else 0."""
    return int(indicator_condition(Sigma_r, d, alpha) <= 0.0)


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
