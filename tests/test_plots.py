"""Figures (momp_opt.plots): each drawn from a real run, holding that run's data.

Checked against independent computations: line data against the mission record, ellipse axes
against the eigen-decomposition of the covariance and the chi-square quantile, d-circle radius,
bar heights and error bars against closed-form Wilson intervals, NEES averages against numpy, the
Theorem IV.1 bounds against the sampled cost differences.
"""

from __future__ import annotations

import csv
import math

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import PAPER_EXPERIMENT, PAPER_SIM, spd_with_eigs  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from scipy import stats  # noqa: E402

from momp_opt.cli import main  # noqa: E402
from momp_opt.config import load_scenario  # noqa: E402
from momp_opt.mission import StepRecord  # noqa: E402
from momp_opt.plots._common import MissingDataWarning, ellipse_axes, load_results  # noqa: E402
from momp_opt.plots.bounds import cost_bound_samples, cost_bounds_figure, sample_bounded_covariances  # noqa: E402
from momp_opt.plots.experiment import experiment_figure, experiment_table, mission_row, trajectory_rmse  # noqa: E402
from momp_opt.plots.indicator import indicator_figure  # noqa: E402
from momp_opt.plots.mission import (  # noqa: E402
    fly_missions,
    load_runs,
    mission_figure,
    mission_title,
    modal_seed,
    record_from_steps_csv,
)
from momp_opt.plots.study import (  # noqa: E402
    declared_precision_figure,
    mission_time_figure,
    nees_figure,
    solver_gap_figure,
    success_figure,
)
from momp_opt.study import run_monte_carlo  # noqa: E402

STRATEGIES = ["naive", "momp", "adaptive"]
RUNS = 4  # missions per strategy and cell of the small Monte Carlo behind the study plots


def _wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Closed-form Wilson score interval."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(centre - half, 0.0), min(centre + half, 1.0)


def _lines(ax, gid):
    return [ln for ln in ax.get_lines() if ln.get_gid() == gid]


def _patches(ax, gid):
    return [p for p in ax.patches if p.get_gid() == gid]


@pytest.fixture(scope="module")
def missions(short_sc):
    return fly_missions(short_sc, STRATEGIES, 3)


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


# ----------------------------------------------------------------------------- ellipses


@settings(max_examples=40, deadline=None)
@given(st.floats(1e-3, 1e4), st.floats(1e-3, 1e4), st.floats(0.0, math.pi), st.floats(0.5, 0.999))
def test_ellipse_axes_match_the_covariance(l1, l2, phi, prob):
    R = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    cov = R @ np.diag([l1, l2]) @ R.T
    width, height, angle = ellipse_axes(cov, prob)
    c = stats.chi2.ppf(prob, 2)
    assert width == pytest.approx(2 * math.sqrt(c * max(l1, l2)), rel=1e-9)
    assert height == pytest.approx(2 * math.sqrt(c * min(l1, l2)), rel=1e-9)
    if abs(l1 - l2) > 1e-6 * max(l1, l2):
        major = R[:, 0] if l1 > l2 else R[:, 1]
        a = math.radians(angle)
        assert abs(abs(major @ np.array([math.cos(a), math.sin(a)])) - 1.0) < 1e-6
    # Points on the drawn ellipse are on the level set x^T cov^-1 x = c.
    from momp_opt.plots._common import confidence_ellipse

    patch = confidence_ellipse(np.zeros(2), cov, prob)
    t = np.linspace(0.0, 2 * math.pi, 50)
    pts = patch.get_patch_transform().transform(np.c_[np.cos(t), np.sin(t)])  # the unit circle, as drawn
    q = np.einsum("ki,ij,kj->k", pts, np.linalg.inv(cov), pts)
    np.testing.assert_allclose(q, c, rtol=1e-6)


