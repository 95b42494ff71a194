"""The long-horizon planner's compiled (8)/(41) block check against the numpy formulation it replaced."""

from __future__ import annotations

import numpy as np
import pytest

from momp_opt.config import load_scenario_with
from momp_opt.solvers.long_horizon import LongHorizonPlanner


def _feasible_blocks_numpy(sc, K, r, v, u, capped, first, v_limit, levels=17):
    """The numpy formulation of LongHorizonPlanner.feasible_blocks (all levels and steps at once)."""
    T = sc.T
    speed = np.hypot(*v.T)
    brake = -v / np.where(speed > 0, speed, 1.0)[:, None] * np.minimum(sc.a_max, speed / (K * T))[:, None]
    lam = np.linspace(0.0, 1.0, levels)[None, :, None]
    c = (1.0 - lam) * u[:, None, :] + lam * brake[:, None, :]
    i = (np.arange(1, K + 1) * T)[None, None, :, None]
    vel = v[:, None, None, :] + i * c[:, :, None, :]
    lim = np.full(vel.shape[:3], sc.v_max)
    if capped:
        pos = r[:, None, None, :] + i * v[:, None, None, :] + 0.5 * i * i * c[:, :, None, :]
        start = np.concatenate([np.broadcast_to(r[:, None, None, :], (*vel.shape[:2], 1, 2)), pos[:, :, :-1]], axis=2)
        lim = np.minimum(lim, np.sqrt(np.hypot(start[..., 0] - sc.waypoint[0], start[..., 1] - sc.waypoint[1])
                                      * sc.a_max))
    if first:
        lim[:, :, 0] = v_limit
    ok = np.all(np.hypot(vel[..., 0], vel[..., 1]) <= lim * (1 - 1e-9), axis=2)
    out = c[np.arange(c.shape[0]), np.argmax(ok, axis=1)]
    none = ~ok.any(axis=1)
    out[none] = brake[none]
    return out


@pytest.mark.parametrize("capped", [False, True])
@pytest.mark.parametrize("first", [False, True])
@pytest.mark.parametrize("block", [1.0, 2.0])
def test_compiled_block_check_gives_the_numpy_formulations_bits(capped, first, block):
    sc = load_scenario_with("configs/paper_sim.toml", [f"planner.long_horizon.block={block}",
                                                       "planner.long_horizon.horizon=10"])
    planner = LongHorizonPlanner(sc)
    rng = np.random.default_rng(int(10 * block) + 2 * capped + first)
    S = 4000
    # Around the waypoint (where (41) binds), at all speeds up to and beyond v_max, any input.
    r = np.asarray(sc.waypoint) + rng.normal(size=(S, 2)) * rng.choice([2.0, 20.0, 300.0], size=(S, 1))
    v = rng.normal(size=(S, 2)) * rng.choice([0.5, 5.0, 15.0], size=(S, 1))
    v[:50] = 0.0  # at rest: no braking direction
    u = rng.normal(size=(S, 2)) * sc.a_max
    v_limit = float(sc.v_max * 0.7)
    got = planner.feasible_blocks(r, v, u, capped, first=first, v_limit=v_limit)
    ref = _feasible_blocks_numpy(sc, planner.K, r, v, u, capped, first, v_limit)
    np.testing.assert_array_equal(got, ref)
    # Both outcomes occur: inputs kept, blended, and replaced by the brake.
    kept = (got == u).all(axis=1)
    assert kept.any() and (~kept).any()


def _track_numpy(planner, problem, first_leg, loiter, capped, blocks):
    """The numpy formulation of LongHorizonPlanner.track (all routes at once, block by block)."""
    import math

    from momp_opt.models import POS, VEL

    sc = planner.scenario
    tau = planner.K * sc.T
    S = first_leg.shape[0]
    rt = sc.waypoint
    r = np.broadcast_to(problem.mean[POS], (S, 2)).copy()
    v = np.broadcast_to(problem.mean[VEL], (S, 2)).copy()
    target = first_leg.copy()
    U = np.zeros((S, blocks, 2))
    rho = planner.settings.loiter_radius if planner.settings.loiter_radius is not None else sc.d
    for j in range(blocks):
        switch = np.hypot(*(target - r).T) < planner.settings.via_offset
        target[switch] = rt
        off = target - r
        dist = np.hypot(*off.T)
        safe = np.where(dist > 0, dist, 1.0)[:, None]
        speed = np.minimum.reduce([np.full(S, sc.v_max), np.sqrt(dist * sc.a_max) * 0.7, dist / tau])
        v_des = off / safe * speed[:, None]
        circling = loiter & (dist < 2.0 * rho) & (target == rt).all(axis=1)
        if circling.any():
            radial = -off[circling] / safe[circling]
            tangent = np.stack([-radial[:, 1], radial[:, 0]], axis=1)
            v_des[circling] = (tangent * 0.5 * math.sqrt(sc.a_max * rho)
                               + 0.5 * (rho - dist[circling])[:, None] * radial / tau)
        u = (v_des - v) / tau
        n = np.hypot(*u.T)
        u *= np.minimum(1.0, sc.a_max / np.where(n > 0, n, 1.0))[:, None]
        u = _feasible_blocks_numpy(sc, planner.K, r, v, u, capped, j == 0, problem.v_limit)
        U[:, j] = u
        r = r + tau * v + 0.5 * tau * tau * u
        v = v + tau * u
    return U


@pytest.mark.parametrize("capped", [False, True])
def test_compiled_tracking_law_gives_the_numpy_formulations_bits(capped):
    from momp_opt.models import POS, VEL
    from momp_opt.solvers.base import PlanningProblem

    sc = load_scenario_with("configs/paper_sim.toml", ["planner.long_horizon.horizon=40"])
    planner = LongHorizonPlanner(sc)
    rng = np.random.default_rng(11 + capped)
    n = planner.model.dim
    for trial in range(20):
        mean = np.zeros(n)
        mean[POS] = np.asarray(sc.waypoint) + rng.normal(size=2) * (30.0 if trial % 2 else 400.0)
        mean[VEL] = rng.normal(size=2) * 8.0
        problem = PlanningProblem(mean=mean, cov=np.eye(n), anchor_state=np.zeros(4), w1=1.0, w2=1.0,
                                  v_limit=float(sc.v_max))
        S = 12
        first_leg = np.where(rng.random((S, 1)) < 0.3, np.asarray(sc.waypoint),
                             np.asarray(sc.waypoint) + rng.normal(size=(S, 2)) * 300.0)
        loiter = rng.random(S) < 0.5
        got = planner.track(problem, first_leg, loiter, capped)
        np.testing.assert_array_equal(got, _track_numpy(planner, problem, first_leg, loiter, capped, planner.M))
