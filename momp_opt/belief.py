"""Belief propagation for candidate inputs, batched over candidates (numpy).

Every planner needs the same computation: for an input u, the predicted UAV position
r_hat(k+1|k) (for J1) and the UAV position covariance after the next update
Sigma_r(k+1|k+1) (for J2), which depends on u through Q_pv(u) of (4) and through the
measurement Jacobian at the predicted position. Sigma(k+1|k+1) does not depend on the
measurement values, so it is computable at step k (Section IV-C).

The update uses the standard form P - P H^T S^-1 H P, which equals the Joseph form the filter
uses for the optimal gain.
"""

from __future__ import annotations

import numpy as np

from momp_opt.models import POS, SOP_DIM, UAV_DIM, VEL, SystemModel


def predicted_positions(mean: np.ndarray, accel: np.ndarray, T: float) -> np.ndarray:
    """Predicted UAV positions r + T v + T^2/2 g_r(u) for candidate accelerations.

    Parameters
    ----------
    mean : (n,) current joint estimate x(k|k)
    accel : (C, 2) candidate acceleration vectors g_r(u)
    T : float

    Returns
    -------
    (C, 2) r_hat(k+1|k) per candidate, eq. (3).
    """
    return mean[POS] + T * mean[VEL] + 0.5 * T**2 * accel


def predicted_velocities(mean: np.ndarray, accel: np.ndarray, T: float) -> np.ndarray:
    """Predicted UAV velocities v + T g_r(u). Shape (C, 2)."""
    return mean[VEL] + T * accel


def posterior_position_covariance(
    model: SystemModel,
    mean: np.ndarray,
    cov: np.ndarray,
    accel: np.ndarray,
    Q_pv: np.ndarray,
    anchor_state: np.ndarray,
    R: np.ndarray,
) -> np.ndarray:
    """UAV position covariance after predict + update, for each candidate input. Shape (C, 2, 2).

    See :func:`posterior_position_terms` for the parameters and the method; this assembles its
    three entries into matrices.
    """
    xx, xy, yy = posterior_position_terms(
        model, mean, cov, accel, Q_pv[:, 0, 0], Q_pv[:, 0, 1], Q_pv[:, 1, 1], anchor_state, R
    )
    out = np.empty((xx.shape[0], 2, 2))
    out[:, 0, 0], out[:, 1, 1] = xx, yy
    out[:, 0, 1] = out[:, 1, 0] = xy
    return out