def test_ellipse_axes_reject_bad_input():
    with pytest.raises(ValueError, match="probability"):
        ellipse_axes(np.eye(2), 1.5)
    with pytest.raises(ValueError, match="positive semi-definite"):
        ellipse_axes(np.diag([1.0, -1.0]), 0.95)
    with pytest.raises(ValueError, match="2 x 2"):
        ellipse_axes(np.eye(3), 0.95)


# ----------------------------------------------------------------------------- one mission (Figs. 5-7)


def test_mission_figure_holds_the_runs(short_sc, missions):
    fig = mission_figure(short_sc, missions)
    fig.canvas.draw()
    axes = [ax for ax in fig.axes if ax.get_gid() != "inset" and ax.get_xlabel()]
    assert len(axes) == 3
    eta = stats.chi2.ppf(1 - short_sc.alpha, 2)
    sops = np.array([s.state[:2] for s in short_sc.sops])
    for ax, (name, m) in zip(axes, missions.items(), strict=True):
        rec = m.record
        assert rec.t.size == m.steps + 1 > 10
        (true,) = _lines(ax, "true_uav")
        (est,) = _lines(ax, "est_uav")
        np.testing.assert_array_equal(true.get_xydata(), rec.truth[:, :2])
        np.testing.assert_array_equal(est.get_xydata(), rec.estimate[:, :2])
        # Final 1 - alpha ellipse: centred on the final estimate, axes 2 sqrt(eta_alpha lambda_i) of Sigma_r.
        (ell,) = _patches(ax, "final_ellipse")
        lam = np.linalg.eigvalsh(m.record.position_cov[-1])
        assert ell.width == pytest.approx(2 * math.sqrt(eta * lam[1]), rel=1e-9)
        assert ell.height == pytest.approx(2 * math.sqrt(eta * lam[0]), rel=1e-9)
        np.testing.assert_allclose(ell.center, m.final_estimated_position)
        (circle,) = _patches(ax, "d_circle")
        assert circle.radius == short_sc.d
        np.testing.assert_allclose(circle.center, short_sc.waypoint)
        (true_sops,) = _lines(ax, "true_sops")
        np.testing.assert_array_equal(true_sops.get_xydata(), sops)
        (est_sops,) = _lines(ax, "est_sops")
        np.testing.assert_array_equal(est_sops.get_xydata(), rec.sop_estimate[-1])
        for j in range(short_sc.n_sops):
            (e,) = _patches(ax, f"sop_ellipse_{j + 1}")
            lam = np.linalg.eigvalsh(rec.sop_position_cov[-1, j])
            assert e.width == pytest.approx(2 * math.sqrt(eta * lam[1]), rel=1e-9)
        # The view holds every trajectory point and every transmitter.
        x0, x1 = ax.get_xlim()
        y0, y1 = ax.get_ylim()
        pts = np.concatenate([rec.truth[:, :2], rec.estimate[:, :2], sops])
        assert np.all((pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1))
        # The zoomed inset is centred on the waypoint and shows the whole d-circle.
        (inset,) = ax.child_axes
        assert inset.get_gid() == "inset"
        (ix0, ix1), (iy0, iy1) = inset.get_xlim(), inset.get_ylim()
        wp, d = short_sc.waypoint, short_sc.d
        assert ix0 <= wp[0] - d and ix1 >= wp[0] + d and iy0 <= wp[1] - d and iy1 >= wp[1] + d
        assert (ix1 - ix0) < (x1 - x0)
        # ... and lies within the main view, so its outline on the main axes is not clipped.
        assert x0 <= ix0 and ix1 <= x1 and y0 <= iy0 and iy1 <= y1
        assert _patches(inset, "d_circle") and _patches(inset, "final_ellipse")
        assert m.strategy in name and ax.get_title().startswith({"naive": "Naive", "momp": "MOMP",
                                                                 "adaptive": "Adaptive MOMP"}[name])


