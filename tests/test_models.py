"""Models of Section III (eqs. 3-14) against closed forms and numerical integration written here."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate, linalg

from momp_opt import models
from momp_opt.config import SPEED_OF_LIGHT, ClockSpec

T_VALUES = [0.1, 0.37, 1.0, 2.5]


def _Qc_closed(a, theta, q_a, q_theta):
    """D diag(q_a, q_theta) D^T with D of eq. (6), written out entry by entry."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array(
        [
            [q_a * c * c + q_theta * a * a * s * s, (q_a - q_theta * a * a) * c * s],
            [(q_a - q_theta * a * a) * c * s, q_a * s * s + q_theta * a * a * c * c],
        ]
    )


def _double_integrator_blocks():
    """A, B of the continuous planar double integrator [r, v]' = A [r, v] + B w."""
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    B = np.vstack([np.zeros((2, 2)), np.eye(2)])
    return A, B


def _expm_nilpotent(A, s):
    """e^{As} for A^2 = 0 (both continuous models here): the series stops after the linear term.
    (scipy.linalg.expm is slow on this machine inside an adaptive quadrature; it is compared with
    this in test_nilpotent_exponential.)"""
    return np.eye(A.shape[0]) + A * s


def test_nilpotent_exponential():
    A, _ = _double_integrator_blocks()
    Ac = np.array([[0.0, 1.0], [0.0, 0.0]])
    for s in (0.0, 0.1, 1.7):
        np.testing.assert_allclose(linalg.expm(A * s), _expm_nilpotent(A, s), atol=1e-14)
        np.testing.assert_allclose(linalg.expm(Ac * s), _expm_nilpotent(Ac, s), atol=1e-14)


@pytest.mark.parametrize("T", T_VALUES)
def test_F_pv_and_Gamma_pv_closed_form(T):
    I2 = np.eye(2)
    F = np.block([[I2, T * I2], [np.zeros((2, 2)), I2]])
    G = np.vstack([T**2 / 2 * I2, T * I2])
    np.testing.assert_array_equal(models.F_pv(T), F)
    np.testing.assert_allclose(models.Gamma_pv(T), G, rtol=0, atol=1e-15)


@pytest.mark.parametrize("T", T_VALUES)
def test_F_pv_Gamma_pv_are_the_zoh_discretisation(T):
    """F = e^{AT}, Gamma = int_0^T e^{As} B ds for the continuous double integrator."""
    A, B = _double_integrator_blocks()
    np.testing.assert_allclose(models.F_pv(T), linalg.expm(A * T), atol=1e-12)
    gamma, _ = integrate.quad_vec(lambda s: _expm_nilpotent(A, s) @ B, 0.0, T, epsabs=1e-13, epsrel=1e-12)
    np.testing.assert_allclose(models.Gamma_pv(T), gamma, rtol=1e-10, atol=1e-13)


def test_accel_vector_and_input_jacobian():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 5, 20)
    th = rng.uniform(-np.pi, np.pi, 20)
    g = models.accel_vector(a, th)
    np.testing.assert_allclose(g[:, 0], a * np.cos(th))
    np.testing.assert_allclose(g[:, 1], a * np.sin(th))
    D = models.input_jacobian(a, th)
    # central differences of g with respect to (a, theta)
    h = 1e-6
    dga = (models.accel_vector(a + h, th) - models.accel_vector(a - h, th)) / (2 * h)
    dgt = (models.accel_vector(a, th + h) - models.accel_vector(a, th - h)) / (2 * h)
    np.testing.assert_allclose(D[:, :, 0], dga, atol=1e-8)
    np.testing.assert_allclose(D[:, :, 1], dgt, atol=1e-8)