def posterior_position_terms(
    model: SystemModel,
    mean: np.ndarray,
    cov: np.ndarray,
    accel: np.ndarray,
    qxx: np.ndarray,
    qxy: np.ndarray,
    qyy: np.ndarray,
    anchor_state: np.ndarray,
    R: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """UAV position covariance after predict + update, for each candidate input.

    Parameters
    ----------
    model : SystemModel
    mean : (n,) x(k|k)
    cov : (n, n) Sigma(k|k)
    accel : (C, 2) g_r(u_c)
    qxx, qxy, qyy : (C,) entries of the position block of Q_pv(u_c), eq. (4)
    anchor_state : (4,) anchor state at k+1 (known)
    R : (p, p) measurement noise covariance

    Returns
    -------
    xx, xy, yy : (C,) entries of Sigma_r(k+1|k+1) per candidate; xx + yy is J2 of eq. (39).

    Notes
    -----
    Exploits the structure of the pseudorange Jacobian (14): row j is
    ``h_j = W_j [u_j; 1]`` with a constant n x 3 matrix W_j and the unit line-of-sight vector u_j,
    which is the only thing that depends on the candidate (through its predicted position), and
    h_j has no velocity entries, so Q_pv(u) enters S only through its position block. Hence
    ``S = [u_i;1]^T (W_i^T P W_j) [u_j;1] + U Q_rr U^T + R`` is assembled from one small
    (3p x 3p) product per step, and the p x p Cholesky factorisation is carried out elementwise
    over candidates. Equal to the dense update (see :func:`predict_update_covariance`).
    """
    P0 = model.F @ cov @ model.F.T + model.Q_fixed  # input-independent part of Sigma(k+1|k)
    x_pred = model.F @ mean  # SOP part and clocks do not depend on u
    r_pred = predicted_positions(mean, accel, model.T)
    W = _jacobian_basis(model.n_sops, model.dim)  # (n, p, 3)
    p = W.shape[1]
    # Candidate axis last: every operation below is elementwise over contiguous (C,) rows, which
    # beats numpy's batched small-matrix routines (about 0.1-0.5 us per tiny matrix) by far.
    sop_pos = np.vstack([anchor_state[None, :2], x_pred[UAV_DIM:].reshape(model.n_sops, SOP_DIM)[:, :2]])
    dx = r_pred[:, 0][None, :] - sop_pos[:, 0:1]  # (p, C)
    dy = r_pred[:, 1][None, :] - sop_pos[:, 1:2]
    rng = np.sqrt(dx * dx + dy * dy)
    ux, uy = dx / rng, dy / rng
    U1 = np.ones((p, 3, ux.shape[1]))  # [u_j; 1]
    U1[:, 0], U1[:, 1] = ux, uy
    Wf = W.reshape(model.dim, 3 * p)
    G = (Wf.T @ P0 @ Wf).reshape(p, 3, 3 * p)
    V = (Wf.T @ P0[:, POS]).reshape(p, 3, 2)
    qux = qxx * ux + qxy * uy  # (p, C): rows of U Q_rr
    quy = qxy * ux + qyy * uy
    S = np.empty((p, p, ux.shape[1]))
    for i in range(p):
        S[i] = np.einsum("jbc,jbc->jc", (G[i].T @ U1[i]).reshape(p, 3, -1), U1)
    S += ux[:, None] * qux[None, :]
    S += uy[:, None] * quy[None, :]
    S[np.arange(p), np.arange(p)] += np.diag(R)[:, None]
    cross = np.einsum("iac,iak->ikc", U1, V)  # (p, 2, C) = H Sigma(k+1|k)[:, r]
    cross[:, 0] += qux
    cross[:, 1] += quy
    gxx, gxy, gyy = _gain_term(S, cross)
    return P0[0, 0] + qxx - gxx, P0[0, 1] + qxy - gxy, P0[1, 1] + qyy - gyy


_BASIS_CACHE: dict[tuple[int, int], np.ndarray] = {}


def _jacobian_basis(n_sops: int, n: int) -> np.ndarray:
    """Constant W with H[j] = W[:, j] @ [u_j; 1] for the pseudorange Jacobian (14). Shape (n, p, 3)."""
    key = (n_sops, n)
    if key not in _BASIS_CACHE:
        W = np.zeros((n, n_sops + 1, 3))
        for j in range(n_sops + 1):
            W[0, j, 0] = W[1, j, 1] = 1.0
            W[4, j, 2] = 1.0
            if j > 0:
                s = UAV_DIM + SOP_DIM * (j - 1)
                W[s, j, 0] = W[s + 1, j, 1] = W[s + 2, j, 2] = -1.0
        W.setflags(write=False)
        _BASIS_CACHE[key] = W
    return _BASIS_CACHE[key]


def _gain_term(S: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entries (xx, xy, yy) of B^T S^-1 B for SPD S[i, j, c] and B[i, r, c] (r = 2).

    Cholesky factorisation S = L L^T and forward substitution Y = L^-1 B written out over plain
    (C,) rows: for p <= 8 this beats numpy's batched LAPACK wrappers several times over.
    """
    p = S.shape[0]
    L = [[None] * p for _ in range(p)]
    Y = [None] * p
    for j in range(p):
        d = S[j, j].copy()
        for k in range(j):
            d -= L[j][k] * L[j][k]
        L[j][j] = np.sqrt(d)
        inv = 1.0 / L[j][j]
        for i in range(j + 1, p):
            acc = S[i, j].copy()
            for k in range(j):
                acc -= L[i][k] * L[j][k]
            L[i][j] = acc * inv
        y = B[j].copy()
        for k in range(j):
            y -= L[j][k] * Y[k]
        Y[j] = y * inv
    Ya = np.stack(Y)  # (p, 2, C)
    return (
        np.einsum("ic,ic->c", Ya[:, 0], Ya[:, 0]),
        np.einsum("ic,ic->c", Ya[:, 0], Ya[:, 1]),
        np.einsum("ic,ic->c", Ya[:, 1], Ya[:, 1]),
    )


def predict_update_covariance(
    model: SystemModel,
    mean: np.ndarray,
    cov: np.ndarray,
    a: float,
    theta: float,
    anchor_state: np.ndarray,
    R: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """One predict + update of the full belief for a single input (dense reference path).

    Returns the predicted mean x(k+1|k) (13) and the full covariance Sigma(k+1|k+1), the Jacobian
    of (14) taken at the predicted mean. Used to check the batched path and by multi-step rollouts.
    """
    x_pred = model.predict_mean(mean, a, theta)
    P_pred = model.F @ cov @ model.F.T + model.process_covariance(a, theta)
    H = model.jacobian(x_pred, anchor_state)
    S = H @ P_pred @ H.T + R
    K = np.linalg.solve(S, H @ P_pred).T
    P_post = P_pred - K @ S @ K.T
    return x_pred, 0.5 * (P_post + P_post.T)
