"""Compiled dense linear algebra shared by the kernels: a Cholesky factor and the norm of a forward solve.

Plain IEEE arithmetic (no fastmath), in a fixed order, so that every caller keeps its bits on every CPU:
the record's NEES/NIS quadratic forms (:mod:`momp_opt.mission._record_kernels`) and the grid search's
J2 lower bound (:mod:`momp_opt.solvers._grid_kernels`).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def cholesky_lower(A, L):
    """Write the lower Cholesky factor of A, A = L L^T, into L's lower triangle; False if a pivot is not > 0.

    A : (k, k) symmetric; L : (k, k) buffer (its upper triangle is neither read nor written).
    """
    k = A.shape[0]
    for j in range(k):
        acc = A[j, j]
        for q in range(j):
            acc -= L[j, q] * L[j, q]
        if not acc > 0.0:
            return False
        d = np.sqrt(acc)
        L[j, j] = d
        for i in range(j + 1, k):
            acc = A[i, j]
            for q in range(j):
                acc -= L[i, q] * L[j, q]
            L[i, j] = acc / d
    return True


@njit(cache=True, error_model="numpy")
def forward_norm2(L, b, y, start):
    """``start`` + ||L^-1 b||^2, the squares added one by one in index order (y : (k,) buffer for L^-1 b).

    b^T (L L^T)^-1 b for a Cholesky factor L of :func:`cholesky_lower`; ``start`` lets several
    right-hand sides accumulate into one sum in a single running order.
    """
    s = start
    for i in range(L.shape[0]):
        acc = b[i]
        for q in range(i):
            acc -= L[i, q] * y[q]
        y[i] = acc / L[i, i]
        s += y[i] * y[i]
    return s
