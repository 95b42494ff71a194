"""Symbolic CasADi belief rollout (momp_opt.symbolic) against the dense numpy reference, eqs. (3)-(5), (13)-(14)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import PAPER_SIM, random_spd

from momp_opt import belief
from momp_opt.config import load_scenario
from momp_opt.mission import initial_truth, prior_covariance
from momp_opt.models import POS, SystemModel, actuation_covariance
from momp_opt.symbolic import SMOOTH_EPS, build_belief_function, pos_cov_matrices, smooth_actuation_covariance

_SC = load_scenario(PAPER_SIM)
RTOL = 1e-9


def numpy_rollout(model: SystemModel, mean, cov, U, anchor_state, R):
    """Chain belief.predict_update_covariance over the columns of U (2, N): the numpy reference."""
    means, covs = [], []
    x, P = mean, cov
    for j in range(U.shape[1]):
        a, th = float(np.hypot(*U[:, j])), float(np.arctan2(U[1, j], U[0, j]))
        x, P = belief.predict_update_covariance(model, x, P, a, th, anchor_state, R)
        means.append(x[:6])
        covs.append(P[POS, POS])
    return np.array(means).T, np.array(covs)


def _random_belief(sc, rng, kind):
    mean = initial_truth(sc) + rng.normal(0.0, 1.0, sc.state_dim) * np.sqrt(np.diag(prior_covariance(sc)))
    mean[0:2] = rng.uniform([-100.0, -100.0], [500.0, 400.0])
    mean[2:4] = rng.uniform(-14.0, 14.0, 2)
    if kind == "prior":
        cov = prior_covariance(sc)
    elif kind == "shrunk":
        cov = rng.uniform(1e-3, 1e-1) * prior_covariance(sc)
    else:  # dense correlated
        cov = prior_covariance(sc) * 0.05 + random_spd(rng, sc.state_dim, scale=30.0)
    return mean, cov


def _random_inputs(rng, N, a_max, a_min=1e-3):
    a = rng.uniform(a_min, a_max, N)
    th = rng.uniform(-np.pi, np.pi, N)
    return np.vstack([a * np.cos(th), a * np.sin(th)])


def _rel(got, exp):
    return float(np.max(np.abs(got - exp)) / np.max(np.abs(exp)))


def _check(sc, N, mean, cov, U, anchor):
    model = SystemModel.from_scenario(sc)
    R = np.diag(sc.measurement_variances)
    fn = build_belief_function(sc, N)
    m, c = fn(mean, cov, anchor[:2], U)
    m, c = np.array(m), pos_cov_matrices(c)
    m_ref, c_ref = numpy_rollout(model, mean, cov, U, anchor, R)
    assert m.shape == (6, N) and c.shape == (N, 2, 2)
    assert _rel(m, m_ref) <= RTOL
    for j in range(N):
        assert _rel(c[j], c_ref[j]) <= RTOL, j


@pytest.mark.parametrize("N", [1, 3])
@pytest.mark.parametrize("kind", ["prior", "shrunk", "dense"])
@pytest.mark.parametrize("seed", range(4))
def test_rollout_matches_numpy(N, kind, seed):
    rng = np.random.default_rng(1000 * N + seed)
    mean, cov = _random_belief(_SC, rng, kind)
    U = _random_inputs(rng, N, _SC.a_max)
    anchor = _SC.anchor.state + rng.normal(0.0, 2.0, 4)
    _check(_SC, N, mean, cov, U, anchor)


@pytest.mark.parametrize("N", [1, 3])
@pytest.mark.parametrize("kind", ["prior", "shrunk", "dense"])
@pytest.mark.parametrize("seed", range(3))
def test_rollout_matches_numpy_at_small_acceleration(N, kind, seed):
    """a = 1e-3 is where the smoothing of Q_c (SMOOTH_EPS) is largest among the checked inputs."""
    rng = np.random.default_rng(70 + seed)
    mean, cov = _random_belief(_SC, rng, kind)
    th = rng.uniform(-np.pi, np.pi, N)
    U = 1e-3 * np.vstack([np.cos(th), np.sin(th)])
    _check(_SC, N, mean, cov, U, _SC.anchor.state)


def test_rollout_other_sop_count(one_sop_sc):
    rng = np.random.default_rng(3)
    mean, cov = _random_belief(one_sop_sc, rng, "dense")
    _check(one_sop_sc, 3, mean, cov, _random_inputs(rng, 3, one_sop_sc.a_max), one_sop_sc.anchor.state)


def test_only_lower_triangle_is_read():
    rng = np.random.default_rng(5)
    mean, cov = _random_belief(_SC, rng, "dense")
    U = _random_inputs(rng, 3, _SC.a_max)
    fn = build_belief_function(_SC, 3)
    junk = cov + np.triu(rng.normal(0.0, 50.0, cov.shape), 1)
    np.testing.assert_array_equal(np.array(fn(mean, junk, _SC.anchor.state[:2], U)[1]),
                                  np.array(fn(mean, cov, _SC.anchor.state[:2], U)[1]))


def test_function_is_cached_by_shape():
    assert build_belief_function(_SC, 3) is build_belief_function(_SC, 3)
    assert build_belief_function(_SC, 1) is not build_belief_function(_SC, 3)
    f = build_belief_function(_SC, 2)
    assert f.name_in() == ["x", "P", "anchor", "U"] and f.name_out() == ["uav_mean", "pos_cov"]
    with pytest.raises(ValueError):
        build_belief_function(_SC, 0)


def test_smooth_actuation_covariance():
    """Q_c of (5) in acceleration coordinates: exact up to eps^2/a^2, trace q_a + q_theta a^2, smooth at 0."""
    u = ca.SX.sym("u", 2)
    f = ca.Function("qc", [u], [smooth_actuation_covariance(u, _SC.q_a, _SC.q_theta)])
    rng = np.random.default_rng(0)
    for a in (1e-3, 0.3, 5.0):
        th = rng.uniform(-np.pi, np.pi)
        got = np.array(f([a * np.cos(th), a * np.sin(th)]))
        exp = actuation_covariance(a, th, _SC.q_a, _SC.q_theta)
        assert np.max(np.abs(got - exp)) <= _SC.q_a * SMOOTH_EPS**2 / a**2
        assert np.trace(got) == pytest.approx(_SC.q_a + _SC.q_theta * a * a, rel=1e-14)
    np.testing.assert_allclose(np.array(f([0.0, 0.0])), 0.5 * _SC.q_a * np.eye(2), rtol=1e-14)
    jac = ca.Function("j", [u], [ca.jacobian(ca.vec(smooth_actuation_covariance(u, _SC.q_a, _SC.q_theta)), u)])
    assert np.all(np.isfinite(np.array(jac([0.0, 0.0]))))
