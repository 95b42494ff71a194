"""Choosing the estimator through the scenario (estimator.kind): the factory, the exact linear prediction
shared by every filter, and closed-loop missions with a non-default filter. The filters' updates
themselves are tested in test_filters.py."""

from __future__ import annotations

import numpy as np
import pytest

from momp_opt.config import ESTIMATOR_KINDS
from momp_opt.estimation import ExtendedKalmanFilter, Gaussian, make_estimator
from momp_opt.mission import initial_truth, prior_covariance, run_mission


def _belief(sc, scale):
    """Truth-centred belief with the prior's correlation structure scaled to ``scale`` m^2-ish."""
    rng = np.random.default_rng(3)
    P = prior_covariance(sc) * scale
    x = initial_truth(sc) + np.linalg.cholesky(P) @ rng.standard_normal(sc.state_dim)
    return Gaussian(x, P)


# rbpf draws its particles, so its prediction has the Kalman prediction's moments only in expectation
# (tests/test_rbpf.py::test_initialization_and_prediction_have_the_kalman_moments)
@pytest.mark.parametrize("kind", [k for k in ESTIMATOR_KINDS if k != "rbpf"])
def test_factory_and_linear_prediction(paper_sc, model, kind):
    est = make_estimator(paper_sc.with_estimator(kind=kind).estimator, model, paper_sc.measurement_variances)
    assert est.name == kind
    ekf = ExtendedKalmanFilter(model, paper_sc.measurement_variances)
    bel = _belief(paper_sc, 1.0)
    for a, th in [(0.0, 0.0), (3.0, 1.2)]:
        p1, p2 = est.predict(bel, a, th), ekf.predict(bel, a, th)
        np.testing.assert_allclose(p1.mean, p2.mean, rtol=1e-14, atol=1e-12)
        np.testing.assert_allclose(p1.cov, p2.cov, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", ["iekf", "ukf"])
def test_missions_run_with_other_estimators(short_sc, kind):
    sc = short_sc.replace(timeout=1.0).with_estimator(kind=kind)
    r1 = run_mission(sc, "adaptive", 2)
    r2 = run_mission(sc, "adaptive", 2)
    assert r1.status in ("timeout", "declared", "diverged")
    np.testing.assert_array_equal(r1.record.estimate, r2.record.estimate)
    # same truth and initial estimate as the EKF mission (common random numbers)
    ref = run_mission(short_sc.replace(timeout=1.0), "adaptive", 2)
    np.testing.assert_array_equal(r1.record.truth[0], ref.record.truth[0])
