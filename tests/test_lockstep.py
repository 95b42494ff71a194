"""Lockstep batched missions: bit-for-bit equal to run_mission, independent of the batch composition.

Also checks the batch-invariance of the stacked kernels both paths share, and that the grid
planner's candidate pruning (a lower bound on J2) never changes the plan.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import PAPER_EXPERIMENT, random_spd
from hypothesis import given, settings
from hypothesis import strategies as st

from momp_opt import belief, load_scenario
from momp_opt.estimation import ekf as ekf_module
from momp_opt.estimation.ekf import ExtendedKalmanFilter, ekf_predict_stacked, ekf_update_stacked
from momp_opt.mission import (
    STATUS_DECLARED,
    STATUS_DIVERGED,
    STATUS_TIMEOUT,
    MissionNoise,
    TruthSimulator,
    initial_belief,
    lockstep,
    run_lockstep,
    run_mission,
    supports,
)
from momp_opt.models import SystemModel
from momp_opt.solvers.base import PlanningProblem
from momp_opt.solvers.grid import GridPlanner

_EXPERIMENT = load_scenario(PAPER_EXPERIMENT)

FIELDS = [
    "seed", "strategy", "solver", "status", "success", "end_time", "final_true_position",
    "final_estimated_position", "final_error", "final_distance", "final_nees", "infeasible_steps",
    "fallback_steps", "steps", "certified_radius", "nees_position", "nees_state", "nis", "record",
]


def _equal(a, b) -> bool:
    """Exact equality (NaN equal to NaN, arrays elementwise with equal shape and dtype)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def _assert_same(res, ref):
    for f in FIELDS:
        assert _equal(getattr(res, f), getattr(ref, f)), f"{res.strategy} seed {res.seed}: field {f} differs"


@pytest.fixture(scope="module")
def near_sc(paper_sc):
    """A coarse-grid variant with a near waypoint and a wide tolerance: missions declare within seconds."""
    return paper_sc.replace(timeout=12.0, waypoint=np.array([30.0, 20.0]), d=100.0).with_planner(
        n_accel=5, n_heading=16
    )


@pytest.fixture(scope="module")
def short_full_sc(paper_sc):
    """The paper's scenario and 20 x 72 grid, cut to 2 s."""
    return paper_sc.replace(timeout=2.0)


MIXED = [(s, seed) for seed in range(6) for s in ("naive", "momp", "adaptive")]


@pytest.fixture(scope="module")
def near_results(near_sc):
    ref = [run_mission(near_sc, s, seed, record=False) for s, seed in MIXED]
    return ref, run_lockstep(near_sc, MIXED)


def test_lockstep_equals_run_mission_near_waypoint(near_results):
    ref, res = near_results
    assert len(res) == len(MIXED)
    for r, q in zip(res, ref, strict=True):
        _assert_same(r, q)
        assert r.record is None
    statuses = {r.status for r in ref}
    assert STATUS_DECLARED in statuses and STATUS_TIMEOUT in statuses  # both ends of the loop exercised
    assert {r.strategy for r in ref if r.declared} == {"naive", "momp", "adaptive"}
    assert len({r.steps for r in ref}) > 3  # missions leave the batch at different steps


def test_lockstep_equals_run_mission_paper_grid(short_full_sc):
    missions = [(s, seed) for seed in (0, 11, 12, 13) for s in ("adaptive", "momp", "naive")]
    res = run_lockstep(short_full_sc, missions)
    for (s, seed), r in zip(missions, res, strict=True):
        _assert_same(r, run_mission(short_full_sc, s, seed, record=False))
        assert r.steps == short_full_sc.n_steps and r.status == STATUS_TIMEOUT


def test_result_independent_of_batch_composition(near_sc, near_results):
    _, mixed = near_results
    picks = [0, 4, 8, 13, 17]
    alone = [run_lockstep(near_sc, [MIXED[i]])[0] for i in picks]
    reordered = run_lockstep(near_sc, [MIXED[i] for i in picks[::-1]] + [("momp", 40), ("naive", 41)])
    for j, i in enumerate(picks):
        _assert_same(alone[j], mixed[i])
        _assert_same(reordered[len(picks) - 1 - j], mixed[i])


def test_wall_time_shares_add_up(near_results):
    _, res = near_results
    walls = np.array([r.wall_time for r in res])
    steps = np.array([r.steps + 1 for r in res])
    assert np.all(walls > 0)
    np.testing.assert_allclose(walls / walls.sum(), steps / steps.sum(), rtol=1e-12)