@pytest.mark.parametrize("names", [["adaptive"], ["naive", "momp", "adaptive"]])
def test_mission_legend_fits_in_the_figure(short_sc, missions, names):
    fig = mission_figure(short_sc, {n: missions[n] for n in names})
    fig.canvas.draw()
    (legend,) = fig.legends
    box = legend.get_window_extent()
    assert box.x0 >= 0 and box.x1 <= fig.bbox.width and box.y0 >= 0
    texts = [t.get_text() for t in legend.get_texts()]
    assert {"true UAV", "estimated UAV", "waypoint", "true SOPs", "estimated SOPs", "anchor SOP"} <= set(texts)
    assert f"final {100 * (1 - short_sc.alpha):.0f} % ellipse" in texts


def test_mission_figure_from_a_stored_run(tmp_path, short_sc, missions):
    """A 'momp run --out' directory is drawn as the flown mission: strategy name, outcome title, strategy
    colour in Fig. 8 and the SOP ellipses from the stored SOP covariances."""
    cfg = tmp_path / "short.toml"
    text = PAPER_SIM.read_text().replace("timeout = 200.0", "timeout = 5.0")
    cfg.write_text(text.replace("n_accel = 20", "n_accel = 5").replace("n_heading = 72", "n_heading = 12"))
    assert main(["run", str(cfg), "--strategy", "adaptive", "--seed", "3", "--out", str(tmp_path / "run")]) == 0
    ref = missions["adaptive"]
    rec = record_from_steps_csv(tmp_path / "run" / "steps.csv")
    np.testing.assert_allclose(rec.truth, ref.record.truth, rtol=1e-12)
    np.testing.assert_allclose(rec.position_cov, ref.record.position_cov, rtol=1e-12)
    np.testing.assert_allclose(rec.sop_estimate, ref.record.sop_estimate, rtol=1e-12)
    np.testing.assert_allclose(rec.sop_position_cov, ref.record.sop_position_cov, rtol=1e-12)
    runs = load_runs([tmp_path / "run"])
    assert list(runs) == ["adaptive"]
    stored = runs["adaptive"]
    assert (stored.strategy, stored.seed, stored.status, stored.end_time) == (ref.strategy, 3, ref.status,
                                                                                ref.end_time)
    fig = mission_figure(short_sc, runs)
    ax = fig.axes[0]
    assert ax.get_title() == mission_title(ref)
    np.testing.assert_allclose(_lines(ax, "est_uav")[0].get_xydata(), ref.record.estimate[:, :2], rtol=1e-12)
    eta = stats.chi2.ppf(1 - short_sc.alpha, 2)
    for j in range(short_sc.n_sops):
        (e,) = _patches(ax, f"sop_ellipse_{j + 1}")
        lam = np.linalg.eigvalsh(ref.record.sop_position_cov[-1, j])
        assert e.width == pytest.approx(2 * math.sqrt(eta * lam[1]), rel=1e-9)
    ind = indicator_figure(runs, d=short_sc.d).axes[0]
    (line,) = _lines(ind, "indicator_adaptive")
    assert line.get_label() == "Adaptive MOMP"
    assert matplotlib.colors.same_color(line.get_color(), "tab:green")
    # Two runs of one strategy: keyed and labelled by seed, same colour, told apart by line style.
    assert main(["run", str(cfg), "--strategy", "adaptive", "--seed", "4", "--out", str(tmp_path / "run4")]) == 0
    two = load_runs([tmp_path / "run", tmp_path / "run4"])
    assert list(two) == ["adaptive (seed 3)", "adaptive (seed 4)"]
    ind = indicator_figure(two, d=short_sc.d).axes[0]
    lines = [_lines(ind, f"indicator_{k}")[0] for k in two]
    assert [ln.get_label() for ln in lines] == ["Adaptive MOMP (seed 3)", "Adaptive MOMP (seed 4)"]
    assert all(matplotlib.colors.same_color(ln.get_color(), "tab:green") for ln in lines)
    assert lines[0].get_linestyle() != lines[1].get_linestyle()
    # A steps.csv written before the SOP covariances were recorded: drawn without them, and said so.
    old = tmp_path / "old.csv"
    with open(tmp_path / "run" / "steps.csv") as fh:
        rows = list(csv.DictReader(fh))
    keep = [k for k in rows[0] if "_cov_" not in k or not k.startswith("sop")]
    with open(old, "w", newline="") as fh:
        w = csv.DictWriter(fh, keep, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    with pytest.warns(MissingDataWarning, match="old.csv: no SOP covariance columns"):
        bare = record_from_steps_csv(old)
    assert not _patches(mission_figure(short_sc, {"adaptive": bare}).axes[0], "sop_ellipse_1")
    with pytest.raises(ValueError, match="column 'cov_xy' missing"):
        bad = tmp_path / "bad.csv"
        bad.write_text("t,cov_xx\n0,1\n")
        record_from_steps_csv(bad)


def test_modal_seed_picks_each_strategys_most_common_outcome():
    rows = [{"seed": s, "strategy": "a", "status": "declared", "success": s != 1} for s in range(4)]
    rows += [{"seed": s, "strategy": "b", "status": "timeout" if s != 2 else "declared", "success": False}
             for s in range(4)]
    # a: (declared, True) is modal (3 of 4); b: (timeout, False) (3 of 4). Seed 0 has both.
    assert modal_seed(rows, ["a", "b"]) == 0
    assert modal_seed([r for r in rows if r["seed"] != 0], ["a", "b"]) == 3
    with pytest.raises(ValueError, match="strategy 'c'"):
        modal_seed(rows, ["c"])


# ----------------------------------------------------------------------------- Fig. 8


def test_indicator_figure_shows_condition_48(short_sc, missions):
    fig = indicator_figure(missions, d=short_sc.d)
    ax = fig.axes[0]
    eta = stats.chi2.ppf(1 - short_sc.alpha, 2)
    for name, m in missions.items():
        (line,) = _lines(ax, f"indicator_{name}")
        rec = m.record
        np.testing.assert_array_equal(line.get_xdata(), rec.t)
        expected = eta * np.linalg.eigvalsh(rec.position_cov)[:, -1] - short_sc.d**2
        np.testing.assert_allclose(line.get_ydata(), expected, rtol=1e-9)
    (thr,) = _lines(ax, "threshold")
    assert set(thr.get_ydata()) == {0.0}
    assert ax.get_yscale() == "symlog"
    with pytest.raises(ValueError, match="empty"):
        indicator_figure({})


def _record_with_indicator(values: np.ndarray, T: float = 0.1) -> StepRecord:
    K = values.size
    z = np.zeros((K, 6))
    return StepRecord(t=np.arange(K) * T, truth=z, estimate=z, position_cov=np.tile(np.eye(2), (K, 1, 1)),
                      sop_estimate=np.zeros((K, 0, 2)), sop_position_cov=np.zeros((K, 0, 2, 2)),
                      input=np.zeros((K, 2)), indicator=values, stopping_bound=np.zeros(K), nis=np.zeros(K),
                      feasible=np.ones(K, dtype=bool))


def test_indicator_near_miss_is_labelled_and_resolved(short_sc):
    """A dip to +2.6 m^2 that does not reach the threshold is marked with its value, and drawn visibly
    apart from zero (issue 13: on the old symlog axis it looked like zero)."""
    d2 = short_sc.d**2
    dip = 2.6
    values = np.concatenate([np.geomspace(1e4, dip, 40), np.linspace(dip, 300.0, 20)[1:],
                             np.linspace(300.0, -400.0, 30)])
    j = 39
    assert values[j] == pytest.approx(dip) and values[j] > 0
    fig = indicator_figure({"adaptive": _record_with_indicator(values)}, d=short_sc.d)
    ax = fig.axes[0]
    fig.canvas.draw()
    (mark,) = _lines(ax, "near_miss_adaptive")
    np.testing.assert_allclose(mark.get_xydata(), [[j * 0.1, dip]])
    (label,) = [t for t in ax.texts if t.get_gid() == "near_miss_label_adaptive"]
    assert label.get_text().startswith(f"+{dip:.1f} m$^2$ at {j * 0.1:.1f} s")
    (holds,) = _lines(ax, "holds_adaptive")
    first = int(np.flatnonzero(values <= 0)[0])
    np.testing.assert_allclose(holds.get_xydata(), [[first * 0.1, values[first]]])
    # On screen, +2.6 m^2 is at least 5 % of the axes height above the threshold.
    y0, y1 = ax.transData.transform([[0.0, 0.0], [0.0, dip]])[:, 1]
    assert (y1 - y0) > 0.05 * ax.bbox.height
    # A dip wider than d^2 above the threshold is not a near miss; nor is the approach to a crossing.
    far = values.copy()
    far[: 60] = np.maximum(far[: 60], 2 * d2)
    ax = indicator_figure({"adaptive": _record_with_indicator(far)}, d=short_sc.d).axes[0]
    assert not _lines(ax, "near_miss_adaptive")


# ----------------------------------------------------------------------------- Fig. 3


@settings(max_examples=30, deadline=None)
@given(st.floats(1e-4, 1e2), st.floats(1e-1, 1e5), st.floats(1e-1, 1e5), st.integers(0, 2**31))
def test_sampled_covariances_respect_26_and_29(p, e1, e2, seed):
    rng = np.random.default_rng(seed)
    upper = spd_with_eigs(rng, np.array([p + e1, p + e2]))
    S = sample_bounded_covariances(rng, upper, p, 16)
    tol = 1e-9 * (p + e1 + e2)
    assert np.all(np.linalg.eigvalsh(S - p * np.eye(2)) >= -tol)
    assert np.all(np.linalg.eigvalsh(upper - S) >= -tol)
    np.testing.assert_allclose(S, np.swapaxes(S, -1, -2))


def test_cost_bounds_hold_and_are_drawn(paper_sc):
    eps, p = 1e-4, 1e-4
    data = cost_bound_samples(paper_sc, eps, p, samples=20, stride=100)
    assert data.t[-1] == pytest.approx(paper_sc.timeout)
    # (36), (37): every sampled difference within delta(zeta(k)) <= delta(zeta(kappa)).
    assert np.all(np.abs(data.kl_diff) <= data.delta1_k[:, None])
    assert np.all(np.abs(data.w_diff) <= data.delta2_k[:, None])
    assert np.all(data.delta1_k <= data.delta1_kappa * (1 + 1e-12))
    assert np.all(np.diff(data.delta2_k) >= 0)
    # The differences are not trivially zero: J_KL - J_Markov = -eps^2 (ln det + 2 - 4 ln eps) < 0 here.
    assert np.all(data.kl_diff < 0) and np.all(data.w_diff < 0)
    fig = cost_bounds_figure(data)
    for ax, diff, dk, dkap in zip(fig.axes, (data.kl_diff, data.w_diff), (data.delta1_k, data.delta2_k),
                                  (data.delta1_kappa, data.delta2_kappa), strict=True):
        (sc,) = [c for c in ax.collections if c.get_gid() == "samples"]
        np.testing.assert_allclose(sc.get_offsets()[:, 1], diff.ravel())
        ys = sorted(tuple(ln.get_ydata()) for ln in _lines(ax, "delta_k"))
        np.testing.assert_allclose(ys[1], dk)
        np.testing.assert_allclose(ys[0], -dk)
        assert sorted(ln.get_ydata()[0] for ln in _lines(ax, "delta_kappa")) == pytest.approx([-dkap, dkap])
    with pytest.raises(ValueError, match="eps"):
        cost_bound_samples(paper_sc, -1.0, p)


# ----------------------------------------------------------------------------- study plots


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory, paper_sc):
    """Two Monte Carlo cells shaped like a sweep export (parent/<label>/summary.json ...)."""
    parent = tmp_path_factory.mktemp("sweep")
    sc = paper_sc.replace(timeout=40.0).with_planner(n_accel=5, n_heading=12)
    for label, seed, s in (("grid-a", 0, sc), ("grid-b", 100, sc.with_planner(stop_inflation=1.5))):
        res = run_monte_carlo(s, ["naive", "adaptive"], runs=RUNS, seed=seed, jobs=1, progress=False)
        res.summary["label"] = label
        res.summary["config"] = str(PAPER_SIM)
        res.write(parent / label)
    return parent