@pytest.mark.parametrize("a,theta", [(0.0, 0.3), (1.3, -2.0), (5.0, 0.0), (2.2, np.pi / 2), (4.0, 3.0)])
def test_actuation_covariance_closed_form(a, theta):
    q_a, q_theta = 0.1, 0.004
    Qc = models.actuation_covariance(a, theta, q_a, q_theta)
    np.testing.assert_allclose(Qc, _Qc_closed(a, theta, q_a, q_theta), rtol=1e-12, atol=1e-16)
    e = np.array([np.cos(theta), np.sin(theta)])
    e_perp = np.array([-np.sin(theta), np.cos(theta)])
    np.testing.assert_allclose(
        Qc, q_a * np.outer(e, e) + q_theta * a**2 * np.outer(e_perp, e_perp), rtol=1e-12, atol=1e-16
    )


def test_actuation_covariance_at_zero_acceleration_is_rank_one():
    for theta in np.linspace(-np.pi, np.pi, 7):
        e = np.array([np.cos(theta), np.sin(theta)])
        Qc = models.actuation_covariance(0.0, theta, 0.25, 0.7)
        np.testing.assert_allclose(Qc, 0.25 * np.outer(e, e), atol=1e-15)
        assert abs(np.linalg.det(Qc)) < 1e-15


@pytest.mark.parametrize("model_name,top", [("continuous", 1.0 / 3.0), ("paper_eq4", 1.0 / 2.0)])
@pytest.mark.parametrize("T", [0.1, 0.7])
def test_Q_pv_block_structure(model_name, top, T):
    rng = np.random.default_rng(1)
    q_a, q_theta = 0.1, 0.004
    for _ in range(5):
        a, th = rng.uniform(0, 5), rng.uniform(-np.pi, np.pi)
        Qc = _Qc_closed(a, th, q_a, q_theta)
        M = np.array([[top * T**3, T**2 / 2], [T**2 / 2, T]])
        expected = np.kron(M, Qc)
        # written as the 2x2 block matrix of eq. (4)
        blocks = np.block([[top * T**3 * Qc, T**2 / 2 * Qc], [T**2 / 2 * Qc, T * Qc]])
        np.testing.assert_allclose(expected, blocks)
        got = models.Q_pv(a, th, T, q_a, q_theta, model=model_name)
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(models.pv_noise_kernel(T, model_name), M, rtol=1e-15)


def test_Q_pv_default_is_continuous():
    np.testing.assert_array_equal(models.Q_pv(1.0, 0.2, 0.1, 0.1, 0.004),
                                  models.Q_pv(1.0, 0.2, 0.1, 0.1, 0.004, model="continuous"))
    with pytest.raises(ValueError):
        models.pv_noise_kernel(0.1, "bogus")


@pytest.mark.parametrize("T", [0.1, 0.5, 2.0])
@pytest.mark.parametrize("a,theta", [(0.0, 1.0), (3.0, -0.4), (5.0, 2.9)])
def test_continuous_Q_pv_equals_integral_of_continuous_noise(T, a, theta):
    """Q_pv = int_0^T e^{As} B Q_c B^T e^{A^T s} ds (exact discretisation of white acceleration noise)."""
    q_a, q_theta = 0.1, 0.004
    A, B = _double_integrator_blocks()
    Qc = _Qc_closed(a, theta, q_a, q_theta)

    def integrand(s):
        E = _expm_nilpotent(A, s) @ B
        return E @ Qc @ E.T

    Qd, _ = integrate.quad_vec(integrand, 0.0, T, epsabs=1e-15, epsrel=1e-12)
    got = models.Q_pv(a, theta, T, q_a, q_theta, model="continuous")
    np.testing.assert_allclose(got, Qd, rtol=1e-9, atol=1e-15 * max(1.0, T**3))


def test_Q_pv_batched_equals_elementwise():
    rng = np.random.default_rng(2)
    a = rng.uniform(0, 5, (3, 4))
    th = rng.uniform(-np.pi, np.pi, (3, 4))
    Q = models.Q_pv(a, th, 0.1, 0.1, 0.004)
    assert Q.shape == (3, 4, 4, 4)
    for i in range(3):
        for j in range(4):
            np.testing.assert_allclose(Q[i, j], models.Q_pv(a[i, j], th[i, j], 0.1, 0.1, 0.004), rtol=1e-14)
            # symmetric PSD
            np.testing.assert_allclose(Q[i, j], Q[i, j].T, rtol=1e-14, atol=0)
            assert np.linalg.eigvalsh(Q[i, j]).min() > -1e-15


