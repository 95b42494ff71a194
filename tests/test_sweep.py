"""Sweeps: validation, expansion, resumability after SIGKILL, executor independence, failures."""

from __future__ import annotations

import json
import math
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from momp_opt import mission as simulation
from momp_opt.config import ConfigError, load_scenario, scenario_from_dict, scenario_to_dict
from momp_opt.study import (
    FamilySpec,
    ResultStore,
    cell_summaries,
    config_hash,
    export_cells,
    family_from_dict,
    load_sweep,
    mission_key,
    run_sweep,
    single_cell_sweep,
    sweep_from_dict,
)

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "configs" / "paper_sim.toml"


def _doc(**sweep) -> dict:
    base = {"name": "t", "scenario": str(PAPER), "strategies": ["naive", "adaptive"], "solvers": ["grid"],
            "horizons": [1], "seeds": {"start": 3, "count": 4}, "vary": {"scenario": {"timeout": [4.0]}}}
    base.update(sweep)
    return {"sweep": base}


def _summaries(db) -> str:
    with ResultStore(db, create=False) as st:
        return json.dumps([r.summary for r in cell_summaries(st)], sort_keys=True, default=str)


# ------------------------------------------------------------------ spec and validation


def test_expansion_cells_labels_and_keys():
    spec = sweep_from_dict(_doc(estimators=["ekf", "ukf"], solvers=["grid", "sqp"], horizons=[1, 3]))
    # grid is greedy: (grid, 3) is dropped; ekf/ukf x {grid-1, sqp-1, sqp-3}
    assert len(spec.cells) == 6
    assert spec.skipped == ("grid with horizon 3 (the grid planner is greedy)",)
    assert {(c.solver, c.horizon, c.scenario.estimator.kind) for c in spec.cells} == {
        (s, h, e) for e in ("ekf", "ukf") for s, h in (("grid", 1), ("sqp", 1), ("sqp", 3))}
    assert all(c.scenario.timeout == 4.0 for c in spec.cells)
    assert spec.seeds == (3, 4, 5, 6)
    assert spec.n_missions == 6 * 2 * 4 == len(spec.tasks())
    assert len({c.config_hash for c in spec.cells}) == 6
    assert spec.cells[0].label == "paper_sim|grid|N1|ekf|scenario.timeout=4.0"


def test_config_hash_is_content_not_path():
    sc = load_scenario(PAPER)
    again = scenario_from_dict(scenario_to_dict(sc), source="elsewhere.toml")
    assert config_hash(sc, "grid", 1) == config_hash(again, "grid", 1)
    assert config_hash(sc, "grid", 1) != config_hash(sc.replace(timeout=10.0), "grid", 1)
    assert config_hash(sc, "sqp", 1) != config_hash(sc, "sqp", 2)
    assert mission_key("abc", "naive", 7) == "abc:naive:7"


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"strategies": ["naive", "fast"]}, "sweep.strategies"),
        ({"solvers": ["gridd"]}, "sweep.solvers"),
        ({"horizons": [0]}, "sweep.horizons"),
        ({"horizons": [2], "solvers": ["grid"]}, "sweep.horizons"),
        ({"estimators": ["kf"]}, "sweep.estimators"),
        ({"seeds": {"start": -1, "count": 3}}, "sweep.seeds.start"),
        ({"seeds": {"start": 0}}, "sweep.seeds"),
        ({"batch_size": 0}, "sweep.batch_size"),
        ({"vary": {"planner": {"stop_inflation": [0.5]}}}, "sweep.vary.planner.stop_inflation"),
        ({"vary": {"uav": {"q_a": []}}}, "sweep.vary.uav.q_a"),
        ({"vary": {"nosuch": {"x": [1]}}}, "sweep.vary.nosuch.x"),
        ({"vary": {"sop": {"measurement_variance": [-1.0]}}}, "sweep.vary -> sop[0].measurement_variance"),
        ({"scenario": "missing.toml"}, "sweep.scenario"),
        ({"colour": "red"}, "sweep.colour"),
    ],
)
def test_bad_sweep_fields_are_named(change, field):
    with pytest.raises(ConfigError) as info:
        sweep_from_dict(_doc(**change))
    assert info.value.field_path.startswith(field), info.value.field_path


