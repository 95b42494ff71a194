"""Closed-loop simulation (Fig. 4): reproducibility, common random numbers, truth noise, invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from momp_opt import criteria
from momp_opt.config import STRATEGY_NAMES
from momp_opt.estimation.ekf import ExtendedKalmanFilter
from momp_opt.mission import (
    STATUS_DECLARED,
    STATUS_DIVERGED,
    STATUS_TIMEOUT,
    MissionNoise,
    StepEvent,
    TruthSimulator,
    initial_belief,
    initial_truth,
    next_anchor_state,
    prior_covariance,
    run_mission,
)
from momp_opt.models import SystemModel
from momp_opt.solvers import PlanResult


def _same(a, b):
    """Bitwise equality of two summary values (NaN equal to NaN; arrays elementwise)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def _rows_equal(r1, r2, skip=("wall_time",), public_only=False):
    """Row equality except ``skip`` (and, with ``public_only``, keys starting with an underscore)."""
    keys1 = [k for k in r1 if k not in skip and not (public_only and k.startswith("_"))]
    keys2 = [k for k in r2 if k not in skip and not (public_only and k.startswith("_"))]
    assert keys1 == keys2
    return all(_same(r1[k], r2[k]) for k in keys1)


class ConstantPlanner:
    """Always the same input: isolates the noise streams from the planning."""

    name = "constant"

    def __init__(self, a, theta):
        self.a, self.theta = a, theta

    def plan(self, problem):
        return PlanResult(self.a, self.theta, 0.0)


@pytest.mark.parametrize("strategy", STRATEGY_NAMES)
def test_same_seed_same_mission(short_sc, strategy):
    r1 = run_mission(short_sc, strategy, 7)
    r2 = run_mission(short_sc, strategy, 7)
    assert _rows_equal(r1.summary_row(), r2.summary_row())
    for name in r1.record.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(r1.record, name), getattr(r2.record, name))
    # record=False changes nothing but the record
    r3 = run_mission(short_sc, strategy, 7, record=False)
    assert r3.record is None
    assert _rows_equal(r1.summary_row(), r3.summary_row())
    # a different seed gives a different mission
    r4 = run_mission(short_sc, strategy, 8)
    assert not np.array_equal(r1.record.estimate, r4.record.estimate)


def test_noise_streams_depend_on_seed_only(short_sc):
    n1, n2, n3 = (MissionNoise.from_seed(s, short_sc) for s in (5, 5, 6))
    K, m = short_sc.n_steps, short_sc.n_sops
    assert n1.prior.shape == (short_sc.state_dim,)
    assert n1.process.shape == (K, 6 + 2 * (m + 1))
    assert n1.measurement.shape == (K + 1, m + 1)
    for f in ("prior", "process", "measurement"):
        np.testing.assert_array_equal(getattr(n1, f), getattr(n2, f))
        assert not np.allclose(getattr(n1, f), getattr(n3, f))
    # the planner grid does not enter the noise
    n4 = MissionNoise.from_seed(5, short_sc.with_planner(n_accel=20, n_heading=72))
    np.testing.assert_array_equal(n1.process, n4.process)


def test_common_random_numbers_across_strategies(short_sc):
    """With the same inputs, every strategy sees the same truth, measurements and initial estimate."""
    runs = {s: run_mission(short_sc, s, 11, planner=ConstantPlanner(1.5, 0.8)) for s in STRATEGY_NAMES}
    ref = runs["momp"].record
    for s, r in runs.items():
        k = r.record.t.size
        np.testing.assert_array_equal(r.record.truth, ref.truth[:k], err_msg=s)
        np.testing.assert_array_equal(r.record.estimate, ref.estimate[:k], err_msg=s)
        np.testing.assert_array_equal(r.record.nis, ref.nis[:k], err_msg=s)
    # with their own planners the strategies still share the initial estimate (row 0)
    own = {s: run_mission(short_sc, s, 11) for s in STRATEGY_NAMES}
    for s in STRATEGY_NAMES:
        np.testing.assert_array_equal(own[s].record.estimate[0], own["momp"].record.estimate[0])
        np.testing.assert_array_equal(own[s].record.truth[0], own["momp"].record.truth[0])
    other = run_mission(short_sc, "momp", 12, planner=ConstantPlanner(1.5, 0.8))
    assert not np.array_equal(other.record.truth[1:], ref.truth[1 : other.record.t.size])


