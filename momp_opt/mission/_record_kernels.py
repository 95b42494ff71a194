"""Compiled consistency statistics of the mission records (numba; issue 34's speed target).

:func:`quadratic_forms` is the NEES / NIS quadratic form e^T P^-1 e of every row, by a Cholesky
factorisation in one pass: numpy's stacked LU solve called LAPACK per matrix and allocated its
temporaries per call, at every step of every mission. The two agree to rounding (~1e-13 relative;
``tests/test_truth_kernels.py``), and the values are recorded, never used in a decision.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def quadratic_forms(err, cov):
    """e^T P^-1 e per row by a Cholesky factorisation of P: (B, k), (B, k, k) -> (B,).

    NaN for a row whose P is not positive definite (numpy's LU solve would still answer for an
    indefinite, non-singular P; the engines check definiteness before they read this).
    """
    B, k = err.shape
    out = np.empty(B)
    L = np.empty((k, k))
    y = np.empty(k)
    for b in range(B):
        P = cov[b]
        ok = True
        for j in range(k):
            acc = P[j, j]
            for q in range(j):
                acc -= L[j, q] * L[j, q]
            if not acc > 0.0:
                ok = False
                break
            d = np.sqrt(acc)
            L[j, j] = d
            for i in range(j + 1, k):
                acc = P[i, j]
                for q in range(j):
                    acc -= L[i, q] * L[j, q]
                L[i, j] = acc / d
        if not ok:
            out[b] = np.nan
            continue
        s = 0.0
        for i in range(k):
            acc = err[b, i]
            for q in range(i):
                acc -= L[i, q] * y[q]
            y[i] = acc / L[i, i]
            s += y[i] * y[i]
        out[b] = s
    return out
