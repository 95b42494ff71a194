"""The certificate (42)/(47), the condition (48) and the certified radius d* for Gaussian-mixture beliefs.

``criteria.mixture_stopping_bound``, ``criteria.mixture_indicator_condition`` and
``criteria.certified_radius``: the one-component case against the paper's functions, the mixture
certificate against sampled probabilities, d* against an independent root of scipy.stats.ncx2.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import PAPER_SIM, spd_with_eigs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import optimize, stats

from momp_opt import criteria
from momp_opt.config import load_scenario
from momp_opt.strategies import Strategy

_PAPER = load_scenario(PAPER_SIM)
R_T = np.array([400.0, 200.0])


def _random_mixture(rng: np.random.Generator, C: int, spread: float = 30.0, scale: float = 100.0):
    """C components around the waypoint: weights (C,), means (C, 2), covariances (C, 2, 2)."""
    w = rng.dirichlet(np.full(C, rng.uniform(0.3, 3.0)))
    means = R_T + rng.normal(0.0, spread, (C, 2))
    covs = np.stack([spd_with_eigs(rng, rng.uniform(0.02, 1.0, 2) * scale) for _ in range(C)])
    return w, means, covs


def _sample_mixture(rng, w, means, covs, n):
    comp = rng.choice(len(w), size=n, p=w / w.sum())
    L = np.linalg.cholesky(covs)
    z = rng.standard_normal((n, 2))
    return means[comp] + np.einsum("nij,nj->ni", L[comp], z)


def _ncx2_root(Sigmas, r_hat, alpha, d_hi):
    """d with max over the given covariances of ncx2.sf(d^2/lambda_max; 2, e^T S^-1 e) = alpha (brentq)."""
    params = [(np.linalg.eigvalsh(S)[-1], float((r_hat - R_T) @ np.linalg.solve(S, r_hat - R_T))) for S in Sigmas]

    def f(d):
        return max(stats.ncx2.sf(d**2 / lam, 2, nc) for lam, nc in params) - alpha

    lo = 0.5 * math.sqrt(min(lam for lam, _ in params))  # ncx2.sf is only asked where d^2/lambda is not tiny
    return optimize.brentq(f, lo, d_hi, xtol=1e-14, rtol=1e-14)


# ------------------------------------------------------------------ one component: the paper's functions

CASES = [
    # (offset of r_hat from r_t, eigenvalues of Sigma, rotation seed, d)
    ((0.0, 0.0), (30.0, 30.0), 0, 25.0),
    ((5.0, -3.0), (40.0, 10.0), 1, 25.0),
    ((12.0, 9.0), (80.0, 5.0), 2, 25.0),
    ((30.0, 0.0), (10.0, 1.0), 6, 25.0),
    ((0.5, -0.2), (2.0, 0.5), 5, 3.0),
    ((1.0, 1.0), (1.0, 0.5), 7, 25.0),  # a tiny tail (the survival-function branch)
]


@pytest.mark.parametrize("offset,eigs,rot,d", CASES)
def test_one_component_is_the_papers_certificate_and_condition(offset, eigs, rot, d):
    S = spd_with_eigs(np.random.default_rng(rot), np.array(eigs))
    r_hat = R_T + np.array(offset)
    bound = criteria.mixture_stopping_bound(np.ones(1), r_hat[None], S[None], R_T, d)
    assert bound == criteria.stopping_bound(r_hat, S, R_T, d)  # bit for bit
    assert isinstance(bound, float)
    for alpha, kappa in ((0.05, 1.0), (0.01, 1.7)):
        s = criteria.mixture_indicator_condition(np.ones(1), S[None], d, alpha, kappa)
        assert s == criteria.indicator_condition(S, d, alpha, kappa)
        # the general formula (two identical halves) gives (48) to rounding
        s2 = criteria.mixture_indicator_condition(np.array([0.5, 0.5]), np.stack([S, S]), d, alpha, kappa)
        ref = criteria.indicator_condition(S, d, alpha, kappa)
        assert s2 == pytest.approx(ref, rel=1e-12, abs=1e-12 * d**2)


def test_stacks_of_one_component_match_the_stacked_papers_functions():
    rng = np.random.default_rng(3)
    S = np.stack([spd_with_eigs(rng, rng.uniform(0.5, 300.0, 2)) for _ in range(40)])
    r_hat = R_T + rng.normal(0.0, 30.0, (40, 2))
    for d in (5.0, 25.0, 80.0, 300.0):  # 300 m: bounds far below 1e-6, the survival-function branch
        got = criteria.mixture_stopping_bound(np.ones((40, 1)), r_hat[:, None], S[:, None], R_T, d)
        assert np.array_equal(got, criteria.stopping_bound(r_hat, S, R_T, d))
        one = [criteria.mixture_stopping_bound(np.ones(1), r_hat[i][None], S[i][None], R_T, d) for i in range(40)]
        assert np.allclose(got, one, rtol=1e-12, atol=0.0)
        assert np.array_equal(criteria.mixture_indicator_condition(np.ones((40, 1)), S[:, None], d, 0.05, 1.3),
                              criteria.indicator_condition(S, d, 0.05, 1.3))


def test_zero_weight_components_are_ignored_whatever_their_arrays():
    rng = np.random.default_rng(4)
    w, m, S = _random_mixture(rng, 3)
    wp = np.concatenate([w, [0.0, 0.0]])
    mp = np.concatenate([m, np.full((2, 2), np.nan)])
    Sp = np.concatenate([S, np.zeros((1, 2, 2)), np.full((1, 2, 2), np.nan)])  # singular and NaN padding
    assert criteria.mixture_stopping_bound(wp, mp, Sp, R_T, 25.0) == pytest.approx(
        criteria.mixture_stopping_bound(w, m, S, R_T, 25.0), rel=1e-15)
    assert criteria.mixture_indicator_condition(wp, Sp, 25.0, 0.05) == pytest.approx(
        criteria.mixture_indicator_condition(w, S, 25.0, 0.05), rel=1e-14)
    assert criteria.certified_radius(wp, mp, Sp, R_T, 0.05) == pytest.approx(
        criteria.certified_radius(w, m, S, R_T, 0.05), rel=1e-12)
    # unnormalised weights are normalised
    assert criteria.mixture_stopping_bound(3.0 * w, m, S, R_T, 25.0) == pytest.approx(
        criteria.mixture_stopping_bound(w, m, S, R_T, 25.0), rel=1e-14)


def test_bad_shapes_and_alpha_are_refused():
    S = np.eye(2)[None]
    with pytest.raises(ValueError, match="mixture components"):
        criteria.mixture_stopping_bound(np.ones(2), R_T[None], S, R_T, 25.0)
    with pytest.raises(ValueError, match="alpha"):
        criteria.certified_radius(np.ones(1), R_T[None], S, R_T, 0.0)
    assert math.isnan(criteria.certified_radius(np.ones(1), np.full((1, 2), np.nan), S, R_T, 0.05))


# ------------------------------------------------------------------ the mixture certificate is a certificate

def _check_mixture_certificate(seed: int, C: int, spread: float, scale: float, d: float, n: int) -> None:
    """1 - mixture_stopping_bound <= the sampled P(||r - r_t|| <= d), up to sampling error."""
    rng = np.random.default_rng(seed)
    w, m, S = _random_mixture(rng, C, spread, scale)
    bound = criteria.mixture_stopping_bound(w, m, S, R_T, d)
    assert 0.0 <= bound <= 1.0
    r = _sample_mixture(rng, w, m, S, n)
    p_in = float(np.mean(np.linalg.norm(r - R_T, axis=1) <= d))
    se = math.sqrt(max(p_in * (1.0 - p_in), 1.0 / n) / n)
    assert 1.0 - bound <= p_in + 4.5 * se, (1.0 - bound, p_in, se)
    # it is the weighted sum of the components' certificates (47)
    per = [criteria.stopping_bound(m[i], S[i], R_T, d) for i in range(C)]
    assert bound == pytest.approx(float(np.dot(w, per)), rel=1e-12, abs=1e-300)
    # and the necessary condition holds whenever the certificate does (here at alpha just above the
    # bound; eta_alpha = chi2.ppf(1 - alpha) itself carries ~1e-16 / alpha relative error, hence the floor)
    alpha = min(max(bound * (1 + 1e-6), 1e-8), 0.999)
    assert criteria.mixture_indicator_condition(w, S, d, alpha) <= 1e-9 * d**2


_MIXTURES = dict(seed=st.integers(0, 2**32 - 1), C=st.integers(1, 5), spread=st.floats(0.0, 60.0),
                 scale=st.floats(1.0, 800.0), d=st.floats(3.0, 80.0))


@settings(max_examples=60)
@given(**_MIXTURES)
def test_mixture_certificate_is_below_the_sampled_probability(seed, C, spread, scale, d):
    _check_mixture_certificate(seed, C, spread, scale, d, 20_000)


@pytest.mark.slow
@settings(max_examples=1000)
@given(**_MIXTURES)
def test_mixture_certificate_is_below_the_sampled_probability_broad(seed, C, spread, scale, d):
    _check_mixture_certificate(seed, C, spread, scale, d, 100_000)


@pytest.mark.parametrize("case", range(4))
def test_fixed_mixtures_against_a_large_sample(case):
    """Hand-made mixtures: two lobes straddling the waypoint, a far light lobe, a thin ellipse, many lobes."""
    rng = np.random.default_rng(100 + case)
    if case == 0:
        w, m, S = np.array([0.5, 0.5]), R_T + np.array([[-8.0, 0.0], [8.0, 0.0]]), np.stack([25.0 * np.eye(2)] * 2)
    elif case == 1:
        w, m = np.array([0.97, 0.03]), R_T + np.array([[2.0, 1.0], [150.0, -40.0]])
        S = np.stack([np.diag([20.0, 10.0]), np.diag([400.0, 400.0])])
    elif case == 2:
        w, m, S = np.array([1.0]), R_T + np.array([[0.0, 3.0]]), np.diag([300.0, 0.5])[None]
    else:
        w, m, S = _random_mixture(rng, 12, spread=10.0, scale=40.0)
    d = 25.0
    bound = criteria.mixture_stopping_bound(w, m, S, R_T, d)
    n = 400_000
    p_in = float(np.mean(np.linalg.norm(_sample_mixture(rng, w, m, S, n) - R_T, axis=1) <= d))
    se = math.sqrt(max(p_in * (1.0 - p_in), 1.0 / n) / n)
    assert 1.0 - bound <= p_in + 4.5 * se
    if case == 0:  # isotropic components: each F_i is exact, so the mixture certificate is too
        assert abs((1.0 - bound) - p_in) <= 4.5 * se


def test_mixture_can_certify_what_its_moment_matched_gaussian_cannot():
    """Two tight lobes either side of the waypoint: the moment-matched Gaussian is wide, the mixture is not."""
    from momp_opt.estimation.mixture import moment_match

    w = np.array([0.5, 0.5])
    m = R_T + np.array([[-10.0, 0.0], [10.0, 0.0]])
    S = np.stack([4.0 * np.eye(2)] * 2)
    mean, cov = moment_match(w, m, S)
    assert criteria.mixture_stopping_bound(w, m, S, R_T, 18.0) <= 0.05
    assert criteria.stopping_bound(mean, cov, R_T, 18.0) > 0.05
    assert criteria.certified_radius(w, m, S, R_T, 0.05) < criteria.certified_radius(
        np.ones(1), mean[None], cov[None], R_T, 0.05)


def test_indicator_of_a_padded_batch_row_has_the_bits_of_its_live_components_alone():
    """The lockstep engine's one call over padded slots gives each mission the one-mission bits."""
    rng = np.random.default_rng(11)
    B, width = 7, 9
    W = np.zeros((B, width))
    S = np.full((B, width, 2, 2), np.nan)  # garbage in the padding
    live = []
    for b in range(B):
        C = [1, 2, 3, 5, 9, 4, 1][b]
        slots = np.sort(rng.choice(width, size=C, replace=False))
        w, _, Sb = _random_mixture(rng, C, scale=float(rng.uniform(1.0, 600.0)))
        W[b, slots], S[b, slots] = w * rng.uniform(0.5, 2.0), Sb  # unnormalised weights
        live.append((W[b, slots].copy(), Sb))
    for d, alpha, kappa in ((25.0, 0.05, 1.0), (8.0, 0.01, 1.4), (0.0, 0.05, 1.0)):
        batch = criteria.mixture_indicator_condition(W, S, d, alpha, kappa)
        for b, (w, Sb) in enumerate(live):
            assert batch[b] == criteria.mixture_indicator_condition(w, Sb, d, alpha, kappa)
        # a row with one present slot is (48) of that component, as a one-component mixture
        assert batch[0] == criteria.indicator_condition(live[0][1][0], d, alpha, kappa)


