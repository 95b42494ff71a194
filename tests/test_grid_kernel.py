"""The grid planner's compiled J2 minimisation against the numpy kernel it replaced (bit for bit)."""

from __future__ import annotations

import numpy as np
import pytest

from momp_opt import belief, criteria
from momp_opt.config import load_scenario
from momp_opt.mission.truth import MissionNoise, initial_belief
from momp_opt.models import SystemModel, sop_positions_stacked, transition_cov_stacked
from momp_opt.solvers._grid_kernels import j2_argmin_rows
from momp_opt.solvers.grid import GridPlanner


def _problems(sc, rng, B):
    """B beliefs around the paper's prior: positions spread over the area, any covariance shape."""
    b = initial_belief(sc, MissionNoise.from_seed(int(rng.integers(1000)), sc))
    n = b.mean.size
    mean = np.tile(b.mean, (B, 1))
    mean[:, :2] += rng.normal(0.0, 300.0, (B, 2))
    mean[:, 2:4] = rng.normal(0.0, 8.0, (B, 2))
    A = rng.normal(size=(B, n, n)) * rng.uniform(0.01, 3.0, (B, 1, 1))
    cov = b.cov * rng.uniform(1e-3, 1.0, (B, 1, 1)) + A @ np.swapaxes(A, 1, 2)
    anchor = np.tile(np.asarray(sc.anchor.state, dtype=float), (B, 1))
    return mean, cov, anchor


def _kernel_inputs(planner, mean, cov, anchor, w1, w2):
    m = planner.model.n_sops
    P0 = transition_cov_stacked(planner.model, cov) + planner.model.Q_fixed
    G, V = belief.relative_blocks_stacked(P0, m)
    sx, sy, _ = sop_positions_stacked(mean, anchor, m)
    r0 = mean[:, 0:2] + planner.scenario.T * mean[:, 2:4]
    rx = r0[:, 0:1] + planner._half_g[0]
    ry = r0[:, 1:2] + planner._half_g[1]
    wp = planner.scenario.waypoint
    j1 = (rx - wp[0]) ** 2 + (ry - wp[1]) ** 2
    return (G, V, P0[:, 0, 0].copy(), P0[:, 1, 1].copy(), sx, sy, np.diag(planner.R).copy(), rx, ry, j1,
            *planner._q_rr, w1, w2)


def _no_pruning(B):
    return np.zeros(B, dtype=bool), np.zeros(B), np.zeros(B), np.zeros(B, dtype=np.int64)


def _numpy_costs_of(planner, mean, cov, anchor, inputs, w1, w2):
    """w1 J1 + w2 J2 of every candidate by the numpy kernel (B, C), from the kernel's inputs."""
    rx, ry, j1, qxx, qxy, qyy = inputs[7:13]
    xx, _, yy = belief.posterior_position_terms_stacked(
        planner.model, mean, cov, rx, ry, qxx, qxy, qyy, anchor, planner.R, need_xy=False)
    return w1[:, None] * j1 + w2[:, None] * (xx + yy)


def _random_case(planner, rng, B):
    """B random problems with MOMP-like and adaptive-like weights, the kernel's inputs and the numpy costs."""
    mean, cov, anchor = _problems(planner.scenario, rng, B)
    w1 = rng.choice([0.0, 1e-3, 1.0], B)
    w2 = rng.choice([1.0, 0.3], B)
    inputs = _kernel_inputs(planner, mean, cov, anchor, w1, w2)
    return mean, cov, anchor, w1, w2, inputs, _numpy_costs_of(planner, mean, cov, anchor, inputs, w1, w2)


@pytest.fixture(scope="module")
def planner():
    sc = load_scenario("configs/paper_sim.toml")
    return GridPlanner(sc, model=SystemModel.from_scenario(sc))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_candidates_cost_has_the_numpy_kernels_bits(planner, seed):
    rng = np.random.default_rng(seed)
    B = 6
    mean, cov, anchor, w1, w2, inputs, ref = _random_case(planner, rng, B)
    C = planner.n_candidates
    # One candidate per row at a time: the kernel's cost of that candidate.
    for c in rng.choice(C, size=40, replace=False):
        only = np.zeros((B, C), dtype=bool)
        only[:, c] = True
        best, cost = j2_argmin_rows(only, *inputs, *_no_pruning(B))
        np.testing.assert_array_equal(best, np.full(B, c))
        np.testing.assert_array_equal(cost, ref[:, c])


@pytest.mark.parametrize("seed", [3, 4, 5, 6])
def test_choice_is_numpys_first_least_cost_among_the_candidates(planner, seed):
    rng = np.random.default_rng(seed)
    B = 8
    mean, cov, anchor, w1, w2, inputs, ref = _random_case(planner, rng, B)
    C = planner.n_candidates
    mask = rng.random((B, C)) < rng.uniform(0.05, 1.0, (B, 1))
    mask[:, 0] = True
    if seed == 6:  # exact ties: candidate 1 made a copy of candidate 2; the first is chosen, as np.argmin does
        mask[:] = False
        mask[:, 1:4] = True
        inputs = [x.copy() for x in inputs]
        for arr in inputs[7:10]:
            arr[:, 1] = arr[:, 2]
        for arr in inputs[10:13]:
            arr[1] = arr[2]
        ref = _numpy_costs_of(planner, mean, cov, anchor, inputs, w1, w2)
        assert (ref[:, 1] == ref[:, 2]).all()
    best, cost = j2_argmin_rows(mask, *inputs, *_no_pruning(B))
    masked = np.where(mask, ref, np.inf)
    want = np.argmin(masked, axis=1)
    np.testing.assert_array_equal(best, want)
    np.testing.assert_array_equal(cost, masked[np.arange(B), want])


