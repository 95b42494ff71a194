"""Sweeps: strategy x solver x horizon x estimator x scenario variant x environment x seed.

A sweep is data (a TOML file under ``configs/sweeps/``, :func:`load_sweep`) that expands into
*cells* — one scenario (a variant of the base, or an environment of a
:class:`momp_opt.families.FamilySpec`) with one solver and horizon — and, per cell, one mission per
strategy and seed. Every mission has a key (:func:`mission_key`) made of the cell's content hash,
the strategy and the seed, so

- :func:`run_sweep` writes each finished mission into the results store
  (:class:`momp_opt.store.ResultStore`) in its own transaction and, rerun, skips every mission
  already stored: an interrupted sweep resumes where it stopped and never duplicates a mission;
- the same mission gives the same row whatever the executor (in-process, a local process pool, a
  Dask cluster), the number of workers, or how missions were batched: each mission is a pure
  function of (scenario, strategy, solver, horizon, seed) on common random numbers, and summaries
  are computed from rows sorted by (cell, seed, strategy).

Missions of a cell are run in work units: batches flown in lockstep by
:func:`momp_opt.lockstep.run_lockstep` where it supports the setting (results identical to one
mission at a time), else one mission per unit. A mission that raises is stored with status
``error`` and its traceback, and the sweep goes on.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import os
import re
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from momp_opt.config import (
    ESTIMATOR_KINDS,
    MAX_SEED,
    STRATEGY_NAMES,
    ConfigError,
    Scenario,
    load_toml,
    scenario_from_dict,
    scenario_to_dict,
    set_field,
)
from momp_opt.families import family_from_dict
from momp_opt.process import BLAS_THREAD_ENV, configure_process
from momp_opt.solvers.base import SOLVER_NAMES, make_planner

SERIES_STRIDE = 10  # NEES/NIS series are kept every SERIES_STRIDE steps (1 s at T = 0.1 s)
SERIES_KEYS = ("nees_position", "nees_state", "nis")
DEFAULT_BATCH_SIZE = 100  # lockstep missions per unit: 0.35-0.4 ms per mission-step at 90-150 (benchmark_mc.py)
EXECUTORS = ("local", "dask")
# A sweep's seeds are held in memory as a list; a million per sweep is far beyond any published study.
MAX_SEEDS_PER_SWEEP = 1_000_000
# A sweep name becomes a file name (results/<name>.sqlite): no path separators, no "..".
_PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
# Longest missions first keeps every worker busy to the end (plain MOMP mostly times out).
_STRATEGY_ORDER = {"momp": 0, "adaptive": 1, "naive": 2}


# ---------------------------------------------------------------------------------------------
# Cells, tasks, keys
# ---------------------------------------------------------------------------------------------


def config_hash(scenario: Scenario, solver: str, horizon: int) -> str:
    """Content hash of a cell: the scenario's full TOML document, the solver and the horizon.

    Two cells with the same hash fly identical missions for the same (strategy, seed); the file
    a scenario came from and its description do not enter.
    """
    doc = {"scenario": scenario_to_dict(scenario), "solver": solver, "horizon": int(horizon)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:20]


def mission_key(cell_hash: str, strategy: str, seed: int) -> str:
    """The unique key of one mission in the results store."""
    return f"{cell_hash}:{strategy}:{int(seed)}"


@dataclass(frozen=True)
class Cell:
    """One scenario with one solver and horizon.

    Attributes
    ----------
    scenario : Scenario
    solver : str
    horizon : int
    label : str
        Human-readable name, e.g. ``paper_sim|grid|N1|ekf`` plus varied fields and the environment.
    environment : int or None
        Index in the scenario family, if any.
    """

    scenario: Scenario
    solver: str
    horizon: int
    label: str
    environment: int | None = None
    config_hash: str = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "config_hash", config_hash(self.scenario, self.solver, self.horizon))


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep: cells x strategies x seeds.

    Attributes
    ----------
    name : str
    cells : tuple of Cell
    strategies : tuple of str
    seeds : tuple of int
        Run ``i`` of every cell uses ``seeds[i]`` for every strategy (common random numbers).
    batch_size : int
        Missions per lockstep work unit.
    trajectories : bool
        Also store every mission's per-step record (forces one mission per work unit).
    skipped : tuple of str
        Combinations dropped as meaningless (the grid solver is greedy: horizon 1 only).
    source : str
    """

    name: str
    cells: tuple[Cell, ...]
    strategies: tuple[str, ...]
    seeds: tuple[int, ...]
    batch_size: int = DEFAULT_BATCH_SIZE
    trajectories: bool = False
    skipped: tuple[str, ...] = ()
    source: str = ""

    @property
    def n_missions(self) -> int:
        """Total missions of the sweep."""
        return len(self.cells) * len(self.strategies) * len(self.seeds)

    def tasks(self) -> list[tuple[Cell, str, int]]:
        """Every (cell, strategy, seed), longest strategies first."""
        strategies = sorted(self.strategies, key=lambda s: _STRATEGY_ORDER.get(s, 3))
        return [(c, s, seed) for c in self.cells for s in strategies for seed in self.seeds]


