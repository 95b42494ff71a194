"""The iterated EKF and the unscented/cubature Kalman filters (alternatives to the paper's EKF).

(a) On a linear-Gaussian model every filter is the Kalman filter; (b) on the paper's models
(13)-(14) their updates reduce to the EKF update as the prior covariance shrinks; (c) they keep a
symmetric positive definite covariance through a 100-step closed run with random inputs.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from momp_opt.config import load_scenario
from momp_opt.estimation.ekf import ExtendedKalmanFilter, Gaussian
from momp_opt.estimation.iekf import IteratedExtendedKalmanFilter, iterated_update
from momp_opt.estimation.ukf import (
    CubatureKalmanFilter,
    UnscentedKalmanFilter,
    measure_points,
    sigma_points,
    unscented_weights,
)
from momp_opt.mission import MissionNoise, TruthSimulator, initial_truth, prior_covariance
from momp_opt.models import SystemModel

PAPER_SIM = Path(__file__).resolve().parents[1] / "configs" / "paper_sim.toml"

# Every new filter, built from (model, R); the UKF also with the classical beta = 2.
FILTER_FACTORIES = {
    "iekf": lambda model, R: IteratedExtendedKalmanFilter(model, R),
    "ukf": lambda model, R: UnscentedKalmanFilter(model, R),
    "ukf_beta2": lambda model, R: UnscentedKalmanFilter(model, R, alpha=1.0, beta=2.0, kappa=0.0),
    "ukf_alpha05": lambda model, R: UnscentedKalmanFilter(model, R, alpha=0.5, beta=2.0, kappa=1.0),
    "ckf": lambda model, R: CubatureKalmanFilter(model, R),
}


def rel(a: np.ndarray, b: np.ndarray) -> float:
    """||a - b|| / ||b|| (Frobenius)."""
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def sim_sc():
    return load_scenario(PAPER_SIM)


@pytest.fixture(scope="module")
def sim_model(sim_sc) -> SystemModel:
    return SystemModel.from_scenario(sim_sc)


# --------------------------------------------------------------------------------------
# (a) linear-Gaussian: all filters are the Kalman filter
# --------------------------------------------------------------------------------------


class LinearModel:
    """A SystemModel look-alike with a linear measurement h(x) = H x + b(anchor)."""

    def __init__(self, rng: np.random.Generator, n: int = 8, p: int = 3, T: float = 0.1):
        F = np.eye(n)
        F[0, 2] = F[1, 3] = T
        F[4:, 4:] += 0.05 * rng.standard_normal((n - 4, n - 4))
        self.F = F
        self.Gamma = np.zeros((n, 2))
        self.Gamma[0:2] = 0.5 * T * T * np.eye(2)
        self.Gamma[2:4] = T * np.eye(2)
        A = rng.standard_normal((n, n))
        self.Q0 = 0.01 * (A @ A.T / n + 0.1 * np.eye(n))
        self.H = rng.standard_normal((p, n))
        self.T = T

    @property
    def dim(self) -> int:
        return self.F.shape[0]

    def process_covariance(self, a: float, theta: float) -> np.ndarray:
        Q = self.Q0.copy()
        e = np.array([math.cos(theta), math.sin(theta)])
        Q[2:4, 2:4] += 0.1 * (1.0 + a * a) * np.outer(e, e)
        return Q

    def predict_mean(self, x: np.ndarray, a: float, theta: float) -> np.ndarray:
        return self.F @ x + self.Gamma @ np.array([a * math.cos(theta), a * math.sin(theta)])

    def measure(self, x: np.ndarray, anchor_state: np.ndarray) -> np.ndarray:
        return self.H @ x + anchor_state[: self.H.shape[0]]

    def measure_and_jacobian(self, x: np.ndarray, anchor_state: np.ndarray):
        return self.measure(x, anchor_state), self.H.copy()


def kalman_reference(mean, cov, z, H, b, R):
    """Textbook Kalman update (independent of the package): K = P H^T S^-1, P = (I - K H) P."""
    S = H @ cov @ H.T + R
    K = cov @ H.T @ np.linalg.inv(S)
    nu = z - H @ mean - b
    P = (np.eye(len(mean)) - K @ H) @ cov
    return mean + K @ nu, 0.5 * (P + P.T), float(nu @ np.linalg.solve(S, nu))


@pytest.mark.parametrize("kind", sorted(FILTER_FACTORIES))
def test_linear_gaussian_matches_kalman_filter(kind):
    rng = np.random.default_rng(20240611)
    model = LinearModel(rng)
    n, p = model.dim, model.H.shape[0]
    R = np.array([0.5, 1.0, 2.0])
    filt = FILTER_FACTORIES[kind](model, R)
    assert filt.name in {"iekf", "ukf", "ckf"}

    x = rng.standard_normal(n)
    P0 = 4.0 * np.eye(n)
    bel = Gaussian(x + 2.0 * rng.standard_normal(n), P0)
    ref_mean, ref_cov = bel.mean.copy(), P0.copy()
    for _ in range(30):
        a, theta = rng.uniform(0.0, 5.0), rng.uniform(-math.pi, math.pi)
        x = model.predict_mean(x, a, theta) + np.linalg.cholesky(model.process_covariance(a, theta)) @ (
            rng.standard_normal(n)
        )
        anchor = rng.standard_normal(4)
        z = model.measure(x, anchor) + np.sqrt(R) * rng.standard_normal(p)

        bel = filt.predict(bel, a, theta)
        ref_mean = model.predict_mean(ref_mean, a, theta)
        ref_cov = model.F @ ref_cov @ model.F.T + model.process_covariance(a, theta)
        assert rel(bel.mean, ref_mean) < 1e-8 and rel(bel.cov, ref_cov) < 1e-8

        bel, nis = filt.update(bel, z, anchor)
        assert isinstance(bel, Gaussian) and isinstance(nis, float)
        ref_mean, ref_cov, ref_nis = kalman_reference(ref_mean, ref_cov, z, model.H, anchor[:p], np.diag(R))
        assert rel(bel.mean, ref_mean) < 1e-8
        assert rel(bel.cov, ref_cov) < 1e-8
        assert nis == pytest.approx(ref_nis, rel=1e-8)


def test_iekf_linear_converges_in_two_steps():
    """Gauss-Newton on a linear model: the second step is zero, so the loop stops there."""
    rng = np.random.default_rng(1)
    model = LinearModel(rng)
    P = 3.0 * np.eye(model.dim)
    res = iterated_update(model, np.zeros(model.dim), P, rng.standard_normal(3), np.zeros(4), np.eye(3))
    assert res.converged and res.iterations == 2


# --------------------------------------------------------------------------------------
# (b) paper models: the updates reduce to the EKF update as Sigma(k|k-1) -> 0
# --------------------------------------------------------------------------------------


def _paper_update_case(sc, model, seed: int, scale: float):
    """Prior x_hat(0|-1) = x(0) + chol(Sigma0) xi, covariance scale * Sigma0, one noisy measurement."""
    rng = np.random.default_rng(seed)
    P0 = prior_covariance(sc)
    x0 = initial_truth(sc)
    mean = x0 + np.linalg.cholesky(P0) @ rng.standard_normal(model.dim)
    z = model.measure(x0, sc.anchor.state) + np.sqrt(sc.measurement_variances) * rng.standard_normal(sc.n_sops + 1)
    return Gaussian(mean, scale * P0), z


@pytest.mark.parametrize(
    "kind,options",
    [
        ("iekf", {}),
        ("iekf", {"tolerance": 0.0, "max_iterations": 10}),  # force every iteration
        ("ukf", {}),
        ("ukf", {"alpha": 1.0, "beta": 2.0, "kappa": 0.0}),
        ("ckf", {}),
    ],
)
def test_update_reduces_to_ekf_for_tiny_prior(sim_sc, sim_model, kind, options):
    R = sim_sc.measurement_variances
    cls = {"iekf": IteratedExtendedKalmanFilter, "ukf": UnscentedKalmanFilter, "ckf": CubatureKalmanFilter}[kind]
    filt, ekf = cls(sim_model, R, **options), ExtendedKalmanFilter(sim_model, R)
    anchor = sim_sc.anchor.state
    for seed in (3, 4):
        errs = []
        for scale in (1e-2, 1e-4, 1e-6, 1e-8):
            prior, z = _paper_update_case(sim_sc, sim_model, seed, scale)
            post_e, nis_e = ekf.update(prior, z, anchor)
            post_f, nis_f = filt.update(prior, z, anchor)
            err = max(
                rel(post_f.mean - prior.mean, post_e.mean - prior.mean),  # the correction K nu
                rel(post_f.cov, post_e.cov),
                abs(nis_f - nis_e) / nis_e,
            )
            errs.append(err)
        # Differences vanish in the limit, at least linearly in the prior scale.
        assert errs[-1] < 1e-7, errs
        assert all(b <= max(a * 1e-1, 1e-12) for a, b in zip(errs, errs[1:], strict=False)), errs


def test_iekf_differs_from_ekf_and_reaches_map_stationary_point(sim_sc, sim_model):
    """With the full prior the IEKF relinearises: its mean satisfies the MAP first-order condition
    Sigma^-1 (x - x_hat) = H(x)^T R^-1 (z - h(x)) of one update (Bell & Cathey 1993)."""
    R = np.diag(sim_sc.measurement_variances)
    prior, z = _paper_update_case(sim_sc, sim_model, seed=5, scale=1.0)
    anchor = sim_sc.anchor.state
    res = iterated_update(sim_model, prior.mean, prior.cov, z, anchor, R, max_iterations=50, tolerance=1e-10)
    assert res.converged and res.iterations > 2
    post_e, _ = ExtendedKalmanFilter(sim_model, R).update(prior, z, anchor)
    assert np.linalg.norm(res.mean - post_e.mean) > 1e-3
    h, H = sim_model.measure_and_jacobian(res.mean, anchor)
    lhs = np.linalg.solve(prior.cov, res.mean - prior.mean)
    rhs = H.T @ np.linalg.solve(R, z - h)
    assert np.linalg.norm(lhs - rhs) <= 1e-8 * np.linalg.norm(rhs)
    # One iteration is the EKF, bit for bit.
    one = IteratedExtendedKalmanFilter(sim_model, R, max_iterations=1).update(prior, z, anchor)
    post_e, nis_e = ExtendedKalmanFilter(sim_model, R).update(prior, z, anchor)
    np.testing.assert_array_equal(one[0].mean, post_e.mean)
    np.testing.assert_array_equal(one[0].cov, post_e.cov)
    assert one[1] == nis_e


# --------------------------------------------------------------------------------------
# (c) covariance stays symmetric PD through a 100-step run with random inputs
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["iekf", "ukf", "ckf"])
def test_covariance_stays_symmetric_pd(sim_sc, sim_model, kind):
    sc, model = sim_sc, sim_model
    filt = FILTER_FACTORIES[kind](model, sc.measurement_variances)
    noise = MissionNoise.from_seed(11, sc)
    truth = TruthSimulator(sc, model, noise)
    rng = np.random.default_rng(12)
    P0 = prior_covariance(sc)
    bel = Gaussian(truth.x + np.linalg.cholesky(P0) @ noise.prior, P0)
    nis_all = []
    for _ in range(100):
        bel, nis = filt.update(bel, truth.measure(), truth.anchor)
        nis_all.append(nis)
        assert np.all(np.isfinite(bel.cov)) and np.array_equal(bel.cov, bel.cov.T)
        np.linalg.cholesky(bel.cov)
        a, theta = rng.uniform(0.0, sc.a_max), rng.uniform(-math.pi, math.pi)
        truth.step(a, theta)
        bel = filt.predict(bel, a, theta)
        assert np.array_equal(bel.cov, bel.cov.T)
        np.linalg.cholesky(bel.cov)
    # Loose sanity: the mean NIS stays near the measurement dimension m + 1 = 4. (No NEES bound: the
    # EKF too is overconfident on single 10 s random-input runs of this poorly observable problem.)
    assert 1.0 < np.mean(nis_all) < 12.0
    assert np.all(np.isfinite(bel.mean))


# --------------------------------------------------------------------------------------
# Pieces of the sigma-point filter and input checks
# --------------------------------------------------------------------------------------


def test_cubature_weights_and_points():
    n = 18
    gamma, Wm, Wc = unscented_weights(n, 1.0, 0.0, 0.0)
    assert gamma == pytest.approx(math.sqrt(n))
    assert Wm[0] == 0.0 and Wc[0] == 0.0
    np.testing.assert_allclose(Wm[1:], 1.0 / (2 * n))
    assert Wm.sum() == pytest.approx(1.0) and Wc.sum() == pytest.approx(1.0)
    rng = np.random.default_rng(0)
    A = rng.standard_normal((n, n))
    P, x = A @ A.T + np.eye(n), rng.standard_normal(n)
    X = sigma_points(x, P, gamma)
    np.testing.assert_allclose(Wm @ X, x, atol=1e-12)
    np.testing.assert_allclose(((X - x).T * Wc) @ (X - x), P, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError):
        unscented_weights(n, 1.0, 2.0, -float(n))


def test_vectorised_measurement_matches_model(sim_sc, sim_model):
    rng = np.random.default_rng(2)
    x0 = initial_truth(sim_sc)
    X = x0 + 30.0 * rng.standard_normal((37, sim_model.dim))
    Z = measure_points(sim_model, X, sim_sc.anchor.state)
    ref = np.stack([sim_model.measure(x, sim_sc.anchor.state) for x in X])
    np.testing.assert_allclose(Z, ref, rtol=1e-14, atol=1e-10)


@pytest.mark.parametrize("kind", ["ukf", "ckf"])
def test_sigma_point_update_raises_on_non_pd_covariance(sim_sc, sim_model, kind):
    filt = FILTER_FACTORIES[kind](sim_model, sim_sc.measurement_variances)
    x0 = initial_truth(sim_sc)
    z = sim_model.measure(x0, sim_sc.anchor.state)
    P = prior_covariance(sim_sc)
    P[0, 0] = -1.0
    with pytest.raises(np.linalg.LinAlgError):
        filt.update(Gaussian(x0, P), z, sim_sc.anchor.state)
    P = prior_covariance(sim_sc)
    P[1, 1] = np.nan
    with pytest.raises(np.linalg.LinAlgError):
        filt.update(Gaussian(x0, P), z, sim_sc.anchor.state)


def test_option_validation(sim_model):
    R = np.ones(sim_model.n_sops + 1)
    with pytest.raises(ValueError):
        IteratedExtendedKalmanFilter(sim_model, R, max_iterations=0)
    with pytest.raises(ValueError):
        IteratedExtendedKalmanFilter(sim_model, R, tolerance=-1.0)
    with pytest.raises(ValueError):
        UnscentedKalmanFilter(sim_model, R, alpha=0.0)
    f = UnscentedKalmanFilter(sim_model, np.diag(R))
    assert f.R.shape == (len(R), len(R))
    assert (f.alpha, f.beta, f.kappa) == (1.0, 0.0, 0.0)