def test_load_results_reads_one_dir_or_a_parent(study_dir, tmp_path):
    cells = load_results(study_dir)
    assert [c.label for c in cells] == ["grid-a", "grid-b"]
    assert [len(c.runs) for c in cells] == [2 * RUNS, 2 * RUNS]
    assert load_results(study_dir / "grid-b")[0].label == "grid-b"
    assert cells[0].time_step() == pytest.approx(0.1)
    with pytest.raises(FileNotFoundError, match="no summary.json"):
        load_results(tmp_path)


def test_success_figure_bars_and_wilson_intervals(study_dir):
    cells = load_results(study_dir)
    ax = success_figure(cells).axes[0]
    bars = {c.get_label(): c for c in ax.containers if type(c).__name__ == "BarContainer"}
    assert set(bars) == {"Naive", "Adaptive MOMP"}
    for label, name in (("Naive", "naive"), ("Adaptive MOMP", "adaptive")):
        heights = [r.get_height() for r in bars[label]]
        k = [sum(r["success"] for r in c.rows(name)) for c in cells]
        assert heights == pytest.approx([100 * ki / RUNS for ki in k])
        (err,) = [c for c in ax.containers if c.get_label() == f"_wilson_{name}"]
        segs = err.lines[2][0].get_segments()
        for seg, ki in zip(segs, k, strict=True):
            lo, hi = _wilson(ki, RUNS)
            assert sorted(seg[:, 1]) == pytest.approx([100 * lo, 100 * hi], abs=1e-9)


