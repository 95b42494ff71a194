"""Plain file formats shared by every writer: CSV with a fixed column schema and strict JSON.

The lowest layer of the package: it imports nothing from momp-opt, so the results store, the
Monte Carlo and the command line can all use it without importing each other.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def json_safe(obj: Any) -> Any:
    """``obj`` with NumPy scalars and arrays made plain and every NaN or infinity made ``None``.

    JSON has no NaN: Python's ``json`` writes a bare ``NaN`` that ``JSON.parse`` and most other
    readers reject, so an undefined metric (a declared precision with nothing declared) is written
    as ``null``.
    """
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def dumps_json(obj: Any, indent: int | None = 2) -> str:
    """Strict JSON text of ``obj`` (see :func:`json_safe`); raises ``ValueError`` on anything left non-finite."""
    return json.dumps(json_safe(obj), indent=indent, allow_nan=False)


def write_csv(path: str | Path, rows: Iterable[dict[str, Any]], columns: Sequence[str] | None = None) -> None:
    """Write dict rows to CSV.

    Parameters
    ----------
    path : str or Path
    rows : iterable of dict
    columns : sequence of str, optional
        The column schema, in order: a row's missing keys are written empty and its other keys are
        dropped, so files written from different sources have the same header. Default: the union
        of the rows' keys in first-seen order.
    """
    rows = list(rows)
    if columns is None:
        keys: list[str] = []
        for r in rows:
            keys += [k for k in r if k not in keys]
    else:
        keys = list(columns)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows({k: _csv_cell(v) for k, v in r.items()} for r in rows)


def _csv_cell(value: Any) -> Any:
    """A missing number is an empty cell, as SQLite's NULL exports: never the text ``nan``."""
    if isinstance(value, np.generic):
        value = value.item()
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    return value


def write_files(out_dir: str | Path, writers: dict[str, Callable[[Path], Any]]) -> Path:
    """Write several files into ``out_dir`` all or nothing: ``writers[name](path)`` writes each.

    They are written into a staging directory inside ``out_dir`` and moved into place only when all
    have been written, so a write that fails (a full disk, say) leaves ``out_dir`` as it was, and
    never a truncated ``runs.csv`` beside an old ``summary.json``. The staging directory is removed
    either way.
    """
    out = Path(out_dir)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        stage = Path(tempfile.mkdtemp(prefix=".momp-writing-", dir=out))
        try:
            for name, write in writers.items():
                write(stage / name)
            for name in writers:
                os.replace(stage / name, out / name)
        finally:
            shutil.rmtree(stage, ignore_errors=True)
    except BaseException:
        if created:  # leave no empty directory behind either
            with contextlib.suppress(OSError):
                out.rmdir()
        raise
    return out


def write_file(path: str | Path, write: Callable[[Path], Any]) -> Path:
    """Write one file whole or not at all (:func:`write_files` for a single file)."""
    p = Path(path)
    write_files(p.parent, {p.name: write})
    return p
