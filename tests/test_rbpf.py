"""The Rao-Blackwellised particle filter ``rbpf`` and the certificate over particles (issue 26, item 3).

Checked against independent computations: with the positions known the filter is the Kalman filter
of the clocks (written out here); its time update has the Kalman prediction's moments; one update
matches brute-force importance sampling over the whole state; the particle certificate is an exact
binomial bound (scipy.stats.beta) that covers the true miss probability (scipy.stats.ncx2) at its
confidence on synthetic particle sets.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import stats

from momp_opt import criteria
from momp_opt.config import ConfigError, RBPFSettings, load_scenario_with
from momp_opt.estimation import make_estimator
from momp_opt.estimation.ekf import Gaussian
from momp_opt.estimation.rbpf import (
    ParticleBelief,
    RaoBlackwellisedParticleFilter,
    clock_measurement_matrix,
    liu_west_move,
    position_index,
    rbpf_initialize,
    rbpf_predict,
    rbpf_update,
    systematic_resample,
)
from momp_opt.mission.lockstep import supports
from momp_opt.mission.loop import run_mission
from momp_opt.mission.record import certified_radius_of
from momp_opt.mission.truth import MissionNoise, TruthSimulator, initial_belief
from momp_opt.models import POS, SystemModel, pseudorange_stacked
from momp_opt.strategies import Strategy

PAPER = "configs/paper_sim.toml"


def _known_positions(paper_sc, model):
    """The paper_sc's prior with the positions and velocities known (zero variance) and no actuation noise."""
    quiet = dataclasses.replace(model, q_a=0.0, q_theta=0.0)
    noise = MissionNoise.from_seed(3, paper_sc)
    prior = initial_belief(paper_sc, noise)
    P = prior.cov.copy()
    pos_vel = np.r_[0, 1, 2, 3, position_index(model.n_sops)[2:]]
    P[pos_vel, :] = 0.0
    P[:, pos_vel] = 0.0
    return quiet, Gaussian(prior.mean, P)


