"""Grid planner (Section IV-C): constraint satisfaction (8), brute-force optimality, infeasibility."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PAPER_SIM, random_spd
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from momp_opt import belief, criteria
from momp_opt.config import STRATEGY_NAMES, load_scenario
from momp_opt.estimation import ExtendedKalmanFilter
from momp_opt.mission import MissionNoise, TruthSimulator, initial_belief
from momp_opt.models import POS, SystemModel
from momp_opt.solvers import GridPlanner, PlanningProblem, make_planner
from momp_opt.solvers.grid import input_grid
from momp_opt.strategies import Strategy

_SC = load_scenario(PAPER_SIM)
_PLANNERS = {"fine": GridPlanner(_SC), "coarse": GridPlanner(_SC.with_planner(n_accel=5, n_heading=12))}
_MODEL = SystemModel.from_scenario(_SC)
_EKF = ExtendedKalmanFilter(_MODEL, _SC.measurement_variances)
_R = np.diag(_SC.measurement_variances)


def _grid_by_hand(a_max, n_accel, n_heading):
    cands = [(0.0, 0.0)]
    for i in range(1, n_accel):
        for j in range(n_heading):
            cands.append((a_max * i / (n_accel - 1), -np.pi + 2 * np.pi * j / n_heading))
    return np.array(cands).T


@pytest.mark.parametrize("n_accel,n_heading", [(2, 3), (5, 12), (20, 72)])
def test_input_grid(n_accel, n_heading):
    a, th = input_grid(5.0, n_accel, n_heading)
    ea, et = _grid_by_hand(5.0, n_accel, n_heading)
    assert a.size == 1 + (n_accel - 1) * n_heading
    # same set of candidates (order independent)
    got = sorted(zip(np.round(a, 12), np.round(th, 12), strict=True))
    exp = sorted(zip(np.round(ea, 12), np.round(et, 12), strict=True))
    assert got == exp
    assert np.sum(a == 0.0) == 1
    assert a.max() == 5.0 and th.min() == pytest.approx(-np.pi) and th.max() < np.pi
    p = GridPlanner(_SC, n_accel=n_accel, n_heading=n_heading)
    assert p.n_candidates == a.size


def _belief_from(seed, pos, vel, updates):
    """A belief from the paper's initial belief (seed), optionally refined by a few EKF updates along a
    short straight flight, with the UAV mean moved to ``pos`` and velocity ``vel``."""
    sc = _SC.replace(timeout=max(updates, 1) * _SC.T)
    noise = MissionNoise.from_seed(seed, sc)
    truth = TruthSimulator(sc, _MODEL, noise)
    bel = initial_belief(sc, noise)
    bel, _ = _EKF.update(bel, truth.measure(), truth.anchor)
    for _ in range(updates):
        truth.step(2.0, 0.5)
        bel = _EKF.predict(bel, 2.0, 0.5)
        bel, _ = _EKF.update(bel, truth.measure(), truth.anchor)
    mean = bel.mean.copy()
    mean[:2] = pos
    mean[2:4] = vel
    return mean, bel.cov


def _check_plan(planner, strategy, mean, cov, sc):
    strat = Strategy.from_name(strategy, sc)
    Sigma_r = cov[POS, POS]
    ind = criteria.indicator_condition(Sigma_r, sc.d, sc.alpha)
    w1, w2 = strat.weights(ind)
    v_limit = strat.velocity_limit(mean[POS])
    anchor = sc.anchor.state.copy()
    res = planner.plan(PlanningProblem(mean, cov, anchor, w1, w2, v_limit))
    g = np.array([res.a * np.cos(res.theta), res.a * np.sin(res.theta)])
    v_hat = mean[2:4]
    if res.feasible:
        assert criteria.satisfies_constraints(res.a, g, v_hat, sc.T, sc.a_max, v_limit, tol=1e-9)
        # its reported cost is the weighted cost at that input
        r_pred = belief.predicted_positions(mean, g[None], sc.T)[0]
        j1 = float(np.sum((r_pred - sc.waypoint) ** 2))
        j2 = 0.0
        if w2:
            _, P = belief.predict_update_covariance(_MODEL, mean, cov, res.a, res.theta, anchor, _R)
            j2 = float(np.trace(P[POS, POS]))
        assert res.cost == pytest.approx(w1 * j1 + w2 * j2, rel=1e-9)
    else:
        assert np.isnan(res.cost)
        a, th = _grid_by_hand(sc.a_max, sc.planner.n_accel, sc.planner.n_heading)
        G = np.stack([a * np.cos(th), a * np.sin(th)], axis=-1)
        assert not np.any(criteria.satisfies_constraints(a, G, v_hat, sc.T, sc.a_max, v_limit))
        assert (res.a, res.theta) == criteria.braking_input(v_hat, sc.T, sc.a_max)
        # coasting is a candidate, so infeasibility means the UAV is already above the limit
        assert np.linalg.norm(v_hat) > v_limit
    return res


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    log_dist=st.floats(-2.0, 3.0),
    bearing=st.floats(-np.pi, np.pi),
    speed_frac=st.floats(0.0, 1.0),
    heading=st.floats(-np.pi, np.pi),
    updates=st.sampled_from([0, 3]),
    grid=st.sampled_from(["fine", "coarse"]),
)
def test_every_planned_input_satisfies_eq8(seed, log_dist, bearing, speed_frac, heading, updates, grid):
    planner = _PLANNERS[grid]
    sc = planner.scenario
    pos = sc.waypoint + 10**log_dist * np.array([np.cos(bearing), np.sin(bearing)])
    vel = speed_frac * sc.v_max * np.array([np.cos(heading), np.sin(heading)])
    mean, cov = _belief_from(seed, pos, vel, updates)
    for name in STRATEGY_NAMES:
        _check_plan(planner, name, mean, cov, sc)


def test_infeasible_case_brakes():
    """Fast and next to the waypoint under the adaptive cap: nothing on the grid satisfies (8)."""
    sc = _SC
    mean, cov = _belief_from(3, sc.waypoint + np.array([0.5, 0.0]), np.array([0.0, 15.0]), 0)
    res = _check_plan(_PLANNERS["fine"], "adaptive", mean, cov, sc)
    assert not res.feasible
    assert res.a == pytest.approx(sc.a_max)
    assert res.theta == pytest.approx(-np.pi / 2)
    # uncapped MOMP is feasible in the same state
    assert _check_plan(_PLANNERS["fine"], "momp", mean, cov, sc).feasible


@pytest.mark.parametrize("margin", [(0.05, 0.45), (0.6, 5.0)])  # some / all candidates feasible
@pytest.mark.parametrize("weights", [(1.0, 0.0), (1.0, 1.0), (0.0, 1.0), (0.3, 0.7)])
@pytest.mark.parametrize("seed", range(4))
def test_grid_choice_equals_brute_force(weights, seed, margin):
    n_accel, n_heading = 4, 8
    sc = _SC.with_planner(n_accel=n_accel, n_heading=n_heading)
    planner = GridPlanner(sc)
    model = SystemModel.from_scenario(sc)
    rng = np.random.default_rng(seed)
    mean, cov = _belief_from(seed, rng.uniform(0, 400, 2), rng.uniform(-12, 12, 2), 2)
    # also perturb the covariance so J2 varies strongly with the input
    cov = cov + random_spd(rng, sc.state_dim, scale=20.0)
    anchor = sc.anchor.state + rng.normal(0, 2, 4)
    # coasting stays feasible; a_max T = 0.5 m/s, so a margin above 0.5 makes every candidate feasible
    v_limit = float(np.linalg.norm(mean[2:4]) + rng.uniform(*margin))
    w1, w2 = weights
    res = planner.plan(PlanningProblem(mean, cov, anchor, w1, w2, v_limit))
    a, th = _grid_by_hand(sc.a_max, n_accel, n_heading)
    costs = []
    for ai, ti in zip(a, th, strict=True):
        g = np.array([ai * np.cos(ti), ai * np.sin(ti)])
        if np.linalg.norm(mean[2:4] + sc.T * g) > v_limit:
            costs.append(np.inf)
            continue
        x_pred, P = belief.predict_update_covariance(model, mean, cov, ai, ti, anchor, np.diag(
            sc.measurement_variances))
        costs.append(w1 * np.sum((x_pred[:2] - sc.waypoint) ** 2) + w2 * np.trace(P[:2, :2]))
    costs = np.array(costs)
    assert np.isinf(costs).any() == (margin[1] < 0.5)
    best = int(np.argmin(costs))
    assert np.isfinite(costs[best]) and res.feasible
    assert res.cost == pytest.approx(costs[best], rel=1e-10)
    # the chosen input is the brute-force minimiser (unless there is an exact tie)
    second = np.partition(costs, 1)[1]
    if second - costs[best] > 1e-9 * abs(costs[best]):
        assert res.a == pytest.approx(a[best], abs=1e-12)
        assert np.cos(res.theta - th[best]) == pytest.approx(1.0, abs=1e-12) or a[best] == 0.0


def test_planner_overrides_and_factory():
    p = GridPlanner(_SC, n_accel=3, n_heading=4)
    assert p.n_candidates == 1 + 2 * 4
    assert make_planner("grid", _SC).n_candidates == 1 + 19 * 72
    with pytest.raises(ValueError, match="solver"):
        make_planner("nlp-does-not-exist", _SC)


def test_strategy_weights_and_limits():
    sc = _SC
    naive, momp, adaptive = (Strategy.from_name(n, sc) for n in ("naive", "momp", "adaptive"))
    assert naive.weights(-1.0) == naive.weights(1.0) == (1.0, 0.0)
    assert momp.weights(-1.0) == momp.weights(1.0) == (1.0, 1.0)
    assert adaptive.weights(-1.0) == (1.0, 0.0) and adaptive.weights(0.0) == (1.0, 0.0)
    assert adaptive.weights(1e-9) == (0.0, 1.0)
    near = sc.waypoint + np.array([3.0, 4.0])
    assert naive.speed_capped and adaptive.speed_capped and not momp.speed_capped
    assert adaptive.velocity_limit(near) == pytest.approx(np.sqrt(5.0 * sc.a_max))
    assert momp.velocity_limit(near) == sc.v_max
    with pytest.raises(ValueError, match="strategy"):
        Strategy.from_name("greedy", sc)
    # the naive stopping rule is the 5 m radius on the estimate
    assert naive.stop(near, np.eye(2), 0.0).done
    assert not naive.stop(sc.waypoint + np.array([3.0, 4.1]), np.eye(2), 0.0).done