def test_declared_precision_and_mission_time_figures(study_dir):
    cells = load_results(study_dir)
    ax = declared_precision_figure(cells, target=0.95).axes[0]
    bars = {c.get_label(): c for c in ax.containers if type(c).__name__ == "BarContainer"}
    for label, name in (("Naive", "naive"), ("Adaptive MOMP", "adaptive")):
        expect = []
        for c in cells:
            decl = [r for r in c.rows(name) if r["status"] == "declared"]
            expect.append(100 * sum(r["success"] for r in decl) / len(decl) if decl else math.nan)
        np.testing.assert_allclose([r.get_height() for r in bars[label]], expect)
        # n on every bar, at the bar's x; the Wilson interval of (k, n).
        texts = [t for t in ax.texts if t.get_gid() == f"n_{name}"]
        centres = [r.get_x() + r.get_width() / 2 for r in bars[label]]
        assert [t.xy[0] for t in texts] == pytest.approx(centres)
        decl = [[r for r in c.rows(name) if r["status"] == "declared"] for c in cells]
        assert [t.get_text() for t in texts] == [f"n = {len(d)}" for d in decl]
        err = [c for c in ax.containers if c.get_label() == f"_wilson_{name}"]
        if err:
            segs = err[0].lines[2][0].get_segments()
            for seg, d in zip(segs, [d for d in decl if d], strict=True):
                lo, hi = _wilson(sum(r["success"] for r in d), len(d))
                assert sorted(seg[:, 1]) == pytest.approx([100 * lo, 100 * hi], abs=1e-9)
    assert [ln.get_ydata()[0] for ln in ax.get_lines() if ln.get_label().startswith("1 - alpha")] == [95.0]
    # Cells promising different 1 - alpha: one segment over each cell's bars; none for an unknown one.
    ax = declared_precision_figure(cells, target=[0.9, None]).axes[0]
    (seg,) = [c for c in ax.collections if c.get_gid() == "target"]
    np.testing.assert_allclose(seg.get_segments()[0], [[-0.45, 90.0], [0.45, 90.0]])
    assert len(seg.get_segments()) == 1
    ax = mission_time_figure(cells).axes[0]
    for name in ("naive", "adaptive"):
        (means,) = _lines(ax, f"mean_{name}")
        expect = [np.mean([r["end_time"] for r in c.rows(name)]) for c in cells]
        np.testing.assert_allclose(means.get_ydata(), expect)
    ticks = [t.get_text() for t in ax.get_xticklabels()]
    assert ticks == ["grid-a", "grid-b"]


