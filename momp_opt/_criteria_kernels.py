"""Compiled per-mixture sums of the mixture criteria (numba): one mixture per row, padding ignored.

:func:`momp_opt.criteria.mixture_indicator_condition` is asked at every step of every mission.
Its sums over components run here one component after another, skipping absent (weight-0)
slots, so a mixture's value does not depend on how many padding slots its row carries: the
lockstep engine evaluates all its missions in one call on their padded component slots and gets
the bits the one-mission loop gets from the live components alone.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def mixture_indicator_rows(W, lam, d2, kappa, eta):
    """s = eta_alpha kappa lambda_eff - d^2 of :func:`momp_opt.criteria.mixture_indicator_condition`, per row.

    Parameters
    ----------
    W : (R, C) raw component weights; slots with W <= 0 are absent
    lam : (R, C) lambda_max of each component's position covariance (read where W > 0)
    d2, kappa, eta : float
        d^2, the stop inflation and eta_alpha = F^-1(1 - alpha; 2, 0).

    Returns
    -------
    (R,) values; a row with one present component gets (48) itself, eta kappa lambda_max - d^2,
    and a row with none NaN.
    """
    R, C = W.shape
    out = np.empty(R)
    for r in range(R):
        total = 0.0
        count = 0
        only = 0
        top = -np.inf
        for c in range(C):
            if W[r, c] > 0.0:
                total += W[r, c]
                count += 1
                only = c
                top = max(top, -d2 / (2.0 * kappa * lam[r, c]))
        if count == 0:
            out[r] = np.nan
            continue
        if count == 1:
            out[r] = eta * kappa * lam[r, only] - d2
            continue
        if not math.isfinite(top):
            top = 0.0
        acc = 0.0
        harmonic = 0.0
        for c in range(C):
            if W[r, c] > 0.0:
                w = W[r, c] / total
                acc += w * math.exp(-d2 / (2.0 * kappa * lam[r, c]) - top)
                harmonic += w / lam[r, c]
        L = -(math.log(acc) + top)
        k_lam_eff = d2 / (2.0 * L) if L > 0.0 else kappa / harmonic
        out[r] = eta * k_lam_eff - d2
    return out
