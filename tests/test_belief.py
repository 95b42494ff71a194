"""Batched belief propagation (belief.py) against the dense reference and the EKF itself."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_spd

from momp_opt import belief
from momp_opt.estimation import ExtendedKalmanFilter, Gaussian
from momp_opt.mission import MissionNoise, initial_belief, prior_covariance
from momp_opt.models import POS, SystemModel, accel_vector


def _random_belief(rng, sc):
    """A random joint belief around the paper scenario: perturbed mean, random SPD covariance whose
    scale mixes the prior (large) and a random dense correlation structure."""
    mean = initial_belief(sc, MissionNoise.from_seed(int(rng.integers(1 << 30)), sc.replace(timeout=sc.T))).mean
    mean = mean.copy()
    mean[:2] = rng.uniform(-200, 600, 2)
    speed, head = rng.uniform(0, sc.v_max), rng.uniform(-np.pi, np.pi)
    mean[2:4] = speed * np.array([np.cos(head), np.sin(head)])
    scale = np.sqrt(np.diag(prior_covariance(sc))) * rng.uniform(0.01, 1.0)
    C = random_spd(rng, sc.state_dim, floor=0.05)
    d = 1.0 / np.sqrt(np.diag(C))
    cov = (C * d[:, None] * d[None, :]) * scale[:, None] * scale[None, :]
    return mean, 0.5 * (cov + cov.T)


def _random_inputs(rng, sc, C):
    a = rng.uniform(0, sc.a_max, C)
    a[0] = 0.0  # the coast candidate, Q_c rank one
    return a, rng.uniform(-np.pi, np.pi, C)


def _rel_err(A, B):
    return np.abs(A - B).max() / np.abs(B).max()


@pytest.mark.parametrize("which", ["paper", "one_sop", "eq4"])
@pytest.mark.parametrize("seed", range(6))
def test_batched_equals_dense_reference(which, seed, paper_sc, one_sop_sc):
    sc = {"paper": paper_sc, "one_sop": one_sop_sc, "eq4": paper_sc.replace(pv_noise_model="paper_eq4")}[which]
    model = SystemModel.from_scenario(sc)
    rng = np.random.default_rng(100 + seed)
    mean, cov = _random_belief(rng, sc)
    a, th = _random_inputs(rng, sc, 25)
    anchor = sc.anchor.state + rng.normal(0, 3, 4)
    R = np.diag(sc.measurement_variances)
    out = belief.posterior_position_covariance(model, mean, cov, accel_vector(a, th), model.Q_pv(a, th), anchor, R)
    assert out.shape == (25, 2, 2)
    for c in range(25):
        x_pred, P_post = belief.predict_update_covariance(model, mean, cov, a[c], th[c], anchor, R)
        assert _rel_err(out[c], P_post[POS, POS]) < 1e-9
        np.testing.assert_array_equal(out[c], out[c].T)


@pytest.mark.parametrize("seed", range(4))
def test_batched_equals_ekf_predict_update(seed, paper_sc, model):
    rng = np.random.default_rng(200 + seed)
    mean, cov = _random_belief(rng, paper_sc)
    a, th = _random_inputs(rng, paper_sc, 10)
    anchor = paper_sc.anchor.state.copy()
    R = np.diag(paper_sc.measurement_variances)
    ekf = ExtendedKalmanFilter(model, paper_sc.measurement_variances)
    out = belief.posterior_position_covariance(model, mean, cov, accel_vector(a, th), model.Q_pv(a, th), anchor, R)
    r_pred = belief.predicted_positions(mean, accel_vector(a, th), paper_sc.T)
    v_pred = belief.predicted_velocities(mean, accel_vector(a, th), paper_sc.T)
    for c in range(10):
        pred = ekf.predict(Gaussian(mean, cov), a[c], th[c])
        z = rng.normal(0, 1e3, paper_sc.n_sops + 1)  # arbitrary values: the covariance ignores them
        post, _ = ekf.update(pred, z, anchor)
        assert _rel_err(out[c], post.cov[POS, POS]) < 1e-9
        np.testing.assert_allclose(r_pred[c], pred.mean[:2], rtol=1e-13, atol=1e-10)
        np.testing.assert_allclose(v_pred[c], pred.mean[2:4], rtol=1e-13, atol=1e-12)
        x_pred, P_full = belief.predict_update_covariance(model, mean, cov, a[c], th[c], anchor, R)
        np.testing.assert_allclose(x_pred, pred.mean, rtol=1e-14, atol=1e-12)
        assert _rel_err(P_full, post.cov) < 1e-8


def test_predicted_positions_closed_form():
    mean = np.zeros(10)
    mean[:4] = [1.0, 2.0, 3.0, -4.0]
    acc = np.array([[0.0, 0.0], [2.0, -1.0]])
    T = 0.5
    np.testing.assert_allclose(belief.predicted_positions(mean, acc, T),
                               [[1 + 1.5, 2 - 2.0], [1 + 1.5 + 0.25, 2 - 2.0 - 0.125]])
    np.testing.assert_allclose(belief.predicted_velocities(mean, acc, T), [[3.0, -4.0], [4.0, -4.5]])


def test_posterior_is_not_larger_than_prediction(paper_sc, model):
    """The update can only shrink the position covariance: Sigma_r(k+1|k) - Sigma_r(k+1|k+1) is PSD."""
    rng = np.random.default_rng(300)
    R = np.diag(paper_sc.measurement_variances)
    for _ in range(5):
        mean, cov = _random_belief(rng, paper_sc)
        a, th = _random_inputs(rng, paper_sc, 8)
        out = belief.posterior_position_covariance(model, mean, cov, accel_vector(a, th), model.Q_pv(a, th),
                                                   paper_sc.anchor.state, R)
        for c in range(8):
            P_pred = model.F @ cov @ model.F.T + model.process_covariance(a[c], th[c])
            diff = P_pred[POS, POS] - out[c]
            assert np.linalg.eigvalsh(diff).min() >= -1e-9 * np.abs(P_pred[POS, POS]).max()
            assert np.linalg.eigvalsh(out[c]).min() > 0