# ------------------------------------------------------------------ the indicator condition

@settings(max_examples=200)
@given(seed=st.integers(0, 2**32 - 1), C=st.integers(1, 6), d=st.floats(1.0, 60.0), alpha=st.floats(0.001, 0.5),
       kappa=st.sampled_from([1.0, 1.3, 2.5]))
def test_mixture_indicator_condition_is_the_central_necessary_condition(seed, C, d, alpha, kappa):
    """s <= 0 iff sum_i w_i (1 - exp(-d^2/(2 kappa lambda_i))) >= 1 - alpha, and it holds whenever (42) does."""
    rng = np.random.default_rng(seed)
    w, m, S = _random_mixture(rng, C, scale=float(rng.uniform(1.0, 600.0)))
    s = criteria.mixture_indicator_condition(w, S, d, alpha, kappa)
    lam = np.linalg.eigvalsh(S)[:, -1]
    central = float(np.sum(w * (1.0 - np.exp(-(d**2) / (2.0 * kappa * lam)))))
    lam_eff = (s + d**2) / (criteria.eta_alpha(alpha) * kappa)
    assert lam.min() * (1 - 1e-9) <= lam_eff <= lam.max() * (1 + 1e-9)  # a mean of the lambda_i
    if abs(central - (1.0 - alpha)) > 1e-9:
        assert (s <= 0.0) == (central >= 1.0 - alpha)
    bound = criteria.mixture_stopping_bound(w, m, kappa * S, R_T, d)
    if bound <= alpha * (1 - 1e-9):
        assert s <= 0.0


