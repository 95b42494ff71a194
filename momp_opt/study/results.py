"""Results: a Monte Carlo directory (``summary.json``, ``runs.csv``, ``consistency.npz``) or a store's cells.

A results directory describes itself: ``summary.json`` embeds the scenario the missions flew
with, so reading it does not depend on the folder a later command runs from.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from momp_opt.config import (
    scenario_from_dict,
)
from momp_opt.io import dumps_json, write_csv, write_files
from momp_opt.registry import STRATEGIES
from momp_opt.study.metrics import consistency_series, summarize
from momp_opt.study.spec import safe_name
from momp_opt.study.store import MISSION_COLUMNS

# One schema for runs.csv, whether the rows come from memory or from a results database.
RUN_COLUMNS: tuple[str, ...] = ("key", *MISSION_COLUMNS)


@dataclass
class MonteCarloResult:
    """Rows (one per mission) and the summary of a Monte Carlo.

    Attributes
    ----------
    rows : list of dict
        :meth:`momp_opt.mission.MissionResult.summary_row` per mission, sorted by (seed, strategy);
        keys starting with ``_`` hold the consistency time series (every ``SERIES_STRIDE`` steps).
    summary : dict
        The ``summary.json`` document (see :func:`summarize`).
    wall_time : float
        Seconds for the whole run.
    """

    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    wall_time: float

    def write(self, out_dir: str | Path) -> Path:
        """Write ``summary.json``, ``runs.csv`` and ``consistency.npz`` into ``out_dir``.

        ``consistency.npz`` holds, per strategy and statistic, a (runs, time) array (NaN after a
        mission ended) and the time axis ``t``, for NEES-over-time plots.
        """
        summary = dumps_json(self.summary)
        series = consistency_series(self.rows)
        # all three or none: a failed write (full disk) leaves no partial results in out_dir
        return write_files(out_dir, {
            "summary.json": lambda p: p.write_text(summary),
            "runs.csv": lambda p: write_csv(p, self.rows, columns=RUN_COLUMNS),
            "consistency.npz": lambda p: np.savez_compressed(p, **series),
        })


class ResultsError(ValueError):
    """A results file is missing, truncated or not what it should be; the message names the file."""


def read_summary(path: str | Path) -> dict[str, Any]:
    """Load a ``summary.json`` (or the one inside a results directory).

    The file holds strict JSON, with ``null`` for an undefined metric; a strategy's metrics (and
    ``wall_time_s``) are read back with NaN there, so the document equals the :func:`summarize`
    dict it was written from. Other ``null`` values (settings a study records) stay ``None``.

    Raises
    ------
    ResultsError
        If the file is missing, unreadable, truncated or not a JSON object (the message names it).
    """
    p = Path(path)
    if p.is_dir():
        p = p / "summary.json"
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ResultsError(f"{p}: no such file (not a Monte Carlo results directory?)") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ResultsError(f"{p}: cannot be read ({exc})") from exc
    except json.JSONDecodeError as exc:
        raise ResultsError(f"{p}: not valid JSON, truncated or corrupt ({exc.msg} at line {exc.lineno})") from exc
    except RecursionError:  # the decoder recurses per nesting level; no summary nests more than 4
        raise ResultsError(f"{p}: not a momp-opt summary (arrays or objects nested too deeply to read)") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("strategies"), dict):
        raise ResultsError(f"{p}: not a momp-opt summary (no 'strategies' table)")
    try:
        doc["strategies"] = _nan_for_null(doc["strategies"])
    except RecursionError:  # nested just shallowly enough for the decoder, not for the recursion here
        raise ResultsError(f"{p}: not a momp-opt summary (field 'strategies' nests too deeply)") from None
    if doc.get("wall_time_s", 0.0) is None:
        doc["wall_time_s"] = float("nan")
    return doc


def _nan_for_null(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _nan_for_null(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_nan_for_null(v) for v in obj]
    return float("nan") if obj is None else obj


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
        ``summary`` as :func:`momp_opt.study.summarize` gives it, plus ``label``,
        ``config_hash``, ``sweep``, ``environment`` and ``missions``. Rows are sorted by (seed,
        strategy), so the summary does not depend on the order the missions finished in.
    """
    out = []
    wanted = None if seeds is None else {int(s) for s in seeds}
    for cell in store.cells():
        rows = [r for r in store.missions(cell=cell["config_hash"], series=True)
                if wanted is None or r["seed"] in wanted]
        if not rows:
            continue
        strategies = sorted(dict.fromkeys(r["strategy"] for r in rows), key=strategy_order)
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
    out = Path(out_dir)
    paths = []
    for res in cell_summaries(store):
        d = out / safe_name(res.summary["label"])
        MonteCarloResult(res.rows, res.summary, float("nan")).write(d)
        paths.append(d)
    return paths


def strategy_order(name: str) -> tuple[int, str]:
    """Registered strategies in registry order, then any other stored name alphabetically."""
    names = STRATEGIES.names()
    return (names.index(name), "") if name in names else (len(names), name)