def test_a_nan_cost_is_chosen_first_as_argmin_does(planner):
    rng = np.random.default_rng(7)
    B = 3
    mean, cov, anchor = _problems(planner.scenario, rng, B)
    w1, w2 = np.ones(B), np.ones(B)
    inputs = list(_kernel_inputs(planner, mean, cov, anchor, w1, w2))
    j1 = inputs[9].copy()
    j1[0, 5] = np.nan  # row 0: candidate 5 costs NaN; row 1: candidates 2 and 9 do
    j1[1, [2, 9]] = np.nan
    inputs[9] = j1
    mask = np.zeros((B, planner.n_candidates), dtype=bool)
    mask[:, :12] = True
    best, cost = j2_argmin_rows(mask, *inputs, *_no_pruning(B))
    ref = _numpy_costs_of(planner, mean, cov, anchor, inputs, w1, w2)[:, :12]
    np.testing.assert_array_equal(best, np.argmin(ref, axis=1))
    assert best[0] == 5 and best[1] == 2 and np.isnan(cost[:2]).all() and np.isfinite(cost[2])


def test_pruned_candidates_are_the_ones_the_bound_rules_out(planner):
    """Where pruning is active, exactly the candidates with w1 J1 + w2 L > U are skipped, least_j1 never."""
    rng = np.random.default_rng(8)
    B = 5
    mean, cov, anchor = _problems(planner.scenario, rng, B)
    w1, w2 = np.ones(B), np.full(B, 0.5)
    inputs = _kernel_inputs(planner, mean, cov, anchor, w1, w2)
    ref = _numpy_costs_of(planner, mean, cov, anchor, inputs, w1, w2)
    j1 = inputs[9]
    C = planner.n_candidates
    mask = rng.random((B, C)) < 0.7
    least = np.array([int(np.flatnonzero(~mask[b])[0]) for b in range(B)])  # outside the mask: still evaluated
    w2_lower = np.zeros(B)
    upper = np.array([np.quantile(j1[b], 0.3) for b in range(B)])
    prune = np.array([True, True, True, True, False])
    best, cost = j2_argmin_rows(mask, *inputs, prune, w2_lower, upper, least)
    for b in range(B):
        evaluated = mask[b] & ~(w1[b] * j1[b] + w2_lower[b] > upper[b]) if prune[b] else mask[b].copy()
        if prune[b]:
            evaluated[least[b]] = True
        masked = np.where(evaluated, ref[b], np.inf)
        assert best[b] == np.argmin(masked) and cost[b] == masked.min()


def _numpy_search(planner, mean, cov, anchor, w1, w2, v_limit):
    """The grid search of (40) in numpy, every feasible candidate evaluated: (best, cost, any feasible)."""
    sc = planner.scenario
    feasible = criteria.satisfies_constraints(planner.a, planner.accel, mean[:, None, 2:4], sc.T, sc.a_max,
                                              v_limit[:, None])
    inputs = _kernel_inputs(planner, mean, cov, anchor, w1, w2)
    j1 = inputs[9]
    xx, _, yy = belief.posterior_position_terms_stacked(planner.model, mean, cov, inputs[7], inputs[8],
                                                        *inputs[10:13], anchor, planner.R, need_xy=False)
    B = mean.shape[0]
    best, cost = np.zeros(B, dtype=np.int64), np.full(B, np.nan)
    for b in range(B):
        f = feasible[b]
        if not f.any():
            continue
        if w2[b] == 0.0:
            c = np.where(f, w1[b] * j1[b], np.inf)
            pick = int(np.argmin(c))
            pick = pick if f[pick] else int(np.argmax(f))
            best[b], cost[b] = pick, c[pick]
        else:
            idx = np.flatnonzero(f)
            c = w1[b] * j1[b, idx] + w2[b] * (xx[b, idx] + yy[b, idx])
            best[b], cost[b] = idx[np.argmin(c)], c[np.argmin(c)]
    return best, cost, feasible.any(axis=1)


@pytest.mark.parametrize("seed", [10, 11, 12, 13])
@pytest.mark.parametrize("prune", [True, False])
def test_compiled_search_is_the_numpy_search(planner, seed, prune):
    """plan_rows (the planner's one compiled call) chooses what the full numpy search chooses, with its cost's bits.

    Random beliefs, weights of every strategy (J1 only, MOMP's, J2 only) and speed limits from
    all-feasible to none feasible (braking); pruning on and off.
    """
    rng = np.random.default_rng(seed)
    B = 24
    mean, cov, anchor = _problems(planner.scenario, rng, B)
    w1 = rng.choice([0.0, 1.0, 0.5, 1e-3], B)
    w2 = rng.choice([0.0, 1.0, 0.3], B)
    speed = np.hypot(mean[:, 2], mean[:, 3])
    v_limit = speed * rng.choice([0.5, 0.98, 1.02, 3.0], B)
    planner.prune = prune
    try:
        best, cost, feasible, evaluated = planner.search_rows(mean, cov, anchor, w1, w2, v_limit)
    finally:
        planner.prune = True
    ref_best, ref_cost, ref_feasible = _numpy_search(planner, mean, cov, anchor, w1, w2, v_limit)
    np.testing.assert_array_equal(feasible, ref_feasible)
    assert 0 < feasible.sum() < B  # both kinds of rows occur
    np.testing.assert_array_equal(best[feasible], ref_best[feasible])
    np.testing.assert_array_equal(cost[feasible], ref_cost[feasible])
    assert np.all(evaluated[w2 == 0.0] == 0)