@pytest.mark.parametrize("a,theta", [(0.0, 0.0), (2.5, 1.1), (5.0, -2.7)])
def test_truth_process_noise_has_model_covariance(paper_sc, model, a, theta):
    """The linear map from the standard-normal stream to the truth's process noise, W, satisfies
    W W^T = G Q(u) G^T of (13) (Q_pv(u) of (4) plus the clock blocks), and the anchor's clock noise
    has covariance Q_clk of the anchor."""
    sc = paper_sc
    n_xi = 6 + 2 * (sc.n_sops + 1)
    cols, anchor_cols = [], []
    x0 = initial_truth(sc)
    base = None
    for i in range(n_xi + 1):
        xi = np.zeros((1, n_xi))
        if i < n_xi:
            xi[0, i] = 1.0
        noise = MissionNoise(np.zeros(sc.state_dim), xi, np.zeros((2, sc.n_sops + 1)))
        tr = TruthSimulator(sc, model, noise)
        tr.step(a, theta)
        if i == n_xi:
            base = (tr.x.copy(), tr.anchor.copy())
        else:
            cols.append(tr.x.copy())
            anchor_cols.append(tr.anchor.copy())
    x_det, anchor_det = base
    # noise-free step is the model's mean prediction
    np.testing.assert_allclose(x_det, model.predict_mean(x0, a, theta), rtol=1e-14, atol=1e-12)
    W = np.array(cols).T - x_det[:, None]
    Wa = np.array(anchor_cols).T - anchor_det[:, None]
    Q = model.process_covariance(a, theta)
    np.testing.assert_allclose(W @ W.T, Q, rtol=1e-7, atol=1e-9 * np.abs(Q).max())
    np.testing.assert_allclose((Wa @ Wa.T)[2:, 2:], model.anchor_Q, rtol=1e-7,
                               atol=1e-9 * np.abs(model.anchor_Q).max())
    np.testing.assert_allclose(Wa[:2], 0.0, atol=0)  # the anchor does not move


def test_truth_measurement_noise(paper_sc, model):
    sc = paper_sc
    meas = np.array([[1.0, -2.0, 0.5, 3.0]])
    noise = MissionNoise(np.zeros(sc.state_dim), np.zeros((1, 14)), meas)
    tr = TruthSimulator(sc, model, noise)
    z = tr.measure()
    np.testing.assert_allclose(z - model.measure(tr.x, tr.anchor), np.sqrt([400, 500, 600, 700]) * meas[0],
                               rtol=1e-12)


def test_initial_belief_distribution(paper_sc):
    """x_hat(0|-1) ~ N(x(0), Sigma(0|-1)): whitened errors over many seeds are standard normal."""
    sc = paper_sc.replace(timeout=paper_sc.T)
    P0 = prior_covariance(sc)
    L = np.linalg.cholesky(P0)
    x0 = initial_truth(sc)
    N = 3000
    E = np.empty((N, sc.state_dim))
    for s in range(N):
        bel = initial_belief(sc, MissionNoise.from_seed(s, sc))
        np.testing.assert_array_equal(bel.cov, P0)
        E[s] = np.linalg.solve(L, bel.mean - x0)
    assert np.abs(E.mean(axis=0)).max() < 5 / np.sqrt(N)
    C = np.cov(E.T)
    assert np.abs(C - np.eye(sc.state_dim)).max() < 0.12
    # Mahalanobis distances are chi-square(n): KS test at a loose level
    d2 = np.sum(E**2, axis=1)
    assert stats.kstest(d2, stats.chi2(sc.state_dim).cdf).pvalue > 1e-3


def test_prior_covariance_block_diagonal(paper_sc):
    P = prior_covariance(paper_sc)
    np.testing.assert_array_equal(P[:6, :6], paper_sc.uav_prior_covariance)
    for j, s in enumerate(paper_sc.sops):
        np.testing.assert_array_equal(P[6 + 4 * j : 10 + 4 * j, 6 + 4 * j : 10 + 4 * j], s.prior_covariance)
    mask = np.ones_like(P, dtype=bool)
    mask[:6, :6] = False
    for j in range(paper_sc.n_sops):
        mask[6 + 4 * j : 10 + 4 * j, 6 + 4 * j : 10 + 4 * j] = False
    assert np.all(P[mask] == 0.0)


