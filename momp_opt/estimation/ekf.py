"""Extended Kalman filter for radio SLAM (paper eqs. 13-14).

Small functions over numpy arrays in the style of filterpy, plus a thin
:class:`ExtendedKalmanFilter` that binds them to a :class:`~momp_opt.models.SystemModel`.
Beliefs are immutable :class:`Gaussian` pairs; nothing is hidden in filter state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from momp_opt.estimation._gsf_kernels import predict_slots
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


def measurement_covariance(R: np.ndarray) -> np.ndarray:
    """R of (12) as a matrix: variances (m+1,) (anchor first) become diag(R); a matrix is kept."""
    R = np.asarray(R, dtype=float)
    return np.diag(R) if R.ndim == 1 else R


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
        self.R = measurement_covariance(R)

    def predict(self, belief: Gaussian, a: float, theta: float) -> Gaussian:
        """Propagate the belief with input u = (a, theta): x(k+1|k), Sigma(k+1|k).

        The B = 1 case of :func:`ekf_predict_stacked` (identical bits to the lockstep engine).
        """
        a, theta = float(a), float(theta)
        mean, cov = ekf_predict_stacked(
            self.model, belief.mean[None], belief.cov[None], np.array([a]),
            np.array([math.cos(theta)]), np.array([math.sin(theta)]),
        )
        return Gaussian(mean[0], cov[0])

    def update(self, belief: Gaussian, z: np.ndarray, anchor_state: np.ndarray) -> tuple[Gaussian, float]:
        """Fuse pseudoranges z (anchor first); returns the posterior and the NIS.

        The B = 1 case of :func:`ekf_update_stacked` (Joseph form, as :func:`joseph_update`).
        """
        mean, cov, nis = ekf_update_stacked(
            self.model, self.R, belief.mean[None], belief.cov[None], np.asarray(z, dtype=float)[None],
            np.asarray(anchor_state, dtype=float)[None],
        )
        return Gaussian(mean[0], cov[0]), float(nis[0])



def ekf_predict_stacked(
    model: SystemModel, mean: np.ndarray, cov: np.ndarray, a: np.ndarray, cos_t: np.ndarray, sin_t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Time update (13) of B stacked beliefs under inputs u_b = (a_b, theta_b), batch-invariant.

    x(k+1|k) = F x + Gamma g_r(u) and Sigma(k+1|k) = sym(F Sigma F^T + G Q(u) G^T), with the
    structured F written out elementwise and Q_pv(u) = M (x) Q_c(u) of (4)-(5). ``cos_t``/``sin_t``
    are cos/sin of theta (from :func:`math.cos`). The one-mission :class:`ExtendedKalmanFilter` is
    the B = 1 case, so both give identical bits.

    Parameters
    ----------
    model : SystemModel
    mean : (B, n)
    cov : (B, n, n)
    a, cos_t, sin_t : (B,)

    Returns
    -------
    mean, cov : (B, n), (B, n, n) new arrays

    Notes
    -----
    Compiled (:func:`momp_opt.estimation._gsf_kernels.predict_slots`, each row a mixture of one
    component): the floating-point operations of the numpy formula
    (:func:`momp_opt.models.transition_mean_stacked`, ``transition_cov_stacked``,
    ``process_noise_blocks_stacked``, then symmetrised) in its order, so the same bits
    (``tests/test_ekf_kernels.py``).
    """
    from momp_opt.models import transition_pairs

    rows, cols, vals = transition_pairs(model)
    B, n = mean.shape
    M = np.ascontiguousarray(mean, dtype=float).reshape(B, 1, n)
    P = np.ascontiguousarray(cov, dtype=float).reshape(B, 1, n, n)
    M2, P2 = np.empty_like(M), np.empty_like(P)
    f = np.ascontiguousarray
    predict_slots(M, P, np.ones((B, 1), dtype=bool), f(a, dtype=float), f(cos_t, dtype=float),
                  f(sin_t, dtype=float), rows, cols, vals, model.Q_fixed, model.pv_kernel, float(model.T),
                  float(model.q_a), float(model.q_theta), M2, P2, False)
    return M2.reshape(B, n), P2.reshape(B, n, n)


