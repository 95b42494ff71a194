"""The Gaussian second-order update of the pseudoranges (14): ``ekf2`` and ``estimator.gsf.second_order``.

Checked against computations that share no code with it: the Rice distribution's exact moments
(the range under an isotropic Gaussian relative position) and Monte Carlo over a joint state with
correlated UAV and SOP positions (a fixed seed, tolerances from batch-means standard errors).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math

import numpy as np
import pytest
from scipy import special

from momp_opt.config import ConfigError, load_scenario, load_scenario_with
from momp_opt.estimation import make_estimator
from momp_opt.estimation._gsf_kernels import joseph_update_rows, joseph_update_rows_second_order
from momp_opt.estimation.ekf import ExtendedKalmanFilter, Gaussian, ekf_update_stacked
from momp_opt.estimation.gsf import GaussianSumFilter, gsf_update_stacked, split_prior
from momp_opt.estimation.mixture import GaussianMixture
from momp_opt.estimation.second_order import (
    SecondOrderEKF,
    cross_track_rows_stacked,
    ekf2_update_stacked,
    second_order_terms_stacked,
)
from momp_opt.mission.lockstep import run_lockstep, supports
from momp_opt.mission.loop import run_mission
from momp_opt.mission.truth import MissionNoise, TruthSimulator, initial_belief
from momp_opt.models import SOP_DIM, UAV_DIM, SystemModel, jacobian_stacked, pseudorange_stacked

PAPER = "configs/paper_sim.toml"


@pytest.fixture(scope="module")
def paper():
    return load_scenario(PAPER)


@pytest.fixture(scope="module")
def model(paper):
    return SystemModel.from_scenario(paper)


def _sop(j: int) -> slice:
    s = UAV_DIM + SOP_DIM * j
    return slice(s, s + 2)


def _close_geometry(model, rng, pos_sd=25.0, sop_sd=15.0):
    """A joint state whose ranges (100-160 m) are a few position spreads long: the range bends across it.

    The covariance is dense (UAV and SOP positions correlated, as after SLAM updates), with standard
    deviations ``pos_sd`` for the UAV position and ``sop_sd`` for each SOP's.
    """
    m = model.n_sops
    n = UAV_DIM + SOP_DIM * m
    mean = np.zeros(n)
    for j, s in enumerate([(120.0, 0.0), (30.0, 150.0), (-100.0, -90.0)][:m]):
        mean[_sop(j)] = s
    anchor = np.array([-60.0, 110.0, 0.0, 0.0])
    A = rng.standard_normal((n, n)) * 0.3
    P = A @ A.T + np.eye(n)
    sd = np.ones(n)
    sd[0:2] = pos_sd
    for j in range(m):
        sd[_sop(j)] = sop_sd
    P = P / np.sqrt(np.outer(np.diag(P), np.diag(P))) * np.outer(sd, sd)
    return mean, 0.5 * (P + P.T), anchor


def _rice_moments(sigma: float, nu: float) -> tuple[float, float]:
    """Exact mean and variance of ||x|| for x ~ N(mu, sigma^2 I_2), ||mu|| = nu (the Rice distribution)."""
    x = -nu * nu / (2.0 * sigma * sigma)
    # L_{1/2}(x) with exponentially scaled Bessel functions (no overflow at large nu / sigma)
    lag = (1.0 - x) * special.ive(0, -x / 2.0) - x * special.ive(1, -x / 2.0)
    mean = sigma * math.sqrt(math.pi / 2.0) * lag
    return mean, 2.0 * sigma * sigma + nu * nu - mean * mean


@pytest.mark.parametrize("sigma, nu", [(30.0, 60.0), (30.0, 90.0), (20.0, 100.0)])
def test_second_order_mean_of_a_range_beats_the_first_order_against_the_rice_distribution(model, sigma, nu):
    """The anchor's range under an isotropic UAV position N(mu, sigma^2 I): E[rho] is Rice's. The EKF
    predicts ||mu||, the second-order filter ||mu|| + sigma^2 / (2 nu); at nu / sigma = 2-5 the latter's
    error is the fourth-order remainder, about sigma^4 / (8 nu^3), 10-60 times smaller."""
    n = UAV_DIM + SOP_DIM * model.n_sops
    anchor = np.array([0.0, 0.0, 0.0, 0.0])
    mean = np.zeros(n)
    for j in range(model.n_sops):
        mean[_sop(j)] = (1000.0 * (j + 1), 500.0)
    mean[0:2] = nu * np.array([0.6, 0.8])
    P = np.eye(n)
    P[0:2, 0:2] = sigma * sigma * np.eye(2)
    bias, _ = second_order_terms_stacked(model, mean[None], P[None], anchor[None])
    exact_mean, _ = _rice_moments(sigma, nu)
    first_err = abs(exact_mean - nu)
    second_err = abs(exact_mean - (nu + bias[0, 0]))
    assert bias[0, 0] == pytest.approx(sigma * sigma / (2.0 * nu), rel=1e-12)
    assert second_err < first_err / 10.0
    assert second_err <= 1.5 * sigma**4 / (8.0 * nu**3)


def test_the_covariance_term_is_the_quadratic_terms_and_omits_the_cubic_one_against_rice(model):
    """Var[rho] to fourth order, isotropic: sigma^2 - sigma^4 / (2 nu^2) (Rice, exact). The
    Gaussian second-order filter adds +sigma^4 / (2 nu^2), the variance of the quadratic term; the
    cubic term's covariance with the linear one, -sigma^4 / nu^2 (it is of the same order), is not in
    it. So the second-order innovation variance of a range is *larger* than the exact one, by about
    sigma^4 / nu^2 (docs/estimators.md §7 measures what that does)."""
    sigma, nu = 20.0, 100.0
    n = UAV_DIM + SOP_DIM * model.n_sops
    mean = np.zeros(n)
    for j in range(model.n_sops):
        mean[_sop(j)] = (1000.0 * (j + 1), 500.0)
    mean[0:2] = (nu, 0.0)
    P = np.eye(n)
    P[0:2, 0:2] = sigma * sigma * np.eye(2)
    _, delta = second_order_terms_stacked(model, mean[None], P[None], np.zeros((1, 4)))
    assert delta[0, 0, 0] == pytest.approx(sigma**4 / (2.0 * nu * nu), rel=1e-12)
    _, exact_var = _rice_moments(sigma, nu)
    assert exact_var - sigma * sigma == pytest.approx(-sigma**4 / (2.0 * nu * nu), rel=0.1)


def _monte_carlo(model, mean, P, anchor, draws=400_000, batches=20, seed=0):
    """Batch means of E[h(x) - h(mean) - H e] and of Cov[h(x)] - Cov[H e], and of the quadratic
    terms' covariance, for x = mean + e ~ N(mean, P) (the linear part's sampling noise cancels)."""
    m = model.n_sops
    h0, ux, uy = pseudorange_stacked(mean[None], anchor[None], m)
    H = jacobian_stacked(ux, uy, mean.size)[0]
    W = cross_track_rows_stacked(model, mean[None], anchor[None])[0]
    L = np.linalg.cholesky(P)
    rng = np.random.default_rng(seed)
    mean_rem, cov_rem, cov_quad = [], [], []
    for _ in range(batches):
        e = rng.standard_normal((draws // batches, mean.size)) @ L.T
        h, _, _ = pseudorange_stacked(mean + e, np.broadcast_to(anchor, (e.shape[0], 4)), m)
        lin = e @ H.T
        mean_rem.append((h - h0[0] - lin).mean(axis=0))
        hc, lc = h - h.mean(axis=0), lin - lin.mean(axis=0)
        cov_rem.append((hc.T @ hc - lc.T @ lc) / e.shape[0])
        q = 0.5 * (e @ W.T) ** 2  # the quadratic terms (e^T w_j)^2 / 2 of the Taylor expansion
        qc = q - q.mean(axis=0)
        cov_quad.append(qc.T @ qc / e.shape[0])
    out = []
    for a in (mean_rem, cov_rem, cov_quad):
        a = np.array(a)
        out.append((a.mean(axis=0), a.std(axis=0, ddof=1) / math.sqrt(batches)))
    return out, H


def test_second_order_terms_against_monte_carlo_on_a_joint_state(model):
    """All four pseudoranges share the UAV position, each its SOP's, with dense correlations:
    * the bias diag(V) / 2 is the mean of the range's nonlinear remainder to a few % (third order),
      where the EKF's is 0;
    * Delta = (V o V) / 2, off-diagonal entries included, is the covariance of the quadratic terms
      (e^T w_j)^2 / 2 (exact for a Gaussian; 4 standard errors);
    * the exact Cov[h] - H P H^T is Delta plus the cubic-linear term Gamma of the range (computed here
      from the third derivatives of ||r - r_s||, -a b^2 / (2 rho^2) in line-of-sight coordinates),
      to ~15 %; Delta alone is not closer to it than 0 (the EKF's) is."""
    rng = np.random.default_rng(5)
    mean, P, anchor = _close_geometry(model, rng)
    bias, delta = second_order_terms_stacked(model, mean[None], P[None], anchor[None])
    bias, delta = bias[0], delta[0]
    ((m_rem, m_se), (c_rem, c_se), (q_cov, q_se)), H = _monte_carlo(model, mean, P, anchor)
    assert np.all(np.abs(bias - m_rem) <= 0.05 * bias + 4 * m_se), (bias, m_rem)
    assert np.all(np.abs(m_rem) > 50 * m_se)  # the bias is real: the EKF's 0 is far outside the noise
    np.testing.assert_array_less(np.abs(delta - q_cov), 4 * q_se + 1e-9)
    # the cubic-linear term: Cov[H_i e, c_j(e)] + Cov[H_j e, c_i(e)], c_j = -a_j b_j^2 / (2 rho_j^2)
    p = model.n_sops + 1
    U, Wp, rho = np.zeros((p, mean.size)), np.zeros((p, mean.size)), np.zeros(p)
    for j in range(p):
        s = anchor[:2] if j == 0 else mean[_sop(j - 1)]
        d = mean[0:2] - s
        rho[j] = np.linalg.norm(d)
        u = d / rho[j]
        for rows, sign in ((slice(0, 2), 1.0), (_sop(j - 1), -1.0)) if j else ((slice(0, 2), 1.0),):
            U[j, rows], Wp[j, rows] = sign * u, sign * np.array([-u[1], u[0]])
    # Isserlis: E[x a b^2] = E[x a] E[b^2] + 2 E[x b] E[a b] for zero-mean jointly Gaussian x, a, b
    G = -((H @ P @ U.T) * np.diag(Wp @ P @ Wp.T) + 2 * (H @ P @ Wp.T) * np.diag(U @ P @ Wp.T)) / (2 * rho**2)
    G = G + G.T
    fourth = delta + G
    assert np.linalg.norm(fourth - c_rem) <= 0.15 * np.linalg.norm(c_rem)
    assert np.linalg.norm(delta - c_rem) > np.linalg.norm(c_rem)  # measured: the term alone does not help S
    assert np.all(c_se < 0.05 * np.abs(c_rem).max())


def test_zero_position_covariance_is_the_ekf_bit_for_bit_and_far_emitters_converge_to_it(paper, model):
    """With no position uncertainty V = 0 exactly: the update is the EKF's, bit for bit (numpy and the
    compiled kernel). With every emitter pushed out along its line of sight the second-order terms
    fall off as 1 / rho and the update tends to the EKF's."""
    prior = initial_belief(paper, MissionNoise.from_seed(2, paper))
    truth = TruthSimulator(paper, model, MissionNoise.from_seed(2, paper))
    z = truth.measure()[None]
    anchor = np.asarray(truth.anchor, dtype=float)[None]
    R = np.diag(np.asarray(paper.measurement_variances, dtype=float))
    P = prior.cov.copy()
    pos = np.r_[0, 1, [i for j in range(model.n_sops) for i in range(*_sop(j).indices(P.shape[0]))]]
    P[pos, :] = 0.0
    P[:, pos] = 0.0
    P[pos, pos] = 0.0
    ref = ekf_update_stacked(model, R, prior.mean[None], P[None], z, anchor)
    got = ekf2_update_stacked(model, R, prior.mean[None], P[None], z, anchor)
    for a, b in zip(ref, got, strict=True):
        np.testing.assert_array_equal(a, b)
    bias, delta = second_order_terms_stacked(model, prior.mean[None], P[None], anchor)
    assert not bias.any() and not delta.any()
    M, Pc = prior.mean[None, None].copy(), P[None, None].copy()
    h, ux, uy = pseudorange_stacked(prior.mean[None], anchor, model.n_sops)
    H = np.ascontiguousarray(jacobian_stacked(ux, uy, P.shape[0]))
    nu = np.ascontiguousarray(z - h)
    W = cross_track_rows_stacked(model, prior.mean[None], anchor)
    outs = []
    for kernel, extra in ((joseph_update_rows, ()), (joseph_update_rows_second_order, (W,))):
        M2, P2 = np.zeros_like(M), np.zeros_like(Pc)
        nis, _, failed = kernel(M, Pc, np.zeros(1, dtype=np.int64), nu, H, *extra, np.diagonal(R).copy(), M2, P2)
        outs.append((M2, P2, nis, failed))
    for a, b in zip(*outs, strict=True):
        np.testing.assert_array_equal(a, b)
    # far away: scale every emitter's offset from the UAV by f; the difference to the EKF shrinks ~ 1/f
    diffs = []
    for f in (1.0, 10.0, 100.0):
        mean = prior.mean.copy()
        anc = anchor.copy()
        anc[0, :2] = mean[0:2] + f * (anc[0, :2] - mean[0:2])
        for j in range(model.n_sops):
            mean[_sop(j)] = mean[0:2] + f * (mean[_sop(j)] - mean[0:2])
        h, _, _ = pseudorange_stacked(mean[None], anc, model.n_sops)
        zf = h + (z - pseudorange_stacked(prior.mean[None], anchor, model.n_sops)[0])  # the same innovation
        e = ekf_update_stacked(model, R, mean[None], prior.cov[None], zf, anc)
        s = ekf2_update_stacked(model, R, mean[None], prior.cov[None], zf, anc)
        diffs.append(np.abs(s[0] - e[0]).max())
    assert diffs[1] < diffs[0] / 5 and diffs[2] < diffs[1] / 5


def test_innovation_covariance_stays_symmetric_positive_definite(model):
    """Delta = (V o V) / 2 is symmetric and positive semidefinite (Schur), so S = H P H^T + R + Delta is
    symmetric positive definite, for random dense beliefs over many geometries and spreads up to ranges."""
    rng = np.random.default_rng(9)
    R = np.diag([400.0, 484.0, 529.0, 676.0][: model.n_sops + 1])
    for _ in range(60):
        mean, P, anchor = _close_geometry(model, rng, pos_sd=rng.uniform(1.0, 120.0), sop_sd=rng.uniform(1.0, 80.0))
        mean[0:2] += rng.uniform(-50.0, 50.0, 2)
        bias, delta = second_order_terms_stacked(model, mean[None], P[None], anchor[None])
        np.testing.assert_array_equal(delta, np.swapaxes(delta, -1, -2))
        assert np.all(bias >= 0.0)
        assert np.linalg.eigvalsh(delta[0]).min() >= -1e-9 * np.abs(delta).max()
        h, ux, uy = pseudorange_stacked(mean[None], anchor[None], model.n_sops)
        H = jacobian_stacked(ux, uy, mean.size)[0]
        S = H @ P @ H.T + R + delta[0]
        S = 0.5 * (S + S.T)
        np.linalg.cholesky(S)
        _, new_cov, nis = ekf2_update_stacked(model, R, mean[None], P[None], h + 3.0, anchor[None])
        np.testing.assert_array_equal(new_cov, np.swapaxes(new_cov, -1, -2))
        np.linalg.cholesky(new_cov[0])
        assert nis[0] >= 0.0


def test_the_compiled_component_update_is_ekf2_and_one_component_gsf_is_ekf2(paper, model):
    """Each component's compiled second-order update equals ekf2_update_stacked to rounding (1e-12),
    and a Gaussian-sum filter with no split and ``second_order = true`` flies as ekf2 for 200 steps."""
    noise = MissionNoise.from_seed(7, paper)
    truth = TruthSimulator(paper, model, noise)
    ekf2 = make_estimator(paper.with_estimator(kind="ekf2").estimator, model, paper.measurement_variances)
    assert isinstance(ekf2, SecondOrderEKF) and isinstance(ekf2, ExtendedKalmanFilter) and ekf2.name == "ekf2"
    sc1 = paper.with_estimator(kind="gsf", gsf={"sop_split": 1, "uav_split": 1, "second_order": True})
    gsf = make_estimator(sc1.estimator, model, paper.measurement_variances)
    assert isinstance(gsf, GaussianSumFilter) and gsf.settings.second_order
    prior = initial_belief(paper, noise)
    z = truth.measure()
    e, _ = ekf2.update(prior, z, truth.anchor)
    g, _ = gsf.update(gsf.initialize(prior), z, truth.anchor)
    for k in range(200):
        a, th = (1.0, 0.3) if k < 40 else (0.0, 0.0)
        truth.step(a, th)
        z = truth.measure()
        e_pred = ekf2.predict(e, a, th)
        one, nis_one = gsf.update(gsf.predict(GaussianMixture(np.ones(1), e.mean[None], e.cov[None]), a, th), z,
                                  truth.anchor)
        e, nis_e = ekf2.update(e_pred, z, truth.anchor)
        scale = np.sqrt(np.diag(e.cov))
        np.testing.assert_allclose(one.means[0] / scale, e.mean / scale, rtol=0,
                                   atol=1e-12 * np.abs(e.mean / scale).max())
        np.testing.assert_allclose(one.covs[0], e.cov, rtol=0, atol=1e-12 * np.abs(e.cov).max())
        assert nis_one == pytest.approx(nis_e, rel=1e-10)
        g, _ = gsf.update(gsf.predict(g, a, th), z, truth.anchor)
    np.testing.assert_allclose(g.means[0][:2], e.mean[:2], rtol=0, atol=1e-6)


def _exact_kernel_inputs():
    """Exactly representable inputs (integers, dyadic fractions, P = diag + v v^T of small integers)."""
    B, C, n, p = 2, 3, 18, 4
    rng = np.random.default_rng(26)
    M = rng.integers(-500, 500, (B, C, n)).astype(float)
    v = rng.integers(-4, 5, (B, C, n)).astype(float)
    P = np.einsum("bci,bcj->bcij", v, v) + np.eye(n) * rng.integers(1, 64, (B, C, 1, 1)).astype(float)
    H = rng.integers(-8, 9, (B * C, p, n)).astype(float) / 8.0
    H[:, :, 7:] *= rng.integers(0, 2, (B * C, p, n - 7))  # structural zeros, as in (14)
    nu = rng.integers(-40, 41, (B * C, p)).astype(float)
    return M, P, np.arange(B * C), nu, H, np.array([400.0, 484.0, 529.0, 676.0])


def test_first_order_kernel_gives_the_bits_it_gave_before_the_second_order_form():
    """The digest of the first-order Joseph kernel's posteriors on exact inputs, pinned from the kernel as it
    was before ``joseph_update_rows_second_order`` shared its body (commit 4136942). Inputs are exact, so
    the digest depends on the kernel's own arithmetic alone (IEEE, no fast-math)."""
    M, P, rows, nu, H, R = _exact_kernel_inputs()
    M2, P2 = np.zeros_like(M), np.zeros_like(P)
    nis, _, failed = joseph_update_rows(M, P, rows, nu, H, R, M2, P2)
    h = hashlib.sha256()
    for a in (M2, P2, nis, failed.astype(np.uint8)):
        h.update(np.ascontiguousarray(a).tobytes())
    assert h.hexdigest() == "1d71656403bd08c7bdee1c55b56495a78c7f16dd581914a9620c1bc05c3708bb"


def test_second_order_false_is_the_first_order_gsf_bit_for_bit(paper, model):
    """``second_order = false`` (the default) is today's filter: the same update as not passing it, and
    the default settings equal the explicit false, in every array."""
    prior = initial_belief(paper, MissionNoise.from_seed(3, paper))
    truth = TruthSimulator(paper, model, MissionNoise.from_seed(3, paper))
    g = split_prior(prior, model.n_sops, 3, 3, 0.6716)
    R = np.diag(np.asarray(paper.measurement_variances, dtype=float))
    args = (model, R, g.weights[None], g.means[None], g.covs[None], np.ones((1, g.n_components), bool),
            truth.measure()[None], np.asarray(truth.anchor, dtype=float)[None], 1e-4)
    base = gsf_update_stacked(*args)
    off = gsf_update_stacked(*args, second_order=False)
    on = gsf_update_stacked(*args, second_order=True)
    for a, b in zip(base, off, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(base[1], on[1])  # and the option does something
    assert load_scenario(PAPER).estimator.gsf.second_order is False
    with pytest.raises(ValueError, match="second_order"):
        gsf_update_stacked(*args, iterations=2, second_order=True)


@pytest.mark.parametrize("kind, gsf", [("ekf2", {}), ("gsf", {"sop_split": 3, "uav_split": 1, "second_order": True})])
def test_lockstep_second_order_equals_run_mission_bit_for_bit(paper, kind, gsf):
    sc = paper.replace(timeout=12.0).with_estimator(kind=kind, gsf=gsf)
    assert supports(sc)
    missions = [("adaptive", 1), ("naive", 2), ("momp", 3)]
    batch = run_lockstep(sc, missions)
    alone = run_lockstep(sc, missions[1:2])
    for (strategy, seed), res in zip(missions, batch, strict=True):
        ref = run_mission(sc, strategy, seed, record=False)
        for f in ("status", "steps", "final_error", "certified_radius"):
            assert getattr(res, f) == getattr(ref, f), f
        np.testing.assert_array_equal(res.final_estimated_position, ref.final_estimated_position)
        np.testing.assert_array_equal(res.nees_state, ref.nees_state)
        np.testing.assert_array_equal(res.nis, ref.nis)
    np.testing.assert_array_equal(alone[0].nees_state, batch[1].nees_state)


def test_ekf2_lockstep_with_missions_ending_apart_equals_run_mission(paper):
    sc = paper.replace(timeout=30.0, d=100.0).with_estimator(kind="ekf2")
    missions = [("adaptive", 1), ("naive", 2), ("momp", 3), ("adaptive", 4)]
    batch = run_lockstep(sc, missions)
    assert len({r.steps for r in batch}) > 1
    for (strategy, seed), res in zip(missions, batch, strict=True):
        ref = run_mission(sc, strategy, seed, record=False)
        assert res.status == ref.status and res.steps == ref.steps
        np.testing.assert_array_equal(res.nees_state, ref.nees_state)


def test_second_order_settings_are_validated_naming_the_field():
    for value in ('"yes"', "1"):
        with pytest.raises(ConfigError, match=r"estimator\.gsf\.second_order"):
            load_scenario_with(PAPER, [f"estimator.gsf.second_order={value}"])
    with pytest.raises(ConfigError, match=r"estimator\.gsf\.second_order"):
        load_scenario_with(PAPER, ["estimator.gsf.second_order=true", "estimator.gsf.iterations=2"])
    sc = load_scenario_with(PAPER, ["estimator.kind=gsf", "estimator.gsf.second_order=true"])
    assert sc.estimator.gsf.second_order is True
    assert load_scenario_with(PAPER, ["estimator.kind=ekf2"]).estimator.kind == "ekf2"
    # the default writes nothing new: existing configuration hashes stand
    from momp_opt.config import scenario_to_dict

    assert "gsf" not in scenario_to_dict(load_scenario(PAPER))["estimator"]
    assert scenario_to_dict(sc)["estimator"]["gsf"] == {"second_order": True}


def test_ekf2_belief_is_a_gaussian(paper, model):
    est = SecondOrderEKF(model, paper.measurement_variances)
    prior = initial_belief(paper, MissionNoise.from_seed(0, paper))
    truth = TruthSimulator(paper, model, MissionNoise.from_seed(0, paper))
    post, nis = est.update(prior, truth.measure(), truth.anchor)
    assert isinstance(post, Gaussian) and math.isfinite(nis)
    assert dataclasses.is_dataclass(post)
