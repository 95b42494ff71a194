"""The EKF's compiled time update and the stacked speed cap against the numpy formulas they replace (issue 34).

Both must give the numpy formulas' bits: the lockstep engine, the one-mission filter and every
stored result depend on them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from momp_opt import criteria
from momp_opt.config import load_scenario
from momp_opt.estimation.ekf import ekf_predict_stacked
from momp_opt.models import (
    SystemModel,
    process_noise_blocks_stacked,
    transition_cov_stacked,
    transition_mean_stacked,
)


def _numpy_predict(model, mean, cov, a, cos_t, sin_t):
    """Time update (13) as numpy computed it before the compiled kernel (the reference formula)."""
    T = model.T
    half = 0.5 * T * T
    ax, ay = a * cos_t, a * sin_t
    x = transition_mean_stacked(model, mean)
    x[:, 0] += half * ax
    x[:, 1] += half * ay
    x[:, 2] += T * ax
    x[:, 3] += T * ay
    P = transition_cov_stacked(model, cov) + model.Q_fixed
    qxx, qxy, qyy = process_noise_blocks_stacked(model, a, cos_t, sin_t)
    M = model.pv_kernel
    for bi, bj in ((0, 0), (0, 2), (2, 0), (2, 2)):
        m = M[bi // 2, bj // 2]
        P[:, bi, bj] += m * qxx
        P[:, bi, bj + 1] += m * qxy
        P[:, bi + 1, bj] += m * qxy
        P[:, bi + 1, bj + 1] += m * qyy
    return x, 0.5 * (P + np.swapaxes(P, -1, -2))


@pytest.mark.parametrize("config", ["configs/paper_sim.toml", "configs/paper_experiment.toml"])
def test_compiled_time_update_has_the_numpy_formulas_bits(config):
    model = SystemModel.from_scenario(load_scenario(config))
    rng = np.random.default_rng(5)
    B, n = 64, model.dim
    mean = rng.normal(0.0, 300.0, (B, n))
    A = rng.normal(size=(B, n, n)) * rng.uniform(0.01, 30.0, (B, 1, 1))
    cov = A @ np.swapaxes(A, 1, 2) + np.eye(n)
    a = rng.uniform(0.0, 3.0, B)
    a[:5] = 0.0  # the zero input too
    theta = rng.uniform(-math.pi, math.pi, B)
    cos_t = np.array([math.cos(t) for t in theta])
    sin_t = np.array([math.sin(t) for t in theta])
    x, P = ekf_predict_stacked(model, mean, cov, a, cos_t, sin_t)
    x_ref, P_ref = _numpy_predict(model, mean, cov, a, cos_t, sin_t)
    np.testing.assert_array_equal(x, x_ref)
    np.testing.assert_array_equal(P, P_ref)
    # a row's result does not depend on its batch
    x1, P1 = ekf_predict_stacked(model, mean[7:8], cov[7:8], a[7:8], cos_t[7:8], sin_t[7:8])
    np.testing.assert_array_equal(x1[0], x[7])
    np.testing.assert_array_equal(P1[0], P[7])


def test_stacked_speed_cap_is_the_one_belief_cap_row_by_row():
    """(41) of a stack equals (41) of each row, and the distance is IEEE sqrt(e_x^2 + e_y^2) in Python floats.

    (Not ``np.linalg.norm`` of one vector: that is a BLAS dot whose last bit depends on the CPU's kernel,
    FMA or not; on one machine here 154 of these 2,000 distances differed from it by an ulp, on another none.)"""
    rng = np.random.default_rng(2)
    r_hat = rng.normal(0.0, 400.0, (2000, 2))
    r_hat[:3] = [[0.0, 0.0], [1e-9, 0.0], [3.0, 4.0]]
    r_t = np.array([1.0, -2.0])
    stacked = criteria.speed_cap(r_hat, r_t, 3.0, 20.0)
    one = np.array([criteria.speed_cap(r, r_t, 3.0, 20.0) for r in r_hat])
    np.testing.assert_array_equal(stacked, one)
    norms = np.array([math.sqrt((x - r_t[0]) * (x - r_t[0]) + (y - r_t[1]) * (y - r_t[1])) for x, y in r_hat.tolist()])
    np.testing.assert_array_equal(criteria.distance_to(r_hat, r_t), norms)
    assert criteria.speed_cap(np.array([4.0, 1.0]), r_t, 3.0, 20.0) == pytest.approx(math.sqrt(math.sqrt(18.0) * 3.0))
    assert (stacked <= 20.0).all() and (stacked >= 0.0).any()
