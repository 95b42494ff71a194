"""The re-linearising smoother ``ieks`` (issue 33): exactness against closed forms and independent solvers.

- with the linearisation trajectory set to the truth, a pass's posterior at the last step is the
  truth-linearised oracle's (:class:`momp_opt.estimation.oracle.TruthLinearisedEKF`);
- with the trajectory held fixed, a pass is the textbook Kalman filter + RTS smoother of the
  model linearised there (written out here with dense matrices);
- the converged iterate is the batch MAP, as ``scipy.optimize.least_squares`` finds it;
- the batch objective never rises over the accepted iterates; results are deterministic and the
  lockstep engine gives run_mission's bits; every declaration is made on a converged
  re-linearised posterior; bad settings are refused naming the field.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import linalg, optimize

from momp_opt.config import ConfigError, SmootherSettings
from momp_opt.estimation import make_estimator
from momp_opt.estimation.ekf import ExtendedKalmanFilter, Gaussian
from momp_opt.estimation.oracle import TruthLinearisedEKF
from momp_opt.estimation.smoother import (
    MissionHistory,
    SmootherSchedule,
    model_arrays,
    relinearise,
    trajectory_cost,
)
from momp_opt.mission.lockstep import run_lockstep, supports
from momp_opt.mission.loop import run_mission
from momp_opt.mission.truth import MissionNoise, TruthSimulator, initial_belief
from momp_opt.strategies import StopDecision


def _fly(sc, model, seed: int, steps: int):
    """A short open-loop flight: its truth, inputs, pseudoranges and the paper's EKF along it."""
    noise = MissionNoise.from_seed(seed, sc)
    truth = TruthSimulator(sc, model, noise)
    ekf = ExtendedKalmanFilter(model, sc.measurement_variances)
    prior = initial_belief(sc, noise)
    hist = MissionHistory(1, steps, model.dim, sc.n_sops + 1)
    hist.record_prior(0, prior.mean, prior.cov)
    xs = [truth.x.copy()]
    z = truth.measure()
    bel, _ = ekf.update(prior, z, truth.anchor)
    hist.record_update(0, 0, z, truth.anchor, bel.mean)
    rng = np.random.default_rng(seed)
    for k in range(steps):
        a, theta = float(rng.uniform(0.0, 3.0)), float(rng.uniform(-math.pi, math.pi))
        if k % 7 == 0:
            a = 0.0  # Q_c(u) of (5) is singular at a = 0: the pseudo-inverse's other branch
        hist.record_input(0, k, a, math.cos(theta), math.sin(theta))
        truth.step(a, theta)
        z = truth.measure()
        bel = ekf.predict(bel, a, theta)
        bel, _ = ekf.update(bel, z, truth.anchor)
        hist.record_update(0, k + 1, z, truth.anchor, bel.mean)
        xs.append(truth.x.copy())
    return hist, np.array(xs), bel


def test_truth_linearised_pass_is_the_oracle(paper_sc, model):
    steps = 80
    hist, X, _ = _fly(paper_sc, model, 3, steps)
    arr = model_arrays(model, np.diag(paper_sc.measurement_variances))
    settings = SmootherSettings(max_iterations=1, restart="none")
    out = relinearise(arr, hist, 0, steps, settings, hist.lin[0, steps], np.eye(model.dim), lin=X)

    oracle = TruthLinearisedEKF(model, paper_sc.measurement_variances)

    class Truth:
        x = X[0]

    oracle.attach_truth(Truth)
    bel = Gaussian(hist.prior_mean[0], hist.prior_cov[0])
    bel, _ = oracle.update(bel, hist.z[0, 0], hist.anchor[0, 0])
    for k in range(steps):
        bel = oracle.predict(bel, hist.a[0, k], math.atan2(hist.sin_t[0, k], hist.cos_t[0, k]))
        Truth.x = X[k + 1]
        bel, _ = oracle.update(bel, hist.z[0, k + 1], hist.anchor[0, k + 1])
    assert out.iterations == 1 and not out.fell_back
    np.testing.assert_allclose(out.mean, bel.mean, rtol=0, atol=1e-8 * (1 + np.abs(bel.mean).max()))
    np.testing.assert_allclose(out.cov, bel.cov, rtol=1e-8, atol=1e-10)