def test_diverging_missions_end_as_in_run_mission(near_sc, monkeypatch):
    """Poison the update of some (mission, step) rows: a NaN covariance (caught by the validity test)
    or a LinAlgError (caught around the update). Both paths must agree and the others be unaffected."""
    original = ekf_update_stacked
    fired = {"raise": 0, "nan": 0}

    def trigger(z):
        return (np.floor(np.abs(z[:, 0]) * 1e4) % 401).astype(int)

    def poisoned(model, R, mean, cov, z, anchor):
        t = trigger(z)
        if np.any(t == 0):
            fired["raise"] += mean.shape[0] == 1
            raise np.linalg.LinAlgError("singular innovation covariance (injected)")
        new_mean, new_cov, nis = original(model, R, mean, cov, z, anchor)
        new_cov[t == 1, 0, 0] = np.nan
        fired["nan"] += int(np.sum(t == 1)) * (mean.shape[0] == 1)
        return new_mean, new_cov, nis

    monkeypatch.setattr(ekf_module, "ekf_update_stacked", poisoned)
    monkeypatch.setattr(lockstep, "ekf_update_stacked", poisoned)
    missions = [(s, seed) for seed in range(8) for s in ("naive", "adaptive")]
    ref = [run_mission(near_sc, s, seed, record=False) for s, seed in missions]
    fired_in_run_mission = dict(fired)
    res = run_lockstep(near_sc, missions)
    for r, q in zip(res, ref, strict=True):
        _assert_same(r, q)
    diverged = [r for r in ref if r.status == STATUS_DIVERGED]
    assert diverged and len(diverged) < len(ref)
    assert all(math.isnan(r.final_nees) for r in diverged)
    # both routes happened in run_mission (batch of one): a failed update and a NaN covariance
    assert fired_in_run_mission["raise"] > 0 and fired_in_run_mission["nan"] > 0


def test_supports_and_errors(paper_sc):
    assert supports(paper_sc)
    assert not supports(paper_sc, "ipopt")
    assert not supports(paper_sc, "grid", horizon=2)
    assert not supports(paper_sc.with_estimator(kind="ukf"))
    with pytest.raises(ValueError, match="unsupported"):
        run_lockstep(paper_sc.with_estimator(kind="ukf"), [("naive", 0)])
    with pytest.raises(ValueError, match=r"missions\[1\]: unknown strategy 'greedy'"):
        run_lockstep(paper_sc, [("naive", 0), ("greedy", 1)])
    with pytest.raises(ValueError, match=r"missions\[0\]: seed"):
        run_lockstep(paper_sc, [("naive", -3)])
    assert run_lockstep(paper_sc, []) == []


# ----------------------------------------------------------------------------- stacked kernels


def _random_beliefs(rng, sc, B):
    n = sc.state_dim
    mean = np.concatenate([sc.uav_state] + [s.state for s in sc.sops]) + rng.normal(0, 30, (B, n))
    mean[:, 2:4] = rng.uniform(-15, 15, (B, 2))
    cov = np.stack([random_spd(rng, n, scale=rng.uniform(1, 300)) for _ in range(B)])
    return mean, cov


def test_stacked_kernels_are_batch_invariant(paper_sc):
    """Each row of a stacked call equals the same row computed alone (bit for bit)."""
    rng = np.random.default_rng(5)
    model = SystemModel.from_scenario(paper_sc)
    B = 7
    mean, cov = _random_beliefs(rng, paper_sc, B)
    anchor = paper_sc.anchor.state + rng.normal(0, 2, (B, 4))
    R = np.diag(paper_sc.measurement_variances)
    a = rng.uniform(0, 5, B)
    th = rng.uniform(-np.pi, np.pi, B)
    c, s = np.cos(th), np.sin(th)
    z = rng.normal(300, 50, (B, paper_sc.n_sops + 1))
    outs = [ekf_predict_stacked(model, mean, cov, a, c, s), ekf_update_stacked(model, R, mean, cov, z, anchor)]
    planner = GridPlanner(paper_sc)
    w1, w2 = rng.uniform(0, 1, B), rng.uniform(0, 1, B)
    w2[0] = 0.0
    w1[1] = 0.0
    vlim = np.linalg.norm(mean[:, 2:4], axis=1) + rng.uniform(0.1, 1.0, B)
    plan = planner.plan_stacked(mean, cov, anchor, w1, w2, vlim)
    for b in range(B):
        sl = slice(b, b + 1)
        one = [ekf_predict_stacked(model, mean[sl], cov[sl], a[sl], c[sl], s[sl]),
               ekf_update_stacked(model, R, mean[sl], cov[sl], z[sl], anchor[sl])]
        for got, alone in zip(outs, one, strict=True):
            for x, y in zip(got, alone, strict=True):
                assert np.array_equal(x[b], y[0])
        p1 = planner.plan_stacked(mean[sl], cov[sl], anchor[sl], w1[sl], w2[sl], vlim[sl])
        for name in ("a", "theta", "cos_t", "sin_t", "cost", "feasible", "index"):
            assert _equal(getattr(plan, name)[b], getattr(p1, name)[0]), name


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), scale=st.floats(0.5, 3000.0), near=st.booleans(),
       w1=st.sampled_from([1.0, 0.3, 1e-3]), w2=st.sampled_from([1.0, 0.7, 50.0]),
       which=st.sampled_from(["paper", "one_sop", "experiment"]))
