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