def test_load_sweep_resolves_scenario_relative_to_file(tmp_path):
    (tmp_path / "s.toml").write_text(
        '[sweep]\nname = "rel"\nscenario = "sc.toml"\nstrategies = ["naive"]\nseeds = [1, 5]\n')
    (tmp_path / "sc.toml").write_text(PAPER.read_text())
    spec = load_sweep(tmp_path / "s.toml")
    assert spec.name == "rel" and spec.seeds == (1, 5) and len(spec.cells) == 1


def test_shipped_sweep_files_validate():
    files = sorted((REPO / "configs" / "sweeps").glob("*.toml"))
    assert files
    for f in files:
        assert load_sweep(f).n_missions > 0


# ------------------------------------------------------------------ families


FAMILY = {"environments": 5, "seed": 11, "n_sops": [1, 4], "sop_region": {"x": [-100.0, 500.0], "y": [0.0, 400.0]},
          "waypoint_distance": [200.0, 600.0], "uav_prior_scale": [0.5, 2.0], "measurement_variance": [100.0, 900.0]}


def test_family_environments_reproducible_and_in_range():
    base = load_scenario(PAPER)
    fam = family_from_dict(FAMILY)
    for i in range(fam.environments):
        a, b = fam.draw(base, i), fam.draw(base, i)
        assert scenario_to_dict(a) == scenario_to_dict(b)
        assert 1 <= a.n_sops <= 4
        for s in a.sops:
            assert -100 <= s.state[0] <= 500 and 0 <= s.state[1] <= 400
        dist = np.linalg.norm(a.waypoint - a.uav_state[:2])
        assert 200 - 1e-9 <= dist <= 600 + 1e-9
        scale = a.uav_prior_covariance[0, 0] / base.uav_prior_covariance[0, 0]
        assert 0.5 - 1e-12 <= scale <= 2.0 + 1e-12
        np.testing.assert_allclose(a.uav_prior_covariance, scale * base.uav_prior_covariance)
        assert np.all((a.measurement_variances >= 100) & (a.measurement_variances <= 900))
        assert a.T == base.T and a.anchor.state.tolist() == base.anchor.state.tolist()
    dicts = [json.dumps(scenario_to_dict(fam.draw(base, i))) for i in range(fam.environments)]
    assert len(set(dicts)) == fam.environments
    other = FamilySpec(**{**fam.__dict__, "seed": 12})
    assert scenario_to_dict(other.draw(base, 0)) != scenario_to_dict(fam.draw(base, 0))


@pytest.mark.parametrize(
    ("change", "field"),
    [({"n_sops": [3, 2]}, "family.n_sops"), ({"environments": 0}, "family.environments"),
     ({"waypoint_distance": [-1.0, 5.0]}, "family.waypoint_distance"), ({"sop_region": {"x": [0, 1]}},
                                                                         "family.sop_region"),
     ({"colour": 1}, "family.colour"), ({"environments": 10_001}, "family.environments"),
     ({"n_sops": [1, 65]}, "family.n_sops"), ({"n_sops": [True, 2]}, "family.n_sops")],
)
def test_bad_family_fields_are_named(change, field):
    with pytest.raises(ConfigError) as info:
        family_from_dict({**FAMILY, **change})
    assert info.value.field_path == field


