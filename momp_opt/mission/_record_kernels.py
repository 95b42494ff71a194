"""Compiled consistency statistics of the mission records (numba; issue 34's speed target).

:func:`quadratic_forms` is the NEES / NIS quadratic form e^T P^-1 e of every row, by a Cholesky
factorisation in one pass: numpy's stacked LU solve called LAPACK per matrix and allocated its
temporaries per call, at every step of every mission. The two agree to rounding (~1e-13 relative;
``tests/test_truth_kernels.py``), and the values are recorded, never used in a decision.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from momp_opt._linalg_kernels import cholesky_lower, forward_norm2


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
        out[b] = forward_norm2(L, err[b], y, 0.0) if cholesky_lower(cov[b], L) else np.nan
    return out