def test_indicator_condition_d_to_zero_is_the_harmonic_limit():
    w = np.array([0.25, 0.75])
    S = np.stack([np.diag([10.0, 1.0]), np.diag([40.0, 5.0])])
    s0 = criteria.mixture_indicator_condition(w, S, 0.0, 0.05)
    assert s0 == pytest.approx(criteria.eta_alpha(0.05) / (0.25 / 10.0 + 0.75 / 40.0), rel=1e-12)
    assert criteria.mixture_indicator_condition(w, S, 1e-4, 0.05) == pytest.approx(s0, rel=1e-6)


# ------------------------------------------------------------------ the certified radius

@pytest.mark.parametrize("seed", range(30))
@pytest.mark.parametrize("kappa", [1.0, 1.6])
def test_certified_radius_of_one_gaussian_against_brentq_on_ncx2(seed, kappa):
    rng = np.random.default_rng(seed)
    S = spd_with_eigs(rng, rng.uniform(0.05, 1.0, 2) * rng.uniform(1.0, 2000.0))
    r_hat = R_T + rng.normal(0.0, rng.uniform(0.0, 60.0), 2)
    alpha = float(rng.choice([1e-6, 0.001, 0.05, 0.3, 0.8]))
    d_star = criteria.certified_radius(np.ones(1), r_hat[None], S[None], R_T, alpha, kappa)
    assert isinstance(d_star, float)
    Sigmas = [S] if kappa == 1.0 else [S, kappa * S]
    d_hi = 2.0 * math.sqrt(kappa * np.linalg.eigvalsh(S)[-1]) * (
        math.sqrt(float((r_hat - R_T) @ np.linalg.solve(S, r_hat - R_T))) + math.sqrt(-2 * math.log(alpha)) + 1)
    # 1 - chndtr just above the 1e-6 switch to the survival function carries ~1e-10 relative error
    assert d_star == pytest.approx(_ncx2_root(Sigmas, r_hat, alpha, d_hi), rel=1e-12 if alpha >= 1e-4 else 1e-10)


