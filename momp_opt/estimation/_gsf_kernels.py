"""Compiled per-component kernels of the Gaussian-sum filter (numba; issue 11's speed target).

The numpy kernels of :mod:`momp_opt.estimation.gsf` run every array operation over all component
rows at once: each of the dozen passes of a Joseph update streams the whole (rows, n, n) stack
through memory, and the gathers of the live rows out of the padded (B, C, n, n) slots and the
scatters back add more. Here each live slot is finished while its covariance sits in the cache,
reading and writing the padded slots directly.

Exactness. :func:`predict_slots` and :func:`moment_match_slots` perform the numpy kernels'
floating-point operations in the same order (elementwise products and sums; the sums over
components run one component after another), so they give the same bits as
:func:`momp_opt.estimation.ekf.ekf_predict_stacked` and as the numpy sums
:func:`momp_opt.estimation.mixture.moment_match` used before it called :func:`moment_match_slots`
(``tests/test_gsf_kernels.py``). :func:`joseph_update_rows` computes the Joseph update of
:func:`momp_opt.estimation.gsf.joseph_update_stacked` with its own summation order (numpy's stacked
matmul goes through BLAS), so the two agree to rounding, not bit for bit. Every kernel handles
each slot on its own: a slot's result does not depend on the other missions or slots in its batch.

The functions compile on first use (cached on disk beside this file when it is writable).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _symmetrise(O):
    """O <- (O + O^T) / 2 in place, entry by entry as numpy's 0.5 * (O + O.swapaxes) computes it."""
    n = O.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            u = 0.5 * (O[i, j] + O[j, i])
            O[i, j] = u
            O[j, i] = u
        O[i, i] = 0.5 * (O[i, i] + O[i, i])


@njit(cache=True)
def _symmetrise_finite(O):
    """:func:`_symmetrise` of O in place, returning whether every entry of the result is finite."""
    n = O.shape[0]
    finite = True
    for i in range(n):
        for j in range(i + 1, n):
            u = 0.5 * (O[i, j] + O[j, i])
            O[i, j] = u
            O[j, i] = u
            finite &= u - u == 0.0
        u = 0.5 * (O[i, i] + O[i, i])
        O[i, i] = u
        finite &= u - u == 0.0
    return finite


