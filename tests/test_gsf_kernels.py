"""The Gaussian-sum filter's compiled kernels against the numpy formulas they replace (issue 11, speed).

The time update and the moment matching must give the numpy kernels' bits (so the lockstep engine,
the one-mission filter and every stored result agree); the Joseph update agrees with the numpy
reference to rounding, and flags exactly the slots numpy's Cholesky would reject.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from momp_opt.config import load_scenario
from momp_opt.estimation._gsf_kernels import joseph_update_rows, moment_match_slots
from momp_opt.estimation.ekf import ekf_predict_stacked, linearize_pseudoranges_stacked
from momp_opt.estimation.gsf import gsf_predict_stacked, gsf_update_stacked, joseph_update_stacked
from momp_opt.estimation.mixture import moment_match
from momp_opt.models import SystemModel


@pytest.fixture(scope="module")
def model():
    return SystemModel.from_scenario(load_scenario("configs/paper_sim.toml"))


def _slots(model, rng, B=4, C=6, dead=0.3):
    n = model.F.shape[0]
    M = rng.normal(size=(B, C, n)) * 50.0
    A = rng.normal(size=(B, C, n, n))
    P = A @ np.swapaxes(A, -1, -2) + 3.0 * np.eye(n)
    alive = rng.random((B, C)) > dead
    alive[:, 0] = True
    return M, P, alive


def test_time_update_gives_the_ekf_kernels_bits_and_leaves_dead_slots_alone(model):
    rng = np.random.default_rng(3)
    M, P, alive = _slots(model, rng)
    B, C, n = M.shape
    a = rng.random(B) * 3.0
    theta = rng.random(B) * 2 * math.pi
    cos_t = np.array([math.cos(t) for t in theta])
    sin_t = np.array([math.sin(t) for t in theta])
    M2, P2 = gsf_predict_stacked(model, M, P, alive, a, cos_t, sin_t)
    rows = np.flatnonzero(alive.reshape(-1))
    owner = rows // C
    m_ref, P_ref = ekf_predict_stacked(model, M.reshape(-1, n)[rows], P.reshape(-1, n, n)[rows],
                                       a[owner], cos_t[owner], sin_t[owner])
    np.testing.assert_array_equal(M2.reshape(-1, n)[rows], m_ref)
    np.testing.assert_array_equal(P2.reshape(-1, n, n)[rows], P_ref)
    np.testing.assert_array_equal(M2[~alive], M[~alive])
    np.testing.assert_array_equal(P2[~alive], P[~alive])
    # Into given buffers: the same bits at the live slots, and the dead slots are not touched.
    out = (np.full_like(M, np.nan), np.full_like(P, np.nan))
    M3, P3 = gsf_predict_stacked(model, M, P, alive, a, cos_t, sin_t, out=out)
    assert M3 is out[0] and P3 is out[1]
    np.testing.assert_array_equal(P3[alive], P2[alive])
    np.testing.assert_array_equal(M3[alive], M2[alive])
    assert np.isnan(P3[~alive]).all() and np.isnan(M3[~alive]).all()


def test_output_buffers_must_be_separate_arrays_of_the_slots_shape(model):
    rng = np.random.default_rng(8)
    M, P, alive = _slots(model, rng, B=2, C=3)
    inputs = (np.ones(2), np.ones(2), np.zeros(2))
    with pytest.raises(ValueError, match="output buffer"):
        gsf_predict_stacked(model, M, P, alive, *inputs, out=(np.empty_like(M), P))  # overlaps the input
    with pytest.raises(ValueError, match="output buffer"):
        gsf_predict_stacked(model, M, P, alive, *inputs, out=(np.empty_like(M), np.empty_like(P)[:, :2]))


def _moments_by_loops(W, M, P):
    """The moment matching written out one component at a time (the order moment_match promises)."""
    B, C, n = M.shape
    mean, cov = np.empty((B, n)), np.empty((B, n, n))
    for b in range(B):
        nz = np.flatnonzero(W[b] != 0.0)
        if nz.size == 1 and W[b].max() == 1.0:
            mean[b] = M[b, nz[0]]
            cov[b] = 0.5 * (P[b, nz[0]] + P[b, nz[0]].T)
            continue
        m = W[b, 0] * M[b, 0]
        for c in range(1, C):
            m = m + W[b, c] * M[b, c]
        acc = None
        for c in range(C):
            e = M[b, c] - m
            term = W[b, c] * (P[b, c] + np.outer(e, e))
            acc = term if acc is None else acc + term
        mean[b], cov[b] = m, 0.5 * (acc + acc.T)
    return mean, cov


def test_moment_matching_sums_one_component_after_another_bit_for_bit(model):
    rng = np.random.default_rng(4)
    M, P, alive = _slots(model, rng, B=5, C=7)
    W = np.where(alive, rng.random(alive.shape), 0.0)
    W /= W.sum(axis=1, keepdims=True)
    W[1] = 0.0
    W[1, 2] = 1.0  # one component of weight exactly 1: that component itself
    mean, cov = moment_match(W, M, P)
    ref_mean, ref_cov = _moments_by_loops(W, M, P)
    np.testing.assert_array_equal(mean, ref_mean)
    np.testing.assert_array_equal(cov, ref_cov)
    np.testing.assert_array_equal(mean[1], M[1, 2])
    # Trailing zero-weight padding slots change no bit (batch invariance).
    pad = lambda x: np.concatenate([x, np.zeros((x.shape[0], 3, *x.shape[2:]))], axis=1)  # noqa: E731
    mean_p, cov_p = moment_match_slots(pad(W), pad(M), pad(P))
    np.testing.assert_array_equal(mean_p, mean)
    np.testing.assert_array_equal(cov_p, cov)
    # A zero-weight slot is never read: NaN garbage there changes no bit either.
    garbage = lambda x: np.where((W == 0.0).reshape(W.shape + (1,) * (x.ndim - 2)), np.nan, x)  # noqa: E731
    mean_g, cov_g = moment_match(W, garbage(M), garbage(P))
    np.testing.assert_array_equal(mean_g, mean)
    np.testing.assert_array_equal(cov_g, cov)


def _rows_update(M, P, alive, nu, H, R_diag, fill=0.0):
    """joseph_update_rows on the live slots of (B, C) slots, outputs pre-filled with ``fill``."""
    rows = np.flatnonzero(alive.reshape(-1))
    M2, P2 = np.full_like(M, fill), np.full_like(P, fill)
    nis, logdet, failed = joseph_update_rows(M, P, rows, nu[rows], H[rows], R_diag, M2, P2)
    return rows, M2, P2, nis, logdet, failed


def test_joseph_update_agrees_with_the_numpy_reference_and_each_slot_is_on_its_own(model):
    rng = np.random.default_rng(5)
    M, P, alive = _slots(model, rng, B=3, C=8)
    B, C, n = M.shape
    anchor = rng.normal(size=(B * C, 4)) * 100.0
    h, H = linearize_pseudoranges_stacked(model, M.reshape(-1, n) + 300.0, anchor)
    nu = rng.normal(size=h.shape) * 5.0
    R_diag = np.full(h.shape[1], 25.0)
    rows, M2, P2, nis, logdet, failed = _rows_update(M, P, alive, nu, H, R_diag, fill=np.nan)
    assert not failed.any()
    m_ref, P_ref, nis_ref, ld_ref = joseph_update_stacked(M.reshape(-1, n)[rows], P.reshape(-1, n, n)[rows],
                                                          nu[rows], H[rows], R_diag)
    np.testing.assert_allclose(M2.reshape(-1, n)[rows], m_ref, rtol=0, atol=1e-12 * np.abs(m_ref).max())
    np.testing.assert_allclose(P2.reshape(-1, n, n)[rows], P_ref, rtol=0, atol=1e-12 * np.abs(P_ref).max())
    np.testing.assert_allclose(nis, nis_ref, rtol=1e-11)
    np.testing.assert_allclose(logdet, ld_ref, rtol=1e-12)
    assert np.array_equal(P2[alive], np.swapaxes(P2[alive], -1, -2))  # exactly symmetric
    assert np.isnan(M2[~alive]).all() and np.isnan(P2[~alive]).all()  # slots not listed are not touched
    # One slot alone gives the bits it gets in the batch.
    b, c = np.argwhere(alive)[-1]
    M1, P1 = np.empty((1, 1, n)), np.empty((1, 1, n, n))
    joseph_update_rows(M[b : b + 1, c : c + 1], P[b : b + 1, c : c + 1], np.zeros(1, dtype=np.int64),
                       nu[b * C + c][None], H[b * C + c][None], R_diag, M1, P1)
    np.testing.assert_array_equal(P1[0, 0], P2[b, c])


def test_joseph_update_fails_exactly_the_slots_numpy_rejects(model):
    rng = np.random.default_rng(6)
    M, P, alive = _slots(model, rng, B=2, C=3, dead=0.0)
    n = M.shape[2]
    anchor = rng.normal(size=(6, 4)) * 100.0
    h, H = linearize_pseudoranges_stacked(model, M.reshape(-1, n) + 300.0, anchor)
    nu = rng.normal(size=h.shape)
    R_diag = np.full(h.shape[1], 25.0)
    P = P.copy()
    P[0, 1] = -1e6 * np.eye(n)  # S not positive definite
    P[1, 2, 3, 3] = np.nan  # a NaN covariance
    with pytest.raises(np.linalg.LinAlgError):
        joseph_update_stacked(M[0, 1:2], P[0, 1:2], nu[1:2], H[1:2], R_diag)
    _, _, P2, _, _, failed = _rows_update(M, P, alive, nu, H, R_diag, fill=np.nan)
    assert failed.tolist() == [False, True, False, False, False, True]
    failed = failed.reshape(2, 3)
    assert not P2[failed].any()
    assert np.isfinite(P2[~failed]).all()


def test_the_mixture_update_drops_a_failed_component_and_keeps_its_mission(model):
    """gsf_update_stacked on the kernel: a component whose S is not positive definite is pruned, the
    mission goes on with the others, and a mission left with none comes back all dead."""
    rng = np.random.default_rng(7)
    M, P, alive = _slots(model, rng, B=2, C=3, dead=0.0)
    P = P.copy()
    P[0, 1] = -1e6 * np.eye(P.shape[-1])
    P[1] = -1e6 * np.eye(P.shape[-1])
    W = np.full((2, 3), 1 / 3)
    z = rng.normal(size=(2, model.n_sops + 1)) + 400.0
    anchor = rng.normal(size=(2, 4)) * 100.0
    R = np.diag(np.full(model.n_sops + 1, 25.0))
    W2, _, _, A2, nis = gsf_update_stacked(model, R, W, M, P, alive, z, anchor, 1e-12)
    assert not A2[0, 1] and A2[1].sum() == 0
    assert W2[0].sum() == pytest.approx(1.0) and W2[0, 1] == 0.0
    assert np.isfinite(nis[0]) and np.isnan(nis[1])


def test_the_mixture_update_into_buffers_gives_the_same_mixture_and_leaves_other_slots_alone(model):
    """With ``out`` (the lockstep engine's spare buffers) the weights, the live posteriors and the NIS
    have the bits of the allocating call; slots dead before or pruned now keep what the buffers held."""
    rng = np.random.default_rng(9)
    M, P, alive = _slots(model, rng, B=3, C=5)
    n = M.shape[2]
    M = M + 300.0
    W = np.where(alive, rng.random(alive.shape), 0.0)
    W /= W.sum(axis=1, keepdims=True)
    z = rng.normal(size=(3, model.n_sops + 1)) * 20.0 + 500.0
    anchor = rng.normal(size=(3, 4)) * 100.0
    R = np.diag(np.full(model.n_sops + 1, 400.0))
    ref = gsf_update_stacked(model, R, W, M, P, alive, z, anchor, 0.2)
    out = (np.full_like(M, np.nan), np.full_like(P, np.nan))
    got = gsf_update_stacked(model, R, W, M, P, alive, z, anchor, 0.2, out=out)
    assert got[1] is out[0] and got[2] is out[1]
    live = ref[3]
    assert (alive & ~live).any()  # some component was pruned by the 0.2 floor
    np.testing.assert_array_equal(got[0], ref[0])
    np.testing.assert_array_equal(got[3], live)
    np.testing.assert_array_equal(got[4], ref[4])
    np.testing.assert_array_equal(got[1][live], ref[1][live])
    np.testing.assert_array_equal(got[2][live], ref[2][live])
    assert not ref[2][~live].any()  # allocated: dead and pruned slots hold zeros
    assert np.isnan(got[2][~alive]).all() and np.isnan(got[1][~alive]).all()
    assert np.isfinite(got[2][alive & ~live]).all() and got[2].shape == (3, 5, n, n)