def cell_label(scenario: Scenario, solver: str, horizon: int, varied: Mapping[str, Any],
               environment: int | None) -> str:
    """``scenario|solver|N<h>|estimator[|field=value ...]`` (family environments are named ``<base>-env<i>``)."""
    parts = [scenario.name, solver, f"N{horizon}", scenario.estimator.kind]
    parts += [f"{k}={_short(v)}" for k, v in varied.items() if k != "estimator.kind"]
    if environment is not None and f"env{environment:03d}" not in scenario.name:
        parts.append(f"env{environment:03d}")
    return "|".join(parts)


def _short(v: Any) -> str:
    return json.dumps(v) if not isinstance(v, str) else v


def single_cell_sweep(scenario: Scenario, strategies: Sequence[str], seeds: Sequence[int], solver: str = "grid",
                      horizon: int = 1, name: str = "mc", batch_size: int = DEFAULT_BATCH_SIZE) -> SweepSpec:
    """The sweep of a plain Monte Carlo (``momp mc``): one cell."""
    _string_list(list(strategies), "strategies", STRATEGY_NAMES)
    make_planner(solver, scenario, horizon)  # fails on a bad solver/horizon before any work
    cell = Cell(scenario, solver, horizon, cell_label(scenario, solver, horizon, {}, None))
    return SweepSpec(name=name, cells=(cell,), strategies=tuple(strategies), seeds=tuple(int(s) for s in seeds),
                     batch_size=batch_size, source=scenario.source)


# ---------------------------------------------------------------------------------------------
# Sweep files
# ---------------------------------------------------------------------------------------------

_SWEEP_KEYS = {"name", "scenario", "strategies", "solvers", "horizons", "estimators", "seeds", "batch_size",
               "trajectories", "vary"}


def load_sweep(path: str | Path) -> SweepSpec:
    """Load and validate a sweep TOML file (format in ``configs/sweeps/README.md``).

    Raises
    ------
    ConfigError
        Naming the field (``sweep.horizons``, ``sweep.vary.planner.stop_inflation``,
        ``family.n_sops``, or a scenario field) and the value, before any mission runs.
    """
    p = Path(path)
    raw = load_toml(p)
    return sweep_from_dict(raw, base_dir=p.parent, source=str(p))