def test_nees_figure_is_the_run_average_with_its_band(study_dir):
    cells = load_results(study_dir)
    fig = nees_figure(cells, min_runs=1)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == 2
    for ax, c in zip(axes, cells, strict=True):
        for name in ("naive", "adaptive"):
            series = c.consistency[f"{name}/nees_position"]
            (line,) = _lines(ax, f"nees_{name}")
            with np.errstate(invalid="ignore"):
                np.testing.assert_allclose(line.get_ydata(), np.nanmean(series, axis=0))
            np.testing.assert_allclose(line.get_xdata(), np.arange(series.shape[1]) * 10 * 0.1)
            (band,) = [p for p in ax.collections if p.get_gid() == f"band_{name}"]
            n = np.isfinite(series).sum(axis=0)
            lo = stats.chi2.ppf(0.025, 2 * n[0]) / n[0]
            hi = stats.chi2.ppf(0.975, 2 * n[0]) / n[0]
            verts = band.get_paths()[0].vertices
            at0 = verts[np.isclose(verts[:, 0], 0.0), 1]
            assert min(at0) == pytest.approx(lo) and max(at0) == pytest.approx(hi)


def test_solver_gap_figure_marks_each_solvers_median():
    rng = np.random.default_rng(0)
    rows = [{"solver": s, "gap_rel": str(g), "time_ms": str(t)} for s, scale in (("grid", 1.0), ("sqp", 3.0))
            for g, t in zip(rng.uniform(0, 1e-5, 31), scale * rng.uniform(0.1, 1.0, 31), strict=True)]
    rows[0]["gap_rel"] = "0.0"
    ax = solver_gap_figure(rows).axes[0]
    for s in ("grid", "sqp"):
        (m,) = _lines(ax, f"median_{s}")
        mine = [r for r in rows if r["solver"] == s]
        assert m.get_xdata()[0] == pytest.approx(np.median([float(r["time_ms"]) for r in mine]))
        assert m.get_ydata()[0] == pytest.approx(np.median([max(float(r["gap_rel"]), 1e-16) for r in mine]))
    assert ax.get_xscale() == ax.get_yscale() == "log"


