"""Adaptive splitting in the Gaussian-sum filter (issue 26, item 2) and the live-component record.

``estimator.gsf.adaptive_split`` splits a component during the mission where a pseudorange (14)
bends across it by more than ``split_threshold`` noise standard deviations, across that range's
line of sight, moments preserved; while the mixture has one component the update is the EKF's own
kernel. Every mission records its live component count after each update (``components_mean``,
``components_max`` in runs.csv and the store).
"""

from __future__ import annotations

import csv
import math
import sqlite3
import subprocess
import sys

import numpy as np
import pytest
from conftest import same_bits
from hypothesis import given
from hypothesis import strategies as st

from momp_opt.cli import main
from momp_opt.config import ConfigError, load_scenario, load_scenario_with
from momp_opt.estimation import make_estimator
from momp_opt.estimation.gsf import (
    GaussianSumFilter,
    adaptive_split,
    component_nonlinearity,
    cross_track_directions,
    range_nonlinearity_stacked,
    runnalls_reduce,
    runnalls_reduce_grouped,
    split_along,
    split_along_each,
)
from momp_opt.estimation.mixture import GaussianMixture
from momp_opt.mission.lockstep import supports
from momp_opt.mission.loop import run_mission
from momp_opt.mission.truth import MissionNoise, TruthSimulator, initial_belief
from momp_opt.models import SystemModel

PAPER = "configs/paper_sim.toml"
#: One starting component, adaptive splitting on.
ADAPTIVE = ['estimator.kind="gsf"', "estimator.gsf.sop_split=1", "estimator.gsf.uav_split=1",
            "estimator.gsf.adaptive_split=true"]
#: Timing fields (the only ones not compared), as tests/test_determinism.py's.
TIMING = {"wall_time", "finished_at", "replan_median_ms"}


@pytest.fixture(scope="module")
def paper():
    return load_scenario(PAPER)


def _mixture_moments(w, m, P):
    """The mixture's mean and covariance in closed form: sum w m, sum w (P + (m - mean)(m - mean)^T)."""
    mean = (w[:, None] * m).sum(axis=0)
    e = m - mean
    return mean, (w[:, None, None] * (P + e[:, :, None] * e[:, None, :])).sum(axis=0)


def _prior_mixture(paper, seed=5):
    """The paper scenario's prior as a one-component mixture, with the truth that drew it."""
    model = SystemModel.from_scenario(paper)
    noise = MissionNoise.from_seed(seed, paper)
    prior = initial_belief(paper, noise)
    return model, TruthSimulator(paper, model, noise), GaussianMixture(np.ones(1), prior.mean[None], prior.cov[None])


@pytest.mark.parametrize("strategy,seed", [("adaptive", 3), ("naive", 7)])
def test_adaptive_gsf_that_never_splits_is_the_ekf_bit_for_bit(strategy, seed):
    """One starting component and split_threshold = inf: every MissionResult field (and every field of
    the per-step record) is the paper's EKF's, bit for bit, the live count 1 throughout."""
    ekf = load_scenario_with(PAPER, ['estimator.kind="ekf"'])
    ada = load_scenario_with(PAPER, [*ADAPTIVE, "estimator.gsf.split_threshold=inf"])
    a, b = run_mission(ekf, strategy, seed), run_mission(ada, strategy, seed)
    assert a.status == "declared" and a.steps > 100  # a real mission, not a first-step stop
    fields = [f for f in a.__dataclass_fields__ if f not in TIMING and f != "record"]
    assert not [f for f in fields if not same_bits(getattr(a, f), getattr(b, f))]
    assert not [f for f in a.record.__dataclass_fields__ if not same_bits(getattr(a.record, f), getattr(b.record, f))]
    assert np.all(b.components == 1.0) and b.components.size == b.steps + 1


def test_split_along_each_is_split_along_for_one_direction():
    rng = np.random.default_rng(1)
    n = 6
    A = rng.standard_normal((3, n, n))
    P = A @ np.swapaxes(A, 1, 2) + n * np.eye(n)
    m, w, v = rng.standard_normal((3, n)), np.array([0.2, 0.3, 0.5]), rng.standard_normal(n)
    for got, ref in zip(split_along_each(w, m, P, np.tile(v, (3, 1)), 5, 0.6716), split_along(w, m, P, v, 5, 0.6716),
                        strict=True):
        np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-13)