def test_cells_are_counted_as_a_product_before_any_is_built(monkeypatch):
    """The limit counts the axes (solver x horizon pairs the expansion keeps) without validating a cell."""
    from momp_opt.study import spec as spec_module

    built = []
    monkeypatch.setattr(spec_module, "Cell", lambda *a, **k: built.append(a))
    vary = {"planner": {"stop_inflation": [1.0 + i / 100 for i in range(50)]}}
    with pytest.raises(ConfigError, match=r"= 10,050 cells, more than the limit of 10,000") as info:
        sweep_from_dict(_doc(vary=vary, solvers=["grid", "sqp"], horizons=[1, 2]) | {"family": FAMILY | {
            "environments": 67}})  # 50 values x 67 environments x 3 pairs (grid N1, sqp N1, sqp N2)
    assert "sweep.solvers x sweep.horizons (3)" in str(info.value) and not built
    assert info.value.field_path == "family.environments"  # the axis with the most values


def test_sweep_over_a_family_has_one_cell_per_environment():
    doc = _doc() | {"family": FAMILY}
    spec = sweep_from_dict(doc)
    assert len(spec.cells) == FAMILY["environments"]
    assert [c.environment for c in spec.cells] == list(range(5))
    assert all(c.label.startswith(f"paper_sim-env{c.environment:03d}|") for c in spec.cells)


# ------------------------------------------------------------------ running


def test_sweep_jobs_and_dask_give_identical_summaries(tmp_path):
    pytest.importorskip("distributed")
    spec = sweep_from_dict(_doc(estimators=["ekf", "ukf"]))
    dbs = {}
    for name, kw in {"jobs1": {"jobs": 1}, "jobs2": {"jobs": 2},
                     "dask2": {"jobs": 2, "executor": "dask"}}.items():
        dbs[name] = tmp_path / f"{name}.sqlite"
        out = run_sweep(spec, store=dbs[name], progress=False, **kw)
        assert out.ran == spec.n_missions and out.errors == 0
    ref = _summaries(dbs["jobs1"])
    assert '"runs": 4' in ref
    assert _summaries(dbs["jobs2"]) == ref
    assert _summaries(dbs["dask2"]) == ref


def test_rerun_skips_completed_missions(tmp_path):
    spec = sweep_from_dict(_doc())
    db = tmp_path / "r.sqlite"
    first = run_sweep(spec, store=db, jobs=1, progress=False)
    again = run_sweep(spec, store=db, jobs=1, progress=False)
    assert first.ran == spec.n_missions and again.ran == 0 and again.skipped == spec.n_missions
    bigger = sweep_from_dict(_doc(seeds={"start": 3, "count": 6}))
    grown = run_sweep(bigger, store=db, jobs=1, progress=False)
    assert grown.ran == 2 * 2 and grown.skipped == spec.n_missions
    with ResultStore(db) as st:
        assert st.count() == bigger.n_missions


def test_sweep_rows_equal_single_missions(tmp_path):
    spec = sweep_from_dict(_doc())
    out = run_sweep(spec, store=None, jobs=1, progress=False)
    sc = spec.cells[0].scenario
    for row in out.rows:
        ref = simulation.run_mission(sc, row["strategy"], row["seed"], record=False).summary_row()
        for k, v in ref.items():
            if k != "wall_time":
                assert row[k] == v or (isinstance(v, float) and math.isnan(v) and math.isnan(row[k])), k


def test_raising_mission_is_recorded_and_sweep_completes(tmp_path, monkeypatch):
    real = simulation.run_mission

    def flaky(scenario, strategy, seed, **kw):
        if seed == 4 and strategy == "adaptive":
            raise RuntimeError("injected failure")
        return real(scenario, strategy, seed, **kw)

    monkeypatch.setattr(simulation, "run_mission", flaky)
    spec = sweep_from_dict(_doc(batch_size=1))
    db = tmp_path / "r.sqlite"
    out = run_sweep(spec, store=db, jobs=1, progress=False)
    assert out.ran == spec.n_missions and out.errors == 1
    with ResultStore(db) as st:
        rows = st.missions()
        bad = [r for r in rows if r["status"] == "error"]
        assert len(bad) == 1 and bad[0]["seed"] == 4 and bad[0]["strategy"] == "adaptive"
        assert "RuntimeError: injected failure" in bad[0]["error"] and "Traceback" in bad[0]["error"]
        summary = cell_summaries(st)[0].summary
    assert summary["strategies"]["adaptive"]["errors"] == 1
    assert summary["strategies"]["naive"]["errors"] == 0