# ----------------------------------------------------------------------------- experiment (Table IV, Fig. 10)


def test_experiment_rows_table_and_figure():
    sc = load_scenario(PAPER_EXPERIMENT).replace(timeout=8.0).with_planner(n_accel=5, n_heading=12)
    ms = fly_missions(sc, ["naive", "adaptive"], 1)
    rows = [mission_row(m) for m in ms.values()]
    for r, m in zip(rows, ms.values(), strict=True):
        e = m.record.estimate[:, :2] - m.record.truth[:, :2]
        assert r["rmse_m"] == pytest.approx(math.sqrt(np.mean(np.sum(e**2, axis=1))))
        assert r["final_distance_m"] == pytest.approx(np.linalg.norm(m.record.truth[-1, :2] - sc.waypoint))
        assert r["time_s"] == m.end_time
    assert trajectory_rmse(ms["naive"].record) == rows[0]["rmse_m"]
    table = experiment_table(rows, rows + rows)
    assert "| Adaptive MOMP | simulated, seed 1 |" in table and f"{rows[1]['rmse_m']:.2f}" in table
    # The Monte Carlo block: two missions of each strategy, mean = median = the single value here.
    r = rows[1]
    assert (f"| Adaptive MOMP | 2 | {r['time_s']:.1f} | {r['rmse_m']:.1f} / {r['rmse_m']:.1f} | "
            f"{r['final_distance_m']:.1f} / {r['final_distance_m']:.1f} |") in table
    fig = experiment_figure(sc, ms)
    for ax in fig.axes:
        for name, m in ms.items():
            np.testing.assert_array_equal(_lines(ax, f"true_{name}")[0].get_xydata(), m.record.truth[:, :2])
            np.testing.assert_array_equal(_lines(ax, f"est_{name}")[0].get_xydata(), m.record.estimate[:, :2])
    (a, b) = fig.axes
    fig.canvas.draw()
    # The legend says how each mission ended (issue 13: a timed-out adaptive MOMP looked like an arrival).
    (legend,) = fig.legends
    texts = [t.get_text() for t in legend.get_texts()]
    for name, m in ms.items():
        (entry,) = [t for t in texts if t.startswith({"naive": "Naive", "adaptive": "Adaptive MOMP"}[name] + ":")]
        assert f"{m.status} at {m.end_time:.0f} s" in entry
        assert f"{m.final_distance:.0f} m from the waypoint" in entry
        assert ("success" if m.success else "failure") in entry
    box = legend.get_window_extent()
    assert box.x0 >= 0 and box.x1 <= fig.bbox.width
    sops = np.array([s.state[:2] for s in sc.sops])
    x0, x1 = a.get_xlim()
    assert x0 <= sops[:, 0].min() and x1 >= sops[:, 0].max()
    assert (b.get_xlim()[1] - b.get_xlim()[0]) < (x1 - x0)