@given(seed=st.integers(0, 2**32 - 1), M=st.sampled_from([3, 5, 7, 9]), spread=st.floats(0.2, 0.95))
def test_a_split_preserves_the_mixtures_mean_and_covariance(seed, M, spread):
    """Each component along its own direction: the children's mixture has the parents' mean and
    covariance (closed form), and each child's variance along its direction is spread^2 of its parent's."""
    rng = np.random.default_rng(seed)
    C, n = 3, 5
    A = rng.standard_normal((C, n, n))
    P = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(n)
    m = 10.0 * rng.standard_normal((C, n))
    w = rng.dirichlet(np.ones(C))
    V = rng.standard_normal((C, n))
    cw, cm, cP = split_along_each(w, m, P, V, M, spread)
    mean0, cov0 = _mixture_moments(w, m, P)
    mean1, cov1 = _mixture_moments(cw, cm, cP)
    scale = np.abs(cov0).max()
    np.testing.assert_allclose(mean1, mean0, atol=1e-11 * (1.0 + np.abs(mean0).max()))
    np.testing.assert_allclose(cov1, cov0, atol=1e-11 * scale)
    assert cw.sum() == pytest.approx(1.0, abs=1e-14)
    for c in range(C):
        for k in range(M):
            child = cP[c * M + k]
            assert V[c] @ child @ V[c] == pytest.approx(spread**2 * (V[c] @ P[c] @ V[c]), rel=1e-9)
            np.linalg.cholesky(child)


def test_the_adaptive_split_of_the_prior_preserves_it_and_narrows_the_bending_range(paper):
    """On the paper's prior (70 m UAV, 32 m SOPs, eta of 0.3-0.6 sigma) every component ends at most
    max_depth splits deep, the mixture keeps the prior's mean and covariance, and a first split
    narrows the split range's eta (by exactly spread^2 for the child at the parent's mean)."""
    model, truth, prior = _prior_mixture(paper)
    R_diag = np.asarray(paper.measurement_variances, dtype=float)
    eta0 = range_nonlinearity_stacked(model, R_diag, prior.means, prior.covs, truth.anchor[None])[0]
    assert eta0.max() > 0.2
    j = int(np.argmax(eta0))
    one, splits = adaptive_split(model, R_diag, prior, truth.anchor, eta0.max() * 0.99, 3, 0.6716, 1, 1000)
    assert splits == 1 and one.n_components == 3 and list(one.depths) == [1, 1, 1]
    eta1 = range_nonlinearity_stacked(model, R_diag, one.means, one.covs, np.tile(truth.anchor, (3, 1)))
    # the middle child keeps the parent's mean: exactly spread^2; the outer ones' lines of sight turn
    # (their means moved across it), so they see some of the along-track spread, but still less
    assert eta1[1, j] == pytest.approx(0.6716**2 * eta0[j], rel=1e-12)
    assert np.all(eta1[:, j] < 0.7 * eta0[j])
    many, splits = adaptive_split(model, R_diag, prior, truth.anchor, 0.1, 3, 0.6716, 4, 200)
    assert 1 < many.n_components <= 200 and many.depths.max() <= 4
    mean, cov = _mixture_moments(many.weights, many.means, many.covs)
    np.testing.assert_allclose(mean, prior.means[0], atol=1e-8 * np.abs(prior.means[0]).max())
    np.testing.assert_allclose(cov, prior.covs[0], atol=1e-9 * np.abs(prior.covs[0]).max())


def test_cross_track_direction_measures_the_variance_eta_is_made_of(paper):
    """v^T P v of :func:`cross_track_directions` is v_perp of every range's eta (eta 2 rho sigma)."""
    model, truth, prior = _prior_mixture(paper, seed=9)
    R_diag = np.asarray(paper.measurement_variances, dtype=float)
    eta = range_nonlinearity_stacked(model, R_diag, prior.means, prior.covs, truth.anchor[None])[0]
    from momp_opt.models import sop_positions_stacked

    sx, sy, _ = sop_positions_stacked(prior.means, truth.anchor[None], model.n_sops)
    rho = np.hypot(prior.means[0, 0] - sx[0], prior.means[0, 1] - sy[0])
    for j in range(model.n_sops + 1):
        v = cross_track_directions(model, prior.means, truth.anchor, np.array([j]))[0]
        assert np.linalg.norm(v[:2]) == pytest.approx(1.0, rel=1e-14)
        assert v @ prior.covs[0] @ v == pytest.approx(eta[j] * 2.0 * rho[j] * math.sqrt(R_diag[j]), rel=1e-12)


