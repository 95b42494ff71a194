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

#: Candidates evaluated together (the innermost loops run over them, so they vectorise).
BLOCK = 32


@njit(cache=True, error_model="numpy")  # numpy's division semantics (x / 0 is inf, not an exception)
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
        among ``candidates``) or w1 J1(c) + ``w2_lower`` <= ``upper``
        (:meth:`momp_opt.solvers.grid.GridPlanner._pruning_bounds`).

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
    # One block of candidates: their inputs, then per emitter i the line of sight u_i, Q_rr u_i,
    # the lower triangle of S, its Cholesky factor L, the columns of Sigma_r H^T and Y = L^-1 (...).
    px, py, bj1 = np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK)
    bqxx, bqxy, bqyy = np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK)
    ux, uy = np.empty((p, BLOCK)), np.empty((p, BLOCK))
    qux, quy = np.empty((p, BLOCK)), np.empty((p, BLOCK))
    cx, cy = np.empty((p, BLOCK)), np.empty((p, BLOCK))
    yx, yy = np.empty((p, BLOCK)), np.empty((p, BLOCK))
    S, L = np.empty((p, p, BLOCK)), np.empty((p, p, BLOCK))
    inv, gxx, gyy = np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK)
    for r in range(R):
        g = G[r]
        v = V[r]
        nc = 0
        for c in range(C):
            if prune[r]:
                take = c == least_j1[r] or (candidates[r, c] and not w1[r] * j1[r, c] + w2_lower[r] > upper[r])
            else:
                take = candidates[r, c]
            if take:
                idx[nc] = c
                nc += 1
        has_nan = False
        for start in range(0, nc, BLOCK):
            nb = min(BLOCK, nc - start)
            for t in range(nb):
                c = idx[start + t]
                px[t], py[t], bj1[t] = rx[r, c], ry[r, c], j1[r, c]
                bqxx[t], bqxy[t], bqyy[t] = qxx[c], qxy[c], qyy[c]
            for i in range(p):
                sxi, syi = sx[r, i], sy[r, i]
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
                val = w1[r] * bj1[t] + w2[r] * ((P0xx[r] + bqxx[t] - gxx[t]) + (P0yy[r] + bqyy[t] - gyy[t]))
                if val != val:
                    has_nan = True
                if (start == 0 and t == 0) or has_nan or val < cost[r]:
                    best[r] = idx[start + t]
                    cost[r] = val
    return best, cost