def sweep_from_dict(raw: Mapping[str, Any], base_dir: str | Path = ".", source: str = "") -> SweepSpec:
    """Validate a parsed sweep document (see :func:`load_sweep`)."""
    unknown = sorted(set(raw) - {"sweep", "family"})
    if unknown:
        raise ConfigError(unknown[0], "unknown table (allowed: sweep, family)")
    if "sweep" not in raw or not isinstance(raw["sweep"], Mapping):
        raise ConfigError("sweep", "a [sweep] table is required")
    sw = raw["sweep"]
    bad = sorted(set(sw) - _SWEEP_KEYS)
    if bad:
        raise ConfigError(f"sweep.{bad[0]}", f"unknown key (allowed: {sorted(_SWEEP_KEYS)})")
    name = sw.get("name", Path(source).stem or "sweep")
    if not isinstance(name, str) or not _PLAIN_NAME.fullmatch(name):
        raise ConfigError("sweep.name", "must be a plain name of letters, digits, '.', '_' and '-' (no path: it "
                          "names the database results/<name>.sqlite)", name)
    if "scenario" not in sw or not isinstance(sw["scenario"], str):
        raise ConfigError("sweep.scenario", "must name a scenario TOML file (relative to the sweep file)",
                          sw.get("scenario"))
    scenario_path = Path(base_dir) / sw["scenario"]
    try:
        base_raw = load_toml(scenario_path)
        base = scenario_from_dict(base_raw, source=str(scenario_path))
    except ConfigError as exc:
        raise ConfigError(f"sweep.scenario ({sw['scenario']}): {exc.field_path}", exc.reason, exc.value) from exc

    strategies = _string_list(sw.get("strategies", list(STRATEGY_NAMES)), "sweep.strategies", STRATEGY_NAMES)
    solvers = _string_list(sw.get("solvers", ["grid"]), "sweep.solvers", SOLVER_NAMES)
    horizons = _int_list(sw.get("horizons", [1]), "sweep.horizons", 1)
    estimators = _string_list(sw.get("estimators", [base.estimator.kind]), "sweep.estimators", ESTIMATOR_KINDS)
    seeds = _seeds(sw.get("seeds", {"start": 0, "count": 10}), "sweep.seeds")
    batch_size = sw.get("batch_size", DEFAULT_BATCH_SIZE)
    if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
        raise ConfigError("sweep.batch_size", "must be a positive integer", batch_size)
    trajectories = sw.get("trajectories", False)
    if not isinstance(trajectories, bool):
        raise ConfigError("sweep.trajectories", "must be true or false", trajectories)
    vary = sw.get("vary", {})
    if not isinstance(vary, Mapping):
        raise ConfigError("sweep.vary", "must be a table of dotted scenario fields to lists of values", vary)
    vary = {k: v for k, v in _flatten(vary).items()}
    for key, values in vary.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"sweep.vary.{key}", "must be a non-empty list of values", values)
        if key == "estimator.kind":
            raise ConfigError("sweep.vary.estimator.kind", "use sweep.estimators to vary the estimator", values)
    family = family_from_dict(raw["family"]) if "family" in raw else None

    # Scenario variants: every combination of the varied fields and the estimators (validated now).
    variants: list[tuple[dict[str, Any], Scenario]] = []
    keys = list(vary) + ["estimator.kind"]
    for combo in itertools.product(*[vary[k] for k in vary], estimators):
        changes = dict(zip(keys, combo, strict=True))
        doc = copy.deepcopy(base_raw)
        for dotted, value in changes.items():
            set_field(doc, dotted, value, where=f"sweep.vary.{dotted}")
        try:
            sc = scenario_from_dict(doc, source=str(scenario_path))
        except ConfigError as exc:
            # The base scenario is valid, so the error comes from a varied value.
            if exc.field_path == "estimator.kind":
                prefix = "sweep.estimators -> "
            else:
                prefix = "sweep.vary." if exc.field_path in changes else "sweep.vary -> "
            raise ConfigError(prefix + exc.field_path, exc.reason, exc.value) from exc
        variants.append((changes, sc))

    cells: list[Cell] = []
    skipped: list[str] = []
    for changes, sc in variants:
        environments: Iterable[tuple[int | None, Scenario]]
        if family is None:
            environments = [(None, sc)]
        else:
            environments = [(i, family.draw(sc, i)) for i in range(family.environments)]
        for env, scenario in environments:
            for solver in solvers:
                for h in horizons:
                    if solver == "grid" and h != 1:
                        skipped.append(f"grid with horizon {h} (the grid planner is greedy)")
                        continue
                    cells.append(Cell(scenario, solver, h, cell_label(scenario, solver, h, changes, env), env))
    if not cells:
        raise ConfigError("sweep.horizons", "no valid solver/horizon combination (the grid solver needs horizon 1)",
                          horizons)
    hashes = [c.config_hash for c in cells]
    if len(set(hashes)) != len(hashes):
        raise ConfigError("sweep.vary", "two cells are identical (a varied value repeats the base or another)")
    return SweepSpec(name=name, cells=tuple(cells), strategies=tuple(strategies), seeds=tuple(seeds),
                     batch_size=batch_size, trajectories=trajectories, skipped=tuple(dict.fromkeys(skipped)),
                     source=source)


