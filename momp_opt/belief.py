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

from momp_opt.models import (
    POS,
    SOP_DIM,
    UAV_DIM,
    VEL,
    SystemModel,
    jacobian_stacked,
    sop_positions_stacked,
    transition_cov_stacked,
)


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
    (3p x 3p) block per step, and the p x p Cholesky factorisation is carried out elementwise
    over candidates. Equal to the dense update (see :func:`predict_update_covariance`).
    :func:`posterior_position_terms_stacked` computes the same for many beliefs at once,
    elementwise (its rounding differs slightly); the grid planner runs its compiled twin
    :func:`momp_opt.solvers._grid_kernels.j2_argmin_rows`, which has its bits.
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


def relative_blocks_stacked(P0: np.ndarray, n_sops: int) -> tuple[np.ndarray, np.ndarray]:
    """G = W^T P0 W (B, 3p, 3p) and V = W^T P0[:, r] (B, 3p, 2) for the pseudorange basis of (14).

    Row j of the Jacobian is ``h_j = W_j [u_j; 1]``: ``W_j^T x`` is (r_x, r_y, c dt_r) of the UAV minus
    (r_x, r_y, c dt) of emitter j (nothing for the known anchor, j = 0). Written as differences of
    rows and columns of P0, elementwise, so each mission's blocks are batch-invariant.
    """
    B, n = P0.shape[0], P0.shape[1]
    p = n_sops + 1
    base = np.tile([0, 1, 4], p)
    sub = np.concatenate([[n, n, n]] + [UAV_DIM + SOP_DIM * j + np.arange(3) for j in range(n_sops)])
    Pz = np.zeros((B, n + 1, n + 1))
    Pz[:, :n, :n] = P0
    TP = Pz[:, base, :] - Pz[:, sub, :]
    return TP[:, :, base] - TP[:, :, sub], TP[:, :, 0:2]