def test_known_positions_is_the_kalman_filter_of_the_clocks(paper_sc, model):
    """Positions known: every particle is the Kalman filter of the linear model z - ||r - r_s|| = H_l x + v."""
    quiet, prior = _known_positions(paper_sc, model)
    R = np.diag(paper_sc.measurement_variances)
    rng = np.random.default_rng(0)
    settings = RBPFSettings(particles=16)
    bel = rbpf_initialize(prior, model.n_sops, 16, rng)
    m, P = prior.mean.copy(), prior.cov.copy()
    H = clock_measurement_matrix(model.n_sops)
    anchor = np.asarray(paper_sc.anchor.state, dtype=float)
    for k in range(40):
        a, theta = (1.5, 0.3 + 0.05 * k) if k else (0.0, 0.0)
        if k:
            bel = rbpf_predict(quiet, bel, a, theta, rng)
            m = quiet.predict_mean(m, a, theta)
            P = quiet.F @ P @ quiet.F.T + quiet.process_covariance(a, theta)
        ranges = np.linalg.norm(m[POS] - np.vstack([anchor[:2], m[6:].reshape(-1, 4)[:, :2]]), axis=1)
        z = ranges + H @ m + np.array([anchor[2] * -1.0, 0, 0, 0]) + rng.normal(0.0, 20.0, 4)
        bel, _ = rbpf_update(quiet, bel, z, anchor, R, settings, rng)
        # the Kalman filter, in its textbook form
        h = ranges + H @ m - np.r_[anchor[2], np.zeros(model.n_sops)]
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        m = m + K @ (z - h)
        P = P - K @ S @ K.T
        np.testing.assert_allclose(bel.means, np.broadcast_to(m, bel.means.shape), rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(bel.shared_cov, P, rtol=1e-7, atol=1e-6)
        np.testing.assert_allclose(bel.weights, np.full(16, 1 / 16), rtol=1e-12)
        np.testing.assert_allclose(bel.mean, m, rtol=1e-9, atol=1e-6)


def test_initialization_and_prediction_have_the_kalman_moments(paper_sc, model):
    """The particles drawn from the prior, then predicted, have the prior's and the Kalman prediction's moments."""
    prior = initial_belief(paper_sc, MissionNoise.from_seed(1, paper_sc))
    N = 100_000
    rng = np.random.default_rng(7)
    bel = rbpf_initialize(prior, model.n_sops, N, rng)
    sd = np.sqrt(np.diag(prior.cov))
    assert np.all(np.abs(bel.mean - prior.mean) < 5 * sd / math.sqrt(N) + 1e-9)
    np.testing.assert_allclose(bel.cov, prior.cov, atol=0.02 * sd.max() ** 2)
    a, theta = 3.0, 0.7
    for _ in range(5):
        bel = rbpf_predict(model, bel, a, theta, rng)
        prior = Gaussian(model.predict_mean(prior.mean, a, theta),
                         model.F @ prior.cov @ model.F.T + model.process_covariance(a, theta))
    sd = np.sqrt(np.diag(prior.cov))
    assert np.all(np.abs(bel.mean - prior.mean) < 5 * sd / math.sqrt(N) + 1e-9)
    np.testing.assert_allclose(bel.cov, prior.cov, atol=0.02 * sd.max() ** 2)
    # the particles' positions carry no covariance of their own
    idx = position_index(model.n_sops)
    assert not np.any(bel.shared_cov[idx]) and not np.any(bel.shared_cov[:, idx])


def test_one_update_matches_brute_force_importance_sampling(paper_sc, model):
    """After one update (14) the particles' moments are those of the prior reweighted by the likelihood."""
    noise = MissionNoise.from_seed(5, paper_sc)
    truth = TruthSimulator(paper_sc, model, noise)
    prior = initial_belief(paper_sc, noise)
    z = truth.measure()
    R = np.diag(paper_sc.measurement_variances)
    rng = np.random.default_rng(11)
    bel = rbpf_initialize(prior, model.n_sops, 50_000, rng)
    bel, _ = rbpf_update(model, bel, z, truth.anchor, R, RBPFSettings(particles=50_000, resample_threshold=1e-9), rng)
    # brute force: whole states from the prior, weighted by N(z; h(x), R), in chunks (the weights are sharp:
    # its effective sample size is ~0.03 % of the draws, the particles' ~5 %, clocks marginalised)
    L = np.linalg.cholesky(prior.cov)
    logw, draws = [], []
    for _ in range(8):
        X = prior.mean + rng.standard_normal((125_000, prior.mean.size)) @ L.T
        h = pseudorange_stacked(X, np.broadcast_to(truth.anchor, (X.shape[0], 4)), model.n_sops)[0]
        lw = -0.5 * np.sum((z - h) ** 2 / np.diag(R), axis=1)
        keep = lw > lw.max() - 30.0  # the rest weigh < e^-30 of the best
        logw.append(lw[keep])
        draws.append(X[keep])
    lw, X = np.concatenate(logw), np.concatenate(draws)
    w = np.exp(lw - lw.max())
    w /= w.sum()
    ess = 1 / np.sum(w * w)
    assert ess > 200
    ref_mean = w @ X
    ref_sd = np.sqrt(w @ (X - ref_mean) ** 2)
    tol = 5 * ref_sd * (1 / math.sqrt(ess) + 1 / math.sqrt(bel.ess))
    assert np.all(np.abs(bel.mean - ref_mean) < tol)
    sd_ratio = np.sqrt(np.diag(bel.cov)) / ref_sd
    assert np.all(np.abs(sd_ratio - 1) < 5 * (1 / math.sqrt(2 * ess) + 1 / math.sqrt(2 * bel.ess))), sd_ratio


def test_systematic_resampling_keeps_each_particle_floor_or_ceil_of_n_w_times():
    rng = np.random.default_rng(2)
    for _ in range(50):
        w = rng.dirichlet(np.full(40, 0.3))
        idx = systematic_resample(w, float(rng.random()))
        counts = np.bincount(idx, minlength=40)
        assert counts.sum() == 40 and np.all(np.diff(idx) >= 0)
        assert np.all(counts >= np.floor(40 * w) - 1e-9) and np.all(counts <= np.ceil(40 * w) + 1e-9)


def test_liu_west_move_keeps_the_cloud_mean_and_covariance():
    """The moved children have (in expectation) the weighted parents' mean and covariance; delta = 1 copies."""
    rng = np.random.default_rng(4)
    N, n = 200_000, 5
    A = rng.normal(size=(n, n))
    X = rng.normal(size=(N, n)) @ A.T + np.arange(n)
    w = rng.random(N)
    w /= w.sum()
    idx = np.array([0, 2])
    parents = systematic_resample(w, 0.37)
    same = liu_west_move(X, w, idx, parents, 1.0, rng.standard_normal((N, 2)))
    np.testing.assert_array_equal(same, X[parents])
    moved = liu_west_move(X, w, idx, parents, 0.9, rng.standard_normal((N, 2)))
    mu = w @ X
    C = ((X - mu) * w[:, None]).T @ (X - mu)
    np.testing.assert_allclose(moved.mean(axis=0), mu, atol=0.02 * np.sqrt(C.diagonal()).max())
    np.testing.assert_allclose(np.cov(moved.T), C, atol=0.03 * C.diagonal().max())
    assert not np.array_equal(moved[:, idx], X[parents][:, idx])


# --------------------------------------------------------------------------------------
# The certificate over particles
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("misses,n", [(0, 100), (3, 100), (17, 1000), (0, 20)])
def test_clopper_pearson_upper_is_the_beta_quantile(misses, n):
    assert criteria.clopper_pearson_upper(misses, n, 0.95) == pytest.approx(
        stats.beta.ppf(0.95, misses + 1, n - misses), rel=1e-12)
    # the defining property: P(Bin(n, U) <= misses) = 1 - confidence
    U = criteria.clopper_pearson_upper(misses, n, 0.95)
    assert stats.binom.cdf(misses, n, U) == pytest.approx(0.05, rel=1e-8)


def _true_miss(mean, sd, r_t, d):
    """Pr(||r - r_t|| > d) for r ~ N(mean, sd^2 I): the noncentral chi-square's survival function."""
    nc = float(np.sum((np.asarray(mean) - r_t) ** 2)) / sd**2
    return float(stats.ncx2.sf(d**2 / sd**2, 2, nc))


@pytest.mark.parametrize("weighted", [False, True])
def test_particle_miss_bound_covers_the_true_miss_probability(weighted):
    """On particle sets drawn from a known Gaussian the bound is >= the true miss probability at its confidence."""
    rng = np.random.default_rng(8)
    r_t, d, sd, mean = np.zeros(2), 25.0, 10.0, np.array([6.0, -4.0])
    truth = _true_miss(mean, sd, r_t, d)
    assert 0.005 < truth < 0.2
    reps, N, covered = 600, 400, 0
    for _ in range(reps):
        if weighted:  # importance sampling from a wider proposal
            x = mean + 1.3 * sd * rng.standard_normal((N, 2))
            logw = -0.5 * np.sum((x - mean) ** 2, axis=1) / sd**2 * (1 - 1 / 1.3**2)
            w = np.exp(logw - logw.max())
        else:
            x = mean + sd * rng.standard_normal((N, 2))
            w = np.ones(N)
        covered += criteria.particle_miss_bound(w, x, r_t, d, 0.95) >= truth
    share = covered / reps
    assert share >= 0.95 - 3 * math.sqrt(0.95 * 0.05 / reps), share
    # and it is not vacuous: the point estimate alone covers far less often
    assert criteria.particle_miss_bound(np.ones(N), x, r_t, d, 0.95) < 0.5


def test_particle_certified_radius_is_where_the_bound_passes():
    rng = np.random.default_rng(9)
    r_t = np.array([400.0, 200.0])
    for _ in range(30):
        N = int(rng.integers(200, 2000))
        x = r_t + rng.normal(0, rng.uniform(2, 30), 2) + rng.normal(0, rng.uniform(1, 20), (N, 2))
        w = rng.random(N) ** rng.uniform(0, 3)
        for kappa in (1.0, 1.5):
            d_star = criteria.particle_certified_radius(w, x, r_t, 0.05, 0.95, kappa)
            assert criteria.particle_miss_bound(w, x, r_t, d_star, 0.95, kappa) <= 0.05
            assert criteria.particle_miss_bound(w, x, r_t, d_star * (1 - 1e-9), 0.95, kappa) > 0.05
    # too few effective particles: no distance can be certified
    assert criteria.particle_certified_radius(np.ones(20), x[:20], r_t, 0.05, 0.95) == math.inf


def test_particle_sets_are_recognised_and_certified_by_the_strategy(paper_sc):
    """A ParticleBelief's components are point masses: Strategy.stop and d* use the particle bound."""
    rng = np.random.default_rng(1)
    r = paper_sc.waypoint + rng.normal(0, 6, (500, 2))
    w = np.ones(500) / 500
    S = np.zeros((500, 2, 2))
    assert criteria.is_particle_set(S) and not criteria.is_particle_set(np.eye(2)[None])
    strat = Strategy.from_name("adaptive", paper_sc)
    decision = strat.stop(r.mean(axis=0), np.cov(r.T), 1e9, components=(w, r, S))
    assert decision.bound == criteria.particle_miss_bound(w, r, paper_sc.waypoint, paper_sc.d, 0.95)
    assert decision.done == (decision.bound <= paper_sc.alpha)
    assert certified_radius_of(paper_sc, w, r, S) == criteria.particle_certified_radius(
        w, r, paper_sc.waypoint, paper_sc.alpha, 0.95)


# --------------------------------------------------------------------------------------
# Missions, settings, determinism
# --------------------------------------------------------------------------------------


def test_a_mission_is_fixed_by_its_seed_and_flies_alone(paper_sc):
    sc = paper_sc.with_estimator(kind="rbpf", rbpf={"particles": 200}).replace(timeout=20.0)
    a = run_mission(sc, "adaptive", 4, record=False)
    b = run_mission(sc, "adaptive", 4, record=False)
    assert a.final_estimated_position.tobytes() == b.final_estimated_position.tobytes()
    assert a.end_time == b.end_time and np.array_equal(a.components, b.components, equal_nan=True)
    assert not supports(sc)
    f = make_estimator(sc.estimator, SystemModel.from_scenario(sc), sc.measurement_variances)
    assert isinstance(f, RaoBlackwellisedParticleFilter) and f.settings.particles == 200
    with pytest.raises(RuntimeError, match="not seeded"):
        f.initialize(initial_belief(sc, MissionNoise.from_seed(0, sc)))


def test_the_filter_draws_leave_the_truth_alone(paper_sc):
    """Common random numbers: the truth's noise stream does not depend on the estimator's draws."""
    sc = paper_sc.replace(timeout=5.0)
    pf = sc.with_estimator(kind="rbpf", rbpf={"particles": 100})
    seen = {}
    for name, s in (("ekf", sc), ("rbpf", pf)):
        noise = MissionNoise.from_seed(6, s)
        seen[name] = (initial_belief(s, noise).mean.tobytes(), noise.prior.tobytes())
    assert seen["ekf"] == seen["rbpf"]


def test_belief_is_a_mixture_of_point_masses(paper_sc, model):
    rng = np.random.default_rng(0)
    bel = rbpf_initialize(initial_belief(paper_sc, MissionNoise.from_seed(0, paper_sc)), model.n_sops, 300, rng)
    assert isinstance(bel, ParticleBelief) and bel.n_components == 300
    assert criteria.is_particle_set(bel.covs[:, POS, POS])
    w, X = bel.weights, bel.means
    mean = w @ X
    ref = bel.shared_cov + ((X - mean) * w[:, None]).T @ (X - mean)
    np.testing.assert_allclose(bel.cov, ref, rtol=1e-12, atol=1e-9)
    with pytest.raises(ValueError):
        bel.covs[0, 0, 0] = 1.0


@pytest.mark.parametrize("field,value,message", [
    ("particles", 5, "particles"),
    ("resample_threshold", 1.5, "resample_threshold"),
    ("resample_threshold", 0, "resample_threshold"),
    ("discount", 0.3, "discount"),
    ("confidence", 1.0, "confidence"),
    ("confidence", 0.2, "confidence"),
    ("particle", 100, "particle"),
    ("move", '"gibbs"', "move"),
    ("mh_scale", 0, "mh_scale"),
])
def test_bad_settings_name_the_field(field, value, message):
    with pytest.raises(ConfigError, match=f"estimator.rbpf.{message}"):
        load_scenario_with(PAPER, ['estimator.kind="rbpf"', f"estimator.rbpf.{field}={value}"])


def test_a_larger_start_halves_at_each_resampling_down_to_particles(paper_sc, model):
    sc = paper_sc.with_estimator(kind="rbpf",
                                 rbpf={"particles": 100, "initial_particles": 800, "resample_threshold": 1.0})
    f = make_estimator(sc.estimator, model, sc.measurement_variances)
    f.seed(0)
    noise = MissionNoise.from_seed(0, sc)
    truth = TruthSimulator(sc, model, noise)
    bel = f.initialize(initial_belief(sc, noise))
    counts = [bel.n_components]
    for _ in range(5):
        bel, _ = f.update(bel, truth.measure(), truth.anchor)
        counts.append(bel.n_components)
        truth.step(1.0, 0.2)
        bel = f.predict(bel, 1.0, 0.2)
    assert counts == [800, 400, 200, 100, 100, 100]
    np.testing.assert_allclose(bel.weights.sum(), 1.0)


def test_velocities_and_clocks_stay_uncorrelated_given_the_positions(paper_sc, model):
    """F, Q(u) and H_l couple no velocity with a clock, so their block of the shared covariance stays exactly 0.

    This is what would let an exact move of the SOP positions replay a Kalman filter over the clocks alone
    (docs/results/rbpf.md, section 4).
    """
    noise = MissionNoise.from_seed(1, paper_sc)
    truth = TruthSimulator(paper_sc, model, noise)
    rng = np.random.default_rng(0)
    bel = rbpf_initialize(initial_belief(paper_sc, noise), model.n_sops, 200, rng)
    R = np.diag(paper_sc.measurement_variances)
    for k in range(100):
        bel, _ = rbpf_update(model, bel, truth.measure(), truth.anchor, R, RBPFSettings(particles=200), rng)
        truth.step(2.0, 0.3 * k)
        bel = rbpf_predict(model, bel, 2.0, 0.3 * k, rng)
    clocks = [4, 5] + [6 + 4 * j + c for j in range(model.n_sops) for c in (2, 3)]
    assert not np.any(bel.shared_cov[np.ix_([2, 3], clocks)])
    assert np.all(np.diag(bel.shared_cov)[[2, 3]] > 0)


def _traced_run(paper_sc, model, settings, steps=60, N=64, seed=2):
    from momp_opt.estimation.rbpf import clock_index  # noqa: F401 (imported where used)

    noise = MissionNoise.from_seed(seed, paper_sc)
    truth = TruthSimulator(paper_sc, model, noise)
    rng = np.random.default_rng(seed)
    bel = rbpf_initialize(initial_belief(paper_sc, noise), model.n_sops, N, rng, trace=True)
    R = np.diag(paper_sc.measurement_variances)
    for k in range(steps):
        bel, _ = rbpf_update(model, bel, truth.measure(), truth.anchor, R, settings, rng)
        truth.step(2.5, 0.02 * k)
        bel = rbpf_predict(model, bel, 2.5, 0.02 * k, rng)
    bel, _ = rbpf_update(model, bel, truth.measure(), truth.anchor, R, settings, rng)
    return bel


@pytest.mark.parametrize("threshold,move", [(1e-9, "mh"), (1.0, "mh"), (1.0, "liu-west+mh")])
def test_the_clock_replay_is_the_filter_itself(paper_sc, model, threshold, move):
    """Replaying the clocks' Kalman filter on a particle's own path and SOPs gives its clock means, its path
    ends at its position, and (without resampling) the replayed log-likelihoods differ as the log weights do."""
    from momp_opt.estimation.rbpf import clock_index, clock_replay, uav_paths

    settings = RBPFSettings(particles=64, resample_threshold=threshold, move=move)
    bel = _traced_run(paper_sc, model, settings)
    paths = uav_paths(bel.trace)
    np.testing.assert_allclose(paths[:, -1], bel.means[:, :2], atol=1e-6)
    sops = bel.means[:, position_index(model.n_sops)[2:]].reshape(-1, model.n_sops, 2)
    loglik, clocks = clock_replay(model, bel.trace, paths, sops)
    np.testing.assert_allclose(clocks, bel.means[:, clock_index(model.n_sops)], rtol=1e-9, atol=1e-6)
    if threshold < 1e-6:
        assert bel.resamples == 0
        logw = np.log(bel.weights)
        np.testing.assert_allclose(loglik - loglik[0], logw - logw[0], atol=1e-6)
    else:
        assert bel.resamples == 61 and len(bel.trace.parents) == 61
