"""Consistency diagnostics and the estimators' NEES on the paper's models."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from momp_opt.config import load_scenario
from momp_opt.estimation import make_estimator
from momp_opt.estimation.consistency import average_nees_band, in_band_fraction, nees
from momp_opt.mission import MissionNoise, TruthSimulator, initial_belief
from momp_opt.models import POS, SystemModel


def test_nees_matches_explicit_quadratic_form():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((5, 3, 3))
    P = A @ np.swapaxes(A, 1, 2) + np.eye(3)
    e = rng.standard_normal((5, 3))
    expected = [e[i] @ np.linalg.inv(P[i]) @ e[i] for i in range(5)]
    np.testing.assert_allclose(nees(e, P), expected, rtol=1e-12)


def test_average_band_covers_consistent_average_at_its_confidence():
    # For a consistent filter the N-run average of chi2(dof) NEES falls in the band 95 % of the time.
    rng = np.random.default_rng(1)
    n_runs, dof, trials = 20, 2, 20000
    avg = rng.chisquare(dof, size=(trials, n_runs)).mean(axis=1)
    lo, hi = average_nees_band(n_runs, dof)
    coverage = np.mean((avg >= lo) & (avg <= hi))
    assert abs(coverage - 0.95) < 4 * math.sqrt(0.95 * 0.05 / trials)
    assert lo == pytest.approx(stats.chi2.ppf(0.025, n_runs * dof) / n_runs)


def test_in_band_fraction_detects_overconfidence_and_ignores_ended_runs():
    rng = np.random.default_rng(2)
    consistent = rng.chisquare(2, size=(50, 400))
    overconfident = 3.0 * rng.chisquare(2, size=(50, 400))
    consistent[:25, 200:] = np.nan  # half the missions ended: the band widens, coverage stays
    assert in_band_fraction(consistent, 2) > 0.85
    assert in_band_fraction(overconfident, 2) < 0.05


def _mean_position_nees(kind: str, seeds: range, steps: int) -> float:
    """Mean position NEES over seeds and time of a filter flying a fixed open-loop circle."""
    sc = load_scenario("configs/paper_sim.toml")
    model = SystemModel.from_scenario(sc)
    values = []
    for seed in seeds:
        noise = MissionNoise.from_seed(seed, sc)
        truth = TruthSimulator(sc, model, noise)
        est = make_estimator(sc.estimator.__class__(kind=kind), model, sc.measurement_variances)
        bel, _ = est.update(initial_belief(sc, noise), truth.measure(), truth.anchor)
        for k in range(steps):
            a, theta = 2.0, 0.05 * k  # the same inputs for every filter: a slow turn
            truth.step(a, theta)
            bel = est.predict(bel, a, theta)
            bel, _ = est.update(bel, truth.measure(), truth.anchor)
            e = truth.x[POS] - bel.mean[POS]
            values.append(e @ np.linalg.solve(bel.cov[POS, POS], e))
    return float(np.mean(values))


def test_sigma_point_filters_are_more_consistent_than_the_ekf():
    """Over 50 seeds of the paper's models, the UKF's and CKF's mean position NEES is closer to 2.

    The iterated EKF is deliberately absent: measured on these models it is *less* consistent than
    the EKF (see docs/results/estimator_consistency.md).
    """
    seeds = range(50)
    ekf = _mean_position_nees("ekf", seeds, 60)
    for kind in ("ukf", "ckf"):
        sigma = _mean_position_nees(kind, seeds, 60)
        assert abs(sigma - 2.0) < abs(ekf - 2.0), (kind, sigma, ekf)
