"""Bad input gets one clear line naming the file or field, exit status 2, before any work.

Every case runs the real ``momp`` entry point in-process: a traceback would fail the test, and a
case that reaches the missions fails through the ``no_work`` fixture.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
from conftest import PAPER_SIM

from momp_opt.cli import app, main
from momp_opt.study import ResultStore, StoreError, executors, results
from momp_opt.study.store import _sqlite_problem

CORPUS = Path(__file__).parent / "bad_inputs"


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if any mission would be flown."""

    def refuse(*args, **kwargs):
        raise AssertionError("work started before the input was validated")

    monkeypatch.setattr(executors, "run_units", refuse)


def run_cli(argv: list[str], capsys) -> tuple[int, list[str]]:
    code = main(argv)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    return code, err


CASES = {
    "config not UTF-8": (["mc", str(CORPUS / "not_utf8.toml"), "--runs", "1"], ["not_utf8.toml", "UTF-8"]),
    "config is a directory": (["mc", str(CORPUS), "--runs", "1"], ["bad_inputs", "is a directory"]),
    "config missing": (["run", str(CORPUS / "nope.toml"), "--strategy", "naive"], ["nope.toml", "not found"]),
    "grid too large": (["mc", str(CORPUS / "huge_grid.toml"), "--runs", "1"], ["planner.n_accel", "50,000"]),
    "--set grid too large": (["mc", str(PAPER_SIM), "--set", "planner.n_heading=40000"],
                             ["planner.n_heading", "50,000"]),
    "--set without =": (["mc", str(PAPER_SIM), "--set", "planner.n_accel"], ["--set", "planner.n_accel"]),
    "--set unknown table": (["run", str(PAPER_SIM), "--strategy", "naive", "--set", "foo.bar=1"],
                            ["--set foo.bar", "unknown scenario table"]),
    "--set unknown field": (["mc", str(PAPER_SIM), "--set", "planner.n_acel=3"], ["planner", "n_acel"]),
    "--set bad value": (["mc", str(PAPER_SIM), "--set", "uav.q_a=-1"], ["uav.q_a", "-1"]),
    "--seed beyond SQLite": (["mc", str(PAPER_SIM), "--runs", "2", "--seed", str(2**63 - 1)],
                             ["--seed", "9223372036854775807"]),
    "--runs too many": (["mc", str(PAPER_SIM), "--runs", "1000000000000"], ["--runs", "1,000,000"]),
    "--set rbpf particles beyond the memory limit": (
        ["mc", str(PAPER_SIM), "--estimator", "rbpf", "--set", "estimator.rbpf.particles=1000000000", "--runs", "1"],
        ["paper_sim.toml", "estimator.rbpf.particles", "1,000,000,000", "1.2 TiB", "limit 1 GiB",
         "largest accepted count for this scenario is 828,504"]),
    "run --set rbpf initial particles beyond the memory limit": (
        ["run", str(PAPER_SIM), "--strategy", "adaptive", "--set", "estimator.rbpf.initial_particles=100000000"],
        ["estimator.rbpf.initial_particles", "100,000,000", "limit 1 GiB"]),
    "sweep name with a path": (["sweep", str(CORPUS / "sweep_name_traversal.toml")], ["sweep.name", "../../x"]),
    "sweep seed count": (["sweep", str(CORPUS / "sweep_huge_count.toml")], ["sweep.seeds.count", "1,000,000"]),
    "sweep seed overflow": (["sweep", str(CORPUS / "sweep_seed_overflow.toml")],
                            ["sweep.seeds", "9223372036854775807"]),
    "sweep not UTF-8": (["sweep", str(CORPUS / "sweep_not_utf8.toml")], ["sweep_not_utf8.toml", "UTF-8"]),
    "timeout beyond the mission memory": (["mc", str(CORPUS / "huge_timeout.toml"), "--runs", "1"],
                                          ["huge_timeout.toml", "scenario.timeout", "46.3 GiB",
                                           "largest accepted timeout for this scenario is 13,502.7 s"]),
    "--set timeout beyond the mission memory": (["run", str(PAPER_SIM), "--strategy", "naive", "--set",
                                                 "scenario.timeout=1e12"], ["scenario.timeout", "13,502.7 s"]),
    "--set integer beyond float": (["mc", str(PAPER_SIM), "--set", "scenario.timeout=1" + "0" * 400],
                                   ["scenario.timeout", "401 digits"]),
    "config nested too deeply": (["mc", str(CORPUS / "deep_waypoint.toml"), "--runs", "1"],
                                 ["deep_waypoint.toml", "line 14 (mission.waypoint)", "5,000 levels"]),
    "--set nested too deeply": (["mc", str(PAPER_SIM), "--set", "mission.waypoint=" + "[" * 20000 + "]" * 20000],
                                ["--set mission.waypoint", "20,000 levels"]),
    "--set negative SOP index": (["mc", str(PAPER_SIM), "--set", "sop[-1].measurement_variance=1"],
                                 ["--set sop[-1].measurement_variance", "sop[0] to sop[2]"]),
    "sweep seeds nested too deeply": (["sweep", str(CORPUS / "sweep_deep_seeds.toml")],
                                      ["sweep_deep_seeds.toml", "sweep.seeds", "5,000 levels"]),
    "sweep of too many cells": (["sweep", str(CORPUS / "sweep_huge_vary.toml")],
                                ["sweep.vary.planner.stop_inflation", "3,200,000 cells", "10,000"]),
    "family of too many environments": (["sweep", str(CORPUS / "sweep_huge_family.toml")],
                                        ["family.environments", "10,000", "1000000000"]),
    "family of too many SOPs": (["sweep", str(CORPUS / "sweep_many_sops.toml")], ["family.n_sops", "64", "1000"]),
    "family beyond the mission memory": (["sweep", str(CORPUS / "sweep_family_memory.toml")],
                                         ["family.n_sops", "64 unknown SOPs", "1,372.5 s"]),
    "--plugin that calls sys.exit": (["mc", str(PAPER_SIM), "--runs", "1", "--plugin", str(CORPUS / "plugin_exits.py")],
                                     ["--plugin", "plugin_exits.py", "sys.exit(3)"]),
    "sweep --plugin that calls sys.exit": (["sweep", str(PAPER_SIM.parent / "sweeps" / "smoke.toml"), "--plugin",
                                            str(CORPUS / "plugin_exits.py")], ["plugin_exits.py", "sys.exit(3)"]),
    "results of a missing database": (["results", str(CORPUS / "nope.sqlite")], ["nope.sqlite", "does not exist"]),
    "results of a directory": (["results", str(CORPUS)], ["bad_inputs", "is a directory"]),
    "--out empty": (["mc", str(PAPER_SIM), "--runs", "1", "--out", ""], ["--out ''", "empty path"]),
    "run --out empty": (["run", str(PAPER_SIM), "--strategy", "naive", "--out", ""], ["--out ''", "empty path"]),
    "mc --db empty": (["mc", str(PAPER_SIM), "--runs", "1", "--db", ""], ["--db ''", "empty path"]),
    "sweep --db empty": (["sweep", str(PAPER_SIM.parent / "sweeps" / "smoke.toml"), "--db", ""],
                         ["--db ''", "empty path"]),
    "report --out empty": (["report", str(CORPUS / "empty_results.sqlite"), "--out", ""], ["--out ''", "empty path"]),
    "--export empty": (["results", str(CORPUS / "empty_results.sqlite"), "--export", ""],
                       ["--export ''", "empty path", "--export ."]),
    "--csv through a file": (["results", str(CORPUS / "empty_results.sqlite"), "--csv",
                              str(CORPUS / "README.md" / "x.csv")], ["--csv", "README.md' is a file, not a directory"]),
    "--scheduler not an address": (["mc", str(PAPER_SIM), "--runs", "1", "--out", "/tmp/momp-bad-input-scheduler",
                                    "--scheduler", "not-an-address"], ["--scheduler 'not-an-address'", "HOST:PORT"]),
    "--scheduler port out of range": (["sweep", str(PAPER_SIM.parent / "sweeps" / "smoke.toml"), "--db",
                                       "/tmp/momp-bad-input-scheduler.sqlite", "--scheduler", "tcp://host:99999"],
                                      ["--scheduler 'tcp://host:99999'"]),
    "--csv into /proc": (["results", str(CORPUS / "empty_results.sqlite"), "--csv", "/proc/x.csv"],
                         ["--csv /proc/x.csv", "cannot write there"]),
    "--parquet a directory": (["results", str(CORPUS / "empty_results.sqlite"), "--parquet", str(CORPUS)],
                              ["--parquet", "is a directory"]),
    "--export through a file": (["results", str(CORPUS / "empty_results.sqlite"), "--export",
                                 str(CORPUS / "README.md" / "x")], ["--export", "README.md"]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_is_one_line_and_exit_2(name, capsys, no_work):
    argv, needles = CASES[name]
    code, err = run_cli(argv, capsys)
    assert code == 2, (name, err)
    assert len(err) == 1, err
    for needle in needles:
        assert needle in err[0], (needle, err[0])


def test_out_that_is_a_file_is_refused_before_any_mission(tmp_path, capsys, no_work):
    existing = tmp_path / "taken"
    existing.write_text("precious")
    code, err = run_cli(["mc", str(PAPER_SIM), "--runs", "1", "--out", str(existing)], capsys)
    assert code == 2 and len(err) == 1 and "taken" in err[0] and "not a directory" in err[0]
    assert existing.read_text() == "precious"
    code, err = run_cli(["run", str(PAPER_SIM), "--strategy", "naive", "--out", str(existing)], capsys)
    assert code == 2 and "not a directory" in err[0]


def test_out_holding_results_is_not_replaced_without_force(tmp_path, capsys, no_work):
    out = tmp_path / "mc"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    code, err = run_cli(["mc", str(PAPER_SIM), "--runs", "1", "--out", str(out)], capsys)
    assert code == 2 and "already holds results" in err[0] and "--force" in err[0]
    assert (out / "summary.json").read_text() == "{}"


def test_out_that_cannot_be_created_is_refused_before_any_mission(capsys, no_work):
    # /proc refuses new directories even to root, unlike a chmod-ed directory
    code, err = run_cli(["mc", str(PAPER_SIM), "--runs", "1", "--out", "/proc/momp-test-out"], capsys)
    assert code == 2 and len(err) == 1 and "/proc/momp-test-out" in err[0] and "cannot write" in err[0]


def test_db_that_cannot_be_created_is_one_line(capsys, no_work):
    code, err = run_cli(["mc", str(PAPER_SIM), "--runs", "1", "--out", "/dev/null/x", "--db", "/proc/m.sqlite"],
                        capsys)
    assert code == 2 and len(err) == 1


def test_db_in_an_unwritable_place_is_refused(capsys, no_work, tmp_path):
    code, err = run_cli(["mc", str(PAPER_SIM), "--runs", "1", "--out", str(tmp_path / "o"), "--db",
                         "/proc/momp.sqlite"], capsys)
    assert code == 2 and len(err) == 1 and "/proc/momp.sqlite" in err[0]


def test_sqlite_refusals_are_named():
    """The real errors SQLite raises for a read-only or full database become one line naming the file."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "x.sqlite"
        sqlite3.connect(path).execute("CREATE TABLE t (x)").connection.commit()
        ro = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        with pytest.raises(sqlite3.OperationalError) as exc:
            ro.execute("INSERT INTO t VALUES (1)")
        ro.close()
        msg = _sqlite_problem(path, exc.value)
        assert "read-only" in msg and str(path) in msg


def test_full_disk_mid_sweep_keeps_what_was_stored(tmp_path):
    """A database that fills up raises StoreError naming it; the missions stored before stay."""
    db = tmp_path / "full.sqlite"
    store = ResultStore(db)
    row = {"seed": 0, "strategy": "naive", "status": "declared"}
    assert store.add_mission("k0", row)
    pages = store._conn.execute("PRAGMA page_count").fetchone()[0]
    store._conn.execute(f"PRAGMA max_page_count = {pages}")  # what a full disk looks like to SQLite
    with pytest.raises(StoreError, match="disk is full") as exc:
        for i in range(1, 200):
            store.add_mission(f"k{i}", row | {"seed": i, "error": "x" * 4000})
    assert str(db) in str(exc.value) and "rerun to resume" in str(exc.value)
    stored = store.count()
    store.close()
    with ResultStore(db, create=False) as again:
        assert again.count() == stored >= 1


def test_unreachable_scheduler_is_one_line(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(executors, "SCHEDULER_TIMEOUT_S", 1)
    code, err = run_cli(["mc", str(PAPER_SIM), "--runs", "1", "--strategies", "naive", "--no-progress",
                         "--out", str(tmp_path / "o"), "--scheduler", "tcp://127.0.0.1:9"], capsys)
    assert code == 2 and len(err) == 1
    assert "tcp://127.0.0.1:9" in err[0] and "no mission was run" in err[0]


@pytest.mark.parametrize("command", ["report", "plot study"])
def test_summary_nested_too_deeply_is_one_line(command, tmp_path, capsys):
    code, err = run_cli([*command.split(), str(CORPUS / "deep_results"), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and len(err) == 1, err
    assert "deep_results/summary.json" in err[0] and "nested too deeply" in err[0]


def test_truncated_summary_names_the_file():
    with pytest.raises(results.ResultsError, match="summary.json.*not valid JSON"):
        results.read_summary(CORPUS / "truncated_results")


@pytest.mark.parametrize("command", [["results"], ["report", "--out", "report.html"]])
def test_an_empty_database_says_so_alike_in_results_and_report(command, tmp_path, capsys, monkeypatch):
    """A valid database with no mission yet is no bad input: status 1 and the same line from both readers."""
    monkeypatch.chdir(tmp_path)
    db = CORPUS / "empty_results.sqlite"
    code, err = run_cli([command[0], str(db), *command[1:]], capsys)
    assert code == 1 and err == [f"momp: {db}: the database holds no missions yet (nothing to show or export)"]
    assert not (tmp_path / "report.html").exists()


def test_help_states_defaults_and_has_no_markup(capsys):
    for argv in (["mc", "--help"], ["run", "--help"], ["sweep", "--help"], ["--help"]):
        with pytest.raises(SystemExit):
            main(argv)
        text = capsys.readouterr().out
        assert "``" not in text and ":func:" not in text, argv
    with pytest.raises(SystemExit):
        main(["mc", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: 500)" in text and "(default: results/mc)" in text and "(default: grid)" in text


def _help_commands() -> list[list[str]]:
    from momp_opt.studies import STUDIES

    figures = ["mission", "indicator", "bounds", "figures", "study", "nees", "solvers", "experiment"]
    return ([[], ["mc"], ["run"], ["sweep"], ["results"], ["plot"], ["report"], ["study"]]
            + [["plot", f] for f in figures] + [["study", s] for s in STUDIES])


@pytest.mark.parametrize("command", _help_commands(), ids=lambda c: " ".join(c) or "momp")
def test_help_states_each_default_once(command, capsys):
    """No option's help reads "(default 0) (default: 0)": a default the text states is not appended again."""
    import re

    with pytest.raises(SystemExit) as exc:
        main([*command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert exc.value.code == 0
    assert not re.findall(r"\(default[^()]*\)[^()]{0,3}\(default", text), text
    if command[:1] == ["study"] and command[1:]:
        assert "(default: " in text  # every study states its defaults


def test_version(capsys):
    from momp_opt import __version__

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and __version__ in capsys.readouterr().out


def test_check_destination_probe_leaves_nothing(tmp_path):
    out = tmp_path / "new" / "dir"
    assert app.check_destination(out, "summary.json", force=False) is None
    assert list(tmp_path.iterdir()) == []  # the directories made for the probe are gone: a failed run leaves none
    (tmp_path / "there").mkdir()
    assert app.check_destination(tmp_path / "there", "summary.json", force=False) is None
    assert (tmp_path / "there").is_dir() and list((tmp_path / "there").iterdir()) == []


@pytest.mark.parametrize("argv, needle", [
    (["plot", "mission", str(PAPER_SIM), "--out", "x.md"], "name an image file"),
    (["plot", "mission", str(PAPER_SIM), "--out", "noext"], "name an image file"),
    (["plot", "indicator", str(PAPER_SIM), "--out", str(PAPER_SIM / "x.png")], "is a file, not a directory"),
    (["plot", "figures", str(PAPER_SIM), "--out", str(PAPER_SIM)], "exists and is not a directory"),
    (["plot", "study", str(CORPUS), "--out", str(PAPER_SIM)], "exists and is not a directory"),
])
def test_a_figure_destination_is_checked_before_any_work(argv, needle, capsys, monkeypatch):
    from momp_opt.plots import mission

    monkeypatch.setattr(mission, "fly_missions", lambda *a, **k: pytest.fail("flew before checking --out"))
    code, err = run_cli(argv, capsys)
    assert code == 2 and len(err) == 1 and needle in err[0], err


@pytest.mark.parametrize("argv, needle", [
    (["plot", "--dpi", "100000", "study", str(CORPUS), "--out", "x"], "--dpi: expected an integer from 1 to 1,200"),
    (["plot", "study", str(CORPUS), "--out", "x", "--dpi", "100000"], "--dpi: expected an integer from 1 to 1,200"),
    (["plot", "mission", str(PAPER_SIM), "--out", "x.png", "--dpi", "0"], "--dpi: expected an integer from 1"),
    (["plot", "bounds", str(PAPER_SIM), "--out", "x.png", "--samples", "1000000000"],
     "--samples: expected an integer from 1 to 1,000"),
    (["plot", "experiment", str(PAPER_SIM), "--runs", "1000000000000"], "--runs: expected an integer from 0 to "
                                                                        "1,000,000"),
])
def test_figure_size_options_are_bounded_in_the_argument_type(argv, needle, capsys):
    """A size option beyond its bound is an argparse error (one line, status 2) before anything is drawn."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert exc.value.code == 2 and len(err) == 1 and needle in err[0], err


@pytest.mark.parametrize("command", ["report", "plot study"])
def test_truncated_runs_csv_counts_the_fields_it_has(command, tmp_path, capsys):
    code, err = run_cli([*command.split(), str(CORPUS / "truncated_runs"), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and len(err) == 1, err
    assert err[0] == f"momp: {CORPUS / 'truncated_runs' / 'runs.csv'}: line 3: 21 fields where the header has 37 " \
                     "(truncated?)"


@pytest.mark.parametrize("name, message", [
    ("huge_grid.toml", "not a solver comparison results.csv (column 'solver' missing)"),
    ("deep_results/summary.json", "not a solver comparison results.csv (column 'solver' missing)"),
    ("not_utf8.toml", "not a solver comparison results.csv (not UTF-8 text"),
    ("truncated_runs", "cannot be read"),
])
def test_plot_solvers_on_another_file_names_it(name, message, tmp_path, capsys):
    code, err = run_cli(["plot", "solvers", str(CORPUS / name), "--out", str(tmp_path / "s.png")], capsys)
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith(f"momp: {CORPUS / name}: {message}"), err


# ------------------------------------------------------- momp study NAME: --runs and destinations (issue 34)

# What starts the work of each study: replaced by a refusal, so a case that gets past validation fails.
STUDY_WORK = {
    "rollout_terminal": ["log_mission"], "reachability": ["greedy_paths", "best_arrival"],
    "benchmark_gsf": ["step_costs", "table2_times"], "benchmark_long_horizon": ["replan_times"],
    "benchmark_step": ["record_mission"], "nlp_timing": ["record_problems"], "certificate": ["run_variant"],
    "honesty": ["run_variant"], "estimator_consistency": ["run_config"], "horizon_length": ["run_setting"],
    "solver_comparison": ["record_beliefs"], "benchmark_mc": ["run_mode", "run_before"],
    "benchmark_executors": ["run_sweep"],
}


@pytest.fixture
def no_study_work(monkeypatch):
    """Fail the test if any study would start flying, recording or timing."""
    import importlib

    def refuse(*args, **kwargs):
        raise AssertionError("the study started before its input was validated")

    for module, names in STUDY_WORK.items():
        mod = importlib.import_module(f"momp_opt.studies.{module}")
        for name in names:
            monkeypatch.setattr(mod, name, refuse)


HUGE = "1000000000000"
THROUGH_A_FILE = str(CORPUS / "README.md" / "x.json")  # its directory would be a file
CONFIG = ["--config", str(PAPER_SIM)]
STUDY_CASES = {
    # --runs: momp mc's rule (at most 1,000,000 missions per strategy) for every study
    "rollout-terminal --runs": (["rollout-terminal", *CONFIG, "--runs", HUGE], ["--runs 1000000000000", "1,000,000"]),
    "certificate --runs": (["certificate", *CONFIG, "--variant", "grid:", "--runs", HUGE], ["--runs", "1,000,000"]),
    "horizon-v2 --runs": (["horizon-v2", *CONFIG, "--variant", "grid:", "--runs", HUGE], ["--runs", "1,000,000"]),
    "honesty --runs": (["honesty", str(PAPER_SIM), "--runs", HUGE], ["--runs", "1,000,000"]),
    "estimator-consistency --runs": (["estimator-consistency", *CONFIG, "--runs", HUGE], ["--runs", "1,000,000"]),
    "estimator-consistency --calibration-runs": (["estimator-consistency", *CONFIG, "--calibration-runs", HUGE],
                                                 ["--calibration-runs", "1,000,000"]),
    "estimator-consistency --kappa-runs": (["estimator-consistency", *CONFIG, "--kappa-runs", HUGE],
                                           ["--kappa-runs", "1,000,000"]),
    "horizon-length --runs": (["horizon-length", *CONFIG, "--runs", HUGE], ["--runs", "1,000,000"]),
    "benchmark-mc --runs": (["benchmark-mc", str(PAPER_SIM), "--runs", HUGE], ["--runs", "1,000,000"]),
    "benchmark-executors --runs": (["benchmark-executors", *CONFIG, "--runs", HUGE], ["--runs", "1,000,000"]),
    "benchmark-gsf --table2-runs": (["benchmark-gsf", *CONFIG, "--table2-runs", HUGE], ["--table2-runs", "1,000,000"]),
    "reachability --greedy-seeds": (["reachability", *CONFIG, "--arrivals", "5", "--greedy-seeds", HUGE],
                                    ["--greedy-seeds", "1,000,000"]),
    "certificate --seed beyond SQLite": (["certificate", *CONFIG, "--variant", "grid:", "--runs", "2", "--seed",
                                          str(2**63 - 1)], ["--seed 9223372036854775807 with --runs 2"]),
    "certificate --seed negative": (["certificate", *CONFIG, "--variant", "grid:", "--seed", "-1"], ["--seed -1"]),
    # a file destination: checked before any work (its directory is a file here)
    "rollout-terminal --json": (["rollout-terminal", *CONFIG, "--runs", "4", "--json", THROUGH_A_FILE],
                                ["--json", "README.md' is a file, not a directory"]),
    "reachability --json": (["reachability", *CONFIG, "--arrivals", "5", "--json", THROUGH_A_FILE],
                            ["--json", "is a file, not a directory"]),
    "benchmark-gsf --json": (["benchmark-gsf", *CONFIG, "--json", THROUGH_A_FILE], ["--json", "is a file"]),
    "benchmark-long-horizon --json": (["benchmark-long-horizon", *CONFIG, "--horizons", "5", "--json",
                                       THROUGH_A_FILE], ["--json", "is a file"]),
    "benchmark-step --json": (["benchmark-step", str(PAPER_SIM), "--json", THROUGH_A_FILE], ["--json", "is a file"]),
    "benchmark-step --json a directory": (["benchmark-step", str(PAPER_SIM), "--json", str(CORPUS)],
                                          ["--json", "is a directory"]),
    "nlp-timing --out": (["nlp-timing", *CONFIG, "--out", THROUGH_A_FILE], ["--out", "is a file"]),
    "solver-comparison --beliefs": (["solver-comparison", *CONFIG, "--out", "/tmp/momp-bad-input-solvers",
                                     "--beliefs", THROUGH_A_FILE], ["--beliefs", "is a file"]),
    # a results directory: checked before any work
    "certificate --out": (["certificate", *CONFIG, "--variant", "grid:", "--out", str(PAPER_SIM)],
                          ["--out", "exists and is not a directory"]),
    "horizon-v2 --out": (["horizon-v2", *CONFIG, "--variant", "grid:", "--out", str(PAPER_SIM)],
                         ["--out", "exists and is not a directory"]),
    "honesty --out": (["honesty", str(PAPER_SIM), "--out", str(PAPER_SIM)], ["--out", "not a directory"]),
    "estimator-consistency --out": (["estimator-consistency", *CONFIG, "--out", str(PAPER_SIM)],
                                    ["--out", "not a directory"]),
    "horizon-length --out": (["horizon-length", *CONFIG, "--out", str(PAPER_SIM)], ["--out", "not a directory"]),
    "solver-comparison --out": (["solver-comparison", *CONFIG, "--out", str(PAPER_SIM)], ["--out", "not a directory"]),
    "benchmark-mc --out": (["benchmark-mc", str(PAPER_SIM), "--out", str(PAPER_SIM)], ["--out", "not a directory"]),
    "benchmark-executors --out into /proc": (["benchmark-executors", *CONFIG, "--out", "/proc/momp-x"],
                                             ["--out /proc/momp-x", "cannot write there"]),
}


@pytest.mark.parametrize("name", list(STUDY_CASES))
def test_study_refuses_bad_runs_and_destinations_in_one_line(name, capsys, no_study_work):
    """``momp study NAME``: an absurd run count or an unwritable --json / --out is one line naming the option
    and the value, exit status 2, before any mission flies (it used to fly all of them first)."""
    argv, needles = STUDY_CASES[name]
    code, err = run_cli(["study", *argv], capsys)
    assert code == 2, (name, err)
    assert len(err) == 1, err
    assert err[0].startswith(f"momp study {argv[0]}: error: "), err[0]
    for needle in needles:
        assert needle in err[0], (needle, err[0])


def test_study_json_into_a_missing_directory_is_written(tmp_path, capsys):
    """``--json DIR/missing/x.json``: the directory is created and the numbers written (the write used to raise
    after every mission had flown)."""
    out = tmp_path / "missing" / "x.json"
    code = main(["study", "rollout-terminal", "--config", str(PAPER_SIM), "--runs", "4", "--every", "50",
                 "--set", "scenario.timeout=3.0", "--json", str(out)])
    assert code == 0, capsys.readouterr().err
    import json

    assert json.loads(out.read_text())["seeds"] == [10000, 10003]


def test_study_write_that_fails_after_the_run_is_one_line_and_kept(tmp_path, monkeypatch):
    """A destination that fails at the end anyway (a disk filled meanwhile) loses nothing: one line says where
    the text went instead."""
    from momp_opt import io
    from momp_opt.studies import write_output

    def full(path, write):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(io, "write_file", full)
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    line = write_output(tmp_path / "x.json", '{"kept": true}', "--json")
    assert "--json" in line and "writing failed after the run (No space left on device)" in line
    rescued = line.split("it was saved to ")[1].removesuffix(" instead")
    assert Path(rescued).read_text() == '{"kept": true}' and not (tmp_path / "x.json").exists()