def _flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _string_list(value: Any, path: str, allowed: Sequence[str]) -> list[str]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ConfigError(path, "must be a non-empty list of strings", value)
    bad = [v for v in value if v not in allowed]
    if bad:
        raise ConfigError(path, f"unknown {bad[0]!r} (choose from {list(allowed)})", value)
    if len(set(value)) != len(value):
        raise ConfigError(path, "has duplicates", value)
    return list(value)


def _int_list(value: Any, path: str, minimum: int) -> list[int]:
    if (not isinstance(value, list) or not value
            or not all(isinstance(v, int) and not isinstance(v, bool) and v >= minimum for v in value)):
        raise ConfigError(path, f"must be a non-empty list of integers >= {minimum}", value)
    if len(set(value)) != len(value):
        raise ConfigError(path, "has duplicates", value)
    return list(value)


def _seeds(value: Any, path: str) -> list[int]:
    if isinstance(value, Mapping):
        if set(value) != {"start", "count"}:
            raise ConfigError(path, "must be {start = S, count = N} or a list of seeds", value)
        start, count = value["start"], value["count"]
        if not isinstance(start, int) or isinstance(start, bool) or not 0 <= start <= MAX_SEED:
            raise ConfigError(f"{path}.start", f"must be an integer in [0, {MAX_SEED}]", start)
        if not isinstance(count, int) or isinstance(count, bool) or not 1 <= count <= MAX_SEEDS_PER_SWEEP:
            raise ConfigError(f"{path}.count", f"must be an integer in [1, {MAX_SEEDS_PER_SWEEP:,}]", count)
        if start + count - 1 > MAX_SEED:
            raise ConfigError(f"{path}.count", f"the last seed start + count - 1 exceeds {MAX_SEED} (the largest "
                              "seed a results database stores)", count)
        return list(range(start, start + count))
    seeds = _int_list(value, path, 0)
    if len(seeds) > MAX_SEEDS_PER_SWEEP:
        raise ConfigError(path, f"more than {MAX_SEEDS_PER_SWEEP:,} seeds", len(seeds))
    if max(seeds) > MAX_SEED:
        raise ConfigError(path, f"seeds must be <= {MAX_SEED}", max(seeds))
    return seeds


# ---------------------------------------------------------------------------------------------
# Work units: run in a worker (process, Dask worker or in-process)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WorkUnit:
    """Missions of one cell run together by :func:`execute_unit`."""

    scenario: Scenario
    solver: str
    horizon: int
    missions: tuple[tuple[str, str, int], ...]  # (key, strategy, seed)
    trajectories: bool = False
    lockstep: bool = False


@dataclass
class MissionOutput:
    """What a worker returns per mission: the row, the NEES/NIS series and the optional record."""

    key: str
    row: dict[str, Any]
    series: dict[str, np.ndarray]
    record: dict[str, np.ndarray] | None = None


def _output(key: str, result: Any, solver: str, horizon: int, trajectories: bool) -> MissionOutput:
    row = result.summary_row()
    row.update(solver=solver, horizon=horizon)
    series = {k: np.asarray(getattr(result, k))[::SERIES_STRIDE].copy() for k in SERIES_KEYS}
    record = None
    if trajectories and result.record is not None:
        record = {name: np.asarray(getattr(result.record, name)) for name in result.record.__dataclass_fields__}
    return MissionOutput(key, row, series, record)


def _error_output(key: str, strategy: str, seed: int, solver: str, horizon: int) -> MissionOutput:
    row = {"seed": seed, "strategy": strategy, "solver": solver, "horizon": horizon, "status": "error",
           "error": traceback.format_exc()}
    return MissionOutput(key, row, {})


