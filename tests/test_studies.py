"""Smoke tests of the study scripts studies/solver_comparison.py and studies/horizon_length.py (tiny settings)."""

from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from momp_opt.solvers.base import PlanningProblem

REPO = Path(__file__).resolve().parents[1]
CONFIG = str(REPO / "configs" / "paper_sim.toml")


def _load(name: str):
    """The study module behind ``momp study NAME``."""
    return importlib.import_module(f"momp_opt.studies.{name}")


@pytest.fixture(scope="module")
def solver_comparison():
    return _load("solver_comparison")


@pytest.fixture(scope="module")
def horizon_length():
    return _load("horizon_length")


def _read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_sample_states_balances_phases_in_blocks(solver_comparison):
    def prob(w2):
        return PlanningProblem(np.zeros(3), np.eye(3), np.zeros(4), 1.0 - w2, w2, 20.0)

    # mission 0: 60 steps J2 then 40 steps J1; mission 1: J2 only (40 steps)
    missions = {0: [prob(1.0)] * 60 + [prob(0.0)] * 40, 1: [prob(1.0)] * 40}
    picks = solver_comparison.sample_states(missions, 20, block=5)
    assert len(picks) == len(set(picks)) == 20
    w2 = np.array([missions[s][k].w2 for s, k in picks])
    assert np.sum(w2 > 0) == 10 and np.sum(w2 == 0) == 10
    assert {s for s, _ in picks} == {0, 1}
    # blocks of consecutive steps: most picks follow their predecessor
    seeds = np.array([s for s, _ in picks])
    steps = np.array([k for _, k in picks])
    assert solver_comparison.warm_flags(seeds, steps).sum() >= 12
    # a phase that never occurs: everything from the other
    only = solver_comparison.sample_states({0: [prob(1.0)] * 30}, 8, block=4)
    assert len(only) == 8


def test_solver_comparison_smoke(solver_comparison, tmp_path, capsys):
    out = tmp_path / "sc"
    argv = ["--config", CONFIG, "--states", "6", "--seeds", "0-1", "--timeout", "3", "--block", "3",
            "--out", str(out)]
    assert solver_comparison.main(argv) == 0
    for name in ("beliefs.npz", "results.csv", "table.md", "gap_vs_time.png"):
        assert (out / name).is_file(), name
    data = solver_comparison.load_beliefs(out / "beliefs.npz")
    for key in ("mean", "cov", "anchor_state", "w1", "w2", "v_limit", "seed", "step", "strategy"):
        assert key in data
    assert data["w1"].size == 6 and data["cov"].shape[1:] == (data["mean"].shape[1],) * 2

    rows = _read_csv(out / "results.csv")
    assert set(solver_comparison.CSV_COLUMNS) <= set(rows[0])
    solvers = list(dict.fromkeys(r["solver"] for r in rows))
    assert len(solvers) == 9 and {"ipopt cold", "ipopt warm", "sqp cold", "sqp warm"} <= set(solvers)
    assert len(rows) == 6 * len(solvers)
    for r in rows:
        if int(r["any_feasible"]):
            assert float(r["violation"]) <= 1e-6, r
        assert float(r["gap_rel"]) >= 0.0
    finest = [r for r in rows if r["solver"] == "grid 80x288"]
    assert finest and all(float(r["gap_rel"]) >= 0.0 for r in finest)
    table = (out / "table.md").read_text()
    assert "| solver |" in table and "grid 20x72 (paper)" in table and "median gap" in table

    # a rerun reuses the saved states (same file content, evaluation repeated on them)
    before = (out / "beliefs.npz").read_bytes()
    capsys.readouterr()
    assert solver_comparison.main(argv[:-2] + ["--nlp", "", "--grids", "5x24", "--out", str(out)]) == 0
    assert "reusing 6 states" in capsys.readouterr().err
    assert (out / "beliefs.npz").read_bytes() == before


def test_horizon_length_smoke(horizon_length, tmp_path, capsys):
    out = tmp_path / "hl"
    argv = ["--config", CONFIG, "--runs", "1", "--horizons", "1", "--timeout", "2", "--jobs", "1", "--out", str(out)]
    assert horizon_length.main(argv) == 0
    for label in ("grid", "ipopt-N1"):
        summary = json.loads((out / label / "summary.json").read_text())
        assert summary["timeout"] == 2.0 and summary["runs"] == 1
        assert (out / label / "runs.csv").is_file()
    for name in ("table.md", "table.csv", "horizon_length.png"):
        assert (out / name).is_file(), name
    rows = _read_csv(out / "table.csv")
    assert [r["label"] for r in rows] == ["grid", "ipopt-N1"]
    assert set(horizon_length.TABLE_COLUMNS) <= set(rows[0])
    assert float(rows[1]["plan_ms_per_step"]) > 0.0
    assert float(rows[1]["mcnemar_p"]) == 1.0  # nobody succeeds within 2 s

    capsys.readouterr()
    assert horizon_length.main(argv) == 0  # resumable: both settings reloaded, nothing rerun
    err = capsys.readouterr().err
    assert "[grid] reusing" in err and "[ipopt-N1] reusing" in err and "running" not in err


def test_paired_time_test(horizon_length):
    ref = [{"seed": s, "status": "declared", "end_time": 50.0 + s} for s in range(8)]
    same = horizon_length.paired_time_test(ref, ref)
    assert same["n"] == 8 and same["p_value"] == 1.0 and same["median_diff_s"] == 0.0
    slower = [{"seed": s, "status": "declared", "end_time": 60.0 + 1.1 * s} for s in range(8)]
    res = horizon_length.paired_time_test(slower, ref)
    assert res["n"] == 8 and res["median_diff_s"] > 0 and res["p_value"] < 0.05
    none = horizon_length.paired_time_test([{"seed": 0, "status": "timeout", "end_time": 200.0}], ref)
    assert none["n"] == 0 and np.isnan(none["p_value"])


def test_benchmark_gsf_times_table2_variants_and_refuses_a_bad_one(tmp_path, capsys):
    """``momp study benchmark-gsf --variant``: a bad variant exits 2 with one line before any work; good
    ones are each flown as Table II (here 1 seed, a 3 s timeout) and written to the JSON."""
    bench = _load("benchmark_gsf")
    assert bench.main(["--variant", "x: estimator.gsf.iterations=0", "--table2-runs", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "estimator.gsf.iterations" in err[0]
    out = tmp_path / "b.json"
    rc = bench.main(["--components", "1", "--missions", "1", "--repeat", "1", "--table2-runs", "1", "--jobs", "1",
                     "--variant", "ekf: scenario.timeout=3.0",
                     "--variant", "gsf27: scenario.timeout=3.0, estimator.kind=gsf, estimator.gsf.uav_split=1",
                     "--json", str(out)])
    assert rc == 0
    rows = json.loads(out.read_text())["table2"]
    assert [r["estimator"] for r in rows] == ["ekf", "gsf27"]
    assert all(r["missions"] == 3 and r["wall_s"] > 0 for r in rows)


def test_a_variant_may_set_list_values():
    """Commas inside brackets belong to the value; the others separate assignments."""
    from momp_opt.studies.certificate import parse_variant

    label, sets = parse_variant('fit: solver=rollout, planner.rollout.terminal_cost=[1, 2.5, 3, 4], '
                                'planner.rollout.candidates=["direct", "mix"], estimator.kind="ekf"')
    assert label == "fit"
    assert sets == ["solver=rollout", "planner.rollout.terminal_cost=[1, 2.5, 3, 4]",
                    'planner.rollout.candidates=["direct", "mix"]', 'estimator.kind="ekf"']