def test_store_trajectories_when_asked(tmp_path):
    spec = sweep_from_dict(_doc(trajectories=True, strategies=["naive"], seeds=[3]))
    db = tmp_path / "r.sqlite"
    run_sweep(spec, store=db, jobs=1, progress=False)
    with ResultStore(db) as st:
        (row,) = st.missions()
        traj = st.trajectory(row["key"])
    assert traj["truth"].shape == (row["steps"] + 1, 6)
    assert traj["position_cov"].shape == (row["steps"] + 1, 2, 2)


def test_export_cells_writes_monte_carlo_directories(tmp_path):
    spec = sweep_from_dict(_doc(estimators=["ekf", "ukf"]))
    db = tmp_path / "r.sqlite"
    run_sweep(spec, store=db, jobs=1, progress=False)
    with ResultStore(db) as st:
        paths = export_cells(st, tmp_path / "export")
    assert len(paths) == 2
    for p in paths:
        summary = json.loads((p / "summary.json").read_text())
        assert summary["runs"] == 4 and set(summary["strategies"]) == {"naive", "adaptive"}
        assert summary["label"].startswith("paper_sim|grid|N1|")
        assert len((p / "runs.csv").read_text().splitlines()) == 1 + 8
        assert (p / "consistency.npz").is_file()


def test_foreign_database_refused_before_any_work(tmp_path):
    path = tmp_path / "foreign.sqlite"
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE t (x)")
    con.commit()
    con.close()
    before = path.read_bytes()
    from momp_opt.study import StoreError

    with pytest.raises(StoreError):
        run_sweep(single_cell_sweep(load_scenario(PAPER).replace(timeout=1.0), ["naive"], [0]), store=path,
                  jobs=1, progress=False)
    assert path.read_bytes() == before