def _textbook_kf_rts(model, sc, hist, K, lin):
    """Kalman filter + Rauch-Tung-Striebel smoother of the model linearised at ``lin``, dense matrices."""
    R = np.diag(sc.measurement_variances)
    F = np.asarray(model.F)
    x, P = hist.prior_mean[0].copy(), hist.prior_cov[0].copy()
    xf, Pf, xp, Pp = [], [], [None], [None]
    for k in range(K + 1):
        if k > 0:
            theta = math.atan2(hist.sin_t[0, k - 1], hist.cos_t[0, k - 1])
            u = model.predict_mean(np.zeros(model.dim), hist.a[0, k - 1], theta)
            x = F @ x + u
            P = F @ P @ F.T + model.process_covariance(hist.a[0, k - 1], theta)
            xp.append(x.copy())
            Pp.append(P.copy())
        h, H = model.measure_and_jacobian(lin[k], hist.anchor[0, k])
        S = H @ P @ H.T + R
        Kg = P @ H.T @ np.linalg.inv(S)
        x = x + Kg @ (hist.z[0, k] - h - H @ (x - lin[k]))
        P = (np.eye(model.dim) - Kg @ H) @ P
        P = 0.5 * (P + P.T)
        xf.append(x.copy())
        Pf.append(P.copy())
    xs = [None] * (K + 1)
    xs[K] = xf[K]
    for k in range(K - 1, -1, -1):
        G = Pf[k] @ F.T @ np.linalg.inv(Pp[k + 1])
        xs[k] = xf[k] + G @ (xs[k + 1] - xp[k + 1])
    return np.array(xs), xf[K], Pf[K]


def test_fixed_linearisation_pass_is_kalman_filter_and_rts(paper_sc, model):
    steps = 60
    hist, X, _ = _fly(paper_sc, model, 5, steps)
    lin = hist.lin[0, : steps + 1].copy()  # the EKF's own trajectory: any fixed one will do
    ref_xs, ref_m, ref_P = _textbook_kf_rts(model, paper_sc, hist, steps, lin)
    arr = model_arrays(model, np.diag(paper_sc.measurement_variances))
    from momp_opt.estimation.smoother import _pass

    ok, xs, mK, PK = _pass(arr, hist, 0, steps, lin)
    assert ok
    scale = 1 + np.abs(ref_xs).max()
    np.testing.assert_allclose(xs, ref_xs, rtol=0, atol=1e-7 * scale)
    np.testing.assert_allclose(mK, ref_m, rtol=0, atol=1e-7 * scale)
    np.testing.assert_allclose(PK, ref_P, rtol=1e-7, atol=1e-9)
    # the smoothed SOP positions are one point for the whole history: they carry no process noise
    sop = xs[:, 6::4]
    np.testing.assert_allclose(sop, np.broadcast_to(sop[-1], sop.shape), rtol=0, atol=1e-6)


def _least_squares_map(model, sc, hist, K, x_init):
    """The batch MAP by scipy.optimize.least_squares, over x(0) and the process noise in the range of Q."""
    n = model.dim
    L0 = np.linalg.cholesky(hist.prior_cov[0])
    factors, us = [], []
    for k in range(K):
        theta = math.atan2(hist.sin_t[0, k], hist.cos_t[0, k])
        lam, V = np.linalg.eigh(model.process_covariance(hist.a[0, k], theta))
        keep = lam > 1e-12 * lam.max()
        factors.append(V[:, keep] * np.sqrt(lam[keep]))
        us.append(model.predict_mean(np.zeros(n), hist.a[0, k], theta))
    sizes = [f.shape[1] for f in factors]
    sigma = np.sqrt(sc.measurement_variances)

    def trajectory(v):
        x = v[:n]
        X, off = [x], n
        for k in range(K):
            xi = v[off : off + sizes[k]]
            off += sizes[k]
            x = model.F @ x + us[k] + factors[k] @ xi
            X.append(x)
        return np.array(X)

    def residuals(v):
        X = trajectory(v)
        r = [linalg.solve_triangular(L0, X[0] - hist.prior_mean[0], lower=True), v[n:]]
        r += [(hist.z[0, k] - model.measure(X[k], hist.anchor[0, k])) / sigma for k in range(K + 1)]
        return np.concatenate(r)

    # the trajectory is affine in v: dX_k/dv = A[k], stacked once
    nv = n + sum(sizes)
    A = [np.hstack([np.eye(n), np.zeros((n, nv - n))])]
    off = n
    for k in range(K):
        step = model.F @ A[-1]
        step[:, off:off + sizes[k]] += factors[k]
        off += sizes[k]
        A.append(step)
    prior_rows = linalg.solve_triangular(L0, A[0], lower=True)
    noise_rows = np.hstack([np.zeros((nv - n, n)), np.eye(nv - n)])

    def jacobian(v):  # model.jacobian is dh/dx; the residuals are (z - h) / sigma
        X = trajectory(v)
        rows = [prior_rows, noise_rows]
        rows += [-(model.jacobian(X[k], hist.anchor[0, k]) @ A[k]) / sigma[:, None] for k in range(K + 1)]
        return np.vstack(rows)

    v0 = np.concatenate([x_init, np.zeros(sum(sizes))])
    for d in np.random.default_rng(0).standard_normal((3, nv)):  # the Jacobian against central differences
        eps = 1e-3
        np.testing.assert_allclose(jacobian(v0) @ d, (residuals(v0 + eps * d) - residuals(v0 - eps * d)) / (2 * eps),
                                   rtol=1e-5, atol=1e-6)
    sol = optimize.least_squares(residuals, v0, jac=jacobian, xtol=1e-14, ftol=1e-14, gtol=1e-14, method="trf")
    return trajectory(sol.x), 2.0 * sol.cost


