"""Cost functions (17), (22), (23), Lemma IV.1 and Theorem IV.1 against general formulas."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import spd_with_eigs
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import linalg

from momp_opt import models, objectives


def _kl_gauss(mu0, S0, mu1, S1):
    """KL(N(mu0, S0) || N(mu1, S1)), the general k-dimensional formula."""
    k = len(mu0)
    S1inv = np.linalg.inv(S1)
    dm = mu1 - mu0
    return 0.5 * (np.trace(S1inv @ S0) + dm @ S1inv @ dm - k + np.log(np.linalg.det(S1) / np.linalg.det(S0)))


def _w2_squared(mu1, S1, mu2, S2):
    """Squared 2-Wasserstein distance between Gaussians (general formula with matrix square roots)."""
    r2 = linalg.sqrtm(S2)
    cross = linalg.sqrtm(r2 @ S1 @ r2)
    return float(np.real(np.trace(S1 + S2 - 2 * cross)) + np.sum((mu1 - mu2) ** 2))


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("eps", [0.05, 0.5, 1.0, 3.0])
def test_J_kl_is_scaled_kl_divergence(seed, eps):
    rng = np.random.default_rng(seed)
    S = spd_with_eigs(rng, rng.uniform(0.1, 50, 2))
    r_hat, r_t = rng.normal(0, 30, 2), rng.normal(0, 30, 2)
    expected = 2 * eps**2 * _kl_gauss(r_hat, S, r_t, eps**2 * np.eye(2))
    assert objectives.J_kl(r_hat, S, r_t, eps) == pytest.approx(expected, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("eps", [0.05, 0.5, 1.0, 3.0])
def test_J_w_is_squared_wasserstein(seed, eps):
    rng = np.random.default_rng(50 + seed)
    S = spd_with_eigs(rng, rng.uniform(0.1, 50, 2))
    r_hat, r_t = rng.normal(0, 30, 2), rng.normal(0, 30, 2)
    expected = _w2_squared(r_hat, S, r_t, eps**2 * np.eye(2))
    assert objectives.J_w(r_hat, S, r_t, eps) == pytest.approx(expected, rel=1e-8, abs=1e-8)


def test_J_markov_J1_J2_closed_forms_and_batching():
    rng = np.random.default_rng(3)
    S = np.stack([spd_with_eigs(rng, rng.uniform(0.1, 50, 2)) for _ in range(6)])
    r_hat = rng.normal(0, 30, (6, 2))
    r_t = np.array([400.0, 200.0])
    jm = objectives.J_markov(r_hat, S, r_t)
    for i in range(6):
        expected = S[i, 0, 0] + S[i, 1, 1] + (r_hat[i, 0] - 400) ** 2 + (r_hat[i, 1] - 200) ** 2
        assert jm[i] == pytest.approx(expected, rel=1e-13)
        assert objectives.J_kl(r_hat, S, r_t, 0.7)[i] == pytest.approx(
            objectives.J_kl(r_hat[i], S[i], r_t, 0.7), rel=1e-13)
        assert objectives.J_w(r_hat, S, r_t, 0.7)[i] == pytest.approx(
            objectives.J_w(r_hat[i], S[i], r_t, 0.7), rel=1e-13)
    np.testing.assert_allclose(objectives.J1(r_hat, r_t), np.sum((r_hat - r_t) ** 2, axis=1), rtol=1e-14)
    np.testing.assert_allclose(objectives.J2(S), np.trace(S, axis1=1, axis2=2), rtol=1e-14)
    j1, j2 = objectives.J1(r_hat, r_t), objectives.J2(S)
    np.testing.assert_allclose(objectives.weighted_cost(0.3, j1, 0.7, j2), 0.3 * j1 + 0.7 * j2, rtol=1e-14)
    np.testing.assert_allclose(objectives.weighted_cost(1.0, j1, 0.0, None), j1)
    np.testing.assert_allclose(objectives.weighted_cost(1.0, j1, 1.0, j2), jm, rtol=1e-13)


def test_delta_closed_forms():
    eps, zeta, p = 1e-2, 300.0, 1e-4
    phi = max(2 * abs(np.log(zeta)), 2 * abs(np.log(p)))
    assert objectives.delta1(eps, zeta, p) == pytest.approx(eps**2 * (phi + 2 + 4 * abs(np.log(eps))), rel=1e-14)
    assert objectives.delta2(eps, zeta) == pytest.approx(2 * eps * (eps + 2 * np.sqrt(zeta)), rel=1e-14)
    # strictly increasing in eps (used to invert them in the proof of Theorem IV.1)
    e = np.linspace(1e-4, 0.3, 50)
    d1 = [objectives.delta1(x, zeta, p) for x in e]
    d2 = [objectives.delta2(x, zeta) for x in e]
    assert np.all(np.diff(d1) > 0) and np.all(np.diff(d2) > 0)


@settings(max_examples=200, deadline=None)
@given(
    log_p=st.floats(-9.0, 0.0),
    log_span=st.floats(0.0, 12.0),
    u=st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 1.0)),
    angle=st.floats(-np.pi, np.pi),
    eps=st.floats(1e-5, 2.0),
    offset=st.tuples(st.floats(-500, 500), st.floats(-500, 500)),
)
def test_theorem_iv1_bounds(log_p, log_span, u, angle, eps, offset):
    """|J_KL - J_Markov| <= delta1 and |J_W - J_Markov| <= delta2 for p I <= Sigma <= zeta I."""
    p_lower = np.exp(log_p)
    zeta = p_lower * np.exp(log_span)
    eigs = p_lower * np.exp(log_span * np.array(u))  # in [p_lower, zeta]
    c, s = np.cos(angle), np.sin(angle)
    U = np.array([[c, -s], [s, c]])
    S = (U * eigs) @ U.T
    r_t = np.array([400.0, 200.0])
    r_hat = r_t + np.array(offset)
    jm = objectives.J_markov(r_hat, S, r_t)
    tol = 1e-12 * max(1.0, abs(jm))
    assert abs(objectives.J_kl(r_hat, S, r_t, eps) - jm) <= objectives.delta1(eps, zeta, p_lower) + tol
    assert abs(objectives.J_w(r_hat, S, r_t, eps) - jm) <= objectives.delta2(eps, zeta) + tol


def _open_loop_Pr(k, T, P_r0, P_v0, a, th, q_a, q_theta, model="continuous"):
    """Position block of (28) with F_pv and Q_pv(u(j)) for inputs a[j], th[j], j < k."""
    F = models.F_pv(T)
    P = np.zeros((4, 4))
    P[:2, :2], P[2:, 2:] = P_r0, P_v0
    for j in range(k):
        P = F @ P @ F.T + models.Q_pv(a[j], th[j], T, q_a, q_theta, model=model)
    return P[:2, :2]


@pytest.mark.parametrize("seed", range(6))
def test_lemma_iv1_bound_dominates_open_loop_covariance(seed, paper_sc):
    rng = np.random.default_rng(seed)
    sc = paper_sc
    T, q_a, q_t, a_max = sc.T, sc.q_a, sc.q_theta, sc.a_max
    P_r0 = spd_with_eigs(rng, rng.uniform(1, 5e3, 2))
    P_v0 = spd_with_eigs(rng, rng.uniform(0.1, 50, 2))
    K = 120
    a = rng.uniform(0, a_max, K)
    th = rng.uniform(-np.pi, np.pi, K)
    for k in [0, 1, 2, 5, 17, 60, 120]:
        Pr = _open_loop_Pr(k, T, P_r0, P_v0, a, th, q_a, q_t)
        bound = objectives.lemma_iv1_bound(k, T, P_r0, P_v0, q_a, q_t, a_max)
        gap = np.linalg.eigvalsh(bound - Pr).min()
        assert gap >= -1e-9 * np.abs(bound).max(), (k, gap)
    # batched over k
    ks = np.array([0, 3, 10])
    B = objectives.lemma_iv1_bound(ks, T, P_r0, P_v0, q_a, q_t, a_max)
    for i, k in enumerate(ks):
        np.testing.assert_allclose(B[i], objectives.lemma_iv1_bound(int(k), T, P_r0, P_v0, q_a, q_t, a_max))


@pytest.mark.parametrize("k", [1, 4, 30, 200])
def test_lemma_iv1_bound_is_tight_when_qc_saturates(k):
    """With q_theta = 0 and a constant heading, Q_c = q_a e e^T reaches the bound (24) along e, so the
    k^3 T^3 / 3 coefficient of (27) is attained exactly in that direction (no slack to hide an error)."""
    T, q_a, a_max = 0.1, 0.3, 5.0
    P_r0, P_v0 = np.diag([7.0, 3.0]), np.diag([0.5, 2.0])
    th = np.full(k, 0.4)
    a = np.full(k, 2.0)
    Pr = _open_loop_Pr(k, T, P_r0, P_v0, a, th, q_a, 0.0)
    bound = objectives.lemma_iv1_bound(k, T, P_r0, P_v0, q_a, 0.0, a_max)
    # velocity/position kernels are diagonal here, so the gap along e is exactly zero
    e = np.array([np.cos(0.4), np.sin(0.4)])
    assert e @ (bound - Pr) @ e == pytest.approx(0.0, abs=1e-9 * np.abs(bound).max())
    # closed form: P_r(k) = P_r0 + k^2 T^2 P_v0 + k^3 T^3 / 3 q_a e e^T
    np.testing.assert_allclose(Pr, P_r0 + k**2 * T**2 * P_v0 + k**3 * T**3 / 3 * q_a * np.outer(e, e),
                               rtol=1e-9)


def test_zeta_is_trace():
    P = np.array([[3.0, 1.0], [1.0, 4.5]])
    assert objectives.zeta(P) == 7.5
