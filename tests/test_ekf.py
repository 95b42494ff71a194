"""EKF building blocks against a plain (standard-form) Kalman filter and a hand-written EKF."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_spd
from scipy import linalg

from momp_opt.estimation import (
    ExtendedKalmanFilter,
    Gaussian,
    covariance_is_valid,
    joseph_update,
    kalman_predict,
)
from momp_opt.mission import initial_truth, prior_covariance


def _plain_kf_update(x, P, z, H, R):
    """Textbook KF update: K = P H^T S^-1, x += K (z - H x), P = (I - K H) P."""
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    nu = z - H @ x
    return x + K @ nu, (np.eye(len(x)) - K @ H) @ P, float(nu @ np.linalg.inv(S) @ nu)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_joseph_predict_equal_plain_kalman_filter_over_many_steps(seed):
    rng = np.random.default_rng(seed)
    n, p = 6, 3
    F = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    Bu = rng.standard_normal((n, 2))
    Q = random_spd(rng, n, scale=0.05)
    H = rng.standard_normal((p, n))
    R = random_spd(rng, p, scale=0.5)
    x_true = rng.standard_normal(n)
    P0 = random_spd(rng, n, scale=4.0)
    xa, Pa = x_true + np.linalg.cholesky(P0) @ rng.standard_normal(n), P0.copy()
    xb, Pb = xa.copy(), P0.copy()
    LQ, LR = np.linalg.cholesky(Q), np.linalg.cholesky(R)
    for _ in range(50):
        u = Bu @ rng.standard_normal(2)
        x_true = F @ x_true + u + LQ @ rng.standard_normal(n)
        z = H @ x_true + LR @ rng.standard_normal(p)
        xa, Pa = kalman_predict(xa, Pa, F, u, Q)
        xa, Pa, nis_a = joseph_update(xa, Pa, z - H @ xa, H, R)
        xb, Pb = F @ xb + u, F @ Pb @ F.T + Q
        xb, Pb, nis_b = _plain_kf_update(xb, Pb, z, H, R)
        np.testing.assert_array_equal(Pa, Pa.T)  # symmetrised every step
        assert nis_a == pytest.approx(nis_b, rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(xa, xb, rtol=1e-9, atol=1e-9 * np.abs(xb).max())
        np.testing.assert_allclose(Pa, Pb, rtol=1e-9, atol=1e-9 * np.abs(Pb).max())
        assert covariance_is_valid(Pa)


def test_kalman_predict_closed_form():
    rng = np.random.default_rng(5)
    F = rng.standard_normal((4, 4))
    P = random_spd(rng, 4)
    Q = random_spd(rng, 4)
    x = rng.standard_normal(4)
    u = rng.standard_normal(4)
    m, C = kalman_predict(x, P, F, u, Q)
    np.testing.assert_allclose(m, F @ x + u, rtol=1e-14)
    np.testing.assert_allclose(C, F @ P @ F.T + Q, rtol=1e-13)
    np.testing.assert_array_equal(C, C.T)


def test_joseph_update_reduces_covariance_and_nis():
    rng = np.random.default_rng(6)
    P = random_spd(rng, 5, scale=10.0)
    H = rng.standard_normal((2, 5))
    R = np.diag([0.3, 0.7])
    nu = rng.standard_normal(2)
    _, P_post, nis = joseph_update(np.zeros(5), P, nu, H, R)
    S = H @ P @ H.T + R
    assert nis == pytest.approx(nu @ linalg.solve(S, nu), rel=1e-12)
    # information never hurts: P - P_post is PSD
    assert np.linalg.eigvalsh(P - P_post).min() > -1e-10
    # posterior equals the information-form posterior (P^-1 + H^T R^-1 H)^-1
    info = np.linalg.inv(np.linalg.inv(P) + H.T @ np.linalg.inv(R) @ H)
    np.testing.assert_allclose(P_post, info, rtol=1e-9, atol=1e-12)


def test_covariance_is_valid():
    rng = np.random.default_rng(7)
    P = random_spd(rng, 4)
    assert covariance_is_valid(P)
    bad = P.copy()
    bad[1, 1] = np.nan
    assert not covariance_is_valid(bad)
    bad = P.copy()
    bad[0, 3] = bad[3, 0] = np.inf
    assert not covariance_is_valid(bad)
    assert not covariance_is_valid(np.zeros((3, 3)))
    assert not covariance_is_valid(np.diag([1.0, -1e-3, 2.0]))
    # symmetric with positive diagonal but an eigenvalue < 0
    indefinite = np.array([[1.0, 2.0], [2.0, 1.0]])
    assert np.linalg.eigvalsh(indefinite).min() < 0
    assert not covariance_is_valid(indefinite)
    assert covariance_is_valid(np.diag([1e-8, 1e8]))


# ---------------------------------------------------------------------------------------------
# The paper's EKF (ExtendedKalmanFilter) against an EKF written here from eqs. (12)-(14)
# ---------------------------------------------------------------------------------------------


def _h_and_H(x, anchor, m):
    """Pseudoranges (12) and their Jacobian, written directly from the state layout."""
    n = 6 + 4 * m
    sops = [anchor] + [x[6 + 4 * j : 10 + 4 * j] for j in range(m)]
    z = np.empty(m + 1)
    H = np.zeros((m + 1, n))
    for i, s in enumerate(sops):
        diff = x[:2] - s[:2]
        rng = np.sqrt(diff @ diff)
        z[i] = rng + x[4] - s[2]
        H[i, :2] = diff / rng
        H[i, 4] = 1.0
        if i > 0:
            c = 6 + 4 * (i - 1)
            H[i, c : c + 2] = -diff / rng
            H[i, c + 2] = -1.0
    return z, H


def test_ekf_matches_hand_written_ekf(paper_sc, model):
    sc = paper_sc
    m = sc.n_sops
    T = sc.T
    rng = np.random.default_rng(11)
    ekf = ExtendedKalmanFilter(model, sc.measurement_variances)
    R = np.diag(sc.measurement_variances)
    x_true = initial_truth(sc)
    P = prior_covariance(sc)
    x_hat = x_true + np.linalg.cholesky(P) @ rng.standard_normal(sc.state_dim)
    bel = Gaussian(x_hat.copy(), P.copy())
    anchor = sc.anchor.state.copy()
    # independent dynamics matrices
    F = np.eye(sc.state_dim)
    F[0, 2] = F[1, 3] = T
    F[4, 5] = T
    for j in range(m):
        F[8 + 4 * j, 9 + 4 * j] = T
    Gamma = np.zeros((sc.state_dim, 2))
    Gamma[0, 0] = Gamma[1, 1] = T**2 / 2
    Gamma[2, 0] = Gamma[3, 1] = T
    for _k in range(40):
        a, th = rng.uniform(0, sc.a_max), rng.uniform(-np.pi, np.pi)
        g = np.array([a * np.cos(th), a * np.sin(th)])
        Q = model.process_covariance(a, th)  # Q itself is tested in test_models
        x_true = F @ x_true + Gamma @ g + np.linalg.cholesky(Q + 1e-12 * np.eye(len(Q))) @ rng.standard_normal(
            sc.state_dim)
        z = _h_and_H(x_true, anchor, m)[0] + np.sqrt(sc.measurement_variances) * rng.standard_normal(m + 1)
        # hand-written EKF
        x_hat = F @ x_hat + Gamma @ g
        P = F @ P @ F.T + Q
        zh, H = _h_and_H(x_hat, anchor, m)
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        nu = z - zh
        x_hat = x_hat + K @ nu
        P = (np.eye(sc.state_dim) - K @ H) @ P
        P = 0.5 * (P + P.T)
        # package EKF
        bel = ekf.predict(bel, a, th)
        bel, nis = ekf.update(bel, z, anchor)
        np.testing.assert_allclose(bel.mean, x_hat, rtol=1e-8, atol=1e-7)
        np.testing.assert_allclose(bel.cov, P, rtol=1e-7, atol=1e-8 * np.abs(P).max())
        assert nis == pytest.approx(float(nu @ np.linalg.solve(S, nu)), rel=1e-7)
        np.testing.assert_array_equal(bel.cov, bel.cov.T)
        assert covariance_is_valid(bel.cov)


def test_ekf_accepts_full_R(paper_sc, model):
    rng = np.random.default_rng(12)
    diag = ExtendedKalmanFilter(model, paper_sc.measurement_variances)
    full = ExtendedKalmanFilter(model, np.diag(paper_sc.measurement_variances))
    np.testing.assert_array_equal(diag.R, full.R)
    bel = Gaussian(initial_truth(paper_sc), prior_covariance(paper_sc))
    z = model.measure(bel.mean, paper_sc.anchor.state) + rng.normal(0, 20, paper_sc.n_sops + 1)
    b1, n1 = diag.update(bel, z, paper_sc.anchor.state)
    b2, n2 = full.update(bel, z, paper_sc.anchor.state)
    np.testing.assert_array_equal(b1.mean, b2.mean)
    np.testing.assert_array_equal(b1.cov, b2.cov)
    assert n1 == n2


def test_ekf_update_covariance_independent_of_measurement_values(paper_sc, model):
    """Sigma(k+1|k+1) depends on the linearisation point only (Section IV-C)."""
    rng = np.random.default_rng(13)
    ekf = ExtendedKalmanFilter(model, paper_sc.measurement_variances)
    bel = ekf.predict(Gaussian(initial_truth(paper_sc), prior_covariance(paper_sc)), 2.0, 0.5)
    z0 = model.measure(bel.mean, paper_sc.anchor.state)
    b1, _ = ekf.update(bel, z0 + rng.normal(0, 30, 4), paper_sc.anchor.state)
    b2, _ = ekf.update(bel, z0 + rng.normal(0, 30, 4), paper_sc.anchor.state)
    np.testing.assert_allclose(b1.cov, b2.cov, rtol=1e-12, atol=1e-12)
    assert not np.allclose(b1.mean, b2.mean)
