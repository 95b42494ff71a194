"""Work units: the missions of one cell flown together in a worker (process, Dask worker or in-process).

Missions of a cell are batched and flown in lockstep by :func:`momp_opt.mission.run_lockstep`
where it supports the setting (results identical to one mission at a time), else one mission per
unit; :mod:`momp_opt.study.balance` splits them so that the workers finish together. A mission
that raises becomes a row with status ``error`` and its traceback.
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
from momp_opt.study.balance import MissionCost, balance, mission_cost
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
    """Group pending missions into work units for ``workers`` workers, longest expected work first.

    Missions of one cell fly in lockstep batches where supported, strategies mixed (a batch's fixed
    cost per step is paid once for all its missions), else one mission per unit. Each cell's
    missions are split into as few units of at most ``spec.batch_size`` missions as make the
    workers finish together under the cost model of :mod:`momp_opt.study.balance` (dealt longest
    first to the unit of least load, LPT, or cut into batches of like-length missions where a cell
    needs several full batches anyway), and the units come back in decreasing predicted cost, the
    order in which the executors hand them out. Within a unit the missions keep their order in
    ``pending``. Deterministic, and batching never changes a result (:mod:`momp_opt.mission.lockstep`).
    """
    return [unit for unit, _ in plan_units(spec, pending, workers)]


def plan_units(spec: SweepSpec, pending: Sequence[tuple[Cell, str, int]],
               workers: int = 1) -> list[tuple[WorkUnit, float]]:
    """:func:`make_units` with each unit's predicted cost (:func:`momp_opt.study.balance.unit_cost`, ms)."""
    groups: list[list[tuple[Cell, str, int]]] = []
    lockstep_groups: dict[str, int] = {}
    batched_cells: dict[str, bool] = {}
    for task in pending:
        cell = task[0]
        if cell.config_hash not in batched_cells:
            batched_cells[cell.config_hash] = (not spec.trajectories
                                               and _lockstep_supported(cell.scenario, cell.solver, cell.horizon))
        if batched_cells[cell.config_hash]:
            if cell.config_hash not in lockstep_groups:
                lockstep_groups[cell.config_hash] = len(groups)
                groups.append([])
            groups[lockstep_groups[cell.config_hash]].append(task)
        else:
            groups.append([task])
    model: dict[tuple[str, str], MissionCost] = {}
    for cell, strategy, _ in pending:
        if (cell.config_hash, strategy) not in model:
            model[cell.config_hash, strategy] = mission_cost(cell.scenario, strategy)
    costs = [[model[c.config_hash, s] for c, s, _ in g] for g in groups]
    plan = balance(costs, workers, spec.batch_size)
    units = []
    for (g, members), cost in zip(plan.units, plan.costs, strict=True):
        cell = groups[g][0][0]
        chunk = [groups[g][i] for i in members]
        units.append((WorkUnit(cell.scenario, cell.solver, cell.horizon,
                               tuple((mission_key(c.config_hash, s, seed), s, seed) for c, s, seed in chunk),
                               trajectories=spec.trajectories, lockstep=batched_cells[cell.config_hash],
                               plugins=spec.plugins), cost))
    return units