def test_kron_kernel_matches_numpy_kron():
    rng = np.random.default_rng(3)
    M = rng.standard_normal((2, 2))
    Qc = rng.standard_normal((5, 2, 2))
    out = models.kron_kernel(M, Qc)
    for i in range(5):
        np.testing.assert_allclose(out[i], np.kron(M, Qc[i]), rtol=1e-15)


@pytest.mark.parametrize("T", [0.1, 1.0])
def test_Q_clk_closed_form_and_integral(T):
    S_b, S_d = 3.7, 0.42
    expected = np.array([[S_b * T + S_d * T**3 / 3, S_d * T**2 / 2], [S_d * T**2 / 2, S_d * T]])
    np.testing.assert_allclose(models.Q_clk(S_b, S_d, T), expected, rtol=1e-14)
    # Exact discretisation of the clock double integrator driven by white noise diag(S_b, S_d).
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    S = np.diag([S_b, S_d])
    Qd, _ = integrate.quad_vec(lambda s: _expm_nilpotent(A, s) @ S @ _expm_nilpotent(A, s).T, 0.0, T,
                              epsrel=1e-12)
    np.testing.assert_allclose(models.Q_clk(S_b, S_d, T), Qd, rtol=1e-9)
    np.testing.assert_array_equal(models.F_clk(T), [[1.0, T], [0.0, 1.0]])


def test_clock_spectra_in_metres():
    clk = ClockSpec(h0=2e-19, h_minus2=2e-20)
    S_dt, S_dtdot = models.clock_spectra(clk, SPEED_OF_LIGHT)
    c = 299_792_458.0
    assert S_dt == pytest.approx(c**2 * 2e-19 / 2, rel=1e-14)
    assert S_dtdot == pytest.approx(c**2 * 2 * np.pi**2 * 2e-20, rel=1e-14)
    # a different speed of light scales both by c^2
    S2 = models.clock_spectra(clk, 2.0)
    assert S2[0] == pytest.approx(4 * 2e-19 / 2, rel=1e-14)
    assert S2[1] == pytest.approx(4 * 2 * np.pi**2 * 2e-20, rel=1e-14)


def test_pseudorange_closed_form():
    r = np.array([3.0, 4.0])
    sop = np.array([0.0, 0.0, 2.5, 0.1])
    assert models.pseudorange(r, 10.0, sop) == pytest.approx(5.0 + 10.0 - 2.5)
    # batched over SOPs
    sops = np.array([[0.0, 0.0, 1.0, 0.0], [3.0, 0.0, -2.0, 0.0]])
    np.testing.assert_allclose(models.pseudorange(r, 1.0, sops), [5.0 + 1 - 1, 4.0 + 1 + 2])


def _assemble_F_Q_Gamma(sc):
    """Independent assembly of F, Gamma and the clock part of Q for (13)."""
    T = sc.T
    I2, Z2 = np.eye(2), np.zeros((2, 2))
    Fpv = np.block([[I2, T * I2], [Z2, I2]])
    Fclk = np.array([[1.0, T], [0.0, 1.0]])
    Fs = linalg.block_diag(I2, Fclk)
    F = linalg.block_diag(Fpv, Fclk, *[Fs] * sc.n_sops)
    c2 = sc.speed_of_light**2

    def qclk(clk):
        Sb, Sd = c2 * clk.h0 / 2, c2 * 2 * np.pi**2 * clk.h_minus2
        return np.array([[Sb * T + Sd * T**3 / 3, Sd * T**2 / 2], [Sd * T**2 / 2, Sd * T]])

    Q = linalg.block_diag(np.zeros((4, 4)), qclk(sc.uav_clock), *[linalg.block_diag(Z2, qclk(s.clock))
                                                                   for s in sc.sops])
    Gamma = np.zeros((F.shape[0], 2))
    Gamma[:4] = np.vstack([T**2 / 2 * I2, T * I2])
    return F, Q, Gamma, qclk(sc.anchor.clock)


