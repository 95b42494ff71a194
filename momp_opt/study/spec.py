"""Sweep specifications: cells (scenario variant x solver x horizon) x strategies x seeds, and their keys.

A sweep is data (a TOML file under ``configs/sweeps/``, :func:`load_sweep`) that expands into
*cells* — one scenario (a variant of the base, or an environment of a
:class:`momp_opt.study.families.FamilySpec`) with one solver and horizon — and, per cell, one
mission per strategy and seed. Every mission has a key (:func:`mission_key`) made of the cell's
content hash, the strategy and the seed: the results store skips what it holds, so an interrupted
sweep resumes and never duplicates a mission. Everything is validated before any work.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from momp_opt.config import (
    ESTIMATOR_KINDS,
    MAX_SEED,
    STRATEGY_NAMES,
    ConfigError,
    Scenario,
    check_mission_memory,
    load_toml,
    scenario_from_dict,
    scenario_to_dict,
    set_field,
)
from momp_opt.registry import PLANNERS, STRATEGIES, PluginError, load_plugins
from momp_opt.solvers.base import make_planner
from momp_opt.study.families import family_from_dict

# Longest missions first keeps every worker busy to the end (plain MOMP mostly times out).
_STRATEGY_ORDER = {"momp": 0, "adaptive": 1, "naive": 2}
SERIES_STRIDE = 10  # NEES/NIS series are kept every SERIES_STRIDE steps (1 s at T = 0.1 s)


SERIES_KEYS = ("nees_position", "nees_state", "nis")


DEFAULT_BATCH_SIZE = 100  # lockstep missions per unit: 0.35-0.4 ms per mission-step at 90-150 (benchmark_mc.py)


# A sweep's seeds are held in memory as a list; a million per sweep is far beyond any published study.
MAX_SEEDS_PER_SWEEP = 1_000_000

# Every cell is a scenario validated and hashed before any mission runs, about 1 ms apiece: 10,000
# cells is 10 s of validation, 250 times the largest shipped sweep (40 cells). Counted as a product
# of the axes before any cell is built.
MAX_CELLS_PER_SWEEP = 10_000


# A sweep name becomes a file name (results/<name>.sqlite): no path separators, no "..".
_PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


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
    plugins : tuple of str
        Modules imported before validation and in every worker (they register strategies or
        planners, :mod:`momp_opt.registry`).
    """

    name: str
    cells: tuple[Cell, ...]
    strategies: tuple[str, ...]
    seeds: tuple[int, ...]
    batch_size: int = DEFAULT_BATCH_SIZE
    trajectories: bool = False
    skipped: tuple[str, ...] = ()
    source: str = ""
    plugins: tuple[str, ...] = ()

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
                      horizon: int = 1, name: str = "mc", batch_size: int = DEFAULT_BATCH_SIZE,
                      plugins: Sequence[str] = ()) -> SweepSpec:
    """The sweep of a plain Monte Carlo (``momp mc``): one cell."""
    load_plugins(plugins)
    _string_list(list(strategies), "strategies", STRATEGIES.names())
    make_planner(solver, scenario, horizon)  # fails on a bad solver/horizon before any work
    cell = Cell(scenario, solver, horizon, cell_label(scenario, solver, horizon, {}, None))
    return SweepSpec(name=name, cells=(cell,), strategies=tuple(strategies), seeds=tuple(int(s) for s in seeds),
                     batch_size=batch_size, source=scenario.source, plugins=tuple(plugins))


_SWEEP_KEYS = {"name", "scenario", "strategies", "solvers", "horizons", "estimators", "seeds", "batch_size",
               "trajectories", "vary", "plugins"}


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

    plugins = sw.get("plugins", [])
    if not isinstance(plugins, list) or not all(isinstance(m, str) and m for m in plugins):
        raise ConfigError("sweep.plugins", "must be a list of module names", plugins)
    try:
        load_plugins(plugins)
    except PluginError as exc:
        raise ConfigError("sweep.plugins", str(exc)) from exc
    strategies = _string_list(sw.get("strategies", list(STRATEGY_NAMES)), "sweep.strategies", STRATEGIES.names())
    solvers = _string_list(sw.get("solvers", ["grid"]), "sweep.solvers", PLANNERS.names())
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
    _check_cell_count(vary, estimators, family.environments if family else 1, solvers, horizons)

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
        if family is not None:  # an environment may have up to n_sops[1] SOPs, each one more noise stream
            check_mission_memory(sc.T, sc.timeout, family.n_sops[1], path="family.n_sops", value=list(family.n_sops))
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
                     source=source, plugins=tuple(plugins))


def _check_cell_count(vary: Mapping[str, list[Any]], estimators: Sequence[str], environments: int,
                      solvers: Sequence[str], horizons: Sequence[int]) -> None:
    """Refuse more than :data:`MAX_CELLS_PER_SWEEP` cells, counted as the product of the axes (nothing is built)."""
    pairs = sum(1 for s in solvers for h in horizons if not (s == "grid" and h != 1))  # as the expansion skips
    axes = [(f"sweep.vary.{k}", len(v)) for k, v in vary.items()]
    axes += [("sweep.estimators", len(estimators)), ("family.environments", environments),
             ("sweep.solvers x sweep.horizons", pairs)]
    cells = math.prod(n for _, n in axes)
    if cells > MAX_CELLS_PER_SWEEP:
        largest = max(axes, key=lambda a: a[1])  # the field named: the axis with the most values
        shown = " x ".join(f"{name} ({n:,})" for name, n in axes if n > 1)
        raise ConfigError(largest[0], f"{shown} = {cells:,} cells, more than the limit of {MAX_CELLS_PER_SWEEP:,} "
                          "per sweep", largest[1])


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


def safe_name(label: str) -> str:
    """A label as a directory name."""
    keep = "".join(ch if ch.isalnum() or ch in "-_.=" else "_" for ch in label)
    return keep.strip("_") or "cell"
