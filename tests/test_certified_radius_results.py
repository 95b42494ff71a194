"""The certified radius d* and both success definitions through the records, results, store, tables and report.

d*(k) in the per-step record and d* at the end in MissionResult (from the belief's components, a
Gaussian or a Gaussian mixture); ``declared_success``; the summary's Section V success rate, the
declared precision's Clopper-Pearson lower bound and the median d*; and results written before these
columns existed (runs.csv, summary.json, a results database) still load, with NaN for what they lack.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import sqlite3

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import PAPER_SIM  # noqa: E402
from scipy import stats  # noqa: E402

from momp_opt import criteria  # noqa: E402
from momp_opt.cli import main  # noqa: E402
from momp_opt.estimation.ekf import Gaussian  # noqa: E402
from momp_opt.estimation.mixture import GaussianMixture, position_components  # noqa: E402
from momp_opt.mission import run_mission  # noqa: E402
from momp_opt.mission.lockstep import run_lockstep  # noqa: E402
from momp_opt.mission.record import (  # noqa: E402
    STATUS_DECLARED,
    STATUS_TIMEOUT,
    allocate_record,
    mission_result,
    sop_position_index,
    store_step,
)
from momp_opt.models import POS  # noqa: E402
from momp_opt.plots._common import load_results  # noqa: E402
from momp_opt.plots.mission import load_run  # noqa: E402
from momp_opt.plots.study import declared_success_interval  # noqa: E402
from momp_opt.report import write_report  # noqa: E402
from momp_opt.study import (  # noqa: E402
    MISSION_COLUMNS,
    ResultStore,
    cell_summaries,
    clopper_pearson_lower,
    format_table,
    read_summary,
    run_monte_carlo,
    strategy_metrics,
    wilson_interval,
)


@pytest.fixture(scope="module")
def near_sc(paper_sc):
    """A near waypoint and a wide tolerance on a coarse grid: missions declare (or time out) within seconds."""
    return paper_sc.replace(timeout=12.0, waypoint=np.array([30.0, 20.0]), d=100.0).with_planner(
        n_accel=5, n_heading=16)


def _d_star(sc, w, m, S):
    return criteria.certified_radius(w, m, S, sc.waypoint, sc.alpha, sc.planner.stop_inflation)


# ------------------------------------------------------------------ the record and the result

@pytest.mark.parametrize("strategy", ["naive", "momp", "adaptive"])
def test_record_and_result_carry_the_certified_radius(near_sc, strategy):
    res = run_mission(near_sc, strategy, 2)
    rec = res.record
    assert rec.certified_radius.shape == rec.t.shape and np.isfinite(rec.certified_radius).all()
    for k in (0, len(rec.t) // 2, len(rec.t) - 1):
        assert rec.certified_radius[k] == _d_star(near_sc, np.ones(1), rec.estimate[k, None, :2],
                                                  rec.position_cov[k][None])
    # the certificate (42) at d holds exactly where d*(k) <= d
    assert np.array_equal(rec.stopping_bound <= near_sc.alpha, rec.certified_radius <= near_sc.d)
    assert res.certified_radius == rec.certified_radius[-1]
    if strategy != "naive":
        assert (res.status == STATUS_DECLARED) == (res.certified_radius <= near_sc.d)
    assert res.declared_success == (res.declared and res.success)
    row = res.summary_row()
    assert row["certified_radius"] == res.certified_radius and row["declared_success"] is res.declared_success
    assert "certified_radius" in rec.as_columns()


def test_lockstep_gives_the_same_certified_radius(near_sc):
    missions = [(s, seed) for seed in range(3) for s in ("naive", "momp", "adaptive")]
    for got, (s, seed) in zip(run_lockstep(near_sc, missions), missions, strict=True):
        ref = run_mission(near_sc, s, seed, record=False)
        assert got.certified_radius == ref.certified_radius  # bit for bit
        assert got.declared_success == ref.declared_success


def test_store_step_and_mission_result_read_a_mixture_by_its_components(near_sc):
    """A Gaussian-mixture belief is certified by its components, not by its moment-matched Gaussian."""
    from momp_opt.mission import initial_truth, prior_covariance

    base = initial_truth(near_sc).astype(float)
    cov = 1e-3 * prior_covariance(near_sc)
    means = np.stack([base, base])
    means[0, :2] = near_sc.waypoint + [-60.0, 0.0]
    means[1, :2] = near_sc.waypoint + [60.0, 0.0]
    bel = GaussianMixture(np.array([0.5, 0.5]), means, np.stack([cov, cov]))
    rec = allocate_record(1, near_sc.n_sops)
    store_step(rec, 0, 0.0, base, bel, 0.0, float("nan"), 1.0, sop_position_index(near_sc.n_sops), scenario=near_sc)
    mixture = _d_star(near_sc, *position_components(bel))
    matched = _d_star(near_sc, np.ones(1), bel.mean[None, POS], bel.cov[None, POS, POS])
    assert rec.certified_radius[0] == mixture and mixture < matched
    np.testing.assert_array_equal(rec.estimate[0], bel.mean[:6])  # the record keeps the moment-matched belief
    args = (near_sc, "adaptive", 0, "grid", STATUS_TIMEOUT, 5, base, bel.mean, bel.cov, 0, 0, 0.1,
            np.zeros(6), np.zeros(6), np.zeros(6))
    assert mission_result(*args, final_components=position_components(bel)).certified_radius == mixture
    assert mission_result(*args).certified_radius == matched  # default: the Gaussian (mean, cov)
    g = Gaussian(bel.mean, bel.cov)
    assert mission_result(*args, final_components=position_components(g)).certified_radius == matched
    assert math.isnan(mission_result(near_sc, "adaptive", 0, "grid", "diverged", *args[5:]).certified_radius)


def test_momp_run_writes_the_certified_radius(tmp_path):
    out = tmp_path / "run"
    argv = ["run", str(PAPER_SIM), "--strategy", "adaptive", "--seed", "1", "--out", str(out),
            "--set", "scenario.timeout=12.0", "--set", "mission.waypoint=[30.0, 20.0]", "--set", "mission.d=100.0",
            "--set", "planner.n_accel=5", "--set", "planner.n_heading=16"]
    assert main(argv) == 0
    row = json.loads((out / "mission.json").read_text())
    assert row["certified_radius"] > 0.0 and isinstance(row["declared_success"], bool)
    with open(out / "steps.csv", newline="") as fh:
        steps = list(csv.DictReader(fh))
    assert float(steps[-1]["certified_radius"]) == pytest.approx(row["certified_radius"], rel=1e-15)
    loaded = load_run(out)
    assert loaded.certified_radius == pytest.approx(row["certified_radius"], rel=1e-15)
    assert np.isfinite(loaded.record.certified_radius).all()
    # a run written before the column existed loads with NaN there
    (tmp_path / "old").mkdir()
    old_row = {k: v for k, v in row.items() if k not in ("certified_radius", "declared_success")}
    (tmp_path / "old" / "mission.json").write_text(json.dumps(old_row))
    fields = [f for f in steps[0] if f != "certified_radius"]
    with open(tmp_path / "old" / "steps.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(steps)
    old = load_run(tmp_path / "old")
    assert math.isnan(old.certified_radius) and np.isnan(old.record.certified_radius).all()


# ------------------------------------------------------------------ the summary's metrics

def _row(seed, status, success, radius=None):
    row = {"seed": seed, "strategy": "adaptive", "solver": "grid", "status": status, "declared": status == "declared",
           "success": success, "end_time": 50.0, "final_error": 1.0, "final_distance": 2.0, "final_nees": 2.0,
           "infeasible_steps": 0, "fallback_steps": 0}
    if radius is not None:
        row["certified_radius"] = radius
    return row


def test_summary_metrics_of_both_success_definitions(paper_sc):
    rows = [_row(0, "declared", True, 20.0), _row(1, "declared", True, 24.0), _row(2, "declared", False, 23.0),
            _row(3, "timeout", True, 40.0), _row(4, "timeout", False, 90.0), _row(5, "timeout", False, 70.0),
            _row(6, "diverged", False, float("nan")),
            {"seed": 7, "strategy": "adaptive", "solver": "grid", "status": "error", "error": "x"}]
    m = strategy_metrics(rows, paper_sc)
    assert m["success_rate"] == pytest.approx(3 / 7)  # Table II: within d whatever the status
    assert m["declared_success_rate"] == pytest.approx(2 / 7)  # Section V: declared and within d
    assert m["declared_success_ci95"] == pytest.approx(list(wilson_interval(2, 7)))
    assert m["declared_precision"] == pytest.approx(2 / 3)
    assert m["declared_precision_lower95"] == pytest.approx(stats.beta.ppf(0.05, 2, 2), rel=1e-12)
    assert m["median_certified_radius_m"] == pytest.approx(np.median([20, 24, 23, 40, 90, 70]))
    assert m["median_certified_radius_timeout_m"] == pytest.approx(70.0)
    # rows stored before the column existed: NaN medians, the rates from status and success as before
    old = strategy_metrics([{k: v for k, v in r.items() if k != "certified_radius"} for r in rows], paper_sc)
    assert math.isnan(old["median_certified_radius_m"]) and math.isnan(old["median_certified_radius_timeout_m"])
    assert old["declared_success_rate"] == m["declared_success_rate"]
    assert math.isnan(strategy_metrics([_row(0, "timeout", False)], paper_sc)["declared_precision_lower95"])


@pytest.mark.parametrize("k,n", [(0, 5), (1, 1), (3, 10), (10, 10), (95, 100), (475, 500)])
def test_clopper_pearson_lower_bound(k, n):
    lo = clopper_pearson_lower(k, n)
    assert 0.0 <= lo <= k / n
    if k == 0:
        assert lo == 0.0
    else:  # P(Binomial(n, lo) >= k) = 5 %
        assert stats.binom.sf(k - 1, n, lo) == pytest.approx(0.05, rel=1e-9)
    if k == n:
        assert lo == pytest.approx(0.05 ** (1 / n), rel=1e-12)
    assert math.isnan(clopper_pearson_lower(0, 0))


# ------------------------------------------------------------------ results directories, tables, report

@pytest.fixture(scope="module")
def mc(near_sc, tmp_path_factory):
    out = tmp_path_factory.mktemp("mc")
    res = run_monte_carlo(near_sc, ["naive", "momp", "adaptive"], runs=3, seed=0, jobs=1, progress=False)
    res.write(out)
    return res, out


def test_runs_csv_summary_and_table(mc):
    res, out = mc
    with open(out / "runs.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert {"certified_radius", "declared_success"} <= set(rows[0])
    for r, mem in zip(rows, res.rows, strict=True):
        assert float(r["certified_radius"]) == pytest.approx(mem["certified_radius"], rel=1e-15)
    summary = read_summary(out)
    for m in summary["strategies"].values():
        assert {"declared_success_rate", "declared_success_ci95", "declared_precision_lower95",
                "median_certified_radius_m", "median_certified_radius_timeout_m"} <= set(m)
    text = format_table(summary)
    undefined = [not np.isfinite(m["nees_in_band_fraction"]) for m in summary["strategies"].values()]
    assert ("NEES in band: the share" in text) == any(undefined)  # the legend says why a '-' is there
    second = text.split("\n\n")[2].splitlines()
    assert second[0].split()[:4] == ["Strategy", "Within", "d", "[%]"]
    assert all(len(line) <= 120 for line in second)
    for name, label in (("naive", "Naive"), ("adaptive", "Adaptive MOMP")):
        m = summary["strategies"][name]
        (line,) = [ln for ln in second if ln.startswith(label + " ")]
        assert f"{100 * m['declared_success_rate']:.1f}" in line
        assert f"{m['median_certified_radius_m']:.2f}" in line


def test_an_old_results_directory_still_reads_and_reports(mc, tmp_path):
    """runs.csv and summary.json written before the columns existed: NaN / '–' for d*, Section V's rate rebuilt."""
    res, out = mc
    old = tmp_path / "old"
    old.mkdir()
    with open(out / "runs.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    fields = [f for f in rows[0] if f not in ("certified_radius", "declared_success")]
    with open(old / "runs.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    doc = json.loads((out / "summary.json").read_text())
    for m in doc["strategies"].values():
        for key in ("declared_success_rate", "declared_success_ci95", "declared_precision_lower95",
                    "median_certified_radius_m", "median_certified_radius_timeout_m"):
            m.pop(key)
    (old / "summary.json").write_text(json.dumps(doc))
    shutil.copy(out / "consistency.npz", old / "consistency.npz")
    text = format_table(read_summary(old))
    assert "Within d [%]" in text
    (cell,) = load_results(old)
    for name, m in res.summary["strategies"].items():
        rate, lo, hi = declared_success_interval(cell, name)
        assert rate == pytest.approx(m["declared_success_rate"]) and [lo, hi] == pytest.approx(
            m["declared_success_ci95"])
    page = write_report(old, tmp_path / "report.html").read_text()
    assert 'id="certificate"' in page and "Section V" in page


# ------------------------------------------------------------------ a results database created before the columns

def _drop_new_columns(path):
    con = sqlite3.connect(path)
    for name in ("declared_success", "certified_radius"):
        con.execute(f"ALTER TABLE missions DROP COLUMN {name}")
    con.commit()
    con.close()


def test_an_old_database_reads_with_null_and_gains_the_columns_when_written(near_sc, tmp_path):
    db = tmp_path / "r.sqlite"
    run_monte_carlo(near_sc, ["naive", "adaptive"], runs=2, seed=0, jobs=1, progress=False, db=db)
    with ResultStore(db, create=False) as st:
        fresh = st.missions()
    _drop_new_columns(db)
    with ResultStore(db, create=False) as st:  # read only: the file is not changed
        rows = st.missions()
        assert [r["key"] for r in rows] == [r["key"] for r in fresh]
        assert all(r["certified_radius"] is None and r["declared_success"] is None for r in rows)
        (res,) = cell_summaries(st)
        assert set(MISSION_COLUMNS) <= set(rows[0])
    for m in res.summary["strategies"].values():
        assert math.isnan(m["median_certified_radius_m"]) and 0.0 <= m["declared_success_rate"] <= 1.0
    con = sqlite3.connect(db)
    assert "certified_radius" not in {r[1] for r in con.execute("PRAGMA table_info(missions)")}
    con.close()
    assert main(["results", str(db)]) == 0
    # a rerun with more seeds opens it for writing: the columns are added, old rows stay NULL there
    run_monte_carlo(near_sc, ["naive", "adaptive"], runs=3, seed=0, jobs=1, progress=False, db=db)
    with ResultStore(db, create=False) as st:
        rows = st.missions()
    assert len(rows) == 6
    by_seed = {(r["seed"], r["strategy"]): r for r in rows}
    assert by_seed[(0, "naive")]["certified_radius"] is None
    new = by_seed[(2, "adaptive")]
    assert new["certified_radius"] == run_mission(near_sc, "adaptive", 2, record=False).certified_radius
    assert isinstance(new["declared_success"], bool)
