"""Compiled check of (8)/(41) along a block of constant input, for the long-horizon planner.

:meth:`momp_opt.solvers.long_horizon.LongHorizonPlanner.feasible_blocks` runs at every block of every
route primitive and of every repaired plan: a few dozen calls per re-plan, each on arrays of a few
hundred elements, where numpy's per-operation overhead dominated a re-plan's time. This kernel
performs the same floating-point operations, in the same order, one element at a time, so it
returns the numpy formulation's bits (tested against it).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def feasible_blend(r, v, u, lam, T, K, v_max, a_max, wx, wy, capped, first, v_limit):
    """Per row s: the first blend (1 - lam_l) u_s + lam_l brake_s whose K steps satisfy (8)/(41).

    brake_s = -v_s / |v_s| min(a_max, |v_s| / (K T)) (0 for v_s = 0); step i of the block has velocity
    v_s + i T c and starts at r_s + (i - 1) T v_s + (i - 1)^2 T^2 c / 2. The speed limit of a step is
    v_max, and min(v_max, sqrt(a_max ||start - r_t||)) with ``capped`` (41); with ``first``, the
    first step's limit is ``v_limit`` (the problem's (8)). A step passes when its speed is
    <= limit (1 - 1e-9). Rows with no feasible blend get brake_s.

    Parameters
    ----------
    r, v, u : (S, 2)
    lam : (L,) blend levels in [0, 1], increasing
    T : float, K : int, v_max, a_max : float, wx, wy : float (the waypoint)
    capped, first : bool, v_limit : float

    Returns
    -------
    (S, 2)
    """
    S = r.shape[0]
    L = lam.shape[0]
    out = np.empty((S, 2))
    shrink = 1 - 1e-9
    for s in range(S):
        vx, vy = v[s, 0], v[s, 1]
        speed = math.hypot(vx, vy)
        denom = speed if speed > 0 else 1.0
        mag = min(a_max, speed / (K * T))
        bx = -vx / denom * mag
        by = -vy / denom * mag
        found = False
        for li in range(L):
            lm = lam[li]
            cx = (1.0 - lm) * u[s, 0] + lm * bx
            cy = (1.0 - lm) * u[s, 1] + lm * by
            ok = True
            sx, sy = r[s, 0], r[s, 1]  # where the step starts
            for k in range(K):
                t = (k + 1) * T
                wvx = vx + t * cx
                wvy = vy + t * cy
                limit = v_max
                if capped:
                    gap = math.sqrt(math.hypot(sx - wx, sy - wy) * a_max)
                    limit = min(limit, gap)
                if first and k == 0:
                    limit = v_limit
                if not math.hypot(wvx, wvy) <= limit * shrink:
                    ok = False
                    break
                if capped:
                    sx = r[s, 0] + t * vx + 0.5 * t * t * cx
                    sy = r[s, 1] + t * vy + 0.5 * t * t * cy
            if ok:
                out[s, 0], out[s, 1] = cx, cy
                found = True
                break
        if not found:
            out[s, 0], out[s, 1] = bx, by
    return out