def test_converged_smoother_is_the_batch_map(paper_sc, model):
    steps = 25
    hist, X, _ = _fly(paper_sc, model, 8, steps)
    arr = model_arrays(model, np.diag(paper_sc.measurement_variances))
    settings = SmootherSettings(max_iterations=60, tolerance=1e-9)
    out = relinearise(arr, hist, 0, steps, settings, hist.lin[0, steps], np.eye(model.dim))
    assert out.converged and not out.fell_back
    X_map, J_map = _least_squares_map(model, paper_sc, hist, steps, hist.lin[0, 0])
    # 25 s of a 70 m prior leave flat directions: the two optima agree to a millimetre, and the
    # smoother's objective is not above scipy's (to its rounding)
    np.testing.assert_allclose(hist.lin[0, : steps + 1], X_map, rtol=0, atol=1e-3)
    assert out.costs[-1] == pytest.approx(J_map, rel=1e-9)
    assert out.costs[-1] <= J_map * (1 + 1e-13)
    assert trajectory_cost(arr, hist, 0, steps, X_map) == pytest.approx(J_map, rel=1e-9)


def test_objective_never_rises_and_results_are_deterministic(paper_sc, model):
    steps = 300
    hist, X, bel = _fly(paper_sc, model, 11, steps)
    arr = model_arrays(model, np.diag(paper_sc.measurement_variances))
    settings = SmootherSettings(max_iterations=10, tolerance=1e-3)
    copy = MissionHistory(1, steps, model.dim, paper_sc.n_sops + 1)
    for name in vars(hist):
        setattr(copy, name, getattr(hist, name).copy())
    out = relinearise(arr, hist, 0, steps, settings, bel.mean, bel.cov)
    again = relinearise(arr, copy, 0, steps, settings, bel.mean, bel.cov)
    assert len(out.costs) >= 2
    assert all(b <= a * (1 + 1e-12) for a, b in zip(out.costs, out.costs[1:], strict=False))
    assert np.array_equal(out.mean, again.mean) and np.array_equal(out.cov, again.cov)
    assert np.array_equal(hist.lin, copy.lin) and out.costs == again.costs
    # the re-linearised trajectory's objective is below the truth's: it is the (local) MAP
    assert out.costs[-1] <= trajectory_cost(arr, hist, 0, steps, X)


def test_a_failing_pass_falls_back_to_the_filter(paper_sc, model):
    steps = 20
    hist, _, bel = _fly(paper_sc, model, 2, steps)
    hist.prior_cov[0] = -np.eye(model.dim)  # no longer a covariance: the first update cannot run
    arr = model_arrays(model, np.diag(paper_sc.measurement_variances))
    lin_before = hist.lin.copy()
    out = relinearise(arr, hist, 0, steps, SmootherSettings(), bel.mean, bel.cov)
    assert out.fell_back and not out.converged
    assert np.array_equal(out.mean, bel.mean) and np.array_equal(out.cov, bel.cov)
    assert np.array_equal(hist.lin, lin_before)


