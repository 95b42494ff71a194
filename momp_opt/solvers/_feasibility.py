"""Compiled check of (8)/(41) along a block of constant input, and the tracking law, for the long-horizon planner.

:meth:`momp_opt.solvers.long_horizon.LongHorizonPlanner.feasible_blocks` runs at every block of every
route primitive and of every repaired plan: a few dozen calls per re-plan, each on arrays of a few
hundred elements, where numpy's per-operation overhead dominated a re-plan's time. This kernel
performs the same floating-point operations, in the same order, one element at a time, so it
returns the numpy formulation's bits (tested against it). :func:`track_routes` is the route
primitives' tracking law (:meth:`~momp_opt.solvers.long_horizon.LongHorizonPlanner.track`) the same way.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _blend_row(rx, ry, vx, vy, ux, uy, lam, T, K, v_max, a_max, wx, wy, capped, first, v_limit):
    """:func:`feasible_blend` of one row: the kept input (cx, cy)."""
    speed = math.hypot(vx, vy)
    denom = speed if speed > 0 else 1.0
    mag = min(a_max, speed / (K * T))
    bx = -vx / denom * mag
    by = -vy / denom * mag
    shrink = 1 - 1e-9
    for li in range(lam.shape[0]):
        lm = lam[li]
        cx = (1.0 - lm) * ux + lm * bx
        cy = (1.0 - lm) * uy + lm * by
        ok = True
        sx, sy = rx, ry  # where the step starts
        for k in range(K):
            t = (k + 1) * T
            limit = v_max
            if capped:
                limit = min(limit, math.sqrt(math.hypot(sx - wx, sy - wy) * a_max))
            if first and k == 0:
                limit = v_limit
            if not math.hypot(vx + t * cx, vy + t * cy) <= limit * shrink:
                ok = False
                break
            if capped:
                sx = rx + t * vx + 0.5 * t * t * cx
                sy = ry + t * vy + 0.5 * t * t * cy
        if ok:
            return cx, cy
    return bx, by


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
    out = np.empty((S, 2))
    for s in range(S):
        out[s, 0], out[s, 1] = _blend_row(r[s, 0], r[s, 1], v[s, 0], v[s, 1], u[s, 0], u[s, 1], lam, T, K, v_max,
                                          a_max, wx, wy, capped, first, v_limit)
    return out


@njit(cache=True)
def track_routes(r0, v0, first_leg, loiter, blocks, tau, rho, via_offset, lam, T, K, v_max, a_max, wx, wy,
                 capped, v_limit):
    """Block inputs (S, blocks, 2) of the tracking law of :meth:`LongHorizonPlanner.track`, route by route.

    Route s flies to ``first_leg[s]``, then (within ``via_offset`` of it) to the waypoint (wx, wy) at
    the speed min(v_max, 0.7 sqrt(a_max dist), dist / tau); a ``loiter`` route circles the waypoint at
    radius ``rho`` once within 2 rho of it. Each block's input is capped at a_max and kept in (8)/(41)
    by :func:`feasible_blend` (``first`` at block 0). The operations of the numpy formulation, in order.
    """
    S = first_leg.shape[0]
    U = np.empty((S, blocks, 2))
    orbit = math.sqrt(a_max * rho)
    for s in range(S):
        rx, ry, vx, vy = r0[0], r0[1], v0[0], v0[1]
        tx, ty = first_leg[s, 0], first_leg[s, 1]
        for j in range(blocks):
            if math.hypot(tx - rx, ty - ry) < via_offset:
                tx, ty = wx, wy
            ox, oy = tx - rx, ty - ry
            dist = math.hypot(ox, oy)
            safe = dist if dist > 0 else 1.0
            speed = min(min(v_max, math.sqrt(dist * a_max) * 0.7), dist / tau)
            dvx = ox / safe * speed
            dvy = oy / safe * speed
            if loiter[s] and dist < 2.0 * rho and tx == wx and ty == wy:
                radx = -ox / safe
                rady = -oy / safe
                dvx = -rady * 0.5 * orbit + 0.5 * (rho - dist) * radx / tau
                dvy = radx * 0.5 * orbit + 0.5 * (rho - dist) * rady / tau
            ux = (dvx - vx) / tau
            uy = (dvy - vy) / tau
            n = math.hypot(ux, uy)
            f = min(1.0, a_max / (n if n > 0 else 1.0))
            ux *= f
            uy *= f
            ux, uy = _blend_row(rx, ry, vx, vy, ux, uy, lam, T, K, v_max, a_max, wx, wy, capped, j == 0, v_limit)
            U[s, j, 0], U[s, j, 1] = ux, uy
            rx = rx + tau * vx + 0.5 * tau * tau * ux
            ry = ry + tau * vy + 0.5 * tau * tau * uy
            vx = vx + tau * ux
            vy = vy + tau * uy
    return U