def test_component_nonlinearity_is_the_range_nonlinearity(paper):
    """The block form the adaptive split uses equals range_nonlinearity_stacked's dense form to rounding,
    on split components of the paper's prior (UAV-SOP cross-covariances included)."""
    model, truth, prior = _prior_mixture(paper, seed=12)
    R_diag = np.asarray(paper.measurement_variances, dtype=float)
    mix, _ = adaptive_split(model, R_diag, prior, truth.anchor, 0.15, 3, 0.6716, 3, 100)
    assert mix.n_components > 3
    A = np.random.default_rng(0).standard_normal(mix.covs.shape)  # and fully correlated covariances
    covs = mix.covs + 50.0 * A @ np.swapaxes(A, 1, 2)
    for P in (mix.covs, covs):
        dense = range_nonlinearity_stacked(model, R_diag, mix.means, P, np.tile(truth.anchor, (mix.n_components, 1)))
        np.testing.assert_allclose(component_nonlinearity(model, R_diag, mix.means, P, truth.anchor), dense,
                                   rtol=1e-12)


def test_grouped_runnalls_is_runnalls_and_names_each_merge():
    """runnalls_reduce_grouped reduces as runnalls_reduce does (same bits), and each reduced component
    is the moment-preserving merge of the inputs its group names."""
    rng = np.random.default_rng(4)
    C, n = 12, 4
    A = rng.standard_normal((C, n, n))
    P = A @ np.swapaxes(A, 1, 2) + np.eye(n)
    m = rng.standard_normal((C, n))
    w = rng.dirichlet(np.ones(C))
    ref = runnalls_reduce(w, m, P, 0.0, 5)
    got = runnalls_reduce_grouped(w, m, P, 0.0, 5)
    for a, b in zip(got[:3], ref[:3], strict=True):
        assert np.array_equal(a, b)
    group = got[4]
    assert sorted(set(group.tolist())) == list(range(5)) and group.shape == (C,)
    for i in range(5):
        part = group == i
        ws = w[part].sum()
        mean, cov = _mixture_moments(w[part] / ws, m[part], P[part])
        assert got[0][i] == pytest.approx(ws, rel=1e-12)
        np.testing.assert_allclose(got[1][i], mean, atol=1e-12)
        np.testing.assert_allclose(got[2][i], cov, atol=1e-11)


def test_live_components_are_recorded_and_capped_by_max_components():
    """A mission that splits: its live count after every update is recorded, never above
    max_components, above one at some step; runs.csv's components_mean / components_max are its
    mean and max; the EKF's count is 1 and the default GSF's starts at its 243-component prior."""
    sc = load_scenario_with(PAPER, [*ADAPTIVE, "estimator.gsf.split_threshold=0.1", "estimator.gsf.max_components=20",
                                    "scenario.timeout=20"])
    res = run_mission(sc, "adaptive", 10001, record=False)
    c = res.components
    assert c.size == res.steps + 1 and np.all(np.isfinite(c))
    assert c.max() <= 20 and c.max() > 1
    row = res.summary_row()
    assert row["components_max"] == c.max() and row["components_mean"] == pytest.approx(c.mean(), rel=1e-15)
    short = ["scenario.timeout=2"]
    ekf = run_mission(load_scenario_with(PAPER, short), "adaptive", 1, record=False)
    assert np.all(ekf.components == 1.0)
    gsf = run_mission(load_scenario_with(PAPER, ['estimator.kind="gsf"', *short]), "adaptive", 1, record=False)
    assert 1 < gsf.components[0] <= 243 and np.all(np.diff(gsf.components) <= 0)  # no merging: pruning only


def test_adaptive_missions_fly_alone_and_any_jobs_gives_the_same_rows(tmp_path):
    """supports() routes adaptive missions to run_mission; --jobs 1 and --jobs 2 write the same
    runs.csv and the same store rows (timing aside), the live-count columns included."""
    sets = [*ADAPTIVE, "estimator.gsf.split_threshold=0.2", "estimator.gsf.max_components=30", "scenario.timeout=3",
            "planner.n_accel=5", "planner.n_heading=16"]
    assert not supports(load_scenario_with(PAPER, sets))
    assert supports(load_scenario_with(PAPER, ['estimator.kind="gsf"']))
    out = {}
    for jobs in ("1", "2"):
        argv = ["mc", PAPER, "--runs", "3", "--seed", "2", "--strategies", "adaptive,naive", "--jobs", jobs,
                "--no-progress", "--force", "--out", str(tmp_path / jobs), "--db", str(tmp_path / f"{jobs}.sqlite")]
        for s in sets:
            argv += ["--set", s]
        assert main(argv) == 0
        with open(tmp_path / jobs / "runs.csv", newline="") as f:
            out[jobs] = list(csv.DictReader(f))
    assert len(out["1"]) == 6 and {"components_mean", "components_max"} <= set(out["1"][0])
    assert max(float(r["components_max"]) for r in out["1"]) > 1
    for a, b in zip(out["1"], out["2"], strict=True):
        assert {k: v for k, v in a.items() if k not in TIMING} == {k: v for k, v in b.items() if k not in TIMING}
    with sqlite3.connect(tmp_path / "1.sqlite") as db:
        stored = dict(db.execute("SELECT seed || strategy, components_max FROM missions").fetchall())
    assert stored == {r["seed"] + r["strategy"]: float(r["components_max"]) for r in out["1"]}


