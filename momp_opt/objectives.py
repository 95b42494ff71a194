"""Cost functions of the MOMP strategy and their equivalence bounds (Section IV-B).

- :func:`J1`, :func:`J2` and :func:`weighted_cost` — the two objectives and their weighted sum (39);
- :func:`J_markov` (17), :func:`J_kl` (22), :func:`J_w` (23);
- :func:`lemma_iv1_bound` — the covariance bound P_bar_r(k) of eq. (27), Lemma IV.1;
- :func:`delta1`, :func:`delta2` — the Theorem IV.1 bounds of eqs. (36)-(37).
"""

from __future__ import annotations

import numpy as np


def J1(r_pred: np.ndarray, r_t: np.ndarray) -> np.ndarray:
    """Squared distance ||r_hat(k+1|k) - r_t||^2 of eq. (39). r_pred: (..., 2)."""
    return np.sum((np.asarray(r_pred) - r_t) ** 2, axis=-1)


def J2(Sigma_r: np.ndarray) -> np.ndarray:
    """A-optimality tr Sigma_r(k+1|k+1) of eq. (39). Sigma_r: (..., 2, 2)."""
    return np.trace(Sigma_r, axis1=-2, axis2=-1)


def weighted_cost(w1: float, j1: np.ndarray, w2: float, j2: np.ndarray | None) -> np.ndarray:
    """w1 J1 + w2 J2; (w, 1 - w) is eq. (39), (1, 1) is J_Markov (38). j2 may be None if w2 = 0."""
    return w1 * j1 if w2 == 0.0 or j2 is None else w1 * j1 + w2 * j2


def J_markov(r_hat: np.ndarray, Sigma_r: np.ndarray, r_t: np.ndarray) -> np.ndarray:
    """tr(Sigma_r) + ||r_hat - r_t||^2, eq. (17)."""
    return J2(Sigma_r) + J1(r_hat, r_t)


def J_kl(r_hat: np.ndarray, Sigma_r: np.ndarray, r_t: np.ndarray, eps: float) -> np.ndarray:
    """2 eps^2 D_KL(N(r_hat, Sigma_r) || N(r_t, eps^2 I)), eq. (22) (planar, n = 2)."""
    logdet = np.linalg.slogdet(Sigma_r)[1]
    return J_markov(r_hat, Sigma_r, r_t) - eps**2 * (logdet + 2.0 - 4.0 * np.log(eps))


def _trace_sqrt(Sigma_r: np.ndarray) -> np.ndarray:
    eig = np.linalg.eigvalsh(Sigma_r)
    return np.sum(np.sqrt(np.clip(eig, 0.0, None)), axis=-1)


def J_w(r_hat: np.ndarray, Sigma_r: np.ndarray, r_t: np.ndarray, eps: float) -> np.ndarray:
    """Squared 2-Wasserstein distance to N(r_t, eps^2 I), eq. (23): J_Markov + 2 eps (eps - tr Sigma^1/2)."""
    return J_markov(r_hat, Sigma_r, r_t) + 2.0 * eps * (eps - _trace_sqrt(Sigma_r))


def lemma_iv1_bound(
    k: np.ndarray | int,
    T: float,
    P_r0: np.ndarray,
    P_v0: np.ndarray,
    q_a: float,
    q_theta: float,
    a_max: float,
) -> np.ndarray:
    """P_bar_r(k) = P_r(0) + k^2 T^2 P_v(0) + k^3 T^3 / 3 (q_a + a_max^2 q_theta) I, eq. (27).

    Returns shape (..., 2, 2) for k of shape (...,).
    """
    k = np.asarray(k, dtype=float)[..., None, None]
    return P_r0 + k**2 * T**2 * P_v0 + k**3 * T**3 / 3.0 * (q_a + a_max**2 * q_theta) * np.eye(2)


def zeta(P_bar_kappa: np.ndarray) -> float:
    """zeta(kappa) = tr P_bar_r(kappa), used in (33)-(37)."""
    return float(np.trace(P_bar_kappa))


def delta1(eps: float, zeta_kappa: float, p_lower: float) -> float:
    """Bound on |J_KL - J_Markov| of eq. (36): eps^2 (phi + 2 + 4 |ln eps|), phi of (34)."""
    phi = max(2.0 * abs(np.log(zeta_kappa)), 2.0 * abs(np.log(p_lower)))
    return eps**2 * (phi + 2.0 + 4.0 * abs(np.log(eps)))


def delta2(eps: float, zeta_kappa: float) -> float:
    """Bound on |J_W - J_Markov| of eq. (37): 2 eps (eps + 2 sqrt(zeta))."""
    return 2.0 * eps * (eps + 2.0 * np.sqrt(zeta_kappa))