@njit(cache=True)
def predict_slots(M, P, alive, a, cos_t, sin_t, t_rows, t_cols, t_vals, Q_fixed, pv, T, q_a, q_theta, M2, P2,
                  copy_dead):
    """Time update (13) of every live slot (B, C) under its mission's input, written into M2, P2.

    The operations of :func:`momp_opt.estimation.ekf.ekf_predict_stacked` (with
    :func:`momp_opt.models.transition_mean_stacked` / ``transition_cov_stacked`` /
    ``process_noise_blocks_stacked``), in the same order: A = F S, then F S F^T = A + (A's column q)
    t_val on each pair's column r, + Q_fixed, + Q_c(u) on the (position, velocity) blocks, then
    symmetrised. F = I + sum_k t_vals[k] e_{t_rows[k]} e_{t_cols[k]}^T
    (:func:`momp_opt.models.transition_pairs`; no pair's row is another's column). Every entry of
    row i of F S F^T depends on row i of A alone, so each row is finished in one pass; Q_fixed is
    added where it is non-zero (adding its zeros changed no value).

    M2 (B, C, n) and P2 (B, C, n, n) receive the live slots; dead slots are copied from M, P when
    ``copy_dead`` and left untouched otherwise (the lockstep engine never reads them, and copying
    them was a large share of a padded batch's time). M2, P2 must not overlap M, P.
    """
    B, C, n = M.shape
    npair = t_rows.shape[0]
    half = 0.5 * T * T
    pair_of = np.full(n, -1, dtype=np.int64)  # the pair whose row is i, or -1
    for k in range(npair):
        pair_of[t_rows[k]] = k
    q_cols = np.empty(n * n, dtype=np.int64)  # row i's columns where Q_fixed is non-zero: q_start[i]..
    q_start = np.zeros(n + 1, dtype=np.int64)
    t = 0
    for i in range(n):
        for j in range(n):
            if Q_fixed[i, j] != 0.0:
                q_cols[t] = j
                t += 1
        q_start[i + 1] = t
    for b in range(B):
        c_, s_ = cos_t[b], sin_t[b]
        ax = a[b] * c_
        ay = a[b] * s_
        qt = q_theta * a[b] * a[b]
        qxx = q_a * c_ * c_ + qt * s_ * s_
        qxy = (q_a - qt) * c_ * s_
        qyy = q_a * s_ * s_ + qt * c_ * c_
        for c in range(C):
            x = M[b, c]
            y = M2[b, c]
            S = P[b, c]
            O = P2[b, c]
            if not alive[b, c]:
                if copy_dead:
                    y[:] = x
                    O[:, :] = S
                continue
            y[:] = x
            for k in range(npair):
                y[t_rows[k]] = x[t_rows[k]] + t_vals[k] * x[t_cols[k]]
            y[0] += half * ax
            y[1] += half * ay
            y[2] += T * ax
            y[3] += T * ay
            for i in range(n):
                Oi = O[i]
                Si = S[i]
                k = pair_of[i]
                if k >= 0:  # row i of A = F S
                    v = t_vals[k]
                    Sq = S[t_cols[k]]
                    for j in range(n):
                        Oi[j] = Si[j] + v * Sq[j]
                else:
                    for j in range(n):
                        Oi[j] = Si[j]
                for k2 in range(npair):  # column r of A F^T, from row i of A
                    r = t_rows[k2]
                    Oi[r] = Oi[r] + t_vals[k2] * Oi[t_cols[k2]]
                for t in range(q_start[i], q_start[i + 1]):
                    j = q_cols[t]
                    Oi[j] += Q_fixed[i, j]
            for bi in (0, 2):
                for bj in (0, 2):
                    m = pv[bi // 2, bj // 2]
                    O[bi, bj] += m * qxx
                    O[bi, bj + 1] += m * qxy
                    O[bi + 1, bj] += m * qxy
                    O[bi + 1, bj + 1] += m * qyy
            _symmetrise(O)


@njit(cache=True)
def sequential_row_sums(W):
    """Sum of each row of (B, C), left to right: ((W[b, 0] + W[b, 1]) + W[b, 2]) + ..."""
    B, C = W.shape
    out = np.empty(B)
    for b in range(B):
        s = W[b, 0]
        for c in range(1, C):
            s = s + W[b, c]
        out[b] = s
    return out


@njit(cache=True)
def _sparse_times(out, H, P, nzc, nzn):
    """out = H P for a sparse (p, n) H: its non-zero columns per row go into nzc / nzn first (reused by
    :func:`_times_sparse_transpose`); the products are summed in column order, as before the split."""
    p, n = H.shape
    for j in range(p):
        cnt = 0
        for k in range(n):
            if H[j, k] != 0.0:
                nzc[j, cnt] = k
                cnt += 1
        nzn[j] = cnt
    for j in range(p):
        outj = out[j]
        for l in range(n):
            outj[l] = 0.0
        for t in range(nzn[j]):
            k = nzc[j, t]
            h = H[j, k]
            Pk = P[k]
            for l in range(n):
                outj[l] += h * Pk[l]


@njit(cache=True)
def _times_sparse_transpose(out, X, H, nzc, nzn):
    """out = X H^T for X (r, n) and H (p, n) whose row j is non-zero only at columns nzc[j, :nzn[j]]."""
    for i in range(X.shape[0]):
        for j in range(H.shape[0]):
            s = 0.0
            for t in range(nzn[j]):
                k = nzc[j, t]
                s += X[i, k] * H[j, k]
            out[i, j] = s


@njit(cache=True, error_model="numpy")
def _add_products(out, base, Ft, V, sign):
    """out = base + sign Ft^T V for (n, n) out and base, Ft (p, n), V (p, n), along contiguous rows of V.

    Entry (i, l) is base[i, l] + (sign Ft[0, i]) V[0, l] + (sign Ft[1, i]) V[1, l] + ..., in that order.
    """
    p, n = Ft.shape
    for i in range(n):
        for l in range(n):
            out[i, l] = base[i, l]
        for j in range(p):
            f = sign * Ft[j, i]
            for l in range(n):
                out[i, l] += f * V[j, l]


@njit(cache=True, error_model="numpy")
def joseph_update_rows(M, P, rows, nu, H, R_diag, M2, P2):
    """Joseph-form measurement update of the listed slots, with NIS and log det S.

    For each slot: S = sym(H P H^T) + R, K = P H^T S^-1, mean + K nu and
    P+ = A - (A H^T) K^T + K R K^T with A = P - K H P (the update of
    :func:`momp_opt.estimation.gsf.joseph_update_stacked`), then symmetrised. The zeros of H (the
    pseudorange Jacobian (14) has six non-zeros per row of 4 + 4 m columns) are skipped.

    Parameters
    ----------
    M : (B, C, n), P : (B, C, n, n) the predicted slots
    rows : (R,) int, the flat indices b * C + c of the slots to update (the live ones)
    nu : (R, p) innovations, H : (R, p, n) Jacobians, one per listed slot
    R_diag : (p,)
    M2 : (B, C, n), P2 : (B, C, n, n)
        Receive the posteriors of the listed slots (zeros for a failed one); other slots are not
        touched. They must not overlap M, P.

    Returns
    -------
    nis, logdet : (R,)
        nu^T S^-1 nu and log det S of each listed slot.
    failed : (R,) bool
        Slots whose S is not positive definite or whose result is not finite.
    """
    return _joseph_rows(M, P, rows, nu, H, np.zeros((1, 1, 1)), False, R_diag, M2, P2)


@njit(cache=True, error_model="numpy")
def joseph_update_rows_second_order(M, P, rows, nu, H, W, R_diag, M2, P2):
    """:func:`joseph_update_rows` with the Gaussian second-order terms of the pseudoranges (14).

    W (R, p, n) holds, per listed slot, the cross-track rows w_j = D_j^T u_perp,j / sqrt(rho_j) of
    :func:`momp_opt.estimation.second_order.cross_track_rows_stacked`, so that the Hessian of
    pseudorange j is w_j w_j^T. With V = W P W^T (p, p) of the slot's predicted covariance P the
    update uses the innovation nu - diag(V) / 2 and the innovation covariance
    S = H P H^T + R + (V o V) / 2 (o the elementwise product), and the Joseph form with R + (V o V) / 2
    in place of R (:func:`momp_opt.estimation.second_order.ekf2_update_stacked`, to rounding).
    Arguments and returns as :func:`joseph_update_rows`'s; ``nu`` is read, not changed.
    """
    return _joseph_rows(M, P, rows, nu, H, W, True, R_diag, M2, P2)


@njit(cache=True, error_model="numpy")
def _joseph_rows(M, P, rows, nu, H, W, second, R_diag, M2, P2):
    """The body of :func:`joseph_update_rows` (``second`` False: W is not read) and its second-order form.

    The first-order path does exactly the operations it did before the second-order form existed
    (a copy of nu into a local vector, then the same arithmetic), so its bits are unchanged.
    """
    B, C, n = M.shape
    nrow = rows.shape[0]
    p = nu.shape[1]
    nis = np.zeros(nrow)
    logdet = np.zeros(nrow)
    failed = np.zeros(nrow, dtype=np.bool_)
    HP = np.empty((p, n))
    S = np.empty((p, p))
    L = np.empty((p, p))
    Li = np.empty((p, p))
    Si = np.empty((p, p))
    Kt = np.empty((p, n))
    A = np.empty((n, n))
    AH = np.empty((n, p))
    Gt = np.empty((p, n))
    nzc = np.empty((p, n), dtype=np.int64)
    nzn = np.empty(p, dtype=np.int64)
    nv = np.empty(p)  # this slot's innovation (less the second-order bias)
    WP = np.empty((p, n))
    V = np.empty((p, p))
    D = np.zeros((p, p))  # (V o V) / 2, the second-order term of S (stays 0 on the first-order path)
    wzc = np.empty((p, n), dtype=np.int64)
    wzn = np.empty(p, dtype=np.int64)
    for r in range(nrow):
        b = rows[r] // C
        c = rows[r] - b * C
        Pc = P[b, c]
        Hc = H[r]
        x = M[b, c]
        y = M2[b, c]
        O = P2[b, c]
        _sparse_times(HP, Hc, Pc, nzc, nzn)
        _times_sparse_transpose(S, HP, Hc, nzc, nzn)  # H P H^T
        for i in range(p):
            for j in range(i + 1, p):
                u = 0.5 * (S[i, j] + S[j, i])
                S[i, j] = u
                S[j, i] = u
            S[i, i] += R_diag[i]
        for j in range(p):
            nv[j] = nu[r, j]
        if second:
            # V = W P W^T, W sparse as H is; then the bias diag(V) / 2 and the term (V o V) / 2.
            Wc = W[r]
            _sparse_times(WP, Wc, Pc, wzc, wzn)
            _times_sparse_transpose(V, WP, Wc, wzc, wzn)
            for i in range(p):
                for j in range(i + 1, p):
                    u = 0.5 * (V[i, j] + V[j, i])
                    D[i, j] = 0.5 * u * u
                    D[j, i] = D[i, j]
                D[i, i] = 0.5 * V[i, i] * V[i, i]
                nv[i] -= 0.5 * V[i, i]
            for i in range(p):
                for j in range(p):
                    S[i, j] += D[i, j]
        # Cholesky S = L L^T (a non-positive pivot fails the slot, as numpy's cholesky raises).
        ok = True
        for j in range(p):
            d = S[j, j]
            for k in range(j):
                d -= L[j, k] * L[j, k]
            if not d > 0.0:
                ok = False
                break
            L[j, j] = np.sqrt(d)
            for i in range(j + 1, p):
                s = S[i, j]
                for k in range(j):
                    s -= L[i, k] * L[j, k]
                L[i, j] = s / L[j, j]
        if not ok:
            failed[r] = True
            y[:] = 0.0
            O[:, :] = 0.0
            continue
        ld = 0.0
        for j in range(p):
            ld += np.log(L[j, j])
        logdet[r] = 2.0 * ld
        # S^-1 = L^-T L^-1 (L^-1 by forward substitution).
        for j in range(p):
            for i in range(p):
                Li[i, j] = 0.0
            Li[j, j] = 1.0 / L[j, j]
            for i in range(j + 1, p):
                s = 0.0
                for k in range(j, i):
                    s -= L[i, k] * Li[k, j]
                Li[i, j] = s / L[i, i]
        for i in range(p):
            for j in range(i, p):
                s = 0.0
                for k in range(j, p):
                    s += Li[k, i] * Li[k, j]
                Si[i, j] = s
                Si[j, i] = s
        for i in range(p):  # innermost loops run along contiguous rows (they vectorise)
            Ki = Kt[i]
            for l in range(n):
                Ki[l] = 0.0
            for j in range(p):
                f = Si[i, j]
                HPj = HP[j]
                for l in range(n):
                    Ki[l] += f * HPj[l]
        q = 0.0
        for i in range(p):
            s = 0.0
            for j in range(p):
                s += Si[i, j] * nv[j]
            q += nv[i] * s
        nis[r] = q
        for l in range(n):
            s = x[l]
            for j in range(p):
                s += Kt[j, l] * nv[j]
            y[l] = s
        _add_products(A, Pc, Kt, HP, -1.0)  # A = P - K (H P)
        _times_sparse_transpose(AH, A, Hc, nzc, nzn)
        for j in range(p):
            for i in range(n):
                Gt[j, i] = Kt[j, i] * R_diag[j] - AH[i, j]
        if second:  # K (R + D) K^T: the (D K^T) part of G^T
            for j in range(p):
                for i in range(n):
                    s = 0.0
                    for k in range(p):
                        s += D[j, k] * Kt[k, i]
                    Gt[j, i] += s
        _add_products(O, A, Gt, Kt, 1.0)  # A + (K R - A H^T) K^T
        # x - x is 0 for a finite x and NaN otherwise: a branch-free test finds any inf or NaN.
        finite = _symmetrise_finite(O) & (logdet[r] - logdet[r] == 0.0) & (q - q == 0.0)
        for i in range(n):
            finite &= y[i] - y[i] == 0.0
        if not finite:
            failed[r] = True
            y[:] = 0.0
            O[:, :] = 0.0
    return nis, logdet, failed


@njit(cache=True)
def moment_match_slots(W, M, P):
    """Moments of each row's mixture sum_c W[b, c] N(M[b, c], P[b, c]), as :func:`moment_match`.

    The same operations in the same order: a row whose only non-zero weight is exactly 1 is that
    component (covariance symmetrised); otherwise mean = sum_c w_c m_c and
    cov = sym(sum_c w_c (P_c + e_c e_c^T)), e_c = m_c - mean, summed one component after another.
    Slots of weight 0 are skipped (adding their exact zeros changed no bit), so whatever they hold
    is never read.

    Returns (B, n), (B, n, n).
    """
    B, C, n = M.shape
    mean = np.empty((B, n))
    cov = np.empty((B, n, n))
    e = np.empty(n)
    for b in range(B):
        nonzero = 0
        wmax = -np.inf
        slot = 0
        for c in range(C):
            if W[b, c] != 0.0:
                nonzero += 1
            if W[b, c] > wmax:
                wmax = W[b, c]
                slot = c
        m = mean[b]
        O = cov[b]
        if nonzero == 1 and wmax == 1.0:
            for i in range(n):
                m[i] = M[b, slot, i]
            for i in range(n):
                for j in range(n):
                    O[i, j] = 0.5 * (P[b, slot, i, j] + P[b, slot, j, i])
            continue
        first = True  # slots of weight 0 are skipped (x + 0.0 == x): their contents are never read
        for c in range(C):
            w = W[b, c]
            if w == 0.0:
                continue
            if first:
                for i in range(n):
                    m[i] = w * M[b, c, i]
                first = False
            else:
                for i in range(n):
                    m[i] = m[i] + w * M[b, c, i]
        if first:  # no weight at all: the zero mixture, as summing zeros gives
            m[:] = 0.0
            O[:, :] = 0.0
            continue
        first = True
        for c in range(C):
            w = W[b, c]
            if w == 0.0:
                continue
            for i in range(n):
                e[i] = M[b, c, i] - m[i]
            if first:
                for i in range(n):
                    for j in range(n):
                        O[i, j] = w * (P[b, c, i, j] + e[i] * e[j])
                first = False
            else:
                for i in range(n):
                    for j in range(n):
                        O[i, j] = O[i, j] + w * (P[b, c, i, j] + e[i] * e[j])
        _symmetrise(O)
    return mean, cov