def execute_unit(unit: WorkUnit) -> list[MissionOutput]:
    """Fly the unit's missions; never raises for a failing mission (it is returned with status ``error``)."""
    from momp_opt.simulation import run_mission

    if unit.lockstep and len(unit.missions) > 1:
        from momp_opt import lockstep

        try:
            results = lockstep.run_lockstep(unit.scenario, [(s, seed) for _, s, seed in unit.missions],
                                            solver=unit.solver, horizon=unit.horizon)
            return [_output(key, r, unit.solver, unit.horizon, False)
                    for (key, _, _), r in zip(unit.missions, results, strict=True)]
        except Exception:  # isolate the raising mission by running them one at a time
            print(f"momp: a lockstep batch raised, rerunning its {len(unit.missions)} missions one by one:\n"
                  f"{traceback.format_exc()}", file=sys.stderr)
    out = []
    for key, strategy, seed in unit.missions:
        try:
            # A fresh planner per mission: no warm start leaks between missions, so results do not
            # depend on task order, batching or worker count.
            planner = make_planner(unit.solver, unit.scenario, unit.horizon)
            result = run_mission(unit.scenario, strategy, seed, planner=planner, record=unit.trajectories)
            out.append(_output(key, result, unit.solver, unit.horizon, unit.trajectories))
        except Exception:
            out.append(_error_output(key, strategy, seed, unit.solver, unit.horizon))
    return out


def _lockstep_supported(scenario: Scenario, solver: str, horizon: int) -> bool:
    try:
        from momp_opt import lockstep
    except ImportError:
        return False
    return bool(lockstep.supports(scenario, solver, horizon))


