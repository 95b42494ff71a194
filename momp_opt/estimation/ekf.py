"""Extended Kalman filter for radio SLAM (paper eqs. 13-14).

Small functions over numpy arrays in the style of filterpy, plus a thin
:class:`ExtendedKalmanFilter` that binds them to a :class:`~momp_opt.models.SystemModel`.
Beliefs are immutable :class:`Gaussian` pairs; nothing is hidden in filter state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from momp_opt.models import SystemModel


@dataclass(frozen=True)
class Gaussian:
    """A Gaussian belief N(mean, cov) over the joint state (13).

    Attributes
    ----------
    mean : ndarray (n,)
    cov : ndarray (n, n)
    """

    mean: np.ndarray
    cov: np.ndarray


def symmetrize(P: np.ndarray) -> np.ndarray:
    """Return (P + P^T) / 2, removing round-off asymmetry."""
    return 0.5 * (P + P.T)


def covariance_is_valid(P: np.ndarray) -> bool:
    """True when P is finite and positive definite (a Cholesky factor exists).

    A filter whose covariance fails this has diverged (non-finite or lost positive definiteness).
    """
    if not np.all(np.isfinite(P)):
        return False
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True


def kalman_predict(mean: np.ndarray, cov: np.ndarray, F: np.ndarray, u_term: np.ndarray, Q: np.ndarray):
    """Time update x = F x + u_term, P = F P F^T + Q (eq. 13).

    Parameters
    ----------
    mean : (n,)
    cov : (n, n)
    F : (n, n)
    u_term : (n,) deterministic input contribution, Gamma g_r(u) in (13)
    Q : (n, n) process noise covariance G Q G^T

    Returns
    -------
    mean, cov : (n,), (n, n)
    """
    return F @ mean + u_term, symmetrize(F @ cov @ F.T + Q)


def joseph_update(mean: np.ndarray, cov: np.ndarray, innovation: np.ndarray, H: np.ndarray, R: np.ndarray):
    """Measurement update in Joseph form, P = (I - K H) P (I - K H)^T + K R K^T.

    Parameters
    ----------
    mean : (n,)
    cov : (n, n)
    innovation : (p,) z - h(mean)
    H : (p, n) measurement Jacobian at ``mean``
    R : (p, p) measurement noise covariance

    Returns
    -------
    mean : (n,)
    cov : (n, n)
    nis : float
        Normalised innovation squared nu^T S^-1 nu (chi-square with p dof for a consistent filter).
    """
    PHt = cov @ H.T
    S = symmetrize(H @ PHt + R)
    # One solve for the gain K = P H^T S^-1 and S^-1 nu (for the NIS); S is SPD and small (p x p).
    sol = np.linalg.solve(S, np.column_stack([PHt.T, innovation]))
    K = sol[:, :-1].T
    s_inv_nu = sol[:, -1]
    IKH = np.eye(cov.shape[0]) - K @ H
    new_cov = symmetrize(IKH @ cov @ IKH.T + K @ R @ K.T)
    return mean + K @ innovation, new_cov, float(innovation @ s_inv_nu)


def linear_predict(model: SystemModel, belief: Gaussian, a: float, theta: float) -> Gaussian:
    """Exact Kalman prediction through the linear dynamics (13) with input u = (a, theta).

    Shared by every estimator: the dynamics are linear, only the pseudorange update differs.
    """
    mean = model.predict_mean(belief.mean, a, theta)
    return Gaussian(mean, symmetrize(model.F @ belief.cov @ model.F.T + model.process_covariance(a, theta)))


class ExtendedKalmanFilter:
    """The paper's EKF on x = [x_r, x_s1, ..., x_sm] with a known anchor (Section III-F).

    Parameters
    ----------
    model : SystemModel
        Dynamics (13) and pseudorange model (14).
    R : ndarray (m+1,) or (m+1, m+1)
        Measurement noise variances (anchor first) or the full covariance.
    """

    name = "ekf"

    def __init__(self, model: SystemModel, R: np.ndarray):
        self.model = model
        R = np.asarray(R, dtype=float)
        self.R = np.diag(R) if R.ndim == 1 else R

    def predict(self, belief: Gaussian, a: float, theta: float) -> Gaussian:
        """Propagate the belief with input u = (a, theta): x(k+1|k), Sigma(k+1|k)."""
        return linear_predict(self.model, belief, a, theta)

    def update(self, belief: Gaussian, z: np.ndarray, anchor_state: np.ndarray) -> tuple[Gaussian, float]:
        """Fuse pseudoranges z (anchor first); returns the posterior and the NIS."""
        m = self.model
        h, H = m.measure_and_jacobian(belief.mean, anchor_state)
        innovation = z - h
        mean, cov, nis = joseph_update(belief.mean, belief.cov, innovation, H, self.R)
        return Gaussian(mean, cov), nis