# ----------------------------------------------------------------------------- command line


def _is_png(path) -> bool:
    data = path.read_bytes()
    return data[:8] == b"\x89PNG\r\n\x1a\n" and plt.imread(path).shape[0] > 100


def test_cli_figure_set_and_study(tmp_path, study_dir, capsys):
    cfg = tmp_path / "short.toml"
    text = PAPER_SIM.read_text().replace("timeout = 200.0", "timeout = 4.0")
    cfg.write_text(text.replace("n_accel = 20", "n_accel = 5").replace("n_heading = 72", "n_heading = 12"))
    out = tmp_path / "figs"
    assert main(["plot", "--dpi", "40", "figures", str(cfg), "--seed", "2", "--strategies", "naive,adaptive",
                 "--stride", "20", "--out", str(out)]) == 0
    for name in ("fig5-7_missions.png", "fig8_indicator.png", "fig3_cost_bounds.png"):
        assert _is_png(out / name)
    assert main(["plot", "--dpi", "40", "study", str(study_dir), "--out", str(tmp_path / "study")]) == 0
    for name in ("success.png", "declared_precision.png", "frmsd.png", "mission_time.png", "nees.png"):
        assert _is_png(tmp_path / "study" / name)
    assert main(["plot", "--dpi", "40", "mission", str(cfg), "--seed-from", str(study_dir / "grid-a"), "--strategies",
                 "naive", "--no-inset", "--out", str(tmp_path / "m.png")]) == 0
    assert "most common outcome" in capsys.readouterr().err
    assert main(["plot", "study", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")]) == 2
    assert "not a directory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["plot", "bounds", str(cfg), "--eps", "-1", "--out", str(tmp_path / "b.png")])
    assert "positive number" in capsys.readouterr().err