def test_anisotropic_belief_needs_the_noncentrality_bracket():
    """Offset along a thin axis: ||e|| + sqrt(eta lambda_max) is no upper bound of d* for (42); the bracket is."""
    S = np.diag([1.0, 1e-4])
    r_hat = R_T + np.array([0.0, 1.0])
    alpha = 0.05
    naive_upper = 1.0 + math.sqrt(criteria.eta_alpha(alpha) * 1.0)
    d_star = criteria.certified_radius(np.ones(1), r_hat[None], S[None], R_T, alpha)
    assert d_star > 10 * naive_upper
    assert d_star == pytest.approx(_ncx2_root([S], r_hat, alpha, 1e3), rel=1e-12)
    assert d_star <= math.sqrt(1.0) * (100.0 + math.sqrt(criteria.eta_alpha(alpha)))  # the documented bracket


def _check_radius(seed: int, C: int, spread: float, scale: float, alpha: float, kappa: float) -> None:
    """At d* the certificate holds with equality; just below it fails; the certificate at d <=> d* <= d."""
    rng = np.random.default_rng(seed)
    w, m, S = _random_mixture(rng, C, spread, scale)

    def bound(d):
        b = criteria.mixture_stopping_bound(w, m, S, R_T, d)
        return max(b, criteria.mixture_stopping_bound(w, m, kappa * S, R_T, d)) if kappa != 1.0 else b

    d_star = criteria.certified_radius(w, m, S, R_T, alpha, kappa)
    assert math.isfinite(d_star) and d_star > 0.0
    assert bound(d_star) == pytest.approx(alpha, rel=1e-9)
    assert bound(d_star * (1 - 1e-7)) > alpha
    assert bound(d_star * (1 + 1e-7)) <= alpha


