"""The compiled truth step against the numpy formula it replaces (bit for bit; issue 34)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from momp_opt.config import load_scenario
from momp_opt.mission.step import next_anchor_state
from momp_opt.mission.truth import MissionNoise, TruthSimulator
from momp_opt.models import SOP_DIM, UAV_DIM, SystemModel, transition_mean_stacked


def _clock(x, s, L, e0, e1):
    x[:, s] += L[0, 0] * e0 + L[0, 1] * e1
    x[:, s + 1] += L[1, 0] * e0 + L[1, 1] * e1


def _numpy_step(sim, X, anchor, xi, a, cos_t, sin_t):
    """x(k+1) of (1)-(6), (10)-(11) as numpy computed it before the compiled kernel (the reference)."""
    T = sim.sc.T
    sq_a, sq_t = sim._sqrt_q
    L = sim._L_M
    A = ((cos_t * sq_a, -a * sin_t * sq_t), (sin_t * sq_a, a * cos_t * sq_t))
    AX = [[A[r][0] * xi[:, 2 * j] + A[r][1] * xi[:, 2 * j + 1] for j in range(2)] for r in range(2)]
    ax, ay = a * cos_t, a * sin_t
    half = 0.5 * T * T
    x = transition_mean_stacked(sim.model, X)
    x[:, 0] += half * ax
    x[:, 1] += half * ay
    x[:, 2] += T * ax
    x[:, 3] += T * ay
    for i in range(2):
        for r in range(2):
            x[:, 2 * i + r] += AX[r][0] * L[i, 0] + AX[r][1] * L[i, 1]
    _clock(x, 4, sim._L_clk_r, xi[:, 4], xi[:, 5])
    for j, Lj in enumerate(sim._L_clk_s):
        _clock(x, UAV_DIM + SOP_DIM * j + 2, Lj, xi[:, 8 + 2 * j], xi[:, 9 + 2 * j])
    an = next_anchor_state(anchor, T)
    _clock(an, 2, sim._L_clk_a, xi[:, 6], xi[:, 7])
    return x, an


@pytest.mark.parametrize("config", ["configs/paper_sim.toml", "configs/paper_experiment.toml"])
def test_compiled_truth_step_has_the_numpy_formulas_bits(config):
    sc = load_scenario(config)
    model = SystemModel.from_scenario(sc)
    sim = TruthSimulator(sc, model, MissionNoise.from_seed(0, sc))
    rng = np.random.default_rng(11)
    B, n = 50, model.dim
    X = rng.normal(0.0, 500.0, (B, n))
    anchor = rng.normal(0.0, 100.0, (B, 4))
    xi = rng.standard_normal((B, 6 + 2 * (sc.n_sops + 1)))
    a = rng.uniform(0.0, sc.a_max, B)
    a[:4] = 0.0
    theta = rng.uniform(-math.pi, math.pi, B)
    cos_t = np.array([math.cos(t) for t in theta])
    sin_t = np.array([math.sin(t) for t in theta])
    x, an = sim.step_stacked(X, anchor, xi, a, cos_t, sin_t)
    x_ref, an_ref = _numpy_step(sim, X, anchor, xi, a, cos_t, sin_t)
    np.testing.assert_array_equal(x, x_ref)
    np.testing.assert_array_equal(an, an_ref)
    assert not np.shares_memory(x, X) and not np.shares_memory(an, anchor)
    one = sim.step_stacked(X[3:4], anchor[3:4], xi[3:4], a[3:4], cos_t[3:4], sin_t[3:4])
    np.testing.assert_array_equal(one[0][0], x[3])
    np.testing.assert_array_equal(one[1][0], an[3])


def test_nees_is_the_lu_solves_quadratic_form_to_rounding():
    """nees_stacked (compiled Cholesky) against numpy's LU solve and scipy's Cholesky solve."""
    from scipy.linalg import cho_factor, cho_solve

    from momp_opt.mission.record import nees_stacked

    rng = np.random.default_rng(4)
    for k in (2, 18):
        A = rng.normal(size=(30, k, k)) * rng.uniform(0.01, 100.0, (30, 1, 1))
        P = A @ np.swapaxes(A, 1, 2) + 1e-3 * np.eye(k)
        e = rng.normal(0.0, 30.0, (30, k))
        got = nees_stacked(e, P)
        lu = (e[:, None, :] @ np.linalg.solve(P, e[:, :, None]))[:, 0, 0]
        np.testing.assert_allclose(got, lu, rtol=1e-9)
        assert [float(e[b] @ cho_solve(cho_factor(P[b]), e[b])) == pytest.approx(got[b], rel=1e-10)
                for b in range(30)] == [True] * 30
    bad = np.array([[[1.0, 2.0], [2.0, 1.0]]])  # indefinite: no Cholesky factor
    assert np.isnan(nees_stacked(np.ones((1, 2)), bad)).all()
