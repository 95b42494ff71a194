"""Compiled passes of the re-linearising smoother (numba; issue 33).

One Gauss-Newton iteration of the iterated extended Kalman smoother (Bell 1994) over a mission's
history is a forward Kalman filter of the dynamics (13) whose pseudorange update (14) is linearised
at a fixed trajectory ``lin`` (the previous iterate), followed by a Rauch-Tung-Striebel backward pass
of the means. :func:`smoother_pass` runs both for one mission; :func:`batch_cost` evaluates the batch
MAP objective that the passes minimise, for the line search of
:func:`momp_opt.estimation.smoother.relinearise`.

Each call handles one mission on its own, so a mission's result does not depend on the batch it is
flown in. The functions compile on first use (cached on disk beside this file when it is writable).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Reassociation and fused multiply-adds let the compiler vectorise the small loops; NaN and inf keep
#: their meaning (no ``nnan``/``ninf``), so the finiteness checks still hold.
_FAST = {"reassoc", "contract", "nsz", "arcp"}


@njit(cache=True, fastmath=_FAST)
def _predict(x, P, a, c, s, t_rows, t_cols, t_vals, Q_fixed, pv, T, q_a, q_theta, xp, A, Pp):
    """Time update (13): xp = F x + Gamma g_r(u), A = F P, Pp = sym(F P F^T + G Q(u) G^T).

    The operations of :func:`momp_opt.estimation.ekf.ekf_predict_stacked` (F = I plus the
    (row, column, value) pairs of :func:`momp_opt.models.transition_pairs`), one mission.
    """
    n = x.shape[0]
    npair = t_rows.shape[0]
    for i in range(n):
        xp[i] = x[i]
    for k in range(npair):
        xp[t_rows[k]] = x[t_rows[k]] + t_vals[k] * x[t_cols[k]]
    half = 0.5 * T * T
    ax = a * c
    ay = a * s
    xp[0] += half * ax
    xp[1] += half * ay
    xp[2] += T * ax
    xp[3] += T * ay
    for i in range(n):
        for j in range(n):
            A[i, j] = P[i, j]
    for k in range(npair):
        r = t_rows[k]
        q = t_cols[k]
        v = t_vals[k]
        for j in range(n):
            A[r, j] = P[r, j] + v * P[q, j]
    for i in range(n):
        for j in range(n):
            Pp[i, j] = A[i, j]
    for k in range(npair):
        r = t_rows[k]
        q = t_cols[k]
        v = t_vals[k]
        for i in range(n):
            Pp[i, r] = A[i, r] + v * A[i, q]
    for i in range(n):
        for j in range(n):
            Pp[i, j] += Q_fixed[i, j]
    qt = q_theta * a * a
    qxx = q_a * c * c + qt * s * s
    qxy = (q_a - qt) * c * s
    qyy = q_a * s * s + qt * c * c
    for bi in range(2):
        for bj in range(2):
            m = pv[bi, bj]
            i0 = 2 * bi
            j0 = 2 * bj
            Pp[i0, j0] += m * qxx
            Pp[i0, j0 + 1] += m * qxy
            Pp[i0 + 1, j0] += m * qxy
            Pp[i0 + 1, j0 + 1] += m * qyy
    for i in range(n):
        for j in range(i + 1, n):
            u = 0.5 * (Pp[i, j] + Pp[j, i])
            Pp[i, j] = u
            Pp[j, i] = u


@njit(cache=True, fastmath=_FAST)
def _linearise(lin, anchor, n_sops, h, H):
    """h(lin) of (14) and its Jacobian H at ``lin`` (anchor first), written into h (p,) and H (p, n)."""
    n = lin.shape[0]
    p = n_sops + 1
    for j in range(p):
        for i in range(n):
            H[j, i] = 0.0
        if j == 0:
            sx = anchor[0]
            sy = anchor[1]
            sclk = anchor[2]
        else:
            b = 6 + 4 * (j - 1)
            sx = lin[b]
            sy = lin[b + 1]
            sclk = lin[b + 2]
        dx = lin[0] - sx
        dy = lin[1] - sy
        rng = math.sqrt(dx * dx + dy * dy)
        ux = dx / rng
        uy = dy / rng
        h[j] = rng + lin[4] - sclk
        H[j, 0] = ux
        H[j, 1] = uy
        H[j, 4] = 1.0
        if j > 0:
            b = 6 + 4 * (j - 1)
            H[j, b] = -ux
            H[j, b + 1] = -uy
            H[j, b + 2] = -1.0


@njit(cache=True, fastmath=_FAST)
def _cholesky(A, L):
    """L L^T = A (lower L written into ``L``); False when A is not positive definite."""
    n = A.shape[0]
    for j in range(n):
        acc = A[j, j]
        for q in range(j):
            acc -= L[j, q] * L[j, q]
        if not acc > 0.0:
            return False
        d = math.sqrt(acc)
        L[j, j] = d
        for i in range(j + 1, n):
            acc = A[i, j]
            for q in range(j):
                acc -= L[i, q] * L[j, q]
            L[i, j] = acc / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(cache=True, fastmath=_FAST)
def _cho_solve(L, b, y):
    """y = (L L^T)^-1 b for a lower Cholesky factor L (b and y may not overlap)."""
    n = L.shape[0]
    for i in range(n):
        acc = b[i]
        for q in range(i):
            acc -= L[i, q] * y[q]
        y[i] = acc / L[i, i]
    for i in range(n - 1, -1, -1):
        acc = y[i]
        for q in range(i + 1, n):
            acc -= L[q, i] * y[q]
        y[i] = acc / L[i, i]


@njit(cache=True, fastmath=_FAST)
def _update(x, P, z, h, H, lin, R, PHt, S, Ls, K, col, sol):
    """Kalman update (14) in place, linearised at ``lin``: nu = z - h(lin) - H (x - lin).

    P <- sym(P - K (P H^T)^T) with K = P H^T S^-1, S = H P H^T + R: the Joseph form's value for
    the optimal gain, in a sixth of its operations. Row j of H of (14) has its non-zeros at the
    UAV position, the receiver clock and (unknown SOP j) its position and clock: products with H
    touch those columns only. Returns False when S is not positive definite.
    """
    n = x.shape[0]
    p = z.shape[0]
    for i in range(n):
        Pi = P[i]
        base = Pi[0] * H[0, 0] + Pi[1] * H[0, 1] + Pi[4]
        PHt[i, 0] = base
        for j in range(1, p):
            b = 6 + 4 * (j - 1)
            PHt[i, j] = (Pi[0] * H[j, 0] + Pi[1] * H[j, 1] + Pi[4]
                         - Pi[b + 2] + Pi[b] * H[j, b] + Pi[b + 1] * H[j, b + 1])
    for i in range(p):
        for j in range(p):
            acc = R[i, j] + H[i, 0] * PHt[0, j] + H[i, 1] * PHt[1, j] + PHt[4, j]
            if i > 0:
                b = 6 + 4 * (i - 1)
                acc += H[i, b] * PHt[b, j] + H[i, b + 1] * PHt[b + 1, j] - PHt[b + 2, j]
            S[i, j] = acc
    for i in range(p):
        for j in range(i + 1, p):
            u = 0.5 * (S[i, j] + S[j, i])
            S[i, j] = u
            S[j, i] = u
    if not _cholesky(S, Ls):
        return False
    for i in range(n):  # row i of K = S^-1 (row i of P H^T)
        for j in range(p):
            col[j] = PHt[i, j]
        _cho_solve(Ls, col, sol)
        for j in range(p):
            K[i, j] = sol[j]
    d0 = x[0] - lin[0]
    d1 = x[1] - lin[1]
    d4 = x[4] - lin[4]
    for j in range(p):
        acc = z[j] - h[j] - H[j, 0] * d0 - H[j, 1] * d1 - d4
        if j > 0:
            b = 6 + 4 * (j - 1)
            acc -= H[j, b] * (x[b] - lin[b]) + H[j, b + 1] * (x[b + 1] - lin[b + 1]) - (x[b + 2] - lin[b + 2])
        col[j] = acc
    for i in range(n):
        acc = 0.0
        for j in range(p):
            acc += K[i, j] * col[j]
        x[i] += acc
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for q in range(p):
                acc += K[i, q] * PHt[j, q]
            P[i, j] = P[i, j] - acc
    for i in range(n):
        for j in range(i + 1, n):
            P[j, i] = P[i, j]
    return True


@njit(cache=True, fastmath=_FAST)
def smoother_pass(x0, P0, a, c, s, Z, anchors, lin, t_rows, t_cols, t_vals, Q_fixed, pv, T, q_a, q_theta, R,
                  n_sops, xs, xK, PK, xf, xp, Pf, Lp):
    """One iteration of the iterated extended Kalman smoother over one mission's history.

    Forward: the Kalman filter of (13) from the prior x(0|-1), Sigma(0|-1), the update of z(k) at
    step k linearised at ``lin[k]``; backward: the Rauch-Tung-Striebel recursion of the means,
    x_s(k) = x_f(k) + Sigma_f(k) F^T Sigma_p(k+1)^-1 (x_s(k+1) - x_p(k+1)), with the Cholesky
    factor of Sigma_p(k+1) kept from the forward pass (one triangular solve per step backwards).

    Parameters
    ----------
    x0 : (n,), P0 : (n, n)
        The prior x(0|-1), Sigma(0|-1) (before the first update).
    a, c, s : (K,)
        The inputs u(k) = (a, theta) applied between steps k and k + 1, with c, s = cos, sin theta.
    Z : (K + 1, p), anchors : (K + 1, 4)
        The pseudoranges z(k) of (12) (anchor first) and the anchor's state at each update.
    lin : (K + 1, n)
        The linearisation trajectory.
    t_rows, t_cols, t_vals, Q_fixed, pv, T, q_a, q_theta
        The model (13): :func:`momp_opt.models.transition_pairs`, ``SystemModel`` fields.
    R : (p, p)
    n_sops : int
    xs : (K + 1, n)
        Out: the smoothed means (the next iterate).
    xK : (n,), PK : (n, n)
        Out: the filtered posterior at the last step K (= the smoothed one there).
    xf, xp : (>= K + 1, n), Pf : (>= K + 1, n, n), Lp : (>= K, n, n)
        Workspace: filtered and predicted means, filtered covariances, Cholesky factors of the
        predicted ones (allocated once per call of the smoother, reused by its passes).

    Returns
    -------
    bool
        False when an innovation covariance or a predicted covariance was not positive definite,
        or a value was not finite (the outputs are then meaningless).
    """
    K = Z.shape[0] - 1
    n = x0.shape[0]
    p = Z.shape[1]
    x = x0.copy()
    P = P0.copy()
    h = np.empty(p)
    H = np.empty((p, n))
    A = np.empty((n, n))
    Pp = np.empty((n, n))
    xpk = np.empty(n)
    PHt = np.empty((n, p))
    S = np.empty((p, p))
    Ls = np.empty((p, p))
    Kg = np.empty((n, p))
    col = np.empty(p)
    sol = np.empty(p)
    for k in range(K + 1):
        if k > 0:
            _predict(x, P, a[k - 1], c[k - 1], s[k - 1], t_rows, t_cols, t_vals, Q_fixed, pv, T, q_a, q_theta,
                     xpk, A, Pp)
            if not _cholesky(Pp, Lp[k - 1]):
                return False
            for i in range(n):
                x[i] = xpk[i]
                xp[k, i] = xpk[i]
                for j in range(n):
                    P[i, j] = Pp[i, j]
        _linearise(lin[k], anchors[k], n_sops, h, H)
        if not _update(x, P, Z[k], h, H, lin[k], R, PHt, S, Ls, Kg, col, sol):
            return False
        for i in range(n):
            xf[k, i] = x[i]
            for j in range(n):
                Pf[k, i, j] = P[i, j]
    for i in range(n):
        xs[K, i] = xf[K, i]
        xK[i] = xf[K, i]
        for j in range(n):
            PK[i, j] = P[i, j]
    d = np.empty(n)
    y = np.empty(n)
    npair = t_rows.shape[0]
    for k in range(K - 1, -1, -1):
        for i in range(n):
            d[i] = xs[k + 1, i] - xp[k + 1, i]
        _cho_solve(Lp[k], d, y)  # y = Sigma_p(k+1)^-1 d
        for i in range(n):
            d[i] = y[i]
        for q in range(npair):  # d = F^T y, F = I + sum v e_r e_c^T
            d[t_cols[q]] += t_vals[q] * y[t_rows[q]]
        for i in range(n):
            acc = xf[k, i]
            for j in range(n):
                acc += Pf[k, i, j] * d[j]
            xs[k, i] = acc
    finite = True
    for k in range(K + 1):
        for i in range(n):
            finite &= xs[k, i] - xs[k, i] == 0.0
    for i in range(n):
        for j in range(n):
            finite &= PK[i, j] - PK[i, j] == 0.0
    return finite


@njit(cache=True, fastmath=_FAST)
def batch_cost(X, x0, P0inv, a, c, s, Z, anchors, Rinv, W_clock, Minv, t_rows, t_cols, t_vals, T, q_a, q_theta,
               n_sops):
    """The batch MAP objective (negative log-posterior, times 2) of a trajectory X (K + 1, n).

    ||x(0) - x(0|-1)||^2 over Sigma(0|-1) + sum_k w(k)^T Q(u_k)^+ w(k) + sum_k ||z(k) - h(x(k))||^2 over R,
    w(k) = x(k+1) - F x(k) - Gamma g_r(u_k) the process noise of (13). Q(u)'s pseudo-inverse is in
    closed form: the clock blocks' inverse ``W_clock`` (= pinv of the input-free part) and, on
    (position, velocity), M^-1 (x) Q_c(u)^+ with Q_c = q_a e e^T + q_theta a^2 e_perp e_perp^T of (5)
    (its second term absent at a = 0). The static SOP positions carry no process noise: a trajectory
    that moves them is not in the model, and the smoother's iterates never do (to rounding).
    """
    K = Z.shape[0] - 1
    n = X.shape[1]
    p = Z.shape[1]
    J = 0.0
    dx0 = X[0] - x0
    J += np.dot(dx0, np.dot(P0inv, dx0))
    w = np.empty(n)
    half = 0.5 * T * T
    npair = t_rows.shape[0]
    for k in range(K):
        for i in range(n):
            w[i] = X[k + 1, i] - X[k, i]
        for q in range(npair):
            w[t_rows[q]] -= t_vals[q] * X[k, t_cols[q]]
        ax = a[k] * c[k]
        ay = a[k] * s[k]
        w[0] -= half * ax
        w[1] -= half * ay
        w[2] -= T * ax
        w[3] -= T * ay
        J += np.dot(w, np.dot(W_clock, w))
        p0 = c[k] * w[0] + s[k] * w[1]
        p1 = c[k] * w[2] + s[k] * w[3]
        J += (Minv[0, 0] * p0 * p0 + 2.0 * Minv[0, 1] * p0 * p1 + Minv[1, 1] * p1 * p1) / q_a
        qt = q_theta * a[k] * a[k]
        if qt > 0.0:
            r0 = -s[k] * w[0] + c[k] * w[1]
            r1 = -s[k] * w[2] + c[k] * w[3]
            J += (Minv[0, 0] * r0 * r0 + 2.0 * Minv[0, 1] * r0 * r1 + Minv[1, 1] * r1 * r1) / qt
    h = np.empty(p)
    H = np.empty((p, n))
    r = np.empty(p)
    for k in range(K + 1):
        _linearise(X[k], anchors[k], n_sops, h, H)
        for j in range(p):
            r[j] = Z[k, j] - h[j]
        J += np.dot(r, np.dot(Rinv, r))
    return J