def ekf_update_stacked(
    model: SystemModel,
    R: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
    z: np.ndarray,
    anchor_state: np.ndarray,
    jacobian_sop_positions: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joseph-form pseudorange update (14) of B stacked beliefs, batch-invariant.

    The same algebra as :func:`joseph_update` with the Jacobian of (14) at each mean, on stacked
    arrays: numpy's matmul and solve loop over the batch calling BLAS/LAPACK once per matrix, so a
    mission's result does not depend on the batch it is in (B = 1 is the one-mission filter).

    With ``jacobian_sop_positions`` the Jacobian H of (14) is evaluated with the unknown SOPs at
    those positions instead of at their means (first-estimates Jacobians, Huang, Mourikis &
    Roumeliotis 2010; :class:`momp_opt.estimation.fej.FirstEstimatesEKF`, and per component in a
    Gaussian-sum filter): the line-of-sight unit vectors of the UAV-position and SOP-position
    blocks are those from each given SOP position to the UAV's predicted position
    ``mean[:, 0:2]``; the anchor row and the clock entries (constant) are unchanged, and the
    innovation is still ``z - h(mean)``. When the given positions equal the means' SOP positions
    the result is bit-for-bit that of ``jacobian_sop_positions=None``.

    Parameters
    ----------
    model : SystemModel
    R : (m+1, m+1) measurement noise covariance
    mean : (B, n) x(k|k-1)
    cov : (B, n, n) Sigma(k|k-1)
    z : (B, m+1) pseudoranges, anchor first
    anchor_state : (B, 4)
    jacobian_sop_positions : (B, m, 2), optional
        Unknown-SOP positions (x, y) at which H is evaluated, SOP j in row j. ``None`` (default):
        at the SOP positions of ``mean``, the paper's EKF (the code path is then exactly the
        original one).

    Returns
    -------
    mean, cov, nis : (B, n), (B, n, n), (B,)

    Raises
    ------
    numpy.linalg.LinAlgError
        If an innovation covariance is singular (for any row: callers re-run rows one by one).
    """
    B, n = mean.shape
    h, H = linearize_pseudoranges_stacked(model, mean, anchor_state, jacobian_sop_positions)
    return joseph_update_stacked(mean, cov, H, z - h, np.repeat(R[None], B, axis=0))


def joseph_update_stacked(mean: np.ndarray, cov: np.ndarray, H: np.ndarray, innovation: np.ndarray,
                          Rb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Kalman update (14) in Joseph form, stacked: the body every stacked EKF update shares.

    Parameters
    ----------
    mean : (B, n), cov : (B, n, n)
        The predicted beliefs.
    H : (B, p, n)
        Measurement Jacobians.
    innovation : (B, p)
        z - h(x_hat) (and whatever correction the caller's measurement model adds).
    Rb : (B, p, p)
        Measurement noise covariance per row (R, or R plus a second-order term).

    Returns
    -------
    new_mean : (B, n), new_cov : (B, n, n), nis : (B,)

    Raises
    ------
    numpy.linalg.LinAlgError
        If an innovation covariance is singular.
    """
    n = mean.shape[1]
    Ht = np.swapaxes(H, -1, -2)
    PHt = cov @ Ht
    S = H @ PHt + Rb
    S = 0.5 * (S + np.swapaxes(S, -1, -2))
    sol = np.linalg.solve(S, np.concatenate([np.swapaxes(PHt, -1, -2), innovation[:, :, None]], axis=-1))
    K = np.swapaxes(sol[:, :, :-1], -1, -2)
    s_inv_nu = sol[:, :, -1]
    IKH = np.eye(n) - K @ H
    new_cov = IKH @ cov @ np.swapaxes(IKH, -1, -2) + K @ Rb @ np.swapaxes(K, -1, -2)
    new_cov = 0.5 * (new_cov + np.swapaxes(new_cov, -1, -2))
    new_mean = mean + (K @ innovation[:, :, None])[:, :, 0]
    nis = (innovation[:, None, :] @ s_inv_nu[:, :, None])[:, 0, 0]
    return new_mean, new_cov, nis


def linearize_pseudoranges_stacked(
    model: SystemModel, mean: np.ndarray, anchor_state: np.ndarray, jacobian_sop_positions: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """h(mean) of (14) and the Jacobian H that :func:`ekf_update_stacked` uses, for B stacked means.

    Parameters
    ----------
    model : SystemModel
    mean : (B, n) x(k|k-1)
    anchor_state : (B, 4)
    jacobian_sop_positions : (B, m, 2), optional
        Unknown-SOP positions at which H is evaluated (the UAV part at ``mean``); ``None``: at ``mean``.

    Returns
    -------
    h : (B, m+1) pseudoranges at ``mean``, anchor first
    H : (B, m+1, n) Jacobian of (14) at ``mean``, or at
        :func:`linearization_points_stacked` ``(mean, jacobian_sop_positions)``
    """
    from momp_opt.models import jacobian_stacked, pseudorange_stacked

    h, ux, uy = pseudorange_stacked(mean, anchor_state, model.n_sops)
    if jacobian_sop_positions is not None:
        # The same arithmetic as for h, on a copy of the mean whose SOP positions are the given ones.
        lin = linearization_points_stacked(mean, jacobian_sop_positions, model.n_sops)
        _, ux, uy = pseudorange_stacked(lin, anchor_state, model.n_sops)
    return h, jacobian_stacked(ux, uy, mean.shape[1])


def sop_positions_of(mean: np.ndarray, n_sops: int) -> np.ndarray:
    """The unknown-SOP positions of stacked joint states (13): (B, n) -> (B, m, 2), a new array.

    Row j of the result is (x, y) of SOP j, the layout ``jacobian_sop_positions`` of
    :func:`ekf_update_stacked` takes.
    """
    from momp_opt.models import SOP_DIM, UAV_DIM

    B = mean.shape[0]
    sops = mean[:, UAV_DIM : UAV_DIM + SOP_DIM * n_sops].reshape(B, n_sops, SOP_DIM)
    return sops[:, :, 0:2].copy()


def linearization_points_stacked(mean: np.ndarray, sop_positions: np.ndarray, n_sops: int) -> np.ndarray:
    """Copies of the stacked means (B, n) with the unknown-SOP positions replaced by ``sop_positions`` (B, m, 2).

    The point at which the first-estimates Jacobian of (14) is evaluated: the UAV part (and the
    clocks, which do not enter H) from ``mean``, the SOP positions from ``sop_positions``.
    """
    from momp_opt.models import SOP_DIM, UAV_DIM

    B = mean.shape[0]
    sop_positions = np.asarray(sop_positions, dtype=float)
    if sop_positions.shape != (B, n_sops, 2):
        raise ValueError(f"sop positions: expected shape {(B, n_sops, 2)}, got {sop_positions.shape}")
    lin = np.array(mean, dtype=float, copy=True)
    sops = lin[:, UAV_DIM : UAV_DIM + SOP_DIM * n_sops].reshape(B, n_sops, SOP_DIM)
    sops[:, :, 0:2] = sop_positions
    lin[:, UAV_DIM : UAV_DIM + SOP_DIM * n_sops] = sops.reshape(B, SOP_DIM * n_sops)
    return lin
