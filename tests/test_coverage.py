"""Coverage of the certified radius d* (issue 26, item 4): the share of missions truly within their final d*.

Checked against independent counts and scipy's Wilson interval, through summary.json, the text tables,
``momp results --compare`` and the integrity diagram.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import PAPER_SIM
from scipy import stats

from momp_opt.study import certified_radius_coverage, compare_missions, format_comparison, format_table
from momp_opt.study.tables import LABELS


def _rows(dist, radius, status="timeout"):
    return [{"final_distance": d, "certified_radius": r, "status": status} for d, r in zip(dist, radius, strict=True)]


def test_coverage_counts_the_truth_within_d_star_and_leaves_out_missions_without_one():
    rng = np.random.default_rng(3)
    dist = rng.uniform(0, 100, 57)
    radius = rng.uniform(0, 100, 57)
    rows = _rows(dist, radius) + _rows([10.0, math.nan], [None, 5.0]) + [{"final_distance": "", "certified_radius": ""}]
    cov = certified_radius_coverage(rows)
    k = int(np.sum(dist <= radius))
    assert (cov["covered"], cov["n"], cov["without_radius"]) == (k, 57, 3)
    assert cov["rate"] == k / 57
    ci = stats.binomtest(k, 57).proportion_ci(confidence_level=0.95, method="wilson")
    assert cov["ci95"] == pytest.approx([ci.low, ci.high], abs=1e-12)
    assert certified_radius_coverage(rows[:1] * 0)["n"] == 0 and math.isnan(certified_radius_coverage([])["rate"])


def test_a_distance_equal_to_d_star_is_covered():
    assert certified_radius_coverage(_rows([25.0, 25.0 + 1e-9], [25.0, 25.0]))["covered"] == 1


def test_an_infinite_d_star_covers():
    """A particle belief too degenerate to certify any distance has d* = inf: the truth is within it."""
    cov = certified_radius_coverage(_rows([10.0, 300.0, 40.0], [math.inf, math.inf, 20.0]))
    assert (cov["covered"], cov["n"], cov["without_radius"]) == (2, 3, 0)


def test_certificate_study_table_recounts_coverage_and_components(tmp_path):
    """The estimator study's coverage and live-component columns are an independent recount of runs.csv."""
    import csv
    import json

    from momp_opt.studies.certificate import main

    out = tmp_path / "study"
    assert main(["--config", str(PAPER_SIM), "--runs", "3", "--seed", "10000", "--jobs", "1", "--out", str(out),
                 "--variant", "ekf: scenario.timeout=15.0",
                 "--variant", "gsf: estimator.kind=gsf, estimator.gsf.sop_split=1, scenario.timeout=15.0"]) == 0
    table = json.loads((out / "table.json").read_text())
    rows_of = {r["variant"]: r for r in (table["rows"] if isinstance(table, dict) else table)}
    for label in ("ekf", "gsf"):
        with open(out / label / "runs.csv", newline="") as f:
            runs = list(csv.DictReader(f))
        covered = sum(float(r["final_distance"]) <= float(r["certified_radius"]) for r in runs)
        assert rows_of[label]["d_star_coverage"] == covered / len(runs)
        lo, hi = stats.binomtest(covered, len(runs)).proportion_ci(confidence_level=0.95, method="wilson")
        assert rows_of[label]["d_star_coverage_lo"] == pytest.approx(lo, abs=1e-12)
        assert rows_of[label]["d_star_coverage_hi"] == pytest.approx(hi, abs=1e-12)
        assert rows_of[label]["components_mean"] == pytest.approx(np.mean([float(r["components_mean"]) for r in runs]))
    assert rows_of["ekf"]["components_mean"] == 1.0 and rows_of["gsf"]["components_mean"] > 1.0
    assert "coverage [95 % CI] | components" in (out / "table.md").read_text()


@pytest.fixture(scope="module")
def tiny_mc(tmp_path_factory):
    from momp_opt.cli import main

    out = tmp_path_factory.mktemp("coverage") / "mc"
    db = out.with_name("cov.sqlite")
    assert main(["mc", str(PAPER_SIM), "--runs", "6", "--set", "scenario.timeout=20", "--jobs", "1", "--no-progress",
                 "--out", str(out), "--db", str(db)]) == 0
    return out, db


def test_summary_tables_and_compare_carry_the_coverage(tiny_mc, capsys):
    from momp_opt.plots._common import read_runs_csv
    from momp_opt.study import read_summary

    out, db = tiny_mc
    capsys.readouterr()
    summary = read_summary(out)
    rows = read_runs_csv(out / "runs.csv")
    for name, m in summary["strategies"].items():
        mine = [r for r in rows if r["strategy"] == name]
        k = sum(r["final_distance"] <= r["certified_radius"] for r in mine)
        assert m["d_star_coverage_missions"] == len(mine) == 6
        assert m["d_star_coverage"] == pytest.approx(k / 6)
        timeouts = [r for r in mine if r["status"] == "timeout"]
        if timeouts:
            kt = sum(r["final_distance"] <= r["certified_radius"] for r in timeouts)
            assert m["d_star_coverage_timeout"] == pytest.approx(kt / len(timeouts))
    table = format_table(summary)
    assert "d* covers the truth" in table
    for name, m in summary["strategies"].items():  # the timeouts' coverage, where d* is what the user reads
        line = next(l for l in table.splitlines() if "at the timeouts" in l and l.strip().startswith(LABELS[name]))
        rate = m["d_star_coverage_timeout"]
        assert line.rstrip().endswith("-" if not np.isfinite(rate) else "]") and (
            not np.isfinite(rate) or f"at the timeouts (d* is what the user reads there) {100 * rate:.1f} [" in line)
    from momp_opt.study import ResultStore

    with ResultStore(db, create=False) as st:
        stored = st.missions()
    doc = compare_missions(stored + [r | {"estimator": "other", "key": r["key"] + "x"} for r in stored], "estimator",
                           "ekf")
    level = doc["strategies"]["adaptive"]["levels"][0]
    mine = [r for r in stored if r["strategy"] == "adaptive"]
    assert level["d_star_coverage"] == pytest.approx(
        sum(r["final_distance"] <= r["certified_radius"] for r in mine) / len(mine))
    text = format_comparison(doc)
    assert "d* covers" in text and "at timeouts" in text
    timeouts = [r for r in mine if r["status"] == "timeout"]
    if timeouts:
        assert level["d_star_coverage_timeouts"] == pytest.approx(
            sum(r["final_distance"] <= r["certified_radius"] for r in timeouts) / len(timeouts))


def test_integrity_diagram_counts_the_missions_outside_d_star(tiny_mc):
    from momp_opt.plots._common import load_results
    from momp_opt.plots.study import integrity_figure

    out, _ = tiny_mc
    cells = load_results(out)
    fig = integrity_figure(cells)
    for ax, name in zip(fig.axes, cells[0].strategies, strict=True):
        dist, radius = cells[0].column(name, "final_distance"), cells[0].column(name, "certified_radius")
        outside = int(np.sum(dist > radius))
        assert f"truth outside d* in {outside} of {dist.size}" in ax.get_title()
        drawn = {c.get_gid(): len(c.get_offsets()) for c in ax.collections if c.get_gid()}
        assert drawn[f"outside_{name}"] == outside and drawn[f"covered_{name}"] == dist.size - outside
