"""Compiled J2 minimisation of the greedy grid search (40) (numba; issue 11's speed target).

:meth:`momp_opt.solvers.grid.GridPlanner.plan_stacked` spends most of a mission step evaluating
J2 = tr Sigma_r(k+1|k+1) of (39) for the grid's candidates (1,369 on the paper's grid). The numpy
kernel :func:`momp_opt.belief.posterior_position_terms_stacked` runs about two hundred elementwise
passes over a (rows, candidates) block, each through memory. Here each candidate is finished in
registers, one after another, and the first least-cost candidate is kept on the fly.

Exactness. :func:`j2_argmin_rows` performs :func:`~momp_opt.belief.posterior_position_terms_stacked`'s
floating-point operations (and :func:`~momp_opt.belief._gain_terms_lists`'s) in the same order for
each candidate, so every cost has the numpy kernel's bits, and the choice is ``np.argmin``'s (the
first least cost; the first NaN if any cost is NaN). ``tests/test_grid_kernel.py`` checks both.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Emitters (anchor + SOPs) the kernel's fixed-size scratch arrays hold.
MAX_EMITTERS = 16


@njit(cache=True)
def j2_argmin_rows(candidates, G, V, P0xx, P0yy, sx, sy, Rd, rx, ry, j1, qxx, qxy, qyy, w1, w2):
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
    ux = np.empty(p)
    uy = np.empty(p)
    qux = np.empty(p)
    quy = np.empty(p)
    cx = np.empty(p)
    cy = np.empty(p)
    S = np.empty((p, p))
    L = np.empty((p, p))
    yx = np.empty(p)
    yy = np.empty(p)
    for r in range(R):
        g = G[r]
        v_ = V[r]
        found = False
        nan_found = False
        for c in range(C):
            if not candidates[r, c]:
                continue
            px = rx[r, c]
            py = ry[r, c]
            a_xx, a_xy, a_yy = qxx[c], qxy[c], qyy[c]
            for i in range(p):
                dx = px - sx[r, i]
                dy = py - sy[r, i]
                rng = dx * dx + dy * dy
                rng = 1.0 / math.sqrt(rng)
                dx = dx * rng
                dy = dy * rng
                ux[i] = dx
                uy[i] = dy
                qux[i] = a_xx * dx + a_xy * dy
                quy[i] = a_xy * dx + a_yy * dy
            for i in range(p):
                a0 = 3 * i
                u = ux[i]
                w = uy[i]
                for j in range(i + 1):
                    b = 3 * j
                    w0 = g[a0, b] * u + g[a0 + 1, b] * w + g[a0 + 2, b]
                    w1_ = g[a0, b + 1] * u + g[a0 + 1, b + 1] * w + g[a0 + 2, b + 1]
                    w2_ = g[a0, b + 2] * u + g[a0 + 1, b + 2] * w + g[a0 + 2, b + 2]
                    w0 = w0 + qux[i]
                    w1_ = w1_ + quy[i]
                    s = w0 * ux[j] + w1_ * uy[j] + w2_
                    if i == j:
                        s = s + Rd[i]
                    S[i, j] = s
            for i in range(p):
                a0 = 3 * i
                cx[i] = v_[a0, 0] * ux[i] + v_[a0 + 1, 0] * uy[i] + v_[a0 + 2, 0] + qux[i]
                cy[i] = v_[a0, 1] * ux[i] + v_[a0 + 1, 1] * uy[i] + v_[a0 + 2, 1] + quy[i]
            # Cholesky S = L L^T and forward substitution, as belief._gain_terms_lists.
            for j in range(p):
                d = S[j, j]
                for k in range(j):
                    d = d - L[j, k] * L[j, k]
                inv = 1.0 / math.sqrt(d) if d >= 0.0 else math.nan
                for i in range(j + 1, p):
                    acc = S[i, j]
                    for k in range(j):
                        acc = acc - L[i, k] * L[j, k]
                    L[i, j] = acc * inv
                tx = cx[j]
                ty = cy[j]
                for k in range(j):
                    tx = tx - L[j, k] * yx[k]
                    ty = ty - L[j, k] * yy[k]
                yx[j] = tx * inv
                yy[j] = ty * inv
            gxx = yx[0] * yx[0]
            gyy = yy[0] * yy[0]
            for k in range(1, p):
                gxx = gxx + yx[k] * yx[k]
                gyy = gyy + yy[k] * yy[k]
            xx = P0xx[r] + a_xx - gxx
            yv = P0yy[r] + a_yy - gyy
            val = w1[r] * j1[r, c] + w2[r] * (xx + yv)
            if not found:
                found = True
                best[r] = c
                cost[r] = val
                if val != val:
                    nan_found = True
            elif not nan_found and (val < cost[r] or val != val):
                best[r] = c
                cost[r] = val
                if val != val:
                    nan_found = True
    return best, cost
