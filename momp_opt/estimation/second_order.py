"""Gaussian second-order measurement update of the pseudoranges (14) (issue 26 item 1): ``ekf2``.

The EKF's update (14) linearises each pseudorange at the predicted mean. The Gaussian
second-order filter (Jazwinski 1970, Sec. 9.3; Bar-Shalom, Li & Kirubarajan 2001, Sec. 10.3.2)
keeps the quadratic term of the Taylor expansion and takes its expectation and covariance under
the Gaussian prior N(x_hat, P).

Derivation for (12)/(14). Pseudorange j (anchor j = 0, then the unknown SOPs) is
h_j(x) = rho_j(x) + c dt_r - c dt_sj with rho_j = ||D_j x - a_j||, where D_j (2, n) picks the
relative position r - r_sj out of the joint state (13) (for the anchor, r alone: its position a_0
is known) and a_j = 0 for an unknown SOP. The clock terms are linear. The range's Hessian in the
relative position is (I - u_j u_j^T) / rho_j = u_perp,j u_perp,j^T / rho_j in the plane (u_j the
unit line of sight, u_perp,j the unit vector across it), so

    d^2 h_j / dx^2 = w_j w_j^T,   w_j = D_j^T u_perp,j / sqrt(rho_j)   (n,),

a rank-one Hessian. With e = x - x_hat ~ N(0, P) and h_j(x_hat + e) ~ h_j + H_j e + (e^T w_j)^2 / 2:

* E[h_j] = h_j(x_hat) + tr(w_j w_j^T P) / 2 = h_j(x_hat) + V_jj / 2, with V = W P W^T (p, p) and
  W (p, n) the rows w_j^T. V_jj / 2 = v_perp,j / (2 rho_j) is the bias that
  :func:`momp_opt.estimation.gsf.range_nonlinearity_stacked` measures in noise units;
* Cov[h_i, h_j] = H_i P H_j^T + tr(w_i w_i^T P w_j w_j^T P) / 2 = (H P H^T)_ij + V_ij^2 / 2: the
  linear and quadratic parts are uncorrelated (the odd moments of a Gaussian vanish), and
  Cov[(e^T A e)/2, (e^T B e)/2] = tr(A P B P) / 2 for symmetric A, B. All pseudoranges share the
  UAV position (and each SOP's appears in its own), so the term is a full (p, p) matrix;
* Cov[x, h] = P H^T (E[e (e^T w)^2] = 0).

So the update is the Kalman update with innovation nu = z - h(x_hat) - diag(V) / 2 and
S = H P H^T + R + Delta, Delta = (V o V) / 2 (o the elementwise product; positive semidefinite
by Schur's product theorem, since V is, so S stays positive definite), K = P H^T S^-1 and
P+ = P - K S K^T, written in Joseph form with R + Delta in place of R:
(I - K H) P (I - K H)^T + K (R + Delta) K^T = P - K S K^T for this K. With P = 0 (or rho -> inf)
V = 0 and the update is the EKF's.

- :func:`cross_track_rows_stacked` — W of B stacked means;
- :func:`second_order_terms_stacked` — the bias diag(V) / 2 and Delta of B stacked beliefs;
- :func:`ekf2_update_stacked` — the update of B stacked beliefs, batch-invariant (the lockstep
  engine's and the one-mission filter's kernel);
- :class:`SecondOrderEKF` — the estimator ``ekf2``; the Gaussian-sum filter applies the same update
  per component with ``estimator.gsf.second_order = true``
  (:func:`momp_opt.estimation._gsf_kernels.joseph_update_rows_second_order`).
"""

from __future__ import annotations

import numpy as np

from momp_opt.estimation.ekf import ExtendedKalmanFilter, Gaussian, joseph_update_stacked
from momp_opt.models import SOP_DIM, UAV_DIM, SystemModel, jacobian_stacked, pseudorange_stacked, sop_positions_stacked


def cross_track_rows_stacked(model: SystemModel, mean: np.ndarray, anchor_state: np.ndarray) -> np.ndarray:
    """Rows w_j^T = u_perp,j^T D_j / sqrt(rho_j) of the pseudorange Hessians w_j w_j^T, at stacked means.

    Parameters
    ----------
    model : SystemModel
    mean : (B, n) joint states (13) at which (14) is expanded
    anchor_state : (B, 4) the known anchor's state

    Returns
    -------
    W : (B, m+1, n), anchor first
        Row j has u_perp,j / sqrt(rho_j) in the UAV position columns and its negative in SOP j's
        position columns (none for the anchor, whose position is known). The sign of u_perp is
        immaterial: only w_j w_j^T enters.
    """
    sx, sy, _ = sop_positions_stacked(mean, anchor_state, model.n_sops)
    dx, dy = mean[:, 0:1] - sx, mean[:, 1:2] - sy
    rho = np.sqrt(dx * dx + dy * dy)
    # u_perp / sqrt(rho) = (-dy, dx) / rho^(3/2)
    scale = 1.0 / (rho * np.sqrt(rho))
    wx, wy = -dy * scale, dx * scale
    B, p = wx.shape
    W = np.zeros((B, p, mean.shape[1]))
    W[:, :, 0] = wx
    W[:, :, 1] = wy
    for j in range(1, p):
        s = UAV_DIM + SOP_DIM * (j - 1)
        W[:, j, s] = -wx[:, j]
        W[:, j, s + 1] = -wy[:, j]
    return W