def test_pruning_never_changes_the_plan(paper_sc, one_sop_sc, seed, scale, near, w1, w2, which):
    """The J2 lower bound holds for every candidate and the pruned search returns the full search's plan."""
    base = {"paper": paper_sc, "one_sop": one_sop_sc, "experiment": _EXPERIMENT}[which]
    sc = base.with_planner(n_accel=6, n_heading=24)
    rng = np.random.default_rng(seed)
    mean, cov = _random_beliefs(rng, sc, 1)
    cov = cov * scale / np.trace(cov[0, :2, :2])
    if near:  # a few metres from an emitter: line-of-sight vectors turn fast
        mean[0, :2] = sc.sops[0].state[:2] + rng.normal(0, 3, 2)
    anchor = sc.anchor.state + rng.normal(0, 1, 4)
    pruned, full = GridPlanner(sc), GridPlanner(sc)
    full.prune = False
    xx, _, yy = belief.posterior_position_terms(pruned.model, mean[0], cov[0], pruned.accel, *pruned._q_rr,
                                                anchor, pruned.R)
    lb = belief.j2_lower_bound_stacked(pruned.model, mean, cov, anchor[None], pruned.R, pruned._max_offset)[0]
    assert lb <= (xx + yy).min()
    problem = PlanningProblem(mean[0], cov[0], anchor, w1, w2, float(np.linalg.norm(mean[0, 2:4])) + 0.3)
    a, b = pruned.plan(problem), full.plan(problem)
    assert (a.a, a.theta, a.feasible) == (b.a, b.theta, b.feasible)
    assert _equal(a.cost, b.cost)


def test_lower_bound_is_tight_enough_to_prune(paper_sc):
    """On a belief from a flown trajectory the bound is within 1 % of min J2 and prunes most of the grid."""
    model = SystemModel.from_scenario(paper_sc)
    noise = MissionNoise.from_seed(0, paper_sc)
    truth = TruthSimulator(paper_sc, model, noise)
    ekf = ExtendedKalmanFilter(model, paper_sc.measurement_variances)
    bel, _ = ekf.update(initial_belief(paper_sc, noise), truth.measure(), truth.anchor)
    for _ in range(20):
        truth.step(5.0, 0.4)
        bel, _ = ekf.update(ekf.predict(bel, 5.0, 0.4), truth.measure(), truth.anchor)
    anchor = truth.anchor.copy()
    anchor[2] += paper_sc.T * anchor[3]
    planner = GridPlanner(paper_sc)
    xx, _, yy = belief.posterior_position_terms(model, bel.mean, bel.cov, planner.accel, *planner._q_rr, anchor,
                                                planner.R)
    M, P, A = bel.mean[None], bel.cov[None], anchor[None]
    lb = belief.j2_lower_bound_stacked(model, M, P, A, planner.R, planner._max_offset)[0]
    j2 = xx + yy
    assert j2.min() > lb > 0.99 * j2.min()
    one = np.array([1.0])
    v_limit = np.array([paper_sc.v_max])
    best, cost, feasible, evaluated = planner.search_rows(M, P, A, one, one, v_limit)
    planner.prune = False
    best_all, cost_all, _, evaluated_all = planner.search_rows(M, P, A, one, one, v_limit)
    assert (best[0], cost[0]) == (best_all[0], cost_all[0]) and feasible[0]
    n_feasible = int(planner._feasible_stacked(M, v_limit).sum())
    assert evaluated_all[0] == n_feasible > 0.9 * planner.n_candidates  # unpruned: every feasible candidate
    assert 0 < evaluated[0] < 0.5 * n_feasible


def test_compiled_lower_bound_is_the_numpy_bound(paper_sc):
    """The search's compiled J2 lower bound is :func:`belief.j2_lower_bound_stacked` to rounding."""
    from momp_opt.models import transition_pairs
    from momp_opt.solvers._grid_kernels import _j2_lower_bound, _predicted_cov

    planner = GridPlanner(paper_sc)
    rng = np.random.default_rng(7)
    mean, cov = _random_beliefs(rng, paper_sc, 40)
    anchor = np.tile(paper_sc.anchor.state, (40, 1)) + rng.normal(0, 1, (40, 4))
    ref = belief.j2_lower_bound_stacked(planner.model, mean, cov, anchor, planner.R, planner._max_offset)
    P0 = np.empty_like(cov[0])
    for b in range(40):
        _predicted_cov(cov[b], *transition_pairs(planner.model), planner.model.Q_fixed, P0)
        got = _j2_lower_bound(P0, mean[b], anchor[b], paper_sc.T, planner._Rd, planner._max_offset,
                              belief.BOUND_BALANCE, 6, 4)
        assert got == pytest.approx(ref[b], rel=1e-9, abs=1e-9)


def test_lockstep_equals_run_mission_experiment_config():
    """Table III's scenario (other emitters, noise and prior): equality does not depend on the config."""
    sc = _EXPERIMENT.replace(timeout=3.0).with_planner(n_accel=5, n_heading=12)
    missions = [(s, seed) for seed in (2, 9) for s in ("naive", "momp", "adaptive")]
    for (s, seed), r in zip(missions, run_lockstep(sc, missions), strict=True):
        _assert_same(r, run_mission(sc, s, seed, record=False))
