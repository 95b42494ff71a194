"""Monte Carlo engine and its statistics (Section V-B)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from scipy import stats
from test_simulation import _rows_equal, _same

from momp_opt.mission import run_mission
from momp_opt.study import (
    mcnemar_exact,
    read_summary,
    run_monte_carlo,
    strategy_metrics,
    summarize,
    wilson_interval,
)

STRATS = ("naive", "momp", "adaptive")


@pytest.mark.parametrize("k,n", [(0, 1), (0, 10), (3, 10), (10, 10), (162, 500), (476, 500), (1, 2), (7, 13)])
@pytest.mark.parametrize("conf", [0.9, 0.95, 0.99])
def test_wilson_interval_against_scipy(k, n, conf):
    lo, hi = wilson_interval(k, n, conf)
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=conf, method="wilson")
    assert lo == pytest.approx(ci.low, abs=1e-12)
    assert hi == pytest.approx(ci.high, abs=1e-12)
    # closed form, written here
    z = stats.norm.ppf(1 - (1 - conf) / 2)
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert lo == pytest.approx(max(0.0, c - h), abs=1e-12)
    assert hi == pytest.approx(min(1.0, c + h), abs=1e-12)
    assert 0.0 <= lo <= p + 1e-12 and p - 1e-12 <= hi <= 1.0


def test_wilson_interval_empty():
    lo, hi = wilson_interval(0, 0)
    assert math.isnan(lo) and math.isnan(hi)


@pytest.mark.parametrize("seed", range(6))
def test_mcnemar_exact_against_binomtest(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 80))
    a = rng.random(n) < rng.uniform(0.2, 0.9)
    b = rng.random(n) < rng.uniform(0.2, 0.9)
    out = mcnemar_exact(a.tolist(), b.tolist())
    n10 = sum(x and not y for x, y in zip(a, b, strict=True))
    n01 = sum(y and not x for x, y in zip(a, b, strict=True))
    assert out["only_first"] == n10 and out["only_second"] == n01
    assert out["both"] == int(np.sum(a & b)) and out["neither"] == int(np.sum(~a & ~b))
    assert out["both"] + out["neither"] + n10 + n01 == n
    expected = 1.0 if n10 + n01 == 0 else stats.binomtest(n10, n10 + n01, 0.5, alternative="two-sided").pvalue
    assert out["p_value"] == pytest.approx(expected, rel=1e-12)


def test_mcnemar_exact_small_cases():
    # no discordant pairs: p = 1
    assert mcnemar_exact([True, False], [True, False])["p_value"] == 1.0
    # 6 vs 0 discordant: two-sided exact p = 2 * 0.5^6
    out = mcnemar_exact([True] * 6 + [False], [False] * 6 + [False])
    assert out["p_value"] == pytest.approx(2 * 0.5**6, rel=1e-12)


def _row(seed, strategy, status, success, end_time, err, dist, nees, infeasible=0):
    return {"seed": seed, "strategy": strategy, "solver": "grid", "status": status, "declared": status == "declared",
            "success": success, "end_time": end_time, "final_error": err, "final_distance": dist,
            "final_nees": nees, "infeasible_steps": infeasible, "fallback_steps": 0}


def test_strategy_metrics_on_synthetic_rows(paper_sc):
    rows = [
        _row(0, "adaptive", "declared", True, 90.0, 3.0, 4.0, 1.5, 2),
        _row(1, "adaptive", "declared", False, 80.0, 30.0, 28.0, 9.0),
        _row(2, "adaptive", "timeout", False, 200.0, 40.0, 1500.0, 2.0, 4),
        _row(3, "adaptive", "diverged", False, 12.0, float("nan"), 60.0, float("nan")),
        {"seed": 4, "strategy": "adaptive", "solver": "grid", "status": "error", "error": "RuntimeError: x"},
    ]
    m = strategy_metrics(rows, paper_sc)
    assert m["runs"] == 5 and m["errors"] == 1
    assert m["success_rate"] == pytest.approx(1 / 4)
    assert m["success_ci95"] == pytest.approx(list(wilson_interval(1, 4)))
    # the diverged mission counts at the timeout, as a failure (not at its 12 s divergence time)
    assert m["mean_time_s"] == pytest.approx((90 + 80 + 200 + paper_sc.timeout) / 4)
    assert m["mean_declared_time_s"] == pytest.approx(85.0)
    assert m["frmse_m"] == pytest.approx(math.sqrt((9 + 900 + 1600) / 3))
    assert m["frmsd_m"] == pytest.approx(math.sqrt((16 + 784 + 1500**2 + 3600) / 4))
    assert m["frmsd_m_excl_lost"] == pytest.approx(math.sqrt((16 + 784 + 3600) / 3))
    assert m["frmse_m_excl_lost"] == pytest.approx(math.sqrt((9 + 900) / 2))
    assert m["lost"] == 1
    assert m["declared_rate"] == pytest.approx(0.5)
    assert m["declared_precision"] == pytest.approx(0.5)
    assert m["timeout_rate"] == pytest.approx(0.25)
    assert m["diverged"] == 1
    assert m["mean_final_nees"] == pytest.approx((1.5 + 9.0 + 2.0) / 3)
    assert m["median_final_nees"] == pytest.approx(2.0)
    assert m["mean_infeasible_steps"] == pytest.approx(6 / 4)


@pytest.fixture(scope="module")
def mc_pair(paper_sc):
    sc = paper_sc.replace(timeout=3.0).with_planner(n_accel=5, n_heading=12)
    r1 = run_monte_carlo(sc, STRATS, runs=4, seed=20, jobs=1, progress=False)
    r2 = run_monte_carlo(sc, STRATS, runs=4, seed=20, jobs=2, progress=False)
    return sc, r1, r2


def test_monte_carlo_independent_of_jobs(mc_pair):
    sc, r1, r2 = mc_pair
    assert len(r1.rows) == len(r2.rows) == 4 * len(STRATS)
    for a, b in zip(r1.rows, r2.rows, strict=True):
        assert _rows_equal(a, b, skip=("wall_time", "finished_at"))
    s1, s2 = json.dumps(r1.summary, sort_keys=True), json.dumps(r2.summary, sort_keys=True)
    assert s1 == s2


def test_monte_carlo_rows_replay_single_missions(mc_pair):
    sc, r1, _ = mc_pair
    keys = [(r["seed"], r["strategy"]) for r in r1.rows]
    assert keys == [(20 + i, s) for i in range(4) for s in STRATS]  # sorted by (seed, strategy order)
    for row in r1.rows:
        assert row["status"] != "error"
        ref = run_mission(sc, row["strategy"], row["seed"], record=False).summary_row()
        # the Monte Carlo row is the mission's row plus the sweep's identification columns
        assert _rows_equal({k: row[k] for k in ref}, ref)


def test_monte_carlo_summary_recomputed(mc_pair):
    sc, r1, _ = mc_pair
    summ = r1.summary
    assert summ["runs"] == 4 and summ["seed"] == 20 and summ["scenario"] == sc.name
    assert set(summ["strategies"]) == set(STRATS)
    for s in STRATS:
        rows = [r for r in r1.rows if r["strategy"] == s]
        m = summ["strategies"][s]
        succ = [r["success"] for r in rows]
        assert m["success_rate"] == pytest.approx(np.mean(succ))
        assert m["mean_time_s"] == pytest.approx(np.mean([r["end_time"] for r in rows]))
        assert m["frmse_m"] == pytest.approx(math.sqrt(np.mean([r["final_error"] ** 2 for r in rows])))
        assert m["timeout_rate"] == pytest.approx(np.mean([r["status"] == "timeout" for r in rows]))
    for a, b in (("naive", "momp"), ("naive", "adaptive"), ("momp", "adaptive")):
        sa = [r["success"] for r in r1.rows if r["strategy"] == a]
        sb = [r["success"] for r in r1.rows if r["strategy"] == b]
        assert summ["paired"][f"{a}_vs_{b}"] == mcnemar_exact(sa, sb)
    assert json.dumps(summ, sort_keys=True) == json.dumps(summarize(r1.rows, sc, STRATS, 4, 20), sort_keys=True)


def test_monte_carlo_write_and_read(mc_pair, tmp_path):
    _, r1, _ = mc_pair
    out = r1.write(tmp_path / "mc")
    summ = read_summary(out)
    assert json.dumps(summ, sort_keys=True) == json.dumps(r1.summary, sort_keys=True)
    with open(out / "runs.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(r1.rows)
    for got, row in zip(rows, r1.rows, strict=True):
        assert int(got["seed"]) == row["seed"] and got["strategy"] == row["strategy"]
        assert _same(float(got["end_time"]), float(row["end_time"]))


def test_monte_carlo_progress_and_subset(paper_sc):
    sc = paper_sc.replace(timeout=0.5).with_planner(n_accel=3, n_heading=4)
    calls = []
    res = run_monte_carlo(sc, ["adaptive", "naive"], runs=2, seed=3, jobs=1,
                          progress=lambda done, total: calls.append((done, total)))
    # one call per finished work unit (a lockstep batch may finish several missions at once)
    done = [c[0] for c in calls]
    assert calls[-1] == (4, 4) and all(t == 4 for _, t in calls) and done == sorted(set(done)) and done[0] >= 1
    assert [(r["seed"], r["strategy"]) for r in res.rows] == [(3, "adaptive"), (3, "naive"),
                                                            (4, "adaptive"), (4, "naive")]
    assert list(res.summary["strategies"]) == ["adaptive", "naive"]


@pytest.mark.parametrize("kwargs,field", [
    ({"strategies": ["bogus"]}, "strategies"),
    ({"strategies": []}, "strategies"),
    ({"strategies": ["naive", "naive"]}, "strategies"),
    ({"runs": 0}, "runs"),
    ({"seed": -1}, "seed"),
    ({"jobs": 0}, "jobs"),
])
def test_monte_carlo_rejects_bad_arguments(paper_sc, kwargs, field):
    args = {"strategies": ["naive"], "runs": 1, "seed": 0, "jobs": 1, "progress": False}
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        run_monte_carlo(paper_sc.replace(timeout=0.2), **args)


@pytest.mark.slow
def test_table_II_adaptive_beats_naive(paper_sc):
    """Qualitative Table II: adaptive MOMP (95.2 %) succeeds far more often than naive (36 %), on paired
    seeds. Full grid, paper timeout; about a minute on two cores."""
    res = run_monte_carlo(paper_sc, ["naive", "adaptive"], runs=30, seed=1000, jobs=2, progress=False)
    s = res.summary["strategies"]
    assert s["adaptive"]["errors"] == s["naive"]["errors"] == 0
    assert s["adaptive"]["success_rate"] > s["naive"]["success_rate"]
    assert res.summary["paired"]["naive_vs_adaptive"]["p_value"] < 0.05
    # naive declares quickly (Table II: 27.5 s), adaptive takes longer (91.3 s)
    assert s["naive"]["mean_time_s"] < s["adaptive"]["mean_time_s"]