_RADIUS_CASES = dict(seed=st.integers(0, 2**32 - 1), C=st.integers(1, 8), spread=st.floats(0.0, 80.0),
                     scale=st.floats(0.5, 1500.0), alpha=st.floats(1e-4, 0.6), kappa=st.sampled_from([1.0, 1.25, 3.0]))


@settings(max_examples=80, suppress_health_check=[HealthCheck.too_slow])
@given(**_RADIUS_CASES)
def test_certified_radius_is_where_the_certificate_starts_to_hold(seed, C, spread, scale, alpha, kappa):
    _check_radius(seed, C, spread, scale, alpha, kappa)


@pytest.mark.slow
@settings(max_examples=1500, suppress_health_check=[HealthCheck.too_slow])
@given(**_RADIUS_CASES)
def test_certified_radius_is_where_the_certificate_starts_to_hold_broad(seed, C, spread, scale, alpha, kappa):
    _check_radius(seed, C, spread, scale, alpha, kappa)


@pytest.mark.parametrize("C", [1, 3, 250])
def test_certified_radius_is_monotone_in_alpha(C):
    rng = np.random.default_rng(C)
    w, m, S = _random_mixture(rng, C, spread=15.0, scale=60.0)
    alphas = [1e-5, 1e-3, 0.01, 0.05, 0.1, 0.3, 0.6]
    radii = [criteria.certified_radius(w, m, S, R_T, a) for a in alphas]
    assert all(a > b for a, b in zip(radii, radii[1:], strict=False))
    # and the kappa-inflated test never certifies a smaller radius
    assert criteria.certified_radius(w, m, S, R_T, 0.05, 2.0) >= radii[3]


