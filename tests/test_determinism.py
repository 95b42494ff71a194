"""Results do not depend on how missions are batched or where they fly (issue 27, item 8).

``momp mc`` groups a cell's missions into lockstep batches split for the worker count
(:func:`momp_opt.study.units.make_units`); a batch of one flies with ``run_mission``. So ``--jobs 1``,
``--jobs 2``, ``--executor dask`` and ``momp run`` fly the same missions by different code paths, and
every number they write must be the same, bit for bit. The missions here (seeds 2-4 on a near
waypoint, 4 s, a coarse grid) give one lockstep batch of all 9 (``--jobs 1``) and two batches of
mixed strategies of 4 and 5 (``--jobs 2``, Dask), and include declarations at different steps as
well as timeouts, so that missions leave a batch mid-flight. Each case runs the real CLI
in-process (the local pool and the Dask LocalCluster start their own workers).

Before the fix the Gaussian-sum EKF's ``certified_radius`` of a lockstep batch was d* of the final
moment-matched Gaussian, while a lone mission's was d* of its mixture, so ``--jobs 1`` and
``--jobs 2`` wrote different numbers.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import PAPER_SIM, same_bits

from momp_opt.cli import main
from momp_opt.config import STRATEGY_NAMES, load_scenario_with
from momp_opt.mission import run_mission
from momp_opt.mission.lockstep import ESTIMATORS as LOCKSTEP_ESTIMATORS
from momp_opt.mission.lockstep import run_lockstep, supports
from momp_opt.study.spec import single_cell_sweep
from momp_opt.study.units import make_units

ESTIMATORS = ("ekf", "gsf", "ieks", "oracle-ekf")
SETS = ["scenario.timeout=4", "mission.waypoint=[30.0, 20.0]", "mission.d=100.0", "planner.n_accel=5",
        "planner.n_heading=16"]
SEED, RUNS = 2, 3

#: Fields that measure time rather than compute a result; they are the only ones not compared.
TIMING_FIELDS = {
    "wall_time": "the mission's measured wall time (in a lockstep batch, its share of the batch's)",
    "finished_at": "the clock time at which the row was stored",
    "replan_median_ms": "the median measured planning time per replan",
    "smoother_median_ms": "the median measured time of the re-linearising smoother's calls",
    "smoother_max_ms": "the longest measured call of the re-linearising smoother",
}
#: summary.json's timing: the Monte Carlo's wall time.
SUMMARY_TIMING = {"wall_time_s": "the Monte Carlo's measured wall time"}

#: How each ``momp mc`` flies the missions: (label, extra arguments).
PATHS = [("jobs1", ["--jobs", "1"]), ("jobs2", ["--jobs", "2"]), ("dask", ["--jobs", "2", "--executor", "dask"])]


def _options(estimator: str) -> list[str]:
    out = ["--estimator", estimator]
    for s in SETS:
        out += ["--set", s]
    return out


@pytest.fixture(scope="module", params=ESTIMATORS)
def flown(request, tmp_path_factory):
    """(estimator, {path label: results directory}) of one Monte Carlo per path of :data:`PATHS`."""
    estimator = request.param
    dirs = {}
    for label, extra in PATHS:
        if label == "dask" and importlib.util.find_spec("distributed") is None:
            continue  # dask.distributed is an optional extra: the other paths still compare
        out = tmp_path_factory.mktemp(f"{estimator}-{label}")
        argv = ["mc", str(PAPER_SIM), "--runs", str(RUNS), "--seed", str(SEED), *_options(estimator), *extra,
                "--no-progress", "--force", "--out", str(out)]
        assert main(argv) == 0
        dirs[label] = out
    return estimator, dirs


@pytest.mark.parametrize("estimator", ["ekf", "gsf"])
def test_the_paths_fly_lockstep_batches_of_different_sizes(estimator):
    """The comparisons below mean something: one lockstep batch of all 9 missions on one worker, two
    batches of mixed strategies (4 and 5 missions) on two (oracle-ekf always flies alone); ``momp
    run`` flies each mission alone (run_mission)."""
    sc = load_scenario_with(PAPER_SIM, [f"estimator.kind={estimator}", *SETS])
    spec = single_cell_sweep(sc, STRATEGY_NAMES, range(SEED, SEED + RUNS))
    units = {w: make_units(spec, spec.tasks(), workers=w) for w in (1, 2)}
    assert all(u.lockstep for w in units for u in units[w])
    sizes = {w: sorted(len(u.missions) for u in units[w]) for w in units}
    assert sizes == {1: [RUNS * len(STRATEGY_NAMES)], 2: [4, 5]}
    assert all(len({s for _, s, _ in u.missions}) > 1 for u in units[2])


def _rows(out: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(out / "runs.csv", newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames or []), list(reader)


def _summary(out: Path) -> str:
    summary = json.loads((out / "summary.json").read_text())
    for key in SUMMARY_TIMING:
        del summary[key]
    return json.dumps(summary, sort_keys=True)  # floats by repr: equal text is equal bits (NaN included)


def test_runs_csv_is_identical_whatever_the_batching(flown):
    estimator, dirs = flown
    header, ref = _rows(dirs["jobs1"])
    assert set(TIMING_FIELDS) <= set(header)
    assert len(ref) == RUNS * len(STRATEGY_NAMES) and len({r["status"] for r in ref}) > 1
    for label, out in dirs.items():
        got_header, got = _rows(out)
        assert got_header == header, label
        assert [r["key"] for r in got] == [r["key"] for r in ref], label
        for a, b in zip(got, ref, strict=True):
            differ = [c for c in header if c not in TIMING_FIELDS and a[c] != b[c]]  # the CSV text: exact bits
            assert not differ, f"{estimator} {label} vs jobs1, {a['key']}: {differ}"


def test_summary_and_consistency_are_identical_whatever_the_batching(flown):
    estimator, dirs = flown
    ref = _summary(dirs["jobs1"])
    with np.load(dirs["jobs1"] / "consistency.npz") as z:
        series = {k: z[k] for k in z.files}
    for label, out in dirs.items():
        assert _summary(out) == ref, f"{estimator} {label}: summary.json differs from --jobs 1"
        with np.load(out / "consistency.npz") as z:
            assert sorted(z.files) == sorted(series), label
            for k in z.files:
                a = z[k]
                assert a.dtype == series[k].dtype and np.array_equal(a, series[k], equal_nan=True), \
                    f"{estimator} {label}: consistency.npz {k} differs from --jobs 1"


def _as_csv(value) -> str:
    """A mission.json value as runs.csv writes it (JSON null is a missing number: an empty cell; floats by repr)."""
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return str(value)


def test_momp_run_writes_the_monte_carlo_row(flown, tmp_path):
    estimator, dirs = flown
    header, rows = _rows(dirs["jobs1"])
    for row in rows:
        out = tmp_path / f"{row['strategy']}-{row['seed']}"
        argv = ["run", str(PAPER_SIM), "--strategy", row["strategy"], "--seed", row["seed"], *_options(estimator),
                "--out", str(out)]
        assert main(argv) == 0
        mission = json.loads((out / "mission.json").read_text())
        assert set(mission) <= set(header)
        differ = [k for k, v in mission.items() if k not in TIMING_FIELDS and _as_csv(v) != row[k]]
        assert not differ, f"{estimator} momp run vs runs.csv, {row['key']}: {differ}"


@pytest.mark.parametrize("estimator", LOCKSTEP_ESTIMATORS)
def test_every_result_field_is_a_function_of_the_mission_alone(estimator):
    """Every MissionResult field but the wall time, for batches of mixed strategies in other orders
    and sizes than ``momp mc`` forms (which batches one strategy at a time): run_mission's bits."""
    sc = load_scenario_with(PAPER_SIM, [f"estimator.kind={estimator}", *SETS])
    assert supports(sc)
    missions = [(s, seed) for seed in range(SEED, SEED + RUNS) for s in STRATEGY_NAMES]
    ref = {m: run_mission(sc, *m, record=False) for m in missions}
    fields = [f for f in next(iter(ref.values())).__dataclass_fields__ if f not in TIMING_FIELDS]
    for batch in (missions, missions[::-1], missions[1::2], missions[::2]):
        for m, res in zip(batch, run_lockstep(sc, batch), strict=True):
            differ = [f for f in fields if not same_bits(_untimed(getattr(res, f)), _untimed(getattr(ref[m], f)))]
            assert not differ, f"{estimator} {m} in a batch of {len(batch)}: {differ}"


def _untimed(value):
    """A report dict without its timing keys (:data:`TIMING_FIELDS`); any other value as it is."""
    return {k: v for k, v in value.items() if k not in TIMING_FIELDS} if isinstance(value, dict) else value
