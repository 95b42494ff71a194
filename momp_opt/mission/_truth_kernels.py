"""Compiled truth step of stacked missions (numba; issue 34's speed target).

:meth:`momp_opt.mission.truth.TruthSimulator.step_stacked` was two dozen numpy passes over (B,)
columns per step, each a fresh temporary; here each mission's state is finished in one pass.

Exactness. :func:`truth_step_rows` performs the numpy formula's floating-point operations in its
order (elementwise products and sums only), so it gives the same bits
(``tests/test_truth_kernels.py``); each row is computed on its own, so a mission's truth does not
depend on its batch.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _add_clock_noise(x, s, L, e0, e1):
    """x[s:s+2] += L [e0; e1], as :func:`momp_opt.mission.truth._add_clock_noise` computes each entry."""
    x[s] = x[s] + (L[0, 0] * e0 + L[0, 1] * e1)
    x[s + 1] = x[s + 1] + (L[1, 0] * e0 + L[1, 1] * e1)


@njit(cache=True)
def truth_step_rows(X, anchor, xi, a, cos_t, sin_t, T, sq_a, sq_t, L_M, L_r, L_a, L_s, t_rows, t_cols, t_vals,
                    uav_dim, sop_dim):
    """One interval T of the true UAV (1)-(6), SOP clocks (10) and anchor clock (11) for B missions.

    Parameters
    ----------
    X : (B, n) true joint states; anchor : (B, 4) true anchor states
    xi : (B, 6 + 2 (m + 1)) standard normal process-noise draws of this step
    a, cos_t, sin_t : (B,) commanded acceleration and cos/sin of the heading
    T, sq_a, sq_t : interval, sqrt(q_a), sqrt(q_theta)
    L_M : (2, 2) Cholesky factor of the (position, velocity) kernel M of (4)
    L_r, L_a : (2, 2) and L_s : (m, 2, 2) factors of the receiver's, anchor's and SOPs' clock noise
    t_rows, t_cols, t_vals : F = I + N of (13) (:func:`momp_opt.models.transition_pairs`)
    uav_dim, sop_dim : the state layout

    Returns
    -------
    x, an : (B, n), (B, 4) new arrays, the states one interval later
    """
    B, n = X.shape
    x = np.empty_like(X)
    an = np.empty_like(anchor)
    half = 0.5 * T * T
    for b in range(B):
        ab, cb, sb = a[b], cos_t[b], sin_t[b]
        # D(u) of (6) scaled by diag(sqrt q_a, sqrt q_theta): the rows of A, then A xi per block j.
        A00 = cb * sq_a
        A01 = -ab * sb * sq_t
        A10 = sb * sq_a
        A11 = ab * cb * sq_t
        AX00 = A00 * xi[b, 0] + A01 * xi[b, 1]
        AX01 = A00 * xi[b, 2] + A01 * xi[b, 3]
        AX10 = A10 * xi[b, 0] + A11 * xi[b, 1]
        AX11 = A10 * xi[b, 2] + A11 * xi[b, 3]
        ax = ab * cb
        ay = ab * sb
        xb = x[b]
        Xb = X[b]
        for i in range(n):
            xb[i] = Xb[i]
        for k in range(t_rows.shape[0]):
            xb[t_rows[k]] = Xb[t_rows[k]] + t_vals[k] * Xb[t_cols[k]]
        xb[0] = xb[0] + half * ax
        xb[1] = xb[1] + half * ay
        xb[2] = xb[2] + T * ax
        xb[3] = xb[3] + T * ay
        # w_pv block i = sum_j L_M[i, j] (A xi)_j: entry 2 i + r gets AX[r][0] L[i, 0] + AX[r][1] L[i, 1].
        xb[0] = xb[0] + (AX00 * L_M[0, 0] + AX01 * L_M[0, 1])
        xb[1] = xb[1] + (AX10 * L_M[0, 0] + AX11 * L_M[0, 1])
        xb[2] = xb[2] + (AX00 * L_M[1, 0] + AX01 * L_M[1, 1])
        xb[3] = xb[3] + (AX10 * L_M[1, 0] + AX11 * L_M[1, 1])
        _add_clock_noise(xb, 4, L_r, xi[b, 4], xi[b, 5])
        for j in range(L_s.shape[0]):
            _add_clock_noise(xb, uav_dim + sop_dim * j + 2, L_s[j], xi[b, 8 + 2 * j], xi[b, 9 + 2 * j])
        for i in range(4):
            an[b, i] = anchor[b, i]
        an[b, 2] = an[b, 2] + T * an[b, 3]
        _add_clock_noise(an[b], 2, L_a, xi[b, 6], xi[b, 7])
    return x, an

