"""The Gaussian-sum EKF (issue 11): splitting, per-component Kalman updates, weights, merging, lockstep."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

from momp_opt.config import ConfigError, load_scenario, load_scenario_with
from momp_opt.estimation import make_estimator
from momp_opt.estimation.ekf import ExtendedKalmanFilter, Gaussian, joseph_update, linear_predict
from momp_opt.estimation.gsf import (
    GaussianSumFilter,
    binomial_split,
    collapse_stacked,
    gsf_update_stacked,
    moment_match,
    range_nonlinearity_stacked,
    reduce_stacked,
    runnalls_reduce,
    split_along,
    split_prior,
)
from momp_opt.estimation.mixture import GaussianMixture, position_components
from momp_opt.mission.lockstep import run_lockstep, supports
from momp_opt.mission.loop import run_mission
from momp_opt.mission.truth import MissionNoise, TruthSimulator, initial_belief
from momp_opt.models import POS, SOP_DIM, UAV_DIM, SystemModel

PAPER = "configs/paper_sim.toml"


@pytest.fixture(scope="module")
def paper():
    return load_scenario(PAPER)


def _random_spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T + n * np.eye(n))


@pytest.mark.parametrize("M", [1, 3, 5, 7, 9])
@pytest.mark.parametrize("spread", [0.3, 0.6716, 0.9])
def test_binomial_split_is_a_standard_normal_in_mean_and_variance(M, spread):
    w, mu = binomial_split(M, spread)
    assert w.sum() == pytest.approx(1.0, abs=1e-15)
    assert np.all(w > 0)
    assert w @ mu == pytest.approx(0.0, abs=1e-15)
    var = spread**2 + w @ mu**2 if M > 1 else 1.0
    assert var == pytest.approx(1.0, abs=1e-14)
    # and the weights are the binomial probabilities (Raitoharju et al. 2015)
    np.testing.assert_allclose(w, stats.binom.pmf(np.arange(M), M - 1, 0.5), rtol=1e-14)


def test_split_along_preserves_mean_and_covariance_and_narrows_the_direction():
    rng = np.random.default_rng(3)
    n = 7
    P = _random_spd(rng, n)
    m = rng.standard_normal(n)
    v = rng.standard_normal(n)
    w, M, C = split_along(np.ones(1), m[None], P[None], v, 5, 0.6716)
    mean, cov = moment_match(w, M, C)
    np.testing.assert_allclose(mean, m, atol=1e-13)
    np.testing.assert_allclose(cov, P, rtol=1e-12, atol=1e-12)
    # each child's variance along v is spread^2 of the parent's
    for Ck in C:
        assert v @ Ck @ v == pytest.approx(0.6716**2 * (v @ P @ v), rel=1e-12)
        np.linalg.cholesky(Ck)  # still positive definite


def test_split_prior_preserves_the_prior_and_splits_across_each_line_of_sight(paper):
    noise = MissionNoise.from_seed(5, paper)
    prior = initial_belief(paper, noise)
    g = split_prior(prior, paper.n_sops, 3, 3, 0.6716)
    assert g.n_components == 3**paper.n_sops * 9
    assert g.weights.sum() == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(g.mean, prior.mean, atol=1e-9)
    np.testing.assert_allclose(g.cov, prior.cov, rtol=1e-10, atol=1e-9)
    # the SOP means move only across the line of sight from the UAV's prior mean
    for j in range(paper.n_sops):
        i = 6 + 4 * j
        los = prior.mean[i : i + 2] - prior.mean[POS]
        shifts = g.means[:, i : i + 2] - prior.mean[i : i + 2]
        np.testing.assert_allclose(shifts @ los, 0.0, atol=1e-8 * np.linalg.norm(los))
        assert np.ptp(shifts @ np.array([-los[1], los[0]])) > 0.0


def _fixed_inputs(k):
    return 1.0 + 0.5 * math.sin(0.05 * k), 0.3 + 0.01 * k


def test_one_component_gsf_equals_the_ekf(paper):
    """A Gaussian-sum filter with no split is the paper's EKF: every predict/update from the same belief
    agrees to 1e-12 (relative), and the two filters run side by side for 300 steps stay within 1e-9
    (rounding accumulates along the chain: the GSF's Joseph update groups its products differently)."""
    model = SystemModel.from_scenario(paper)
    noise = MissionNoise.from_seed(11, paper)
    truth = TruthSimulator(paper, model, noise)
    ekf = ExtendedKalmanFilter(model, paper.measurement_variances)
    sc1 = paper.with_estimator(kind="gsf", gsf={"sop_split": 1, "uav_split": 1})
    gsf = make_estimator(sc1.estimator, model, paper.measurement_variances)
    assert isinstance(gsf, GaussianSumFilter)

    def close(g, e, rtol):
        scale = np.sqrt(np.diag(e.cov))
        np.testing.assert_allclose(g.mean / scale, e.mean / scale, rtol=0, atol=rtol * np.abs(e.mean / scale).max())
        np.testing.assert_allclose(g.cov, e.cov, rtol=0, atol=rtol * np.max(np.abs(e.cov)))

    prior = initial_belief(paper, noise)
    z = truth.measure()
    e, nis_e = ekf.update(prior, z, truth.anchor)
    g, nis_g = gsf.update(gsf.initialize(prior), z, truth.anchor)
    for k in range(300):
        assert g.n_components == 1 and g.weights[0] == 1.0
        close(g, e, 1e-9)
        a, th = _fixed_inputs(k)
        truth.step(a, th)
        z = truth.measure()
        e_pred = ekf.predict(e, a, th)
        g_from_e, nis_one = gsf.update(gsf.predict(GaussianMixture(np.ones(1), e.mean[None], e.cov[None]), a, th),
                                       z, truth.anchor)
        e, nis_e = ekf.update(e_pred, z, truth.anchor)
        close(g_from_e, e, 1e-12)
        assert nis_one == pytest.approx(nis_e, rel=1e-12)
        g, nis_g = gsf.update(gsf.predict(g, a, th), z, truth.anchor)


def test_on_a_linear_gaussian_model_every_component_is_the_kalman_filter(paper):
    """With a linear measurement z = C x + v, each component is the Kalman filter from its own prior
    and the weights are the exact posterior weights w_i N(z; C m_i, C P_i C^T + R) / sum."""
    model = SystemModel.from_scenario(paper)
    n = model.F.shape[0]
    rng = np.random.default_rng(2)
    p = 4
    Cm = rng.standard_normal((p, n))
    R_diag = np.array([4.0, 9.0, 1.0, 2.0])
    w0 = np.array([0.2, 0.5, 0.3])
    means = rng.standard_normal((3, n)) * 10
    covs = np.stack([_random_spd(rng, n, 5.0) for _ in range(3)])

    def linear(mean, anchor):
        return mean @ Cm.T, np.broadcast_to(Cm, (mean.shape[0], p, n)).copy()

    kf = [Gaussian(means[i], covs[i]) for i in range(3)]
    W, M, P = w0[None].copy(), means[None].copy(), covs[None].copy()
    alive = np.ones((1, 3), dtype=bool)
    anchor = np.zeros((1, 4))
    w_exact = w0.copy()
    for k in range(20):
        a, th = _fixed_inputs(k)
        kf = [linear_predict(model, b, a, th) for b in kf]
        from momp_opt.estimation.gsf import gsf_predict_stacked

        M, P = gsf_predict_stacked(model, M, P, alive, np.array([a]), np.array([math.cos(th)]),
                                   np.array([math.sin(th)]))
        x = kf[k % 3].mean + rng.standard_normal(n)  # measurements the components find plausible
        z = Cm @ x + rng.standard_normal(p) * np.sqrt(R_diag)
        lik = np.array([stats.multivariate_normal(Cm @ b.mean, Cm @ b.cov @ Cm.T + np.diag(R_diag)).pdf(z)
                        for b in kf])
        w_exact = w_exact * lik / (w_exact @ lik)
        kf = [Gaussian(*joseph_update(b.mean, b.cov, z - Cm @ b.mean, Cm, np.diag(R_diag))[:2]) for b in kf]
        W, M, P, alive, _ = gsf_update_stacked(model, np.diag(R_diag), W, M, P, alive, z[None], anchor, 0.0,
                                               linearise=linear)
        for i in range(3):
            np.testing.assert_allclose(M[0, i], kf[i].mean, rtol=1e-10, atol=1e-9)
            np.testing.assert_allclose(P[0, i], kf[i].cov, rtol=1e-9, atol=1e-9 * np.abs(kf[i].cov).max())
        np.testing.assert_allclose(W[0], w_exact, rtol=1e-8, atol=1e-300)
        assert w_exact.min() > 1e-12  # the weights compared are not all 0 or 1


def test_merging_preserves_the_mixtures_mean_and_covariance():
    rng = np.random.default_rng(7)
    n, C = 6, 12
    w = rng.dirichlet(np.ones(C))
    m = rng.standard_normal((C, n)) * 3
    P = np.stack([_random_spd(rng, n) for _ in range(C)])
    mean, cov = moment_match(w, m, P)
    for threshold, cap in ((0.0, 5), (0.5, 1000), (np.inf, 1000), (0.0, 1)):
        w2, m2, P2, _ = runnalls_reduce(w, m, P, threshold, cap)
        assert w2.shape[0] <= max(cap, 1) or threshold > 0
        assert w2.sum() == pytest.approx(1.0, abs=1e-14)
        mean2, cov2 = moment_match(w2, m2, P2)
        np.testing.assert_allclose(mean2, mean, atol=1e-12)
        np.testing.assert_allclose(cov2, cov, rtol=1e-11, atol=1e-11)
    w1, m1, P1, _ = runnalls_reduce(w, m, P, np.inf, 1000)
    assert w1.shape[0] == 1
    np.testing.assert_allclose(P1[0], cov, rtol=1e-11)


def test_merging_takes_identical_components_first_and_stacked_equals_one_by_one():
    rng = np.random.default_rng(8)
    n = 5
    P = _random_spd(rng, n)
    m = np.stack([np.zeros(n), np.zeros(n), np.full(n, 30.0)])
    w = np.array([0.3, 0.3, 0.4])
    w2, m2, _, _ = runnalls_reduce(w, m, np.stack([P, P, P]), 1e-9, 1000)  # only the zero-cost pair
    np.testing.assert_allclose(w2, [0.6, 0.4])
    np.testing.assert_allclose(m2[1], m[2])
    # the stacked form (padded slots, two missions) gives each mission's one-by-one result
    Ws = np.array([[0.3, 0.3, 0.4, 0.0], [0.5, 0.5, 0.0, 0.0]])
    Ms = np.zeros((2, 4, n))
    Ms[0, :3] = m
    Ms[1, 1] = 1.0
    Ps = np.zeros((2, 4, n, n))
    Ps[:, :3] = P
    alive = Ws > 0
    W, M, Pr, A, _ = reduce_stacked(Ws, Ms, Ps, alive, 0.0, 1)
    for b in range(2):
        ref = runnalls_reduce(Ws[b, alive[b]], Ms[b, alive[b]], Ps[b, alive[b]], 0.0, 1)
        assert A[b].sum() == 1
        np.testing.assert_array_equal(W[b, A[b]], ref[0])
        np.testing.assert_array_equal(M[b, A[b]], ref[1])


def test_weights_prune_below_the_floor_and_always_keep_the_heaviest(paper):
    model = SystemModel.from_scenario(paper)
    noise = MissionNoise.from_seed(2, paper)
    truth = TruthSimulator(paper, model, noise)
    gsf = GaussianSumFilter(model, paper.measurement_variances,
                            paper.with_estimator(kind="gsf", gsf={"weight_floor": 0.9}).estimator.gsf)
    g, _ = gsf.update(gsf.initialize(initial_belief(paper, noise)), truth.measure(), truth.anchor)
    assert g.n_components >= 1 and g.weights.sum() == pytest.approx(1.0)
    assert np.all(g.weights >= 0.9) or g.n_components == 1


def test_position_components_of_a_gaussian_is_one_component(paper):
    b = initial_belief(paper, MissionNoise.from_seed(0, paper))
    w, r, S = position_components(b)
    assert w.tolist() == [1.0]
    np.testing.assert_array_equal(r[0], b.mean[POS])
    np.testing.assert_array_equal(S[0], b.cov[POS, POS])
    g = GaussianMixture(np.ones(1), b.mean[None], b.cov[None])
    np.testing.assert_array_equal(g.mean, b.mean)
    np.testing.assert_array_equal(g.cov, b.cov)


def _assert_each_equals_run_mission(sc, missions, batch):
    """Each lockstep result has the status, steps, final estimate, NEES and NIS of run_mission, bit for bit."""
    for (strategy, seed), res in zip(missions, batch, strict=True):
        ref = run_mission(sc, strategy, seed, record=False)
        assert res.status == ref.status and res.steps == ref.steps
        np.testing.assert_array_equal(res.final_estimated_position, ref.final_estimated_position)
        np.testing.assert_array_equal(res.nees_state, ref.nees_state)
        np.testing.assert_array_equal(res.nis, ref.nis)


@pytest.mark.parametrize("gsf", [{}, {"merge_threshold": 1e-3, "merge_interval": 5, "max_components": 20},
                                 {"collapse_nonlinearity": 0.15}])  # naive 2 and momp 3 collapse mid-flight
def test_lockstep_gsf_equals_run_mission_bit_for_bit(paper, gsf):
    sc = paper.replace(timeout=12.0).with_estimator(kind="gsf", gsf={"sop_split": 3, "uav_split": 1, **gsf})
    assert supports(sc)
    missions = [("adaptive", 1), ("naive", 2), ("momp", 3)]
    batch = run_lockstep(sc, missions)
    alone = run_lockstep(sc, missions[1:2])
    _assert_each_equals_run_mission(sc, missions, batch)
    np.testing.assert_array_equal(alone[0].nees_state, batch[1].nees_state)
    if gsf.get("collapse_nonlinearity"):  # the case is the one meant: a collapse in the batch, not at k = 0
        sizes = []
        run_mission(sc, "naive", 2, record=False, on_step=lambda ev: sizes.append(ev.belief.n_components))
        assert sizes[0] > 1 and sizes[-1] == 1


def test_lockstep_gsf_with_missions_ending_apart_equals_run_mission(paper):
    """Missions that declare at different steps leave the batch mid-flight (its slots shrink, the spare
    buffers are reallocated, dead slots hold stale components): each still gets run_mission's bits."""
    sc = paper.replace(timeout=30.0, d=100.0).with_estimator(kind="gsf", gsf={"sop_split": 3, "uav_split": 1})
    missions = [("adaptive", 1), ("naive", 2), ("momp", 3), ("adaptive", 4)]
    batch = run_lockstep(sc, missions)
    assert len({r.steps for r in batch}) == len(missions) and all(r.status == "declared" for r in batch)
    _assert_each_equals_run_mission(sc, missions, batch)


def test_bad_gsf_settings_name_the_field(paper):
    for field, value in (("sop_split", 2), ("uav_split", 0), ("split_spread", 1.0), ("weight_floor", 1.0),
                         ("merge_threshold", -1.0), ("merge_interval", 0), ("jacobians", "last"), ("bogus", 1),
                         ("collapse_nonlinearity", -0.1), ("iterations", 0)):
        with pytest.raises(ConfigError, match=rf"estimator\.gsf\.{field}"):
            load_scenario_with(PAPER, [f"estimator.gsf.{field}={value!r}".replace("'", '"')])
    sc = load_scenario_with(PAPER, ["estimator.kind=gsf", "estimator.gsf.sop_split=5"])
    assert sc.estimator.kind == "gsf" and sc.estimator.gsf.sop_split == 5


def test_cli_rejects_a_bad_gsf_setting_in_one_line(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "momp_opt.cli", "mc", PAPER, "--runs", "2", "--out", str(tmp_path / "x"),
         "--set", "estimator.gsf.sop_split=4"], capture_output=True, text=True,
    )
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "estimator.gsf.sop_split" in lines[0] and "4" in lines[0]
    assert "Traceback" not in out.stderr