def _check_mission_invariants(res, sc):
    rec = res.record
    assert res.status in (STATUS_DECLARED, STATUS_TIMEOUT, STATUS_DIVERGED)
    assert res.end_time == pytest.approx(sc.T * res.steps)
    assert res.success == (res.final_distance <= sc.d)
    assert res.final_distance == pytest.approx(np.linalg.norm(res.final_true_position - sc.waypoint))
    assert res.final_error == pytest.approx(np.linalg.norm(res.final_estimated_position - res.final_true_position))
    if res.status == STATUS_TIMEOUT:
        assert res.steps == sc.n_steps
    assert rec.t.size == res.steps + 1
    np.testing.assert_allclose(rec.t, sc.T * np.arange(rec.t.size))
    np.testing.assert_array_equal(rec.estimate[-1, :2], res.final_estimated_position)
    np.testing.assert_array_equal(rec.truth[-1, :2], res.final_true_position)
    e = res.final_estimated_position - res.final_true_position
    assert res.final_nees == pytest.approx(e @ np.linalg.solve(rec.position_cov[-1], e), rel=1e-10)
    eta = criteria.eta_alpha(sc.alpha)
    strat_capped = res.strategy in sc.planner.speed_cap_strategies
    for k in range(rec.t.size):
        S = rec.position_cov[k]
        r_hat = rec.estimate[k, :2]
        assert rec.indicator[k] == pytest.approx(eta * np.linalg.eigvalsh(S)[-1] - sc.d**2, rel=1e-12, abs=1e-9)
        assert rec.stopping_bound[k] == pytest.approx(criteria.stopping_bound(r_hat, S, sc.waypoint, sc.d),
                                                      rel=1e-9, abs=1e-14)
        if k < rec.t.size - 1:
            a, th = rec.input[k]
            g = np.array([a * np.cos(th), a * np.sin(th)])
            v_limit = criteria.speed_cap(r_hat, sc.waypoint, sc.a_max, sc.v_max) if strat_capped else sc.v_max
            if rec.feasible[k]:
                assert criteria.satisfies_constraints(a, g, rec.estimate[k, 2:4], sc.T, sc.a_max, v_limit,
                                                      tol=1e-9)
            else:
                assert (a, th) == criteria.braking_input(rec.estimate[k, 2:4], sc.T, sc.a_max)
    assert res.infeasible_steps == int(np.sum(~rec.feasible[:-1]))
    # the stopping rule did not fire before the end, and fired at the end iff declared
    if res.strategy == "naive":
        fired = np.linalg.norm(rec.estimate[:, :2] - sc.waypoint, axis=1) <= sc.planner.naive_declare_radius
    else:
        fired = rec.stopping_bound <= sc.alpha
    assert not fired[:-1].any()
    assert fired[-1] == (res.status == STATUS_DECLARED)


@pytest.mark.parametrize("strategy,timeout", [("naive", 60.0), ("momp", 8.0), ("adaptive", 150.0)])
def test_mission_invariants(paper_sc, strategy, timeout):
    sc = paper_sc.replace(timeout=timeout).with_planner(n_accel=5, n_heading=12)
    res = run_mission(sc, strategy, 0)
    _check_mission_invariants(res, sc)
    if strategy == "momp":
        assert res.status == STATUS_TIMEOUT
    else:
        # Table II: naive declares after ~27 s, adaptive MOMP after ~91 s on average; both rules must
        # have fired here for the end-of-mission checks above to mean anything.
        assert res.status == STATUS_DECLARED


def test_constant_planner_mission_solver_name(short_sc):
    res = run_mission(short_sc, "momp", 0, planner=ConstantPlanner(0.0, 0.0))
    assert res.solver == "constant"
    assert run_mission(short_sc, "momp", 0).solver == "grid"
    with pytest.raises(ValueError):
        run_mission(short_sc, "bogus", 0)


def test_system_model_matches_scenario(short_sc):
    m = SystemModel.from_scenario(short_sc)
    assert m.n_sops == short_sc.n_sops and m.T == short_sc.T


@pytest.fixture(scope="module")
def near_sc(paper_sc):
    """A near waypoint with a wide tolerance on a coarse grid: missions declare within seconds."""
    return paper_sc.replace(timeout=12.0, waypoint=np.array([30.0, 20.0]), d=100.0).with_planner(
        n_accel=5, n_heading=16
    )