def make_units(spec: SweepSpec, pending: Sequence[tuple[Cell, str, int]], workers: int = 1) -> list[WorkUnit]:
    """Group pending missions into work units: lockstep batches of one cell and strategy where supported.

    A group of n missions becomes a multiple of ``workers`` batches of equal size (at most
    ``spec.batch_size``), so that the workers finish each group together instead of one worker
    flying the last batch alone. Batching never changes a result (:mod:`momp_opt.lockstep`).
    """
    units: list[WorkUnit] = []
    by_group: dict[tuple[str, str], list[tuple[Cell, str, int]]] = {}
    for task in pending:
        by_group.setdefault((task[0].config_hash, task[1]), []).append(task)
    for tasks in by_group.values():
        cell = tasks[0][0]
        batched = not spec.trajectories and _lockstep_supported(cell.scenario, cell.solver, cell.horizon)
        size = 1
        if batched:
            n_units = workers * -(-len(tasks) // (workers * spec.batch_size))
            size = max(1, -(-len(tasks) // n_units))
        for i in range(0, len(tasks), size):
            chunk = tasks[i : i + size]
            units.append(WorkUnit(cell.scenario, cell.solver, cell.horizon,
                                  tuple((mission_key(c.config_hash, s, seed), s, seed) for c, s, seed in chunk),
                                  trajectories=spec.trajectories, lockstep=batched))
    return units


# ---------------------------------------------------------------------------------------------
# Executors
# ---------------------------------------------------------------------------------------------


class SweepInterrupted(RuntimeError):
    """Raised when a sweep is interrupted (Ctrl-C); every finished mission is already stored."""


def _run_units(units: Sequence[WorkUnit], jobs: int, executor: str, scheduler: str | None,
               on_done: Callable[[list[MissionOutput]], None]) -> None:
    if executor == "dask":
        _run_dask(units, jobs, scheduler, on_done)
        return
    if jobs == 1:
        for u in units:
            on_done(execute_unit(u))
        return
    from concurrent.futures import ProcessPoolExecutor, as_completed

    pool = ProcessPoolExecutor(max_workers=jobs, initializer=configure_process)
    try:
        futures = [pool.submit(execute_unit, u) for u in units]
        for fut in as_completed(futures):
            on_done(fut.result())
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()




SCHEDULER_TIMEOUT_S = 10


class SchedulerUnreachable(RuntimeError):
    """The Dask scheduler given with ``--scheduler`` could not be reached (before any mission ran)."""


def _run_dask(units: Sequence[WorkUnit], jobs: int, scheduler: str | None,
              on_done: Callable[[list[MissionOutput]], None]) -> None:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError("--executor dask needs dask.distributed: pip install 'momp-opt[cluster]'") from exc
    cluster = None
    if scheduler:
        try:
            client = Client(scheduler, timeout=f"{SCHEDULER_TIMEOUT_S}s")
        except (OSError, TimeoutError, ValueError) as exc:
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise SchedulerUnreachable(f"--scheduler {scheduler}: no Dask scheduler answered within "
                                       f"{SCHEDULER_TIMEOUT_S} s ({reason}); no mission was run") from exc
    else:
        cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None,
                               env=BLAS_THREAD_ENV)
        client = Client(cluster)
    try:
        # Workers of a running cluster were started by someone else: their BLAS is already loaded,
        # but the allocator setting still applies (run on every worker before any mission).
        client.run(configure_process)
        futures = [client.submit(execute_unit, u, pure=False) for u in units]
        for fut in as_completed(futures):
            on_done(fut.result())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def code_version() -> str:
    """Package version and, inside a git checkout, the commit (``+dirty`` with local changes)."""
    from momp_opt import __version__

    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
        return f"{__version__}+{commit}{'.dirty' if dirty else ''}"
    except (OSError, subprocess.SubprocessError):
        return __version__


@dataclass
class SweepOutcome:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    spec : SweepSpec
    total, skipped, ran, errors : int
        Missions in the sweep, already stored before (skipped), run now, and run now with an error.
    wall_time : float
        Seconds.
    rows : list of dict
        The rows of the missions run now (with their ``_`` series), in completion order.
    """

    spec: SweepSpec
    total: int
    skipped: int
    ran: int
    errors: int
    wall_time: float
    rows: list[dict[str, Any]]


def run_sweep(
    spec: SweepSpec,
    store: Any = None,
    jobs: int | None = None,
    executor: str = "local",
    scheduler: str | None = None,
    progress: bool | Callable[[int, int], None] = True,
) -> SweepOutcome:
    """Run every mission of ``spec`` not yet in ``store``.

    Parameters
    ----------
    spec : SweepSpec
    store : ResultStore, str, Path or None
        The results database (opened or created; a foreign or corrupt file raises
        :class:`momp_opt.store.StoreError` before any work). None keeps rows in memory only.
    jobs : int, optional
        Worker processes (default: all cores). With ``executor="dask"`` and no scheduler, the
        number of LocalCluster workers.
    executor : {"local", "dask"}
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:port``); implies ``executor="dask"``.
    progress : bool or callable
        Progress bar with ETA on stderr, or ``progress(done, total)``.

    Returns
    -------
    SweepOutcome

    Raises
    ------
    SweepInterrupted
        On Ctrl-C; the finished missions are stored, rerunning resumes.
    """
    from momp_opt.store import ResultStore

    if executor not in EXECUTORS:
        raise ValueError(f"executor: must be one of {list(EXECUTORS)}, got {executor!r}")
    if scheduler:
        executor = "dask"
    if jobs is not None and (not isinstance(jobs, int) or jobs < 1):
        raise ValueError(f"jobs: must be a positive integer, got {jobs!r}")
    jobs = jobs or os.cpu_count() or 1
    owned = store is not None and not isinstance(store, ResultStore)
    db = ResultStore(store) if owned else store
    try:
        if db is None:
            return _run_pending(spec, None, jobs, executor, scheduler, progress)
        with db.writer_lock(on_wait=lambda msg: print(f"momp: {msg}", file=sys.stderr)):
            return _run_pending(spec, db, jobs, executor, scheduler, progress)
    finally:
        if owned and db is not None:
            db.close()


def _run_pending(spec: SweepSpec, db: Any, jobs: int, executor: str, scheduler: str | None,
                 progress: bool | Callable[[int, int], None]) -> SweepOutcome:
    """The body of :func:`run_sweep`, with the store (if any) open and its writer lock held."""
    started = time.perf_counter()
    rows: list[dict[str, Any]] = []
    done_keys: set[str] = set()
    if db is not None:
        for c in spec.cells:
            db.add_cell(c.config_hash, sweep=spec.name, label=c.label, solver=c.solver, horizon=c.horizon,
                        estimator=c.scenario.estimator.kind, scenario=c.scenario.name,
                        environment=c.environment, raw_config=scenario_to_dict(c.scenario),
                        source=c.scenario.source)
        done_keys = db.completed_keys()
    tasks = spec.tasks()
    pending = [t for t in tasks if mission_key(t[0].config_hash, t[1], t[2]) not in done_keys]
    units = make_units(spec, pending, workers=jobs)
    cells = {c.config_hash: c for c in spec.cells}
    version = code_version()
    bar = _progress(progress, len(pending))
    errors = 0

    def on_done(outputs: list[MissionOutput]) -> None:
        nonlocal errors
        for out in outputs:
            cell = cells[out.key.split(":", 1)[0]]
            row = dict(out.row)
            row.update(key=out.key, sweep=spec.name, cell=cell.label, config_hash=cell.config_hash,
                       scenario=cell.scenario.name, environment=cell.environment,
                       estimator=cell.scenario.estimator.kind, code_version=version, finished_at=time.time())
            errors += row.get("status") == "error"
            if db is not None:
                db.add_mission(out.key, row, out.series or None, out.record)
            rows.append(row | {"_" + k: v for k, v in out.series.items()})
        bar(len(rows))

    try:
        _run_units(units, jobs, executor, scheduler, on_done)
    except KeyboardInterrupt as exc:
        bar(None)
        raise SweepInterrupted(f"interrupted after {len(rows)} of {len(pending)} pending missions; "
                               "they are stored — rerun the same command to resume") from exc
    bar(None)
    return SweepOutcome(spec, len(tasks), len(tasks) - len(pending), len(rows), errors,
                        time.perf_counter() - started, rows)


def _progress(progress: bool | Callable[[int, int], None], total: int) -> Callable[[int | None], None]:
    if callable(progress):
        return lambda done: None if done is None else progress(done, total)
    if not progress or total == 0:
        return lambda done: None
    from tqdm import tqdm

    bar = tqdm(total=total, unit="mission", file=sys.stderr, dynamic_ncols=True)

    def update(done: int | None) -> None:
        if done is None:
            bar.close()
        else:
            bar.update(done - bar.n)

    return update


# ---------------------------------------------------------------------------------------------
# Summaries from the store
# ---------------------------------------------------------------------------------------------


@dataclass
class CellResult:
    """One stored cell: its store record, its ``summary.json`` document and its mission rows."""

    cell: dict[str, Any]
    summary: dict[str, Any]
    rows: list[dict[str, Any]]


def cell_summaries(store: Any, seeds: Sequence[int] | None = None) -> list[CellResult]:
    """The ``summary.json`` document of every cell in a results store.

    Parameters
    ----------
    store : ResultStore
    seeds : sequence of int, optional
        Only these seeds.

    Returns
    -------
    list of CellResult
        ``summary`` as :func:`momp_opt.montecarlo.summarize` gives it, plus ``label``,
        ``config_hash``, ``sweep``, ``environment`` and ``missions``. Rows are sorted by (seed,
        strategy), so the summary does not depend on the order the missions finished in.
    """
    from momp_opt.montecarlo import summarize

    out = []
    wanted = None if seeds is None else {int(s) for s in seeds}
    for cell in store.cells():
        rows = [r for r in store.missions(cell=cell["config_hash"], series=True)
                if wanted is None or r["seed"] in wanted]
        if not rows:
            continue
        strategies = sorted(dict.fromkeys(r["strategy"] for r in rows), key=STRATEGY_NAMES.index)
        rows.sort(key=lambda r: (r["seed"], strategies.index(r["strategy"])))
        scenario = scenario_from_dict(cell["raw_config"], source=cell["source"] or "")
        seed_values = sorted({r["seed"] for r in rows})
        summary = summarize(rows, scenario, strategies, len(seed_values), seed_values[0], solver=cell["solver"],
                            horizon=cell["horizon"])
        summary.update(label=cell["label"], config_hash=cell["config_hash"], sweep=cell["sweep"],
                       environment=cell["environment"], missions=len(rows))
        out.append(CellResult(cell, summary, rows))
    return out


def export_cells(store: Any, out_dir: str | Path) -> list[Path]:
    """Write one Monte Carlo results directory per cell (``summary.json``, ``runs.csv``, ``consistency.npz``).

    Directory names are the cell labels made filesystem-safe; the summary carries the label.
    """
    from momp_opt.montecarlo import MonteCarloResult

    out = Path(out_dir)
    paths = []
    for res in cell_summaries(store):
        d = out / safe_name(res.summary["label"])
        MonteCarloResult(res.rows, res.summary, float("nan")).write(d)
        paths.append(d)
    return paths


def safe_name(label: str) -> str:
    """A label as a directory name."""
    keep = "".join(ch if ch.isalnum() or ch in "-_.=" else "_" for ch in label)
    return keep.strip("_") or "cell"