def test_one_component_gsf_with_first_estimates_is_fej_ekf(paper):
    """``jacobians = "first"`` is the first-estimates EKF per component: with no split, fej-ekf (to 1e-12
    per step from the same belief, first estimates = the posterior of the initial update)."""
    from momp_opt.estimation.fej import FirstEstimatesEKF, FirstEstimatesGaussian

    model = SystemModel.from_scenario(paper)
    noise = MissionNoise.from_seed(4, paper)
    truth = TruthSimulator(paper, model, noise)
    fej = FirstEstimatesEKF(model, paper.measurement_variances)
    est = paper.with_estimator(kind="gsf", gsf={"sop_split": 1, "uav_split": 1, "jacobians": "first"}).estimator
    gsf = make_estimator(est, model, paper.measurement_variances)
    prior = initial_belief(paper, noise)
    z = truth.measure()
    f, _ = fej.update(prior, z, truth.anchor)
    g, _ = gsf.update(gsf.initialize(prior), z, truth.anchor)
    assert isinstance(f, FirstEstimatesGaussian)
    for k in range(120):
        a, th = _fixed_inputs(k)
        truth.step(a, th)
        z = truth.measure()
        g_from_f = GaussianMixture(np.ones(1), f.mean[None], f.cov[None], first_means=g.first_means, updates=k + 1)
        g1, _ = gsf.update(gsf.predict(g_from_f, a, th), z, truth.anchor)
        f, _ = fej.update(fej.predict(f, a, th), z, truth.anchor)
        np.testing.assert_allclose(g1.means[0], f.mean, rtol=1e-12, atol=1e-12 * np.abs(f.mean).max())
        np.testing.assert_allclose(g1.covs[0], f.cov, rtol=0, atol=1e-12 * np.abs(f.cov).max())
    # the first estimates never moved, and they are the initial posterior's
    np.testing.assert_array_equal(g1.first_means, g.first_means)


