"""Work units: the missions of one cell flown together in a worker (process, Dask worker or in-process).

Missions of a cell are batched and flown in lockstep by :func:`momp_opt.mission.run_lockstep`
where it supports the setting (results identical to one mission at a time), else one mission per
unit. A mission that raises becomes a row with status ``error`` and its traceback.
"""

from __future__ import annotations

import sys
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from momp_opt.config import (
    Scenario,
)
from momp_opt.models import SystemModel
from momp_opt.registry import load_plugins
from momp_opt.solvers.base import make_planner
from momp_opt.study.spec import SERIES_KEYS, SERIES_STRIDE, Cell, SweepSpec, mission_key
from momp_opt.study.store import WORKER_DIED


@dataclass(frozen=True)
class WorkUnit:
    """Missions of one cell run together by :func:`execute_unit`."""

    scenario: Scenario
    solver: str
    horizon: int
    missions: tuple[tuple[str, str, int], ...]  # (key, strategy, seed)
    trajectories: bool = False
    lockstep: bool = False
    plugins: tuple[str, ...] = ()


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


def _error_output(key: str, strategy: str, seed: int, solver: str, horizon: int,
                  error: str | None = None) -> MissionOutput:
    row = {"seed": seed, "strategy": strategy, "solver": solver, "horizon": horizon, "status": "error",
           "error": traceback.format_exc() if error is None else error}
    return MissionOutput(key, row, {})


def unit_error_outputs(unit: WorkUnit, error: str) -> list[MissionOutput]:
    """Error rows (status ``error``, text ``error``) for every mission of ``unit``."""
    return [_error_output(key, strategy, seed, unit.solver, unit.horizon, error)
            for key, strategy, seed in unit.missions]


def lost_unit_outputs(unit: WorkUnit, reason: str) -> list[MissionOutput]:
    """Error rows for the missions of a unit whose worker process died; ``reason`` starts with :data:`WORKER_DIED`."""
    if not reason.startswith(WORKER_DIED):
        raise ValueError(f"reason: must start with {WORKER_DIED!r}, got {reason!r}")
    return unit_error_outputs(unit, reason)


def execute_unit(unit: WorkUnit) -> list[MissionOutput]:
    """Fly the unit's missions; never raises for a failing mission (it is returned with status ``error``)."""
    from momp_opt.mission import run_mission

    load_plugins(unit.plugins)  # a spawned worker (Dask) has not imported them yet
    if unit.lockstep and len(unit.missions) > 1:
        from momp_opt.mission import lockstep

        try:
            results = lockstep.run_lockstep(unit.scenario, [(s, seed) for _, s, seed in unit.missions],
                                            solver=unit.solver, horizon=unit.horizon)
            return [_output(key, r, unit.solver, unit.horizon, False)
                    for (key, _, _), r in zip(unit.missions, results, strict=True)]
        except Exception:  # isolate the raising mission by running them one at a time
            print(f"momp: a lockstep batch raised, rerunning its {len(unit.missions)} missions one by one:\n"
                  f"{traceback.format_exc()}", file=sys.stderr)
    out = []
    model = SystemModel.from_scenario(unit.scenario)  # built once per unit, shared by planner and mission
    for key, strategy, seed in unit.missions:
        try:
            # A fresh planner per mission: no warm start leaks between missions, so results do not
            # depend on task order, batching or worker count.
            planner = make_planner(unit.solver, unit.scenario, unit.horizon, model=model)
            result = run_mission(unit.scenario, strategy, seed, planner=planner, record=unit.trajectories,
                                 model=model)
            out.append(_output(key, result, unit.solver, unit.horizon, unit.trajectories))
        except Exception:
            out.append(_error_output(key, strategy, seed, unit.solver, unit.horizon))
    return out


def _lockstep_supported(scenario: Scenario, solver: str, horizon: int) -> bool:
    try:
        from momp_opt.mission import lockstep
    except ImportError:
        return False
    return bool(lockstep.supports(scenario, solver, horizon))


def make_units(spec: SweepSpec, pending: Sequence[tuple[Cell, str, int]], workers: int = 1) -> list[WorkUnit]:
    """Group pending missions into work units: lockstep batches of one cell and strategy where supported.

    A group of n missions becomes a multiple of ``workers`` batches of equal size (at most
    ``spec.batch_size``), so that the workers finish each group together instead of one worker
    flying the last batch alone. Batching never changes a result (:mod:`momp_opt.mission.lockstep`).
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
                                  trajectories=spec.trajectories, lockstep=batched, plugins=spec.plugins))
    return units
