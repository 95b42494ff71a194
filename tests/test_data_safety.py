"""Nothing already computed is lost, results describe themselves, concurrent writers cooperate."""

from __future__ import annotations

import csv
import json
import re
import sqlite3
import subprocess
import sys

import pytest
from conftest import PAPER_SIM

from momp_opt.cli import main
from momp_opt.config import scenario_from_dict, scenario_to_dict
from momp_opt.study import RUN_COLUMNS, read_summary, results, run_monte_carlo, scenario_sha256


def _strict_json(text: str):
    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def tiny_mc(short_sc):
    sc = short_sc.replace(timeout=1.0)
    return sc, run_monte_carlo(sc, ["naive", "momp"], runs=2, seed=3, jobs=1, progress=False)


def test_summary_is_strict_json_and_reads_back_equal(tiny_mc, tmp_path):
    _, res = tiny_mc
    # nothing declares within 1 s: declared precision is undefined (NaN in memory)
    assert res.summary["strategies"]["naive"]["declared_precision"] != res.summary["strategies"]["naive"][
        "declared_precision"]
    out = res.write(tmp_path / "mc")
    doc = _strict_json((out / "summary.json").read_text())
    assert doc["strategies"]["naive"]["declared_precision"] is None
    assert json.dumps(read_summary(out), sort_keys=True) == json.dumps(res.summary, sort_keys=True)


def test_summary_describes_its_scenario(tiny_mc, tmp_path, monkeypatch):
    sc, res = tiny_mc
    out = res.write(tmp_path / "mc")
    monkeypatch.chdir(tmp_path)  # wherever a later command runs from
    doc = read_summary(out)
    again = scenario_from_dict(doc["scenario_config"])
    assert scenario_to_dict(again) == scenario_to_dict(sc)
    assert doc["config_sha256"] == scenario_sha256(sc) == scenario_sha256(again)


def test_runs_csv_has_one_schema_with_and_without_db(short_sc, tmp_path):
    sc = short_sc.replace(timeout=1.0)
    a = run_monte_carlo(sc, ["naive"], runs=2, seed=0, jobs=1, progress=False)
    b = run_monte_carlo(sc, ["naive"], runs=2, seed=0, jobs=1, progress=False, db=tmp_path / "r.sqlite")
    headers, bodies = [], []
    for name, res in (("mem", a), ("db", b)):
        res.write(tmp_path / name)
        with open(tmp_path / name / "runs.csv") as fh:
            rows = list(csv.reader(fh))
        headers.append(rows[0])
        bodies.append([dict(zip(rows[0], r, strict=True)) for r in rows[1:]])
    assert headers[0] == headers[1] == list(RUN_COLUMNS)
    for ra, rb in zip(*bodies, strict=True):
        for col in ("key", "seed", "strategy", "status", "end_time", "final_error", "horizon", "estimator"):
            assert ra[col] == rb[col], col


def test_mc_results_are_rescued_when_the_final_write_fails(tmp_path, monkeypatch, capsys):
    out = tmp_path / "mc"
    real_write = results.MonteCarloResult.write

    def write(self, where):
        if str(where) == str(out):
            raise OSError(28, "No space left on device")
        return real_write(self, where)

    monkeypatch.setattr(results.MonteCarloResult, "write", write)
    code = main(["mc", str(PAPER_SIM), "--runs", "1", "--strategies", "naive", "--jobs", "1", "--no-progress",
                 "--set", "scenario.timeout=1.0", "--set", "planner.n_accel=3", "--set", "planner.n_heading=8",
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1
    rescued = re.search(r"saved to (\S+) instead", err)
    assert rescued, err
    summary = read_summary(rescued.group(1))
    assert summary["runs"] == 1 and "naive" in summary["strategies"]


def test_mc_force_replaces_results(tmp_path, capsys):
    out = tmp_path / "mc"
    argv = ["mc", str(PAPER_SIM), "--runs", "1", "--strategies", "naive", "--jobs", "1", "--no-progress",
            "--set", "scenario.timeout=0.5", "--set", "planner.n_accel=3", "--set", "planner.n_heading=8",
            "--out", str(out)]
    assert main(argv) == 0
    assert main(argv) == 2 and "already holds results" in capsys.readouterr().err
    assert main([*argv, "--seed", "7", "--force"]) == 0
    assert read_summary(out)["seed"] == 7


def test_estimator_and_set_reach_the_missions(tmp_path):
    out = tmp_path / "mc"
    assert main(["mc", str(PAPER_SIM), "--runs", "1", "--strategies", "naive", "--jobs", "1", "--no-progress",
                 "--estimator", "ukf", "--set", "scenario.timeout=0.5", "--set", "planner.n_accel=3",
                 "--set", "planner.n_heading=8", "--out", str(out)]) == 0
    s = read_summary(out)
    assert s["estimator"] == "ukf"
    assert s["scenario_config"]["scenario"]["timeout"] == 0.5
    assert s["scenario_config"]["planner"]["n_accel"] == 3


def _sweep_file(tmp_path, name: str, count: int):
    f = tmp_path / f"{name}.toml"
    f.write_text(f'[sweep]\nname = "{name}"\nscenario = "{PAPER_SIM}"\nstrategies = ["naive", "adaptive"]\n'
                 f'seeds = {{start = 0, count = {count}}}\nbatch_size = 2\n[sweep.vary]\n"scenario.timeout" = [2.0]\n'
                 '"planner.n_accel" = [4]\n"planner.n_heading" = [12]\n')
    return f


def test_two_sweeps_started_together_on_a_new_database_share_the_work(tmp_path):
    total = 2 * 6
    pairs = []
    for trial in range(3):
        sweep_file = _sweep_file(tmp_path, f"race{trial}", 6)
        db = tmp_path / f"race{trial}.sqlite"
        cmd = [sys.executable, "-m", "momp_opt.cli", "sweep", str(sweep_file), "--db", str(db), "--jobs", "1",
               "--no-progress"]
        pairs.append((db, [subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                            text=True) for _ in range(2)]))
    for db, procs in pairs:
        ran = 0
        for p in procs:
            _, err = p.communicate(timeout=300)
            assert p.returncode == 0, err
            m = re.search(r"(\d+) missions already stored, (\d+) run now", err)
            assert m, err
            ran += int(m.group(2))
        assert ran == total, "a mission was flown twice (or not at all)"
        con = sqlite3.connect(db)
        n, distinct = con.execute("SELECT COUNT(*), COUNT(DISTINCT key) FROM missions").fetchone()
        con.close()
        assert n == distinct == total