def test_default_gsf_is_not_adaptive(paper):
    """The defaults leave adaptive splitting off (existing gsf missions unchanged; tests/test_gsf.py and
    tests/test_determinism.py pin their bits), and scenario_to_dict writes no new field for them."""
    from momp_opt.config import scenario_to_dict

    s = paper.estimator.gsf
    assert s.adaptive_split is False
    sc = paper.with_estimator(kind="gsf")
    assert "gsf" not in scenario_to_dict(sc).get("estimator", {})
    est = make_estimator(sc.estimator, SystemModel.from_scenario(sc), sc.measurement_variances)
    assert isinstance(est, GaussianSumFilter)


BAD = [
    ("split_threshold", "0"), ("split_threshold", "-1.0"), ("split_threshold", "nan"), ("split_threshold", "-inf"),
    ("split_threshold", '"high"'), ("split_threshold", "true"), ("split_components", "1"),
    ("split_components", "4"), ("split_components", "11"), ("split_components", "3.0"), ("max_split_depth", "0"),
    ("adaptive_split", '"yes"'), ("adaptive_split", "1"),
]


@pytest.mark.parametrize("field,value", BAD)
def test_bad_adaptive_settings_are_refused_naming_the_field(field, value):
    with pytest.raises(ConfigError) as info:
        load_scenario_with(PAPER, [f"estimator.gsf.{field}={value}"])
    assert info.value.field_path == f"estimator.gsf.{field}"
    assert "\n" not in str(info.value)


def test_a_bad_adaptive_setting_is_one_line_from_the_cli():
    proc = subprocess.run(
        [sys.executable, "-m", "momp_opt.cli", "run", PAPER, "--strategy", "adaptive", "--estimator", "gsf",
         "--set", "estimator.gsf.split_threshold=0"], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode != 0 and len(lines) == 1 and "estimator.gsf.split_threshold" in lines[0]


def test_good_adaptive_settings_are_read():
    sc = load_scenario_with(PAPER, [*ADAPTIVE, "estimator.gsf.split_threshold=inf", "estimator.gsf.split_components=5",
                                    "estimator.gsf.max_split_depth=2"])
    s = sc.estimator.gsf
    assert s.adaptive_split and s.split_threshold == math.inf and s.split_components == 5 and s.max_split_depth == 2
    assert load_scenario_with(PAPER, ["estimator.gsf.split_threshold=2"]).estimator.gsf.split_threshold == 2.0


def test_a_merge_keeps_the_deepest_depth_and_the_cap_stops_splitting(paper):
    """Through the filter: the first update splits the prior (depths 1..max_split_depth); merging
    everything into one component gives it the deepest part's depth, so a lineage at the cap is not
    split again however large its eta."""
    model, truth, prior = _prior_mixture(paper, seed=21)
    sc = paper.with_estimator(kind="gsf", gsf={"adaptive_split": True, "sop_split": 1, "uav_split": 1,
                                               "split_threshold": 0.05, "max_split_depth": 2, "max_components": 500,
                                               "merge_threshold": 1e9, "merge_interval": 1})
    gsf = make_estimator(sc.estimator, model, paper.measurement_variances)
    z = truth.measure()
    split, _ = adaptive_split(model, np.asarray(paper.measurement_variances, dtype=float), prior, truth.anchor, 0.05, 3,
                              sc.estimator.gsf.split_spread, 2, 500)
    assert split.n_components == 9 and set(split.depths.tolist()) == {2}  # two splits, both levels used
    post, _ = gsf.update(prior, z, truth.anchor)  # splits as above, updates, merges all into one
    assert post.n_components == 1 and post.depths.tolist() == [2]
    assert range_nonlinearity_stacked(model, np.asarray(paper.measurement_variances, dtype=float), post.means,
                                      post.covs, truth.anchor[None]).max() > 0.05
    again, splits = adaptive_split(model, np.asarray(paper.measurement_variances, dtype=float), post, truth.anchor,
                                   0.05, 3, sc.estimator.gsf.split_spread, 2, 500)
    assert splits == 0 and again is post