def test_range_nonlinearity_is_the_sampled_second_order_linearisation_error(paper):
    """eta_j sqrt(R_jj) is the mean error of linearising the range (14) at the belief's mean, checked by
    sampling the belief: E[rho(x) - rho(mean) - d rho (x - mean)] over 400,000 draws, for the anchor
    and every unknown SOP, at priors 4 and 16 times narrower than the paper's (where the higher orders
    are small; at the full prior they add up to ~12 % for the farthest-bending SOP)."""
    model = SystemModel.from_scenario(paper)
    prior = initial_belief(paper, MissionNoise.from_seed(4, paper))
    anchor = np.asarray(paper.anchor.state, dtype=float)
    R = np.asarray(paper.measurement_variances, dtype=float)
    rng = np.random.default_rng(0)
    for scale in (1.0 / 4.0, 1.0 / 16.0):
        cov = prior.cov * scale
        eta = range_nonlinearity_stacked(model, R, prior.mean[None], cov[None], anchor[None])[0]
        x = rng.multivariate_normal(prior.mean, cov, size=400_000)
        r = x[:, 0:2]
        emitters = [np.broadcast_to(anchor[:2], r.shape)] + [
            x[:, UAV_DIM + SOP_DIM * j : UAV_DIM + SOP_DIM * j + 2] for j in range(model.n_sops)]
        for j, s in enumerate(emitters):
            s0 = anchor[:2] if j == 0 else prior.mean[UAV_DIM + SOP_DIM * (j - 1) : UAV_DIM + SOP_DIM * (j - 1) + 2]
            rho0 = np.linalg.norm(prior.mean[0:2] - s0)
            u = (prior.mean[0:2] - s0) / rho0
            rel = r - s
            err = np.linalg.norm(rel, axis=1) - rho0 - (rel - (prior.mean[0:2] - s0)) @ u
            sampled = err.mean() / math.sqrt(R[j])
            se = err.std() / math.sqrt(err.size) / math.sqrt(R[j])
            # second order: agreement to the third-order term (a few % at these ranges) plus sampling noise
            assert abs(eta[j] - sampled) <= 0.05 * eta[j] + 4 * se, (scale, j, eta[j], sampled)