def test_system_model_assembly(paper_sc, model):
    F, Q, Gamma, Qa = _assemble_F_Q_Gamma(paper_sc)
    assert model.dim == 6 + 4 * 3 == paper_sc.state_dim
    np.testing.assert_array_equal(model.F, F)
    np.testing.assert_allclose(model.Gamma, Gamma, atol=1e-16)
    np.testing.assert_allclose(model.Q_fixed, Q, rtol=1e-13)
    np.testing.assert_allclose(model.anchor_Q, Qa, rtol=1e-13)
    a, th = 3.3, -1.1
    Qfull = Q.copy()
    Qfull[:4, :4] = np.kron([[paper_sc.T**3 / 3, paper_sc.T**2 / 2], [paper_sc.T**2 / 2, paper_sc.T]],
                            _Qc_closed(a, th, paper_sc.q_a, paper_sc.q_theta))
    np.testing.assert_allclose(model.process_covariance(a, th), Qfull, rtol=1e-12, atol=1e-18)
    x = np.arange(model.dim, dtype=float)
    np.testing.assert_allclose(model.predict_mean(x, a, th),
                               F @ x + Gamma @ [a * np.cos(th), a * np.sin(th)], rtol=1e-14)
    for j in range(3):
        s = models.sop_slice(j)
        assert (s.start, s.stop) == (6 + 4 * j, 10 + 4 * j)


def test_system_model_paper_eq4_kernel(paper_sc):
    m = models.SystemModel.from_scenario(paper_sc.replace(pv_noise_model="paper_eq4"))
    T = paper_sc.T
    np.testing.assert_allclose(m.pv_kernel, [[T**3 / 2, T**2 / 2], [T**2 / 2, T]], rtol=1e-15)


def _random_joint_state(rng, sc):
    x = np.concatenate([sc.uav_state] + [s.state for s in sc.sops]).astype(float)
    x[:2] += rng.uniform(-300, 300, 2)
    x[2:4] += rng.uniform(-20, 20, 2)
    x[4:6] += rng.uniform(-50, 50, 2)
    for j in range(sc.n_sops):
        s = models.sop_slice(j)
        x[s] += rng.uniform(-30, 30, 4)
    return x


def test_measure_closed_form(paper_sc, model):
    rng = np.random.default_rng(4)
    x = _random_joint_state(rng, paper_sc)
    anchor = paper_sc.anchor.state
    z = model.measure(x, anchor)
    expected = [np.hypot(*(x[:2] - anchor[:2])) + x[4] - anchor[2]]
    for j in range(paper_sc.n_sops):
        s = x[models.sop_slice(j)]
        expected.append(np.hypot(*(x[:2] - s[:2])) + x[4] - s[2])
    np.testing.assert_allclose(z, expected, rtol=1e-14)


@pytest.mark.parametrize("seed", range(5))
def test_jacobian_matches_central_differences(paper_sc, model, seed):
    rng = np.random.default_rng(seed)
    x = _random_joint_state(rng, paper_sc)
    anchor = paper_sc.anchor.state + rng.normal(0, 5, 4)
    H = model.jacobian(x, anchor)
    assert H.shape == (paper_sc.n_sops + 1, model.dim)
    h = 1e-3
    H_fd = np.empty_like(H)
    for i in range(model.dim):
        dx = np.zeros(model.dim)
        dx[i] = h
        H_fd[:, i] = (model.measure(x + dx, anchor) - model.measure(x - dx, anchor)) / (2 * h)
    np.testing.assert_allclose(H, H_fd, rtol=0, atol=1e-7)
    # batched form agrees with the single-point form at several UAV positions
    r = x[:2] + rng.uniform(-50, 50, (6, 2))
    Hb = models.measurement_jacobian(r, x, anchor, paper_sc.n_sops)
    for b in range(6):
        xb = x.copy()
        xb[:2] = r[b]
        np.testing.assert_allclose(Hb[b], model.jacobian(xb, anchor), rtol=1e-14)
