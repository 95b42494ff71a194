"""The ``momp`` command line: ``run`` and ``mc`` outputs, and config errors as exit code 2."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from conftest import PAPER_SIM

from momp_opt.cli import main
from momp_opt.config import load_scenario
from momp_opt.mission import run_mission

SCHEMA_STRATEGY_KEYS = {"success_rate", "success_ci95", "mean_time_s", "frmse_m", "frmsd_m", "declared_rate",
                        "declared_precision", "timeout_rate", "diverged", "mean_final_nees"}
RATE_KEYS = ("success_rate", "declared_rate", "timeout_rate")


def _short_config(tmp_path, timeout="2.0", extra=""):
    """paper_sim.toml with a short timeout and a coarse grid, written to a temporary file."""
    text = PAPER_SIM.read_text()
    text = text.replace("timeout = 200.0", f"timeout = {timeout}")
    text = text.replace("n_accel = 20", "n_accel = 5").replace("n_heading = 72", "n_heading = 12")
    text += extra
    path = tmp_path / "short.toml"
    path.write_text(text)
    sc = load_scenario(path)
    assert (sc.timeout, sc.planner.n_accel, sc.planner.n_heading) == (float(timeout), 5, 12)
    return path


@pytest.mark.parametrize("strategy", ["naive", "adaptive"])
def test_run_writes_mission_and_steps(tmp_path, capsys, strategy):
    cfg = _short_config(tmp_path)
    out = tmp_path / "run"
    assert main(["run", str(cfg), "--strategy", strategy, "--seed", "3", "--out", str(out)]) == 0
    mission = json.loads((out / "mission.json").read_text())
    ref = run_mission(load_scenario(cfg), strategy, 3)
    expected = ref.summary_row()
    assert set(mission) == set(expected)
    for k, v in expected.items():
        if k == "wall_time":
            continue
        if isinstance(v, float) and math.isnan(v):
            assert mission[k] is None, k  # strict JSON: NaN is written as null
        else:
            assert mission[k] == v, k
    with open(out / "steps.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == ref.steps + 1 == ref.record.t.size
    cols = ref.record.as_columns()
    assert list(rows[0]) == list(cols)
    for name in ("t", "est_x", "est_y", "true_x", "cov_xx", "stopping_bound"):
        got = np.array([float(r[name]) for r in rows])
        np.testing.assert_array_equal(got, cols[name])
    assert float(rows[-1]["est_x"]) == mission["final_est_x"]
    # stdout carries the same summary row
    printed = capsys.readouterr().out
    assert json.loads(printed)["seed"] == 3


def test_run_without_out_writes_nothing(tmp_path, capsys, monkeypatch):
    cfg = _short_config(tmp_path, timeout="0.5")
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(cfg), "--strategy", "momp"]) == 0
    assert json.loads(capsys.readouterr().out)["strategy"] == "momp"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["short.toml"]


def test_mc_writes_summary_with_schema(tmp_path, capsys):
    cfg = _short_config(tmp_path)
    out = tmp_path / "mc"
    code = main(["mc", str(cfg), "--runs", "2", "--jobs", "1", "--seed", "4", "--out", str(out), "--no-progress"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert {"runs", "seed", "config", "scenario", "strategies", "paired"} <= set(summary)
    assert summary["runs"] == 2 and summary["seed"] == 4
    assert summary["config"] == str(cfg)
    assert set(summary["strategies"]) == {"naive", "momp", "adaptive"}
    import importlib.metadata
    import platform

    import numpy
    env = summary["environment"]  # what the last bits of a closed loop depend on, recorded beside the results
    assert env["numpy"] == numpy.__version__ and env["python"] == platform.python_version()
    assert env["numba"] == importlib.metadata.version("numba") and env["machine"] == platform.machine()
    assert env["cpu"]
    for name, m in summary["strategies"].items():
        assert SCHEMA_STRATEGY_KEYS <= set(m), name
        for k in RATE_KEYS:
            assert 0.0 <= m[k] <= 1.0, (name, k)
        lo, hi = m["success_ci95"]
        assert 0.0 <= lo <= m["success_rate"] <= hi + 1e-12 and hi <= 1.0
        assert isinstance(m["diverged"], int) and 0 <= m["diverged"] <= 2
        assert 0.0 < m["mean_time_s"] <= 2.0 + 1e-9  # timed-out missions count at the timeout
    with open(out / "runs.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 3
    assert {int(r["seed"]) for r in rows} == {4, 5}
    assert {r["code_version"] for r in rows} == {env["code_version"]}
    assert "naive" in capsys.readouterr().out.lower()


def test_mc_strategy_subset(tmp_path):
    cfg = _short_config(tmp_path, timeout="0.5")
    out = tmp_path / "mc"
    assert main(["mc", str(cfg), "--runs", "1", "--jobs", "1", "--strategies", "adaptive,naive", "--out", str(out),
                 "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["strategies"]) == {"adaptive", "naive"}


@pytest.mark.parametrize("sub", [["run", "--strategy", "naive"], ["mc", "--runs", "1", "--no-progress"]])
def test_bad_config_exit_code_2(tmp_path, capsys, sub):
    cfg = _short_config(tmp_path, extra="\n")
    text = cfg.read_text().replace("q_a = 0.1", "q_a = -0.1")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    argv = [sub[0], str(bad), *sub[1:], "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "uav.q_a" in err
    assert not (tmp_path / "o").exists()


def test_missing_config_file_exit_code_2(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.toml"), "--strategy", "naive"]) == 2
    assert "nope.toml: file not found" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [
    ["mc", "cfg.toml", "--strategies", "naive,fast"],
    ["mc", "cfg.toml", "--runs", "0"],
    ["mc", "cfg.toml", "--seed", "-1"],
    ["run", "cfg.toml", "--strategy", "greedy"],
    ["run", "cfg.toml"],
])
def test_bad_arguments_are_usage_errors(argv, capsys):
    # argparse rejects malformed values (SystemExit 2); a strategy name is checked after --plugin
    # modules load, before the config is read (exit status 2, one line)
    try:
        code = main(argv)
    except SystemExit as info:
        code = info.code
    assert code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize(("strategy", "timeout"), [("momp", "20"), ("adaptive", "200")])
def test_run_says_how_close_in_one_line(tmp_path, capsys, strategy, timeout):
    """After the row, ``momp run`` says on stderr what the certificate grants: the declaration's d, else d*."""
    cfg = PAPER_SIM if timeout == "200" else _short_config(tmp_path, timeout=timeout)
    assert main(["run", str(cfg), "--strategy", strategy, "--seed", "3"]) == 0
    captured = capsys.readouterr()
    row = json.loads(captured.out)
    (line,) = captured.err.strip().splitlines()
    sc = load_scenario(cfg)
    d_star = f"d* = {row['certified_radius']:.1f} m"
    truth = f"(simulated truth: {row['final_distance']:.1f} m from the waypoint)"
    assert d_star in line and truth in line and "1 - alpha = 0.95" in line, line
    if row["status"] == "declared":
        assert line.startswith(f"declared at {row['end_time']:.1f} s: within d = {sc.d:g} m"), line
    else:
        assert row["status"] == "timeout", row
        assert line.startswith(f"no declaration by the timeout ({sc.timeout:.1f} s)"), line
