"""Stopping certificate (42), indicator (48)/(53), speed cap (41), constraints (8) and braking."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PAPER_SIM, spd_with_eigs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import stats

from momp_opt import criteria
from momp_opt.config import load_scenario
from momp_opt.strategies import Strategy

_PAPER = load_scenario(PAPER_SIM)


def _lam_max_2x2(S):
    a, b, d = S[0, 0], S[0, 1], S[1, 1]
    return 0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b * b)


def _inv_2x2(S):
    a, b, d = S[0, 0], S[0, 1], S[1, 1]
    return np.array([[d, -b], [-b, a]]) / (a * d - b * b)


def _independent_bound(r_hat, S, r_t, d):
    e = r_hat - r_t
    nc = float(e @ _inv_2x2(S) @ e)
    return 1.0 - stats.ncx2.cdf(d**2 / _lam_max_2x2(S), 2, nc)


CASES = [
    # (r_hat offset from r_t, eigenvalues of Sigma, rotation seed, d)
    ((0.0, 0.0), (30.0, 30.0), 0, 25.0),
    ((5.0, -3.0), (40.0, 10.0), 1, 25.0),
    ((12.0, 9.0), (80.0, 5.0), 2, 25.0),
    ((-20.0, 4.0), (25.0, 20.0), 3, 25.0),
    ((1.0, 1.0), (150.0, 150.0), 4, 25.0),
    ((0.5, -0.2), (2.0, 0.5), 5, 3.0),
    ((30.0, 0.0), (10.0, 1.0), 6, 25.0),
]


@pytest.mark.parametrize("offset,eigs,rot,d", CASES)
def test_stopping_bound_equals_scipy_expression(offset, eigs, rot, d):
    rng = np.random.default_rng(rot)
    S = spd_with_eigs(rng, np.array(eigs))
    r_t = np.array([400.0, 200.0])
    r_hat = r_t + np.array(offset)
    got = criteria.stopping_bound(r_hat, S, r_t, d)
    assert got == pytest.approx(_independent_bound(r_hat, S, r_t, d), rel=1e-9, abs=1e-13)
    assert 0.0 <= got <= 1.0


@pytest.mark.parametrize("offset,eigs,rot,d", CASES)
def test_stopping_bound_dominates_monte_carlo_miss_probability(offset, eigs, rot, d):
    """Theorem IV.2 / eq. (47): Pr(||r - r_t|| >= d) <= 1 - F(d^2/lambda_max; 2, sum b^2)."""
    rng = np.random.default_rng(1000 + rot)
    S = spd_with_eigs(rng, np.array(eigs))
    r_t = np.array([400.0, 200.0])
    r_hat = r_t + np.array(offset)
    N = 200_000
    r = r_hat + rng.standard_normal((N, 2)) @ np.linalg.cholesky(S).T
    miss = np.linalg.norm(r - r_t, axis=1) >= d
    p_mc = miss.mean()
    se = np.sqrt(max(p_mc * (1 - p_mc), 1.0 / N) / N)
    bound = criteria.stopping_bound(r_hat, S, r_t, d)
    assert bound >= p_mc - 4 * se
    # and the bound is exact for isotropic Sigma (the replacement lambda_i -> lambda_max is exact)
    if eigs[0] == eigs[1]:
        assert abs(bound - p_mc) <= 4 * se


@pytest.mark.parametrize("seed", range(5))
def test_noncentrality_via_eigendecomposition(seed):
    rng = np.random.default_rng(seed)
    S = spd_with_eigs(rng, rng.uniform(0.5, 200.0, 2))
    r_hat, r_t = rng.normal(0, 40, 2), rng.normal(0, 40, 2)
    lam, U = np.linalg.eigh(S)
    b = (U.T @ (r_hat - r_t)) / np.sqrt(lam)  # b = Lambda^-1/2 U^T (r_hat - r_t)
    assert criteria.noncentrality(r_hat, S, r_t) == pytest.approx(np.sum(b**2), rel=1e-10)
    # and (43): ||r - r_t||^2 = sum lambda_i (y_i + b_i)^2 for r = r_hat + U Lambda^1/2 y
    y = rng.standard_normal(2)
    r = r_hat + U @ (np.sqrt(lam) * y)
    assert np.sum((r - r_t) ** 2) == pytest.approx(np.sum(lam * (y + b) ** 2), rel=1e-10)


@pytest.mark.parametrize("alpha", [0.01, 0.05, 0.1, 0.5])
def test_eta_alpha(alpha):
    assert criteria.eta_alpha(alpha) == pytest.approx(stats.chi2.ppf(1 - alpha, 2), rel=1e-12)
    # for n = 2 the chi-square quantile has the closed form -2 ln(alpha)
    assert criteria.eta_alpha(alpha) == pytest.approx(-2.0 * np.log(alpha), rel=1e-10)
    assert criteria.eta_alpha(alpha, 3) == pytest.approx(stats.chi2.ppf(1 - alpha, 3), rel=1e-12)


def test_indicator_condition_closed_form():
    rng = np.random.default_rng(9)
    for _ in range(20):
        S = spd_with_eigs(rng, rng.uniform(1, 400, 2))
        d, alpha = rng.uniform(5, 50), rng.uniform(0.01, 0.3)
        cond = -2 * np.log(alpha) * _lam_max_2x2(S) - d**2
        assert criteria.indicator_condition(S, d, alpha) == pytest.approx(cond, rel=1e-9, abs=1e-9)
        assert criteria.indicator(S, d, alpha) == int(cond <= 0)


def test_indicator_boundary():
    alpha, d = 0.05, 25.0
    lam = d**2 / criteria.eta_alpha(alpha)
    assert criteria.indicator(np.diag([lam * (1 - 1e-9), 1.0]), d, alpha) == 1
    assert criteria.indicator(np.diag([lam * (1 + 1e-9), 1.0]), d, alpha) == 0


_sigma_eigs = st.tuples(st.floats(0.01, 2000.0), st.floats(0.01, 2000.0))
_offset = st.tuples(st.floats(-100.0, 100.0), st.floats(-100.0, 100.0))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(eigs=_sigma_eigs, angle=st.floats(-np.pi, np.pi), offset=_offset, d=st.floats(1.0, 60.0),
       alpha=st.floats(0.001, 0.5))
def test_lemma_iv2_indicator_is_necessary(eigs, angle, offset, d, alpha):
    """Whenever the certificate (42) holds, the indicator (53) is 1 (Lemma IV.2)."""
    c, s = np.cos(angle), np.sin(angle)
    U = np.array([[c, -s], [s, c]])
    S = (U * np.array(eigs)) @ U.T
    r_t = np.array([400.0, 200.0])
    r_hat = r_t + np.array(offset)
    bound = criteria.stopping_bound(r_hat, S, r_t, d)
    assert 0.0 <= bound <= 1.0
    # (52): the certificate is never below the central chi-square tail at the same point
    central = stats.chi2.sf(d**2 / max(eigs), 2)
    assert bound >= central * (1 - 1e-9) - 1e-15
    if bound <= alpha * (1 - 1e-9):
        assert criteria.indicator(S, d, alpha) == 1
        assert criteria.indicator_condition(S, d, alpha) <= 0.0
    # The MOMP stopping rule (which skips the bound when the indicator is 0) agrees with (42).
    sc = _PAPER.replace(d=d, alpha=alpha, waypoint=r_t)
    for name in ("momp", "adaptive"):
        dec = Strategy.from_name(name, sc).stop(r_hat, S, criteria.indicator_condition(S, d, alpha))
        if abs(bound - alpha) > 1e-9 * alpha:
            assert dec.done == (bound <= alpha)


@pytest.mark.parametrize("dist,expected", [(0.0, 0.0), (1.0, np.sqrt(5.0)), (20.0, 10.0), (80.0, 20.0),
                                           (1000.0, 20.0)])
def test_speed_cap_eq41(dist, expected):
    r_t = np.array([400.0, 200.0])
    ang = 0.7
    r_hat = r_t + dist * np.array([np.cos(ang), np.sin(ang)])
    assert criteria.speed_cap(r_hat, r_t, 5.0, 20.0) == pytest.approx(expected, rel=1e-12, abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(vx=st.floats(-25, 25), vy=st.floats(-25, 25), a_max=st.floats(0.5, 6.0), T=st.sampled_from([0.1, 0.5]))
def test_braking_input_minimises_next_speed(vx, vy, a_max, T):
    v = np.array([vx, vy])
    a, th = criteria.braking_input(v, T, a_max)
    assert 0.0 <= a <= a_max + 1e-12
    g = np.array([a * np.cos(th), a * np.sin(th)])
    got = float(criteria.next_speed(v, g, T))
    # closed form of the minimum over the disc ||g|| <= a_max: max(0, ||v|| - a_max T)
    assert got == pytest.approx(max(0.0, np.hypot(vx, vy) - a_max * T), abs=1e-9)
    # and no input on a dense grid does better
    aa, tt = np.meshgrid(np.linspace(0, a_max, 41), np.linspace(-np.pi, np.pi, 181))
    G = np.stack([aa * np.cos(tt), aa * np.sin(tt)], axis=-1).reshape(-1, 2)
    assert got <= criteria.next_speed(v, G, T).min() + 1e-9


def test_satisfies_constraints_eq8():
    v = np.array([19.0, 0.0])
    T = 0.1
    a = np.array([0.0, 5.0, 5.0, 5.0, 6.0, -1.0])
    th = np.array([0.0, 0.0, np.pi, np.pi / 2, np.pi, 0.0])
    g = np.stack([a * np.cos(th), a * np.sin(th)], axis=-1)
    ok = criteria.satisfies_constraints(a, g, v, T, a_max=5.0, v_limit=20.0)
    # ||v + T g||: 19, 19.5, 18.5, sqrt(19^2 + 0.25), 18.4 (a too large), a < 0
    np.testing.assert_array_equal(ok, [True, True, True, True, False, False])
    # second form of (8): ||g + v/T||^2 <= (v_limit/T)^2
    lhs = np.sum((g + v / T) ** 2, axis=-1)
    np.testing.assert_array_equal(ok[:4], lhs[:4] <= (20.0 / T) ** 2)
    # tolerance
    assert not criteria.satisfies_constraints(5.0 + 1e-6, np.zeros(2), np.zeros(2), T, 5.0, 1.0)
    assert criteria.satisfies_constraints(5.0 + 1e-6, np.zeros(2), np.zeros(2), T, 5.0, 1.0, tol=1e-5)


def test_lambda_max_closed_form_matches_eigvalsh():
    rng = np.random.default_rng(21)
    for _ in range(50):
        S = spd_with_eigs(rng, 10 ** rng.uniform(-3, 4, 2))
        assert criteria.lambda_max(S) == pytest.approx(np.linalg.eigvalsh(S)[-1], rel=1e-12)
    S3 = spd_with_eigs(rng, np.array([1.0, 2.0, 7.0]))
    assert criteria.lambda_max(S3) == pytest.approx(7.0, rel=1e-12)


@settings(max_examples=150, deadline=None)
@given(eigs=_sigma_eigs, angle=st.floats(-np.pi, np.pi), offset=_offset, kappa=st.floats(1.0, 4.0))
def test_stop_inflation_never_declares_where_the_paper_rule_would_not(eigs, angle, offset, kappa):
    c, s = np.cos(angle), np.sin(angle)
    U = np.array([[c, -s], [s, c]])
    S = (U * np.array(eigs)) @ U.T
    base = _PAPER
    r_hat = base.waypoint + np.array(offset)
    inflated = base.with_planner(stop_inflation=kappa)
    for name in ("momp", "adaptive"):
        paper, strat = Strategy.from_name(name, base), Strategy.from_name(name, inflated)
        ind_p, ind_k = paper.indicator_value(S), strat.indicator_value(S)
        lam = np.linalg.eigvalsh(S)[-1]
        assert ind_p == pytest.approx(-2 * np.log(base.alpha) * lam - base.d**2, rel=1e-9, abs=1e-9)
        assert ind_k == pytest.approx(-2 * np.log(base.alpha) * kappa * lam - base.d**2, rel=1e-9, abs=1e-9)
        if strat.stop(r_hat, S, ind_k).done:
            assert paper.stop(r_hat, S, ind_p).done
            assert criteria.stopping_bound(r_hat, kappa * S, base.waypoint, base.d) <= base.alpha


def test_vectorised_criteria_equal_the_one_matrix_case_and_scipy():
    """(42), (48) and (53) on a stack equal the same functions on each matrix, and scipy's ncx2."""
    rng = np.random.default_rng(11)
    n = 64
    A = rng.standard_normal((n, 2, 2))
    S = 50.0 * (A @ np.swapaxes(A, 1, 2)) + 5.0 * np.eye(2)
    r_hat = rng.normal(0.0, 15.0, size=(n, 2))
    S[:8], r_hat[:8] = 4.0 * np.eye(2), rng.normal(0.0, 1.0, size=(8, 2))  # confident and close: tiny tails
    r_hat[8] = 0.0  # central chi-square
    r_t, d, alpha = np.zeros(2), 25.0, 0.05
    bound = criteria.stopping_bound(r_hat, S, r_t, d)
    cond = criteria.indicator_condition(S, d, alpha, kappa=1.5)
    ind = criteria.indicator(S, d, alpha, kappa=1.5)
    assert bound.shape == cond.shape == ind.shape == (n,)
    for i in range(n):
        # equal to rounding: the stacked solve and dot product may round the last bit differently
        assert bound[i] == pytest.approx(criteria.stopping_bound(r_hat[i], S[i], r_t, d), rel=1e-12, abs=1e-300)
        assert cond[i] == criteria.indicator_condition(S[i], d, alpha, kappa=1.5)
        assert ind[i] == criteria.indicator(S[i], d, alpha, kappa=1.5) == int(cond[i] <= 0)
        lam = np.linalg.eigvalsh(S[i])[-1]
        nc = r_hat[i] @ np.linalg.solve(S[i], r_hat[i])
        assert bound[i] == pytest.approx(stats.ncx2.sf(d**2 / lam, 2, nc), rel=1e-8, abs=1e-300)
    assert (bound < 1e-6).any() and (bound > 0.5).any()  # both branches of the tail switch are exercised