def test_sigkill_mid_sweep_then_rerun_loses_and_duplicates_nothing(tmp_path):
    sweep_file = tmp_path / "kill.toml"
    sweep_file.write_text(
        f'[sweep]\nname = "kill"\nscenario = "{PAPER}"\nstrategies = ["naive", "momp", "adaptive"]\n'
        'seeds = {start = 0, count = 25}\nbatch_size = 1\n[sweep.vary]\n"scenario.timeout" = [6.0]\n')
    total = 75
    db = tmp_path / "kill.sqlite"
    cmd = [sys.executable, "-m", "momp_opt.cli", "sweep", str(sweep_file), "--db", str(db), "--jobs", "1",
           "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stored = 0
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
            if db.exists():
                try:
                    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
                    stored = con.execute("SELECT COUNT(*) FROM missions").fetchone()[0]
                    con.close()
                except sqlite3.OperationalError:
                    continue
                if stored >= 10:
                    os.kill(proc.pid, signal.SIGKILL)
                    break
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, "the sweep ended before it could be killed"
    with ResultStore(db) as st:
        after_kill = st.count()
    assert 10 <= after_kill < total

    rerun = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert f"{after_kill} missions already stored, {total - after_kill} run now" in rerun.stderr
    con = sqlite3.connect(db)
    query = "SELECT COUNT(*), COUNT(DISTINCT config_hash || strategy || seed) FROM missions"
    n, distinct = con.execute(query).fetchone()
    con.close()
    assert n == distinct == total

    reference = tmp_path / "ref.sqlite"
    run_sweep(load_sweep(sweep_file), store=reference, jobs=1, progress=False)
    assert _summaries(db) == _summaries(reference)


@pytest.mark.slow
def test_external_dask_scheduler_gives_identical_summary(tmp_path):
    """``--scheduler tcp://...``: a separately started scheduler and two worker processes on loopback."""
    pytest.importorskip("distributed")
    dask = Path(sys.executable).with_name("dask")
    port = 8000 + os.getpid() % 1000
    sched = subprocess.Popen([str(dask), "scheduler", "--port", str(port), "--no-dashboard"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = subprocess.Popen([str(dask), "worker", f"tcp://127.0.0.1:{port}", "--nworkers", "2", "--nthreads", "1",
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        spec = sweep_from_dict(_doc())
        ext, ref = tmp_path / "ext.sqlite", tmp_path / "ref.sqlite"
        time.sleep(3)
        run_sweep(spec, store=ext, scheduler=f"tcp://127.0.0.1:{port}", progress=False)
        run_sweep(spec, store=ref, jobs=1, progress=False)
        assert _summaries(ext) == _summaries(ref)
    finally:
        worker.terminate()
        sched.terminate()
        worker.wait(timeout=30)
        sched.wait(timeout=30)


def test_momp_results_and_report_read_a_database(tmp_path, capsys):
    from html.parser import HTMLParser

    from momp_opt.cli import main

    spec = sweep_from_dict(_doc(estimators=["ekf", "ukf"]))
    db = tmp_path / "r.sqlite"
    run_sweep(spec, store=db, jobs=1, progress=False)
    assert main(["results", str(db), "--csv", str(tmp_path / "m.csv")]) == 0
    printed = capsys.readouterr().out
    assert printed.count("== paper_sim|grid|N1|") == 2 and "Adaptive MOMP" in printed
    assert len((tmp_path / "m.csv").read_text().splitlines()) == 1 + spec.n_missions
    assert main(["report", str(db), "--out", str(tmp_path / "rep")]) == 0
    html = (tmp_path / "rep" / "report.html").read_text()

    class Collect(HTMLParser):
        tables = images = 0

        def handle_starttag(self, tag, attrs):
            Collect.tables += tag == "table"
            Collect.images += tag == "img" and dict(attrs).get("src", "").startswith("data:image/png;base64,")

    Collect().feed(html)
    assert Collect.tables >= 2 and Collect.images >= 1
    assert "ekf" in html and "ukf" in html
    assert main(["results", str(tmp_path / "missing.sqlite")]) == 2

    # read from the store directly, the cells equal those of the same missions exported as directories
    from momp_opt.plots._common import cells_from_store, load_results
    from momp_opt.report import cells_table, metrics_table, paired_table
    from momp_opt.study import ResultStore, export_cells

    direct = cells_from_store(db)
    with ResultStore(db, create=False) as store:
        exported = load_results(export_cells(store, tmp_path / "export")[0].parent)
    assert [c.label for c in direct] == [c.label for c in exported]
    for table in (cells_table, metrics_table, paired_table):
        assert table(direct) == table(exported)
    for a, b in zip(direct, exported, strict=True):
        assert set(a.consistency) == set(b.consistency)
        for k in a.consistency:
            np.testing.assert_array_equal(a.consistency[k], b.consistency[k])


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_work_units_cover_every_mission_once_in_balanced_batches(workers):
    from momp_opt.study import make_units

    # The split itself (mixed strategies, LPT on the cost model) is tested in test_balanced_units.py.
    spec = single_cell_sweep(load_scenario(PAPER), ["naive", "momp", "adaptive"], range(250), batch_size=60)
    units = make_units(spec, spec.tasks(), workers=workers)
    keys = [k for u in units for k, _, _ in u.missions]
    assert sorted(keys) == sorted(mission_key(c.config_hash, s, seed) for c, s, seed in spec.tasks())
    assert all(u.lockstep and len(u.missions) <= 60 for u in units)
    assert -(-spec.n_missions // 60) <= len(units) <= -(-spec.n_missions // 60) + 4 * workers + 1