def posterior_position_terms_stacked(
    model: SystemModel,
    mean: np.ndarray,
    cov: np.ndarray,
    rx: np.ndarray,
    ry: np.ndarray,
    qxx: np.ndarray,
    qxy: np.ndarray,
    qyy: np.ndarray,
    anchor_state: np.ndarray,
    R: np.ndarray,
    need_xy: bool = True,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Sigma_r(k+1|k+1) for C candidate inputs of each of B stacked beliefs (J2 of eq. 39).

    Parameters
    ----------
    model : SystemModel
    mean : (B, n) x(k|k)
    cov : (B, n, n) Sigma(k|k)
    rx, ry : (B, C) predicted UAV positions r_hat(k+1|k) of the candidates, eq. (3)
    qxx, qxy, qyy : arrays broadcastable to (B, C), the position block of Q_pv(u_c), eq. (4)
    anchor_state : (B, 4) anchor states at k+1
    R : (p, p) measurement noise covariance (its diagonal is used)
    need_xy : bool
        Compute the off-diagonal entry (the planner only needs the trace).

    Returns
    -------
    xx, xy, yy : (B, C) entries of Sigma_r(k+1|k+1); xy is None unless ``need_xy``.

    Notes
    -----
    ``S_ij = [u_i;1]^T G_ij [u_j;1] + u_i^T Q_rr u_j + R_ij`` with the per-mission blocks of
    :func:`relative_blocks_stacked`; only the lower triangle is formed, and the Cholesky
    factorisation and forward substitution run elementwise over (B, C). Every operation is
    elementwise over the candidates and missions (coefficients broadcast per mission), so the value
    for one (mission, candidate) pair does not depend on the other pairs in the call: the
    one-mission planner and the lockstep engine agree bit for bit.
    """
    m = model.n_sops
    p = m + 1
    P0 = transition_cov_stacked(model, cov) + model.Q_fixed
    G, V = relative_blocks_stacked(P0, m)
    sx, sy, _ = sop_positions_stacked(mean, anchor_state, m)
    Rd = np.diag(R)
    ux, uy, qux, quy = [], [], [], []
    # In-place operations below only save allocations: each is the same elementwise operation.
    for i in range(p):
        dx = rx - sx[:, i, None]
        dy = ry - sy[:, i, None]
        rng = dx * dx
        rng += dy * dy
        np.sqrt(rng, out=rng)
        np.divide(1.0, rng, out=rng)
        dx *= rng
        dy *= rng
        ux.append(dx)
        uy.append(dy)
        t = qxx * dx
        t += qxy * dy
        qux.append(t)
        t = qxy * dx
        t += qyy * dy
        quy.append(t)
    c = G[:, :, :, None]  # per-mission coefficients, broadcast over candidates
    S = [[None] * p for _ in range(p)]
    tmp = np.empty_like(ux[0])
    for i in range(p):
        a0, a1, a2 = 3 * i, 3 * i + 1, 3 * i + 2
        u, v = ux[i], uy[i]
        for j in range(i + 1):
            ws = []
            for b in (3 * j, 3 * j + 1, 3 * j + 2):  # w_b = sum_a [u_i; 1]_a G[(i, a), (j, b)]
                w = c[:, a0, b] * u
                w += np.multiply(c[:, a1, b], v, out=tmp)
                w += c[:, a2, b]
                ws.append(w)
            ws[0] += qux[i]
            ws[1] += quy[i]
            s = ws[0]
            s *= ux[j]
            s += np.multiply(ws[1], uy[j], out=tmp)
            s += ws[2]
            if i == j:
                s += Rd[i]
            S[i][j] = s
    vv = V[:, :, :, None]
    cx, cy = [], []
    for i in range(p):
        for k, out, qu in ((0, cx, qux), (1, cy, quy)):
            w = vv[:, 3 * i, k] * ux[i]
            w += np.multiply(vv[:, 3 * i + 1, k], uy[i], out=tmp)
            w += vv[:, 3 * i + 2, k]
            w += qu[i]
            out.append(w)
    gxx, gxy, gyy = _gain_terms_lists(S, cx, cy, need_xy)
    P0r = P0[:, 0:2, 0:2, None]
    xx = P0r[:, 0, 0] + qxx - gxx
    yy = P0r[:, 1, 1] + qyy - gyy
    xy = P0r[:, 0, 1] + qxy - gxy if need_xy else None
    return xx, xy, yy


def _gain_terms_lists(S: list, bx: list, by: list, need_xy: bool) -> tuple:
    """(xx, xy, yy) of B^T S^-1 B for the lower triangle S[i][j] (i >= j) and columns bx, by (lists of arrays).

    Cholesky S = L L^T and forward substitution Y = L^-1 B, written out elementwise.
    """
    p = len(S)
    L = [[None] * p for _ in range(p)]
    yx, yy = [None] * p, [None] * p
    for j in range(p):
        d = S[j][j]
        for k in range(j):
            d = d - L[j][k] * L[j][k]
        inv = 1.0 / np.sqrt(d)
        for i in range(j + 1, p):
            acc = S[i][j]
            for k in range(j):
                acc = acc - L[i][k] * L[j][k]
            L[i][j] = acc * inv
        tx, ty = bx[j], by[j]
        for k in range(j):
            tx = tx - L[j][k] * yx[k]
            ty = ty - L[j][k] * yy[k]
        yx[j], yy[j] = tx * inv, ty * inv
    gxx, gyy = yx[0] * yx[0], yy[0] * yy[0]
    gxy = yx[0] * yy[0] if need_xy else None
    for k in range(1, p):
        gxx = gxx + yx[k] * yx[k]
        gyy = gyy + yy[k] * yy[k]
        if need_xy:
            gxy = gxy + yx[k] * yy[k]
    return gxx, gxy, gyy


BOUND_BALANCE = 16.0  # e_j / delta_j in :func:`j2_lower_bound_stacked` (any positive value is valid)


def j2_lower_bound_stacked(
    model: SystemModel,
    mean: np.ndarray,
    cov: np.ndarray,
    anchor_state: np.ndarray,
    R: np.ndarray,
    max_offset: float,
) -> np.ndarray:
    """A lower bound on J2 = tr Sigma_r(k+1|k+1) of (39) valid for every candidate input, per row.

    Parameters
    ----------
    model : SystemModel
    mean : (B, n), cov : (B, n, n)
        x(k|k), Sigma(k|k).
    anchor_state : (B, 4) anchor states at k+1
    R : (p, p) measurement noise covariance (diagonal)
    max_offset : float
        Bound on ||T^2/2 g_r(u)|| over the candidates (a_max T^2 / 2 for the grid).

    Returns
    -------
    (B,) lower bounds, including a safety margin for round-off (NaN if the bound is undefined).

    Notes
    -----
    For a candidate u, Sigma(k+1|k+1) = (P(u)^-1 + H(u)^T R^-1 H(u))^-1 with P(u) = P0 + E Q_rr(u) E^T
    >= P0 (P0 = F Sigma F^T + Q_fixed) and H(u) = H0 + D(u), H0 the Jacobian (14) at the coasting
    prediction r0 = r + T v. The line-of-sight vectors move by ||D_j|| <= 2 ||delta r|| / ||r0 - s_j||
    (delta r = T^2/2 g_r(u)), and (H0 + D)^T R^-1 (H0 + D) <= (1 + e) H0^T R^-1 H0 + (1 + 1/e) D^T R^-1 D
    with D^T R^-1 D <= lambda_max(R^-1) ||D||_F^2 Pi, Pi the projection on the UAV and SOP position
    coordinates. Row by row, with D_j = N_j^T (u_j(u) - u_j(0)) and N_j x = r - r_sj (r for the
    anchor), h_j h_j^T <= (1 + e_j) h0_j h0_j^T + (1 + 1/e_j) delta_j^2 N_j^T N_j for any e_j > 0.
    Hence Sigma(k+1|k+1) >= the posterior of P0 under the ranges of H0 with variances R_j / (1 + e_j)
    plus direct measurements of r - r_sj with variance R_j / ((1 + 1/e_j) delta_j^2), computed here
    in Kalman form (no inverse of P0), e_j = ``BOUND_BALANCE`` delta_j. The planner uses it to skip
    candidates that provably cannot minimise w1 J1 + w2 J2 when w1 > 0.
    """
    m = model.n_sops
    p = m + 1
    B, n = mean.shape
    P0 = transition_cov_stacked(model, cov) + model.Q_fixed
    x0 = mean.copy()
    x0[:, 0:2] = mean[:, 0:2] + model.T * mean[:, 2:4]
    sx, sy, _ = sop_positions_stacked(mean, anchor_state, m)
    dx = x0[:, 0:1] - sx
    dy = x0[:, 1:2] - sy
    rng = np.sqrt(dx * dx + dy * dy)
    ux, uy = dx / rng, dy / rng
    delta = 2.0 * max_offset / rng  # bound on ||u_j(u) - u_j(0)|| per emitter, (B, p)
    e = BOUND_BALANCE * delta
    Rd = np.diag(R)
    # Rows: the p ranges at r0 with variance R_j / (1 + e_j), then for each emitter j the relative
    # position N_j x = r - r_sj (r for the anchor) with variance R_j / ((1 + 1/e_j) delta_j^2).
    H = np.zeros((B, 3 * p, n))
    H[:, :p] = jacobian_stacked(ux, uy, n)
    var = np.empty((B, 3 * p))
    var[:, :p] = Rd / (1.0 + e)
    for j in range(p):
        for a in (0, 1):
            H[:, p + 2 * j + a, a] = 1.0
            if j > 0:
                H[:, p + 2 * j + a, UAV_DIM + SOP_DIM * (j - 1) + a] = -1.0
            var[:, p + 2 * j + a] = Rd[j] / ((1.0 + 1.0 / e[:, j]) * delta[:, j] ** 2)
    Raug = np.zeros((B, 3 * p, 3 * p))
    Raug[:, np.arange(3 * p), np.arange(3 * p)] = var
    PHt = P0 @ np.swapaxes(H, -1, -2)
    S = H @ PHt + Raug
    C = PHt[:, 0:2, :]  # (B, 2, q)
    try:
        sol = np.linalg.solve(S, np.swapaxes(C, -1, -2))  # (B, q, 2)
    except np.linalg.LinAlgError:
        return np.full(B, np.nan)
    gain = (C[:, 0:1, :] @ sol[:, :, 0:1])[:, 0, 0] + (C[:, 1:2, :] @ sol[:, :, 1:2])[:, 0, 0]
    tr0 = P0[:, 0, 0] + P0[:, 1, 1]
    return tr0 - gain - 1e-6 * np.abs(tr0)