def test_schedule_triggers_and_veto():
    s = SmootherSchedule(SmootherSettings(trigger="certificate", min_interval=1.0, interval=0.0), T=0.1)
    passing = StopDecision(True, 0.01)
    failing = StopDecision(False, 0.2)
    naive = StopDecision(True, math.nan)
    assert s.due(5, -1.0, passing) and not s.due(5, -1.0, failing) and not s.due(5, -1.0, naive)
    assert not s.allows(5, passing) and s.allows(5, naive)

    class Outcome:
        iterations, converged, fell_back, seconds = 3, True, False, 0.01

    s.note(5, Outcome)
    assert s.allows(5, passing) and not s.allows(6, passing)
    assert not s.due(14, -1.0, passing) and s.due(15, -1.0, passing)  # at most once per second
    Outcome.converged = False
    s.note(15, Outcome)
    assert not s.allows(15, passing)  # an unconverged smoother does not certify
    every = SmootherSchedule(SmootherSettings(interval=2.0), T=0.1)
    assert not every.due(0, 1.0, failing) and every.due(20, 1.0, failing)
    late = SmootherSchedule(SmootherSettings(interval=2.0, interval_from=30.0), T=0.1)
    due = [k for k in range(400) if late.due(k, 1.0, failing) and late.note(k, Outcome) is None]
    assert due == [300, 320, 340, 360, 380]  # the schedule starts at 30 s, then every 2 s
    ind = SmootherSchedule(SmootherSettings(trigger="indicator"), T=0.1)
    assert ind.due(3, -0.5, failing) and not ind.due(3, 0.5, failing)
    switch = SmootherSchedule(SmootherSettings(trigger="switch"), T=0.1)
    assert not switch.due(1, 0.5, failing)  # (48) fails
    assert switch.due(2, -0.5, failing)  # (48) starts to hold: the weights switch
    switch.note(2, Outcome)
    assert not switch.due(30, -0.5, failing)  # still holding: no new onset
    assert switch.due(31, -0.5, passing)  # the certificate would declare
    assert not switch.due(32, 0.5, failing) and switch.due(33, -0.5, failing)  # a new onset
    rep = s.report()
    assert rep["smoother_calls"] == 2 and rep["smoother_iterations"] == 6 and rep["smoother_unconverged"] == 1


@pytest.fixture(scope="module")
def ieks_sc(paper_sc):
    """ieks on a coarse grid with a near waypoint and a wide tolerance: missions declare within seconds."""
    return paper_sc.replace(timeout=15.0, waypoint=np.array([30.0, 20.0]), d=100.0).with_planner(
        n_accel=5, n_heading=16).with_estimator(kind="ieks")