@pytest.mark.parametrize("seed", range(6))
def test_splitting_a_component_into_identical_copies_changes_nothing(seed):
    rng = np.random.default_rng(seed)
    w, m, S = _random_mixture(rng, 3)
    split = rng.dirichlet(np.ones(4))
    w2 = np.concatenate([w[:2], w[2] * split])
    m2 = np.concatenate([m[:2], np.repeat(m[2:], 4, axis=0)])
    S2 = np.concatenate([S[:2], np.repeat(S[2:], 4, axis=0)])
    for kappa in (1.0, 1.5):
        assert criteria.certified_radius(w2, m2, S2, R_T, 0.05, kappa) == pytest.approx(
            criteria.certified_radius(w, m, S, R_T, 0.05, kappa), rel=1e-12)
    assert criteria.mixture_stopping_bound(w2, m2, S2, R_T, 25.0) == pytest.approx(
        criteria.mixture_stopping_bound(w, m, S, R_T, 25.0), rel=1e-13)
    assert criteria.mixture_indicator_condition(w2, S2, 25.0, 0.05) == pytest.approx(
        criteria.mixture_indicator_condition(w, S, 25.0, 0.05), rel=1e-12, abs=1e-12 * 25.0**2)
    # one Gaussian split in two equals the one-Gaussian (float) path
    one = criteria.certified_radius(np.ones(1), m[:1], S[:1], R_T, 0.05)
    halves = criteria.certified_radius(np.array([0.3, 0.7]), np.repeat(m[:1], 2, 0), np.repeat(S[:1], 2, 0), R_T, 0.05)
    assert halves == pytest.approx(one, rel=1e-12)


def test_stacked_radii_equal_one_by_one():
    rng = np.random.default_rng(11)
    mixtures = [_random_mixture(rng, 4) for _ in range(6)]
    w = np.stack([x[0] for x in mixtures]).reshape(2, 3, 4)
    m = np.stack([x[1] for x in mixtures]).reshape(2, 3, 4, 2)
    S = np.stack([x[2] for x in mixtures]).reshape(2, 3, 4, 2, 2)
    got = criteria.certified_radius(w, m, S, R_T, 0.05, 1.2)
    assert got.shape == (2, 3)
    one = [criteria.certified_radius(*x, R_T, 0.05, 1.2) for x in mixtures]
    assert np.allclose(got.ravel(), one, rtol=1e-12, atol=0.0)
    # one-component stacks run the array iteration, a single one the float iteration: the same numbers
    g = np.stack([spd_with_eigs(rng, rng.uniform(1.0, 200.0, 2)) for _ in range(8)])
    r = R_T + rng.normal(0.0, 20.0, (8, 2))
    stacked = criteria.certified_radius(np.ones((8, 1)), r[:, None], g[:, None], R_T, 0.05)
    single = [criteria.certified_radius(np.ones(1), r[i][None], g[i][None], R_T, 0.05) for i in range(8)]
    assert np.allclose(stacked, single, rtol=1e-13, atol=0.0)


@settings(max_examples=150)
@given(eigs=st.tuples(st.floats(0.05, 2000.0), st.floats(0.05, 2000.0)), angle=st.floats(-np.pi, np.pi),
       offset=st.tuples(st.floats(-60.0, 60.0), st.floats(-60.0, 60.0)), kappa=st.sampled_from([1.0, 1.4]))
def test_strategy_declares_iff_the_certified_radius_is_within_d(eigs, angle, offset, kappa):
    """Strategy.stop (MOMP) fires at a Gaussian belief iff d*(k) <= d (ties within 1e-9 d excepted)."""
    c, s = np.cos(angle), np.sin(angle)
    U = np.array([[c, -s], [s, c]])
    S = (U * np.array(eigs)) @ U.T
    r_hat = R_T + np.array(offset)
    sc = _PAPER.replace(waypoint=R_T).with_planner(stop_inflation=kappa)
    strat = Strategy.from_name("momp", sc)
    d_star = criteria.certified_radius(np.ones(1), r_hat[None], S[None], R_T, sc.alpha, kappa)
    if abs(d_star - sc.d) > 1e-9 * sc.d:
        assert strat.stop(r_hat, S, strat.indicator_value(S)).done == (d_star <= sc.d)
