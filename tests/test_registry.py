"""User code plugs a strategy into the registry and flies it through missions, momp mc and sweeps."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import PAPER_SIM

from momp_opt.cli import main
from momp_opt.registry import STRATEGIES, Registry
from momp_opt.study import read_summary, run_monte_carlo

PLUGINS = Path(__file__).parent / "plugins"


@pytest.fixture
def plugin_path(monkeypatch):
    monkeypatch.syspath_prepend(str(PLUGINS))
    monkeypatch.setenv("PYTHONPATH", str(PLUGINS))  # for worker processes started fresh
    yield
    STRATEGIES.unregister("uncertainty-first")
    for name in [m for m in sys.modules if m == "uncertainty_first" or m.startswith("momp_plugin_")]:
        del sys.modules[name]


def test_registry_rules():
    reg = Registry("thing", {"a": "math:sqrt"})
    assert reg.get("a")(4.0) == 2.0  # built-ins resolve lazily from "module:attribute"
    with pytest.raises(ValueError, match="already registered"):
        reg.register("a", print)
    reg.register("b", print)
    assert reg.names() == ("a", "b") and "b" in reg
    with pytest.raises(ValueError, match="unknown name 'c'.*registered: a, b"):
        reg.get("c")
    with pytest.raises(ValueError, match="cannot be removed"):
        reg.unregister("a")
    with pytest.raises(ValueError, match="name must be"):
        reg.register("../x", print)


def test_a_registered_strategy_flies_through_monte_carlo(plugin_path, short_sc):
    sc = short_sc.replace(timeout=3.0)
    res = run_monte_carlo(sc, ["uncertainty-first", "adaptive"], runs=3, seed=0, jobs=2, progress=False,
                          plugins=["uncertainty_first"])
    assert set(res.summary["strategies"]) == {"uncertainty-first", "adaptive"}
    mine = [r for r in res.rows if r["strategy"] == "uncertainty-first"]
    assert len(mine) == 3 and all(r["status"] in ("declared", "timeout") for r in mine)
    # its weights differ from adaptive MOMP's only where (48) holds, which needs a narrow covariance:
    # early on both fly J2 only, so the same seeds start identically
    from momp_opt.mission import run_mission

    a = run_mission(sc, "adaptive", 0)
    u = run_mission(sc, "uncertainty-first", 0)
    ind = a.record.indicator
    first_switch = int(np.argmax(ind <= 0.0)) if (ind <= 0.0).any() else len(ind)
    n = min(first_switch, len(u.record.t), len(a.record.t))
    assert n > 0
    assert np.array_equal(a.record.input[:n - 1], u.record.input[:n - 1])


def test_a_registered_strategy_runs_through_the_command_line(plugin_path, tmp_path, capsys):
    out = tmp_path / "mc"
    # a plugin given as a file, as a user would (a module name needs PYTHONPATH)
    code = main(["mc", str(PAPER_SIM), "--plugin", str(PLUGINS / "uncertainty_first.py"), "--strategies",
                 "uncertainty-first,naive",
                 "--runs", "2", "--jobs", "2", "--no-progress", "--set", "scenario.timeout=2.0",
                 "--set", "planner.n_accel=4", "--set", "planner.n_heading=12", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    assert set(read_summary(out)["strategies"]) == {"uncertainty-first", "naive"}


def test_an_unknown_strategy_or_plugin_is_one_line(capsys):
    assert main(["mc", str(PAPER_SIM), "--strategies", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0] and "registered: naive, momp, adaptive" in err[0]
    assert main(["mc", str(PAPER_SIM), "--plugin", "no_such_module_xyz"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--plugin no_such_module_xyz" in err[0]


def test_a_sweep_file_names_its_plugins(plugin_path, tmp_path, capsys):
    sweep = tmp_path / "mine.toml"
    sweep.write_text(f'[sweep]\nname = "mine"\nscenario = "{PAPER_SIM}"\nplugins = ["uncertainty_first"]\n'
                     'strategies = ["uncertainty-first"]\nseeds = {start = 0, count = 2}\n'
                     '[sweep.vary]\n"scenario.timeout" = [2.0]\n"planner.n_accel" = [4]\n"planner.n_heading" = [12]\n')
    db = tmp_path / "mine.sqlite"
    assert main(["sweep", str(sweep), "--db", str(db), "--jobs", "2", "--no-progress"]) == 0
    from momp_opt.study import ResultStore

    with ResultStore(db, create=False) as st:
        rows = st.missions()
    assert len(rows) == 2 and {r["strategy"] for r in rows} == {"uncertainty-first"}
    assert all(r["status"] != "error" for r in rows)


def test_a_registered_planner_runs_through_the_command_line(tmp_path, capsys):
    from momp_opt.registry import PLANNERS

    out = tmp_path / "mc"
    try:
        code = main(["mc", str(PAPER_SIM), "--plugin", str(PLUGINS / "toy_planner.py"), "--solver", "toy",
                     "--strategies", "naive", "--runs", "2", "--jobs", "2", "--no-progress",
                     "--set", "scenario.timeout=2.0", "--out", str(out)])
        assert code == 0, capsys.readouterr().err
        s = read_summary(out)
        assert s["solver"] == "toy" and s["strategies"]["naive"]["runs"] == 2
    finally:
        if "toy" in PLANNERS:
            PLANNERS.unregister("toy")
        for name in [m for m in sys.modules if m.startswith("momp_plugin_") or m == "toy_planner"]:
            del sys.modules[name]
    assert main(["mc", str(PAPER_SIM), "--solver", "toy"]) == 2
    assert "--solver: unknown toy" in capsys.readouterr().err


def test_a_registered_strategy_flies_in_lockstep(plugin_path, short_sc, capfd):
    """A user strategy is batched like the paper's three (no lockstep failure and one-by-one rerun)."""
    import uncertainty_first  # noqa: F401  (registers it)

    from momp_opt.mission import run_lockstep, run_mission

    sc = short_sc.replace(timeout=2.0)
    batch = run_lockstep(sc, [("uncertainty-first", 0), ("uncertainty-first", 1)])
    for seed, res in enumerate(batch):
        one = run_mission(sc, "uncertainty-first", seed)
        assert (res.status, res.steps, res.final_error) == (one.status, one.steps, one.final_error)
    run_monte_carlo(sc, ["uncertainty-first"], runs=2, seed=0, jobs=1, progress=False)
    assert "lockstep batch raised" not in capfd.readouterr().err