def test_declarations_stand_on_a_converged_relinearisation(paper_sc, ieks_sc, monkeypatch):
    import momp_opt.mission.loop as loop

    made = []

    def capture(*args, **kwargs):
        made.append(make_estimator(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(loop, "make_estimator", capture)
    coarse = paper_sc.with_planner(n_accel=5, n_heading=16).with_estimator(kind="ieks")
    outcomes = []
    for sc, seed in ((coarse, 0), (coarse, 1), (coarse, 2), (coarse, 3), (ieks_sc, 0)):
        res = run_mission(sc, "adaptive", seed, record=True)
        schedule = made[-1].schedule
        assert res.planner_report["smoother_calls"] == schedule.calls >= 1
        k = res.steps
        if res.declared:  # re-linearised, to convergence, at the declaring step, and certified there
            assert schedule.fresh_step == k
            assert res.record.stopping_bound[k] <= sc.alpha
            assert res.certified_radius <= sc.d
        else:  # at_end: the final belief is re-linearised too, and the record's last row is it
            assert schedule.last_call == k
        np.testing.assert_array_equal(res.record.estimate[k, :2], res.final_estimated_position)
        outcomes.append(res.status)
    assert outcomes.count("declared") >= 2 and outcomes[-1] == "timeout"


def test_lockstep_equals_run_mission(ieks_sc):
    assert supports(ieks_sc)
    missions = [(s, seed) for seed in (0, 1, 2, 3) for s in ("naive", "momp", "adaptive")]
    batch = run_lockstep(ieks_sc, missions)
    alone = run_lockstep(ieks_sc, missions[5:7])
    for (s, seed), r in zip(missions, batch, strict=True):
        ref = run_mission(ieks_sc, s, seed, record=False)
        for f in dataclasses.fields(ref):
            if f.name in ("wall_time", "record"):
                continue
            a, b = getattr(r, f.name), getattr(ref, f.name)
            if f.name == "planner_report":
                a = {key: v for key, v in a.items() if not key.endswith("_ms")}
                b = {key: v for key, v in b.items() if not key.endswith("_ms")}
                assert a.keys() == b.keys() and all(a[q] == b[q] or (a[q] != a[q] and b[q] != b[q]) for q in a)
            elif isinstance(a, np.ndarray):
                assert np.array_equal(a, b, equal_nan=True), (s, seed, f.name)
            else:
                assert a == b or (a != a and b != b), (s, seed, f.name)
    for r, q in zip(alone, batch[5:7], strict=True):
        assert np.array_equal(r.nees_state, q.nees_state, equal_nan=True) and r.status == q.status
    assert any(r.planner_report["smoother_calls"] >= 1 for r in batch)


@pytest.mark.parametrize(("field", "value"), [
    ("trigger", "sometimes"), ("min_interval", 0.0), ("interval", -1.0), ("max_iterations", 0),
    ("tolerance", 0.0), ("at_end", "yes"), ("max_iterations", 10**6), ("window", 3.0), ("restart", "always"),
    ("interval_from", -5.0), ("interval_from", 2e6),
])
def test_bad_settings_name_the_field(paper_sc, field, value):
    with pytest.raises(ConfigError) as err:
        paper_sc.with_estimator(kind="ieks", smoother={field: value})
    assert f"estimator.smoother.{field}" in str(err.value) or (field == "window" and "window" in str(err.value))


def _copy(hist: MissionHistory) -> MissionHistory:
    out = MissionHistory(1, 1, 1, 1)
    for name in vars(hist):
        setattr(out, name, getattr(hist, name).copy())
    return out


def test_restart_from_the_prior_sops_leaves_a_wrong_basin(paper_sc, model, monkeypatch):
    """Seed 45 of Table II: without the restart, ieks declares 31.8 m off, an SOP 82 m off, on a
    local minimum of the batch objective; Gauss-Newton from the prior's SOP positions finds the
    lower one (docs/results/smoother.md section 1)."""
    import momp_opt.mission.loop as loop

    made = []

    def capture(*args, **kwargs):
        made.append(make_estimator(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(loop, "make_estimator", capture)
    one = paper_sc.with_estimator(kind="ieks", smoother={"restart": "none"})
    res = run_mission(one, "adaptive", 45, record=False)
    assert res.declared and res.final_distance > one.d
    est = made[-1]
    k, arr, hist = est.k, est.arrays, est.history
    X = hist.lin[0, : k + 1].copy()
    J_one = trajectory_cost(arr, hist, 0, k, X)
    out = relinearise(arr, hist, 0, k, SmootherSettings(restart="every-call"), X[-1], np.eye(model.dim))
    assert out.restarted and out.converged
    assert out.costs[-1] < J_one - 50.0  # chi-square units: a decisively better basin
    assert trajectory_cost(arr, hist, 0, k, hist.lin[0, : k + 1]) == pytest.approx(out.costs[-1], rel=1e-12)
    # the run kept is the one with the lower objective, whichever it is
    arr2 = model_arrays(model, np.diag(paper_sc.measurement_variances))
    for seed in (11, 12, 13):
        hist2, _, bel = _fly(paper_sc, model, seed, 200)
        a = relinearise(arr2, _copy(hist2), 0, 200, SmootherSettings(restart="none"), bel.mean, bel.cov)
        b = relinearise(arr2, _copy(hist2), 0, 200, SmootherSettings(restart="every-call"), bel.mean, bel.cov)
        assert b.iterations > a.iterations
        if b.restarted:
            assert b.costs[-1] < a.costs[-1]
        else:
            assert np.array_equal(a.mean, b.mean) and a.costs == b.costs


def test_the_second_start_runs_before_a_declaration(paper_sc, monkeypatch):
    """restart = "declaration": seed 45 no longer declares on the wrong basin; the restart ran where the
    certificate passed, and a mission flown with restart = "none" declares 31.8 m off."""
    import momp_opt.mission.loop as loop

    made = []

    def capture(*args, **kwargs):
        made.append(make_estimator(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(loop, "make_estimator", capture)
    res = run_mission(paper_sc.with_estimator(kind="ieks"), "adaptive", 45, record=False)
    schedule = made[-1].schedule
    assert schedule.restarts >= 1 and res.planner_report["smoother_restarts"] == schedule.restarts
    assert not (res.declared and res.final_distance > paper_sc.d)
    assert res.declared and schedule.fresh_step == res.steps
    lock = run_lockstep(paper_sc.with_estimator(kind="ieks"), [("adaptive", 45), ("adaptive", 46)])[0]
    assert lock.status == res.status and lock.steps == res.steps
    assert np.array_equal(lock.nees_state, res.nees_state, equal_nan=True)
    assert lock.certified_radius == res.certified_radius
    assert lock.planner_report["smoother_restarts"] == res.planner_report["smoother_restarts"]
