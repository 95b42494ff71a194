"""The first-estimates Jacobian EKF (estimator.kind = "fej-ekf", momp_opt.estimation.fej).

What it must do: equal the EKF wherever the SOP means still sit at their first estimates, use the
Jacobian of (14) at (UAV predicted position, first SOP estimates) with the innovation at the
predicted mean, keep its first estimates in the belief (not in the filter object), fly full
missions, and be reachable from a config override. The default EKF path of ekf_update_stacked is
unchanged bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PAPER_SIM, random_spd

from momp_opt.config import load_scenario_with
from momp_opt.estimation import ExtendedKalmanFilter, Gaussian, covariance_is_valid, joseph_update, make_estimator
from momp_opt.estimation.ekf import (
    ekf_update_stacked,
    linearization_points_stacked,
    linearize_pseudoranges_stacked,
    sop_positions_of,
)
from momp_opt.estimation.fej import FirstEstimatesEKF, FirstEstimatesGaussian, first_sop_positions
from momp_opt.mission import initial_truth, run_mission
from momp_opt.mission.truth import MissionNoise, TruthSimulator, initial_belief
from momp_opt.models import SOP_DIM, UAV_DIM

# An input sequence that moves the UAV (the SOP means then move off their first estimates).
INPUTS = [(3.0, 0.4), (3.0, 0.5), (2.0, 0.5), (0.0, 0.0), (1.0, -0.3)]


def _start(sc, model, seed):
    """The mission loop's start: truth, the prior belief x(0|-1) and the truth's first pseudoranges."""
    noise = MissionNoise.from_seed(seed, sc)
    truth = TruthSimulator(sc, model, noise)
    return truth, initial_belief(sc, noise)


def _sop_positions(x: np.ndarray, m: int) -> np.ndarray:
    return x[UAV_DIM:].reshape(m, SOP_DIM)[:, :2]


def test_default_path_unchanged_and_equal_positions_bitwise(model, paper_sc):
    """jacobian_sop_positions = the means' own SOP positions gives the None path's bits (B = 3)."""
    rng = np.random.default_rng(0)
    B, n, m = 3, model.dim, model.n_sops
    mean = initial_truth(paper_sc)[None] + rng.standard_normal((B, n)) * 10.0
    cov = np.stack([random_spd(rng, n, 100.0) for _ in range(B)])
    anchor = np.repeat(paper_sc.anchor.state[None], B, axis=0)
    z = linearize_pseudoranges_stacked(model, mean, anchor)[0] + rng.standard_normal((B, m + 1)) * 20.0
    R = np.diag(paper_sc.measurement_variances)
    ref = ekf_update_stacked(model, R, mean, cov, z, anchor)
    same = ekf_update_stacked(model, R, mean, cov, z, anchor, jacobian_sop_positions=sop_positions_of(mean, m))
    for a, b in zip(ref, same, strict=True):
        np.testing.assert_array_equal(a, b)
    # and the None path is the EKF's textbook Joseph update with the Jacobian of (14) at the mean
    for b in range(B):
        h, H = model.measure_and_jacobian(mean[b], anchor[b])
        m_ref, c_ref, nis_ref = joseph_update(mean[b], cov[b], z[b] - h, H, R)
        np.testing.assert_allclose(ref[0][b], m_ref, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(ref[1][b], c_ref, rtol=1e-9, atol=1e-9)
        assert ref[2][b] == pytest.approx(nis_ref, rel=1e-9)


@pytest.mark.parametrize("seed", [0, 7])
def test_equals_ekf_while_sops_at_first_estimates(model, paper_sc, seed):
    """Initial update: bitwise the EKF's. The next update (SOP means still x_s(0|0), the first
    estimates, since (13) does not move them): the EKF's to 1e-12. Afterwards the two differ."""
    R = paper_sc.measurement_variances
    fej, ekf = FirstEstimatesEKF(model, R), ExtendedKalmanFilter(model, R)
    truth, prior = _start(paper_sc, model, seed)
    z0 = truth.measure()
    f0, nis_f = fej.update(prior, z0, truth.anchor)
    e0, nis_e = ekf.update(prior, z0, truth.anchor)
    assert isinstance(f0, FirstEstimatesGaussian) and not isinstance(e0, FirstEstimatesGaussian)
    np.testing.assert_array_equal(f0.mean, e0.mean)
    np.testing.assert_array_equal(f0.cov, e0.cov)
    assert nis_f == nis_e
    first = _sop_positions(f0.mean, model.n_sops)
    np.testing.assert_array_equal(f0.first_sop_positions, first)  # x_s(0|0), the first posterior

    a, th = INPUTS[0]
    truth.step(a, th)
    z1 = truth.measure()
    fp, ep = fej.predict(f0, a, th), ekf.predict(e0, a, th)
    np.testing.assert_array_equal(fp.mean, ep.mean)
    np.testing.assert_array_equal(fp.cov, ep.cov)
    np.testing.assert_array_equal(_sop_positions(fp.mean, model.n_sops), first)
    f1, nis_f = fej.update(fp, z1, truth.anchor)
    e1, nis_e = ekf.update(ep, z1, truth.anchor)
    np.testing.assert_allclose(f1.mean, e1.mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(f1.cov, e1.cov, rtol=0, atol=1e-12)
    assert nis_f == pytest.approx(nis_e, rel=0, abs=1e-12)

    # the SOP means have now moved off their first estimates: the next update is no longer the EKF's
    assert np.max(np.abs(_sop_positions(f1.mean, model.n_sops) - first)) > 1e-3
    a, th = INPUTS[1]
    truth.step(a, th)
    z2 = truth.measure()
    f2, _ = fej.update(fej.predict(f1, a, th), z2, truth.anchor)
    e2, _ = ekf.update(ekf.predict(f1, a, th), z2, truth.anchor)
    assert np.max(np.abs(f2.mean - e2.mean)) > 1e-6
    assert np.max(np.abs(f2.cov - e2.cov)) > 1e-6
    np.testing.assert_array_equal(f2.first_sop_positions, first)  # fixed once captured


def _fd_jacobian(model, x, anchor, step=1e-3):
    """Central finite differences of the pseudoranges (14) at x. Shape (m+1, n)."""
    J = np.empty((model.n_sops + 1, model.dim))
    for i in range(model.dim):
        e = np.zeros(model.dim)
        e[i] = step
        J[:, i] = (model.measure(x + e, anchor) - model.measure(x - e, anchor)) / (2 * step)
    return J


def test_jacobian_is_fd_jacobian_at_uav_prediction_and_first_estimates(model, paper_sc):
    """The H fej-ekf uses is the finite-difference Jacobian of (14) at (UAV predicted position,
    first SOP estimates); the innovation is z - h at the predicted mean; and the update is the
    Joseph update with that pair."""
    R = paper_sc.measurement_variances
    fej = FirstEstimatesEKF(model, R)
    truth, prior = _start(paper_sc, model, 3)
    bel, _ = fej.update(prior, truth.measure(), truth.anchor)
    first = bel.first_sop_positions.copy()
    for a, th in INPUTS[:3]:
        truth.step(a, th)
        bel, _ = fej.update(fej.predict(bel, a, th), truth.measure(), truth.anchor)
    truth.step(*INPUTS[3])
    pred = fej.predict(bel, *INPUTS[3])
    z = truth.measure()
    m = model.n_sops
    assert np.max(np.abs(_sop_positions(pred.mean, m) - first)) > 0.5  # the SOP means have moved

    x_lin = pred.mean.copy()
    x_lin[UAV_DIM:].reshape(m, SOP_DIM)[:, :2] = first
    np.testing.assert_array_equal(linearization_points_stacked(pred.mean[None], first[None], m)[0], x_lin)
    h, H = linearize_pseudoranges_stacked(model, pred.mean[None], truth.anchor[None], first[None])
    H_fd = _fd_jacobian(model, x_lin, truth.anchor)
    np.testing.assert_allclose(H[0], H_fd, rtol=0, atol=1e-8)
    np.testing.assert_allclose(h[0], model.measure(pred.mean, truth.anchor), rtol=1e-15, atol=1e-9)
    # ... and it is not the EKF's Jacobian at the predicted mean
    assert np.max(np.abs(H[0] - _fd_jacobian(model, pred.mean, truth.anchor))) > 1e-4

    post, nis = fej.update(pred, z, truth.anchor)
    m_ref, c_ref, nis_ref = joseph_update(pred.mean, pred.cov, z - model.measure(pred.mean, truth.anchor), H_fd,
                                          np.diag(R))
    np.testing.assert_allclose(post.mean, m_ref, rtol=0, atol=1e-5)
    np.testing.assert_allclose(post.cov, c_ref, rtol=1e-6, atol=1e-6)
    assert nis == pytest.approx(nis_ref, rel=1e-6)


def test_prior_first_estimates_option(model, paper_sc):
    """first_estimate="prior" fixes x_s(0|-1); the initial update is the EKF's either way."""
    R = paper_sc.measurement_variances
    truth, prior = _start(paper_sc, model, 1)
    z0 = truth.measure()
    p0, _ = FirstEstimatesEKF(model, R, first_estimate="prior").update(prior, z0, truth.anchor)
    q0, _ = FirstEstimatesEKF(model, R).update(prior, z0, truth.anchor)
    np.testing.assert_array_equal(p0.mean, q0.mean)
    np.testing.assert_array_equal(p0.first_sop_positions, _sop_positions(prior.mean, model.n_sops))
    with pytest.raises(ValueError, match="first_estimate"):
        FirstEstimatesEKF(model, R, first_estimate="latest")


def test_first_estimates_live_in_the_belief(model, paper_sc):
    """One filter object reused across missions (and interleaved) gives each mission's own result."""
    R = paper_sc.measurement_variances

    def fly(fej, seeds):
        runs = {s: list(_start(paper_sc, model, s)) for s in seeds}
        for s in seeds:  # interleaved: every mission's initial update first, then the steps
            truth, prior = runs[s]
            runs[s][1] = fej.update(prior, truth.measure(), truth.anchor)[0]
        for a, th in INPUTS:
            for s in seeds:
                truth, bel = runs[s]
                truth.step(a, th)
                runs[s][1] = fej.update(fej.predict(bel, a, th), truth.measure(), truth.anchor)[0]
        return {s: runs[s][1] for s in seeds}

    shared = fly(FirstEstimatesEKF(model, R), [4, 5])
    for s in (4, 5):
        alone = fly(FirstEstimatesEKF(model, R), [s])[s]
        np.testing.assert_array_equal(shared[s].mean, alone.mean)
        np.testing.assert_array_equal(shared[s].cov, alone.cov)
        np.testing.assert_array_equal(shared[s].first_sop_positions, alone.first_sop_positions)
    assert not np.array_equal(shared[4].first_sop_positions, shared[5].first_sop_positions)


def test_first_estimates_gaussian():
    """Read-only copy of the first estimates; a plain Gaussian has none; the field is required."""
    src = np.array([[1.0, 2.0], [3.0, 4.0]])
    g = FirstEstimatesGaussian(np.zeros(14), np.eye(14), src)
    src[0, 0] = 99.0
    assert g.first_sop_positions[0, 0] == 1.0 and not g.first_sop_positions.flags.writeable
    assert isinstance(g, Gaussian)
    assert first_sop_positions(Gaussian(np.zeros(14), np.eye(14))) is None
    with pytest.raises(ValueError):
        FirstEstimatesGaussian(np.zeros(14), np.eye(14))
    with pytest.raises(ValueError):
        FirstEstimatesGaussian(np.zeros(14), np.eye(14), np.zeros(3))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_full_missions_do_not_diverge(paper_sc, seed):
    """Closed-loop adaptive missions of paper_sim.toml (cut to 4 s) with fej-ekf: no divergence,
    valid covariance, finite NEES; deterministic; same truth/prior as the EKF mission."""
    sc = paper_sc.replace(timeout=4.0).with_estimator(kind="fej-ekf")
    r = run_mission(sc, "adaptive", seed)
    assert r.status in ("timeout", "declared")
    assert r.steps >= 10
    assert np.all(np.isfinite(r.nees_position[: r.steps + 1]))
    assert np.all(np.isfinite(r.nees_state[: r.steps + 1]))
    assert np.all(r.nees_position[: r.steps + 1] < 1e3)
    cov = r.record.position_cov[-1]
    assert covariance_is_valid(cov)
    again = run_mission(sc, "adaptive", seed)
    np.testing.assert_array_equal(r.record.estimate, again.record.estimate)
    ekf = run_mission(paper_sc.replace(timeout=4.0), "adaptive", seed)
    np.testing.assert_array_equal(r.record.truth[0], ekf.record.truth[0])
    np.testing.assert_array_equal(r.record.estimate[0], ekf.record.estimate[0])  # the initial update


def test_config_override_selects_fej(model):
    sc = load_scenario_with(PAPER_SIM, ["estimator.kind=fej-ekf"])
    assert sc.estimator.kind == "fej-ekf"
    est = make_estimator(sc.estimator, model, sc.measurement_variances)
    assert isinstance(est, FirstEstimatesEKF) and est.name == "fej-ekf"
    np.testing.assert_array_equal(est.R, np.diag(sc.measurement_variances))


def test_fej_ekf_flies_in_lockstep_bit_for_bit_as_run_mission():
    """The lockstep engine keeps each mission's first estimates (the initial posterior's SOP positions)."""
    from momp_opt.config import load_scenario
    from momp_opt.mission.lockstep import run_lockstep, supports
    from momp_opt.mission.loop import run_mission

    sc = load_scenario("configs/paper_sim.toml").with_estimator(kind="fej-ekf").replace(timeout=15.0)
    assert supports(sc)
    missions = [("adaptive", 1), ("naive", 2), ("momp", 3)]
    for (strategy, seed), res in zip(missions, run_lockstep(sc, missions), strict=True):
        ref = run_mission(sc, strategy, seed, record=False)
        assert (res.status, res.steps) == (ref.status, ref.steps)
        np.testing.assert_array_equal(res.final_estimated_position, ref.final_estimated_position)
        np.testing.assert_array_equal(res.nees_state, ref.nees_state)
    ekf = run_mission(sc.with_estimator(kind="ekf"), "adaptive", 1, record=False)
    assert not np.array_equal(ekf.nees_state, run_mission(sc, "adaptive", 1, record=False).nees_state)