@pytest.mark.parametrize("strategy,seed", [(s, seed) for s in STRATEGY_NAMES for seed in (0, 3)])
def test_on_step_observer_sees_every_step(near_sc, strategy, seed):
    """on_step gets one StepEvent per planning step, k = 0 .. steps - 1 in order, consistent with the
    record: the recorded input is the plan's (a, theta), the belief and truth are row k's, and the
    paper's EKF update with the event's next measurement gives row k + 1's estimate bit for bit."""
    sc = near_sc
    events: list[StepEvent] = []
    res = run_mission(sc, strategy, seed, on_step=events.append)
    rec = res.record
    assert [e.k for e in events] == list(range(res.steps))
    ekf = ExtendedKalmanFilter(SystemModel.from_scenario(sc), sc.measurement_variances)
    first_w = {"naive": (1.0, 0.0), "momp": (1.0, 1.0)}
    for e in events:
        k = e.k
        assert isinstance(e, StepEvent) and e.t == sc.T * k
        assert (rec.input[k, 0], rec.input[k, 1]) == (e.plan.a, e.plan.theta)
        assert rec.feasible[k] == e.plan.feasible
        np.testing.assert_array_equal(rec.truth[k], e.truth[:6])
        np.testing.assert_array_equal(rec.estimate[k], e.belief.mean[:6])
        np.testing.assert_array_equal(rec.position_cov[k], e.belief.cov[:2, :2])
        assert rec.indicator[k] == e.indicator
        assert not e.stop.done
        # the problem posed is the belief, the anchor's next state, the weights and the speed limit
        assert e.problem.mean is e.belief.mean and e.problem.cov is e.belief.cov
        assert e.weights == (e.problem.w1, e.problem.w2)
        if strategy in first_w:
            assert e.weights == first_w[strategy]
        assert 0.0 < e.problem.v_limit <= sc.v_max
        np.testing.assert_array_equal(e.next_anchor[:2], sc.anchor.state[:2])
        upd, _ = ekf.update(ekf.predict(e.belief, e.plan.a, e.plan.theta), e.next_measurement, e.next_anchor)
        np.testing.assert_array_equal(upd.mean[:6], rec.estimate[k + 1])
        if k + 1 < len(events):
            np.testing.assert_array_equal(events[k + 1].problem.anchor_state, next_anchor_state(e.next_anchor, sc.T))
    # observing changes nothing
    plain = run_mission(sc, strategy, seed)
    assert _rows_equal(res.summary_row(), plain.summary_row())
    for name in rec.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(rec, name), getattr(plain.record, name))


def test_on_step_observer_statuses(near_sc, short_sc):
    """Declared and timed-out missions both report exactly their planning steps; an exception raised
    by the observer ends the mission and propagates."""
    ks = []
    declared = run_mission(near_sc, "naive", 0, on_step=lambda e: ks.append(e.k))
    assert declared.status == STATUS_DECLARED and ks == list(range(declared.steps))
    ks.clear()
    timeout = run_mission(short_sc, "momp", 0, record=False, on_step=lambda e: ks.append(e.k))
    assert timeout.status == STATUS_TIMEOUT and ks == list(range(short_sc.n_steps))

    class Enough(Exception):
        pass

    def stop_at_3(e):
        if e.k == 3:
            raise Enough

    with pytest.raises(Enough):
        run_mission(short_sc, "momp", 0, on_step=stop_at_3)


@pytest.mark.parametrize("strategy", STRATEGY_NAMES)
def test_prebuilt_model_gives_identical_mission(near_sc, strategy):
    model = SystemModel.from_scenario(near_sc)
    ref = run_mission(near_sc, strategy, 2)
    got = run_mission(near_sc, strategy, 2, model=model)
    assert _rows_equal(ref.summary_row(), got.summary_row())
    for f in ("nees_position", "nees_state", "nis"):
        np.testing.assert_array_equal(getattr(ref, f), getattr(got, f))
    for name in ref.record.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(ref.record, name), getattr(got.record, name))
    with pytest.raises(ValueError, match="model"):
        run_mission(near_sc, strategy, 2, model=SystemModel.from_scenario(near_sc.replace(sops=near_sc.sops[:1])))


def test_prebuilt_model_is_not_rebuilt(short_sc, monkeypatch):
    """With ``model`` given, the loop builds no SystemModel of its own (estimator and truth share it)."""
    model = SystemModel.from_scenario(short_sc)
    planner = ConstantPlanner(1.0, 0.3)
    ref = run_mission(short_sc, "momp", 4, planner=planner)

    def no_rebuild(sc):
        raise AssertionError("SystemModel.from_scenario called")

    monkeypatch.setattr(SystemModel, "from_scenario", staticmethod(no_rebuild))
    got = run_mission(short_sc, "momp", 4, planner=planner, model=model)
    assert _rows_equal(ref.summary_row(), got.summary_row())
    with pytest.raises(AssertionError, match="from_scenario"):
        run_mission(short_sc, "momp", 4, planner=planner)