def test_collapse_keeps_the_moments_and_leaves_the_others_alone():
    rng = np.random.default_rng(8)
    B, C, n = 3, 4, 5
    W = rng.random((B, C))
    W /= W.sum(axis=1, keepdims=True)
    M = rng.standard_normal((B, C, n))
    P = np.stack([[_random_spd(rng, n) for _ in range(C)] for _ in range(B)])
    A = np.ones((B, C), dtype=bool)
    mean, cov = moment_match(W, M, P)
    eta = np.array([[0.05, 0.01], [0.5, 0.01], [0.1, 0.1]])
    W2, M2, P2, A2, collapsed = collapse_stacked(W, M, P, A, mean, cov, eta, threshold=0.1)
    assert collapsed.tolist() == [True, False, True]
    for b in (0, 2):
        assert A2[b].tolist() == [True, False, False, False] and W2[b, 0] == 1.0
        m2, c2 = moment_match(W2[b : b + 1], M2[b : b + 1], P2[b : b + 1])
        np.testing.assert_allclose(m2[0], mean[b], rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(c2[0], cov[b], rtol=1e-14, atol=1e-14)
    np.testing.assert_array_equal(W2[1], W[1])
    np.testing.assert_array_equal(P2[1], P[1])
    assert not collapse_stacked(W, M, P, A, mean, cov, eta, threshold=0.0)[4].any()


def test_a_collapsed_mixture_runs_the_ekf_from_its_moment_matched_belief(paper):
    """With a threshold above every nonlinearity the first update collapses the mixture to the
    moment-matched Gaussian of its posterior components; from there the filter is the EKF's one
    component (equal to 1e-12 at every step)."""
    model = SystemModel.from_scenario(paper)
    noise = MissionNoise.from_seed(2, paper)
    truth = TruthSimulator(paper, model, noise)
    kept = make_estimator(paper.with_estimator(kind="gsf").estimator, model, paper.measurement_variances)
    sc = paper.with_estimator(kind="gsf", gsf={"collapse_nonlinearity": 1e9})
    gsf = make_estimator(sc.estimator, model, paper.measurement_variances)
    ekf = ExtendedKalmanFilter(model, paper.measurement_variances)
    prior = initial_belief(paper, noise)
    z = truth.measure()
    full, _ = kept.update(kept.initialize(prior), z, truth.anchor)
    g, _ = gsf.update(gsf.initialize(prior), z, truth.anchor)
    assert full.n_components > 1 and g.n_components == 1 and g.weights[0] == 1.0
    np.testing.assert_array_equal(g.means[0], full.mean)
    np.testing.assert_array_equal(g.covs[0], full.cov)
    e = Gaussian(full.mean, full.cov)
    for k in range(50):
        a, th = _fixed_inputs(k)
        truth.step(a, th)
        z = truth.measure()
        g, _ = gsf.update(gsf.predict(g, a, th), z, truth.anchor)
        e, _ = ekf.update(ekf.predict(e, a, th), z, truth.anchor)
        assert g.n_components == 1
        np.testing.assert_allclose(g.mean, e.mean, rtol=0, atol=1e-12 * np.abs(e.mean).max())
        np.testing.assert_allclose(g.cov, e.cov, rtol=0, atol=1e-12 * np.abs(e.cov).max())


@pytest.mark.parametrize("iterations", [2, 5])
def test_iterated_component_update_is_the_iterated_ekf(paper, iterations):
    """With no split and N Gauss-Newton relinearisations the GSF's update is the iterated EKF's
    (:func:`momp_opt.estimation.iekf.iterated_update` with N iterations, tolerance 0), to 1e-10."""
    from momp_opt.estimation.iekf import iterated_update

    model = SystemModel.from_scenario(paper)
    noise = MissionNoise.from_seed(5, paper)
    truth = TruthSimulator(paper, model, noise)
    sc = paper.with_estimator(kind="gsf", gsf={"sop_split": 1, "uav_split": 1, "iterations": iterations})
    gsf = make_estimator(sc.estimator, model, paper.measurement_variances)
    prior = initial_belief(paper, noise)
    z = truth.measure()
    g, _ = gsf.update(gsf.initialize(prior), z, truth.anchor)
    ref = iterated_update(model, prior.mean, prior.cov, z, truth.anchor, np.diag(paper.measurement_variances),
                          max_iterations=iterations, tolerance=0.0)
    assert ref.iterations == iterations
    scale = np.sqrt(np.diag(prior.cov))
    np.testing.assert_allclose(g.mean / scale, ref.mean / scale, rtol=0, atol=1e-10)
    np.testing.assert_allclose(g.cov, ref.cov, rtol=0, atol=1e-10 * np.abs(ref.cov).max())
    # and the relinearisation moved the update: the plain EKF's differs
    plain = make_estimator(paper.with_estimator(kind="gsf", gsf={"sop_split": 1, "uav_split": 1}).estimator, model,
                           paper.measurement_variances).update(GaussianMixture(np.ones(1), prior.mean[None],
                                                                               prior.cov[None]), z, truth.anchor)[0]
    assert np.abs((plain.mean - ref.mean) / scale).max() > 1e-6
