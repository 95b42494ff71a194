"""Compiled J2 minimisation of the greedy grid search (40) (numba; issue 11's speed target).

:meth:`momp_opt.solvers.grid.GridPlanner.plan_stacked` spends most of a mission step evaluating
J2 = tr Sigma_r(k+1|k+1) of (39) for the grid's candidates (1,369 on the paper's grid). The numpy
kernel :func:`momp_opt.belief.posterior_position_terms_stacked` runs about two hundred elementwise
passes over a (rows, candidates) block, each through memory. Here each candidate is finished in
the cache, a block of candidates at a time (the innermost loops run over the block, so they
vectorise), and the first least-cost candidate is kept on the fly.

Exactness. :func:`j2_argmin_rows` performs :func:`~momp_opt.belief.posterior_position_terms_stacked`'s
floating-point operations (and :func:`~momp_opt.belief._gain_terms_lists`'s) in the same order for
each candidate, so every cost has the numpy kernel's bits, and the choice is ``np.argmin``'s (the
first least cost; the first NaN if any cost is NaN). ``tests/test_grid_kernel.py`` checks both.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from momp_opt._linalg_kernels import cholesky_lower, forward_norm2

#: Candidates evaluated together (the innermost loops run over them, so they vectorise).
BLOCK = 32


@njit(cache=True, error_model="numpy")  # numpy's division semantics (x / 0 is inf, not an exception)
def _argmin_of(idx, nc, g, v, P0xx, P0yy, sx, sy, Rd, rx, ry, j1, qxx, qxy, qyy, w1, w2,
               px, py, bj1, bqxx, bqxy, bqyy, ux, uy, qux, quy, cx, cy, yx, yy, S, L, inv, gxx, gyy):
    """First least w1 J1 + w2 J2 over the candidates ``idx[:nc]`` of one belief (in their order).

    ``g`` (3p, 3p), ``v`` (3p, 2): the belief's :func:`momp_opt.belief.relative_blocks_stacked`;
    ``sx``, ``sy`` (p,) its emitters; ``rx``, ``ry``, ``j1`` (C,) every candidate's predicted
    position and J1; the remaining arrays are work buffers of :data:`BLOCK` columns. Returns the
    grid index chosen (``np.argmin``'s choice over ``idx[:nc]``: the first NaN if any cost is NaN,
    else the first least cost) and its cost.
    """
    p = sx.shape[0]
    best = 0
    cost = np.inf
    has_nan = False
    for start in range(0, nc, BLOCK):
        nb = min(BLOCK, nc - start)
        for t in range(nb):
            c = idx[start + t]
            px[t], py[t], bj1[t] = rx[c], ry[c], j1[c]
            bqxx[t], bqxy[t], bqyy[t] = qxx[c], qxy[c], qyy[c]
        for i in range(p):
            sxi, syi = sx[i], sy[i]
            for t in range(nb):
                dx = px[t] - sxi
                dy = py[t] - syi
                rng = 1.0 / np.sqrt(dx * dx + dy * dy)
                dx = dx * rng
                dy = dy * rng
                ux[i, t] = dx
                uy[i, t] = dy
                qux[i, t] = bqxx[t] * dx + bqxy[t] * dy
                quy[i, t] = bqxy[t] * dx + bqyy[t] * dy
        # S_ij = [u_i; 1]^T G_ij [u_j; 1] + u_i^T Q_rr u_j (+ R_ii): w_b = sum_a [u_i; 1]_a G[(i, a), (j, b)].
        for i in range(p):
            a = 3 * i
            for j in range(i + 1):
                b = 3 * j
                g00, g10, g20 = g[a, b], g[a + 1, b], g[a + 2, b]
                g01, g11, g21 = g[a, b + 1], g[a + 1, b + 1], g[a + 2, b + 1]
                g02, g12, g22 = g[a, b + 2], g[a + 1, b + 2], g[a + 2, b + 2]
                for t in range(nb):
                    u = ux[i, t]
                    w = uy[i, t]
                    w0 = g00 * u + g10 * w + g20 + qux[i, t]
                    w1_ = g01 * u + g11 * w + g21 + quy[i, t]
                    w2_ = g02 * u + g12 * w + g22
                    S[i, j, t] = w0 * ux[j, t] + w1_ * uy[j, t] + w2_
                if i == j:
                    for t in range(nb):
                        S[i, i, t] = S[i, i, t] + Rd[i]
        for i in range(p):
            a = 3 * i
            v00, v10, v20 = v[a, 0], v[a + 1, 0], v[a + 2, 0]
            v01, v11, v21 = v[a, 1], v[a + 1, 1], v[a + 2, 1]
            for t in range(nb):
                cx[i, t] = v00 * ux[i, t] + v10 * uy[i, t] + v20 + qux[i, t]
                cy[i, t] = v01 * ux[i, t] + v11 * uy[i, t] + v21 + quy[i, t]
        # Cholesky S = L L^T and forward substitution Y = L^-1 [cx cy], column by column.
        for j in range(p):
            for t in range(nb):
                inv[t] = S[j, j, t]
            for k in range(j):
                for t in range(nb):
                    inv[t] = inv[t] - L[j, k, t] * L[j, k, t]
            for t in range(nb):
                inv[t] = 1.0 / np.sqrt(inv[t])
            for i in range(j + 1, p):
                for t in range(nb):
                    L[i, j, t] = S[i, j, t]
                for k in range(j):
                    for t in range(nb):
                        L[i, j, t] = L[i, j, t] - L[i, k, t] * L[j, k, t]
                for t in range(nb):
                    L[i, j, t] = L[i, j, t] * inv[t]
            for t in range(nb):
                yx[j, t] = cx[j, t]
                yy[j, t] = cy[j, t]
            for k in range(j):
                for t in range(nb):
                    yx[j, t] = yx[j, t] - L[j, k, t] * yx[k, t]
                    yy[j, t] = yy[j, t] - L[j, k, t] * yy[k, t]
            for t in range(nb):
                yx[j, t] = yx[j, t] * inv[t]
                yy[j, t] = yy[j, t] * inv[t]
        for t in range(nb):
            gxx[t] = yx[0, t] * yx[0, t]
            gyy[t] = yy[0, t] * yy[0, t]
        for k in range(1, p):
            for t in range(nb):
                gxx[t] = gxx[t] + yx[k, t] * yx[k, t]
                gyy[t] = gyy[t] + yy[k, t] * yy[k, t]
        # np.argmin's choice: the first NaN if there is one, else the first least cost.
        for t in range(nb):
            if has_nan:
                break
            val = w1 * bj1[t] + w2 * ((P0xx + bqxx[t] - gxx[t]) + (P0yy + bqyy[t] - gyy[t]))
            if val != val:
                has_nan = True
            if (start == 0 and t == 0) or has_nan or val < cost:
                best = idx[start + t]
                cost = val
    return best, cost


@njit(cache=True)
def _buffers(p):
    """The work buffers of :func:`_argmin_of` for p emitters."""
    return (np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK),
            np.empty((p, BLOCK)), np.empty((p, BLOCK)), np.empty((p, BLOCK)), np.empty((p, BLOCK)),
            np.empty((p, BLOCK)), np.empty((p, BLOCK)), np.empty((p, BLOCK)), np.empty((p, BLOCK)),
            np.empty((p, p, BLOCK)), np.empty((p, p, BLOCK)), np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK))


@njit(cache=True, error_model="numpy")
def j2_argmin_rows(candidates, G, V, P0xx, P0yy, sx, sy, Rd, rx, ry, j1, qxx, qxy, qyy, w1, w2,
                   prune, w2_lower, upper, least_j1):
    """First least w1 J1 + w2 J2 over each row's candidates, J2 = tr Sigma_r(k+1|k+1) of (39).

    Parameters
    ----------
    candidates : (R, C) bool
        The candidates to evaluate per row (at least one per row).
    G : (R, 3p, 3p), V : (R, 3p, 2)
        :func:`momp_opt.belief.relative_blocks_stacked` of each row's P0 = F Sigma F^T + Q_fixed.
    P0xx, P0yy : (R,)
        P0's position variances.
    sx, sy : (R, p)
        Emitter positions, anchor first (:func:`momp_opt.models.sop_positions_stacked`).
    Rd : (p,)
        Measurement noise variances.
    rx, ry, j1 : (R, C)
        Predicted UAV positions (3) of every candidate and their J1.
    qxx, qxy, qyy : (C,)
        The position block of Q_pv(u) (4) per candidate.
    w1, w2 : (R,)
        Cost weights of (39).
    prune : (R,) bool, w2_lower, upper : (R,), least_j1 : (R,) int64
        Where ``prune``, candidate c is evaluated only if it is ``least_j1`` (whether or not it is
        among ``candidates``) or w1 J1(c) + ``w2_lower`` <= ``upper``.

    Returns
    -------
    best : (R,) int64
        Grid index of the chosen candidate.
    cost : (R,)
        Its cost.
    """
    R, C = candidates.shape
    p = sx.shape[1]
    best = np.zeros(R, dtype=np.int64)
    cost = np.full(R, np.inf)
    idx = np.empty(C, dtype=np.int64)
    buf = _buffers(p)
    for r in range(R):
        nc = 0
        for c in range(C):
            if prune[r]:
                take = c == least_j1[r] or (candidates[r, c] and not w1[r] * j1[r, c] + w2_lower[r] > upper[r])
            else:
                take = candidates[r, c]
            if take:
                idx[nc] = c
                nc += 1
        best[r], cost[r] = _argmin_of(idx, nc, G[r], V[r], P0xx[r], P0yy[r], sx[r], sy[r], Rd, rx[r], ry[r], j1[r],
                                      qxx, qxy, qyy, w1[r], w2[r], *buf)
    return best, cost


@njit(cache=True)
def _predicted_cov(P, t_rows, t_cols, t_vals, Q_fixed, P0):
    """P0 = F P F^T + Q_fixed into P0, the operations of ``transition_cov_stacked(model, P) + Q_fixed``."""
    n = P.shape[0]
    for i in range(n):
        for j in range(n):
            P0[i, j] = P[i, j]
    for k in range(t_rows.shape[0]):  # rows: A[r] = P[r] + v P[c] (no pair's row is another's column)
        r, c, val = t_rows[k], t_cols[k], t_vals[k]
        for j in range(n):
            P0[r, j] = P[r, j] + val * P[c, j]
    for k in range(t_rows.shape[0]):  # columns: out[:, r] = A[:, r] + v A[:, c]
        r, c, val = t_rows[k], t_cols[k], t_vals[k]
        for i in range(n):
            P0[i, r] = P0[i, r] + val * P0[i, c]
    for i in range(n):
        for j in range(n):
            P0[i, j] = P0[i, j] + Q_fixed[i, j]


@njit(cache=True)
def _relative_blocks(P0, p, uav_dim, sop_dim, G, V):
    """G = W^T P0 W and V = W^T P0[:, r] into G (3p, 3p), V (3p, 2): :func:`momp_opt.belief.relative_blocks_stacked`.

    Basis row a = 3 i + q is coordinate ``base`` = (0, 1, 4)[q] of the UAV minus coordinate q of
    emitter i (nothing for the anchor, i = 0): TP[a, :] = P0[base, :] - P0[sub, :], then
    G[a, b] = TP[a, base_b] - TP[a, sub_b], with the padded zero row and column for the anchor.
    """
    n = P0.shape[0]
    q = 3 * p
    base = np.empty(q, dtype=np.int64)
    sub = np.empty(q, dtype=np.int64)
    for i in range(p):
        for k in range(3):
            base[3 * i + k] = (0, 1, 4)[k]
            sub[3 * i + k] = n if i == 0 else uav_dim + sop_dim * (i - 1) + k
    TP = np.empty((q, n + 1))
    for a in range(q):
        for col in range(n + 1):
            x = P0[base[a], col] if col < n else 0.0
            y = 0.0 if sub[a] == n or col == n else P0[sub[a], col]
            TP[a, col] = x - y
    for a in range(q):
        for b in range(q):
            G[a, b] = TP[a, base[b]] - TP[a, sub[b]]
        V[a, 0] = TP[a, 0]
        V[a, 1] = TP[a, 1]


@njit(cache=True, error_model="numpy")
def _j2_lower_bound(P0, mean, anchor, T, Rd, max_offset, balance, uav_dim, sop_dim):
    """A lower bound on J2 over every candidate: :func:`momp_opt.belief.j2_lower_bound_stacked` of one row.

    The same bound (the posterior of P0 under the ranges at the coasting prediction with
    variances R_j / (1 + e_j) and direct relative-position measurements with variances
    R_j / ((1 + 1/e_j) delta_j^2)), computed by one Cholesky factorisation of its 3p x 3p innovation
    covariance; the margin 1e-6 |tr P0_r| covers the rounding of either computation. NaN where the
    factorisation fails (then nothing is pruned).
    """
    n = P0.shape[0]
    p = Rd.shape[0]
    q = 3 * p
    x0 = mean[0] + T * mean[2]
    y0 = mean[1] + T * mean[3]
    # H (q, n) and the variances of its rows.
    H = np.zeros((q, n))
    var = np.empty(q)
    for j in range(p):
        sxj = anchor[0] if j == 0 else mean[uav_dim + sop_dim * (j - 1)]
        syj = anchor[1] if j == 0 else mean[uav_dim + sop_dim * (j - 1) + 1]
        dx = x0 - sxj
        dy = y0 - syj
        rng = np.sqrt(dx * dx + dy * dy)
        ux, uy = dx / rng, dy / rng
        delta = 2.0 * max_offset / rng
        e = balance * delta
        H[j, 0], H[j, 1], H[j, 4] = ux, uy, 1.0
        if j > 0:
            s = uav_dim + sop_dim * (j - 1)
            H[j, s], H[j, s + 1], H[j, s + 2] = -ux, -uy, -1.0
        var[j] = Rd[j] / (1.0 + e)
        for a in range(2):
            row = p + 2 * j + a
            H[row, a] = 1.0
            if j > 0:
                H[row, uav_dim + sop_dim * (j - 1) + a] = -1.0
            var[row] = Rd[j] / ((1.0 + 1.0 / e) * delta * delta)
    PHt = np.zeros((n, q))
    for k in range(q):
        for c in range(n):
            h = H[k, c]
            if h != 0.0:
                for i in range(n):
                    PHt[i, k] += P0[i, c] * h
    S = np.zeros((q, q))
    for k in range(q):
        for c in range(n):
            h = H[k, c]
            if h != 0.0:
                for j in range(q):
                    S[k, j] += h * PHt[c, j]
        S[k, k] += var[k]
    # Cholesky S = L L^T, then the gain tr(C S^-1 C^T) = ||L^-1 C^T||^2 with C = PHt[0:2].
    Lc = np.zeros((q, q))
    if not cholesky_lower(S, Lc):
        return np.nan
    y = np.empty(q)
    gain = forward_norm2(Lc, PHt[1], y, forward_norm2(Lc, PHt[0], y, 0.0))
    tr0 = P0[0, 0] + P0[1, 1]
    return tr0 - gain - 1e-6 * abs(tr0)


@njit(cache=True, error_model="numpy")
def _first_min(vals):
    """``np.argmin(vals)``: the first NaN if there is one, else the first least value."""
    best = 0
    for c in range(vals.shape[0]):
        x = vals[c]
        if x != x:
            return c
        if x < vals[best]:
            best = c
    return best


@njit(cache=True, error_model="numpy")
def plan_rows(mean, cov, anchor, w1, w2, v_limit, a, half_gx, half_gy, T_gx, T_gy, qxx, qxy, qyy, T, a_max,
              T_amax, wx, wy, Rd, t_rows, t_cols, t_vals, Q_fixed, uav_dim, sop_dim, max_offset, balance, prune):
    """The grid search (40) of B stacked problems: (8), J1, the pruning bounds and J2, one row at a time.

    Row r is :meth:`momp_opt.solvers.grid.GridPlanner.plan_stacked`'s problem r: the mask of (8)
    (``satisfies_constraints``' operations; all candidates where the speed is clearly inside the
    limit), J1 of (39) at r_hat(k+1|k) = (r + T v) + T^2/2 g_r(u), and

    - where w2 = 0: ``np.argmin`` of w1 J1 over the feasible candidates (the first feasible one if
      every feasible cost is infinite);
    - where w2 != 0: the first least w1 J1 + w2 J2 over the feasible candidates (:func:`_argmin_of`,
      the bits of :func:`momp_opt.belief.posterior_position_terms_stacked`). Where ``prune`` and
      w1 > 0, w2 > 0 (both finite), a candidate c is skipped when w1 J1(c) + w2 L > U, with L
      :func:`_j2_lower_bound` and U the cost of the candidate of least w1 J1 (evaluated first by
      the same kernel, so U is a cost the search computes): such a candidate costs more than U,
      so skipping it never changes the choice, only the work.

    Parameters
    ----------
    mean (B, n), cov (B, n, n), anchor (B, 4)
        x(k|k), Sigma(k|k) and the anchor states at k+1.
    w1, w2, v_limit : (B,)
    a, half_gx, half_gy, T_gx, T_gy, qxx, qxy, qyy : (C,)
        Per candidate: |u|, T^2/2 g_r(u), T g_r(u) and the position block of Q_pv(u) (4).
    T, a_max, T_amax, wx, wy : floats
        Interval, acceleration bound, max ||T g_r(u)||, waypoint.
    Rd : (p,) measurement variances; t_rows, t_cols, t_vals, Q_fixed: F = I + N and Q_fixed of (13).
    uav_dim, sop_dim, max_offset, balance, prune
        State layout, max ||T^2/2 g_r(u)||, :data:`momp_opt.belief.BOUND_BALANCE`, whether to prune.

    Returns
    -------
    best : (B,) int64 grid index (0 where nothing is feasible)
    cost : (B,) its cost (NaN where nothing is feasible)
    any_feasible : (B,) bool
    evaluated : (B,) int64, the candidates whose J2 was evaluated (0 where w2 = 0)
    """
    B, n = mean.shape
    C = a.shape[0]
    p = Rd.shape[0]
    best = np.zeros(B, dtype=np.int64)
    cost = np.full(B, np.nan)
    any_feasible = np.zeros(B, dtype=np.bool_)
    evaluated = np.zeros(B, dtype=np.int64)
    feasible = np.empty(C, dtype=np.bool_)
    rx, ry, j1, vals = np.empty(C), np.empty(C), np.empty(C), np.empty(C)
    idx = np.empty(C, dtype=np.int64)
    P0 = np.empty((n, n))
    G, V = np.empty((3 * p, 3 * p)), np.empty((3 * p, 2))
    sx, sy = np.empty(p), np.empty(p)
    one = np.empty(1, dtype=np.int64)
    buf = _buffers(p)
    for r in range(B):
        vx, vy, lim = mean[r, 2], mean[r, 3], v_limit[r]
        inside = (np.sqrt(vx * vx + vy * vy) + T_amax) * (1.0 + 1e-9) < lim
        r0x = mean[r, 0] + T * mean[r, 2]
        r0y = mean[r, 1] + T * mean[r, 3]
        # Separate passes without branches, so that each vectorises.
        for c in range(C):
            rx[c] = r0x + half_gx[c]
            ry[c] = r0y + half_gy[c]
        for c in range(C):
            ex = rx[c] - wx
            ey = ry[c] - wy
            j1[c] = ex * ex + ey * ey
        if inside:
            feasible[:] = True
        else:
            for c in range(C):
                sx_ = vx + T_gx[c]
                sy_ = vy + T_gy[c]
                feasible[c] = (a[c] >= 0.0) & (a[c] <= a_max) & (np.sqrt(sx_ * sx_ + sy_ * sy_) <= lim)
        w1r = w1[r]
        for c in range(C):
            vals[c] = w1r * j1[c] if feasible[c] else np.inf
        nf = 0
        first = -1
        for c in range(C):
            if feasible[c]:
                first = c
                break
        if first >= 0:
            nf = 1
        if nf == 0:
            continue
        any_feasible[r] = True
        if w2[r] == 0.0:
            pick = _first_min(vals)
            if not feasible[pick]:  # every feasible cost infinite: the first feasible candidate
                pick = first
            best[r], cost[r] = pick, vals[pick]
            continue
        _predicted_cov(cov[r], t_rows, t_cols, t_vals, Q_fixed, P0)
        _relative_blocks(P0, p, uav_dim, sop_dim, G, V)
        sx[0], sy[0] = anchor[r, 0], anchor[r, 1]
        for i in range(1, p):
            sx[i] = mean[r, uav_dim + sop_dim * (i - 1)]
            sy[i] = mean[r, uav_dim + sop_dim * (i - 1) + 1]
        usable = False
        c1, w2_lower, upper = 0, 0.0, 0.0
        if prune and w1[r] > 0.0 and w2[r] > 0.0 and np.isfinite(w1[r]) and np.isfinite(w2[r]):
            c1 = _first_min(vals)
            lb = _j2_lower_bound(P0, mean[r], anchor[r], T, Rd, max_offset, balance, uav_dim, sop_dim)
            one[0] = c1
            _, upper = _argmin_of(one, 1, G, V, P0[0, 0], P0[1, 1], sx, sy, Rd, rx, ry, j1, qxx, qxy, qyy,
                                  w1[r], w2[r], *buf)
            w2_lower = w2[r] * lb
            usable = np.isfinite(lb) and np.isfinite(upper)
        nc = 0
        for c in range(C):
            if usable:
                take = c == c1 or (feasible[c] and not w1[r] * j1[c] + w2_lower > upper)
            else:
                take = feasible[c]
            if take:
                idx[nc] = c
                nc += 1
        best[r], cost[r] = _argmin_of(idx, nc, G, V, P0[0, 0], P0[1, 1], sx, sy, Rd, rx, ry, j1, qxx, qxy, qyy,
                                      w1[r], w2[r], *buf)
        evaluated[r] = nc
    return best, cost, any_feasible, evaluated