def second_order_terms_stacked(
    model: SystemModel, mean: np.ndarray, cov: np.ndarray, anchor_state: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The second-order terms of the pseudoranges (14) under N(mean, cov): bias and covariance term.

    bias_j = tr(Hess_j P) / 2 = V_jj / 2 and Delta_ij = tr(Hess_i P Hess_j P) / 2 = V_ij^2 / 2 with
    V = W P W^T (:func:`cross_track_rows_stacked`; derivation in the module docstring).

    Parameters
    ----------
    model : SystemModel
    mean : (B, n), cov : (B, n, n) x(k|k-1), Sigma(k|k-1)
    anchor_state : (B, 4)

    Returns
    -------
    bias : (B, m+1)
        E[h(x)] - h(mean) to second order, anchor first (>= 0: a range bends away from its chord).
    Delta : (B, m+1, m+1)
        The term added to H P H^T + R in the innovation covariance; symmetric positive semidefinite.
    """
    W = cross_track_rows_stacked(model, mean, anchor_state)
    V = W @ cov @ np.swapaxes(W, -1, -2)
    V = 0.5 * (V + np.swapaxes(V, -1, -2))
    return 0.5 * np.diagonal(V, axis1=-2, axis2=-1).copy(), 0.5 * V * V


def ekf2_update_stacked(
    model: SystemModel, R: np.ndarray, mean: np.ndarray, cov: np.ndarray, z: np.ndarray, anchor_state: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gaussian second-order pseudorange update (14) of B stacked beliefs, Joseph form, batch-invariant.

    nu = z - h(x_hat) - bias, S = H P H^T + R + Delta (:func:`second_order_terms_stacked`),
    K = P H^T S^-1, x+ = x_hat + K nu, P+ = (I - K H) P (I - K H)^T + K (R + Delta) K^T. The algebra
    of :func:`momp_opt.estimation.ekf.ekf_update_stacked` with R + Delta for R and the bias taken
    off the innovation; numpy's stacked matmul and solve work matrix by matrix, so a row's result
    does not depend on its batch (B = 1 is :class:`SecondOrderEKF`).

    Parameters
    ----------
    model : SystemModel
    R : (m+1, m+1) measurement noise covariance of (12)
    mean : (B, n) x(k|k-1)
    cov : (B, n, n) Sigma(k|k-1)
    z : (B, m+1) pseudoranges, anchor first
    anchor_state : (B, 4)

    Returns
    -------
    mean, cov, nis : (B, n), (B, n, n), (B,)
        The posterior and nu^T S^-1 nu with the second-order nu and S.

    Raises
    ------
    numpy.linalg.LinAlgError
        If an innovation covariance is singular (callers re-run rows one by one).
    """
    B, n = mean.shape
    h, ux, uy = pseudorange_stacked(mean, anchor_state, model.n_sops)
    H = jacobian_stacked(ux, uy, n)
    bias, delta = second_order_terms_stacked(model, mean, cov, anchor_state)
    # the quadratic term's covariance acts as extra measurement noise: R + delta, (B, p, p)
    return joseph_update_stacked(mean, cov, H, z - h - bias, R[None] + delta)


class SecondOrderEKF(ExtendedKalmanFilter):
    """The Gaussian second-order EKF ``ekf2``: the EKF's prediction (13), the second-order update of (14).

    Parameters
    ----------
    model : SystemModel
    R : (m+1,) or (m+1, m+1) measurement noise variances (anchor first) or the full covariance
    """

    name = "ekf2"

    def update(self, belief: Gaussian, z: np.ndarray, anchor_state: np.ndarray) -> tuple[Gaussian, float]:
        """Fuse pseudoranges z (anchor first); the B = 1 case of :func:`ekf2_update_stacked`.

        Returns the posterior and the NIS.
        """
        mean, cov, nis = ekf2_update_stacked(
            self.model, self.R, belief.mean[None], belief.cov[None], np.asarray(z, dtype=float)[None],
            np.asarray(anchor_state, dtype=float)[None],
        )
        return Gaussian(mean[0], cov[0]), float(nis[0])


__all__ = [
    "SecondOrderEKF",
    "cross_track_rows_stacked",
    "ekf2_update_stacked",
    "second_order_terms_stacked",
]
