"""Embedded results store: one SQLite file, one row per finished mission.

A sweep (:mod:`momp_opt.sweep`) writes each mission's row in its own transaction as soon as the
mission ends, so an interrupted sweep (Ctrl-C, SIGKILL, a crash) loses at most the missions in
flight. Every row carries a unique *mission key* — a hash of the scenario content, the strategy,
the solver, the horizon and the seed — so rerunning the same sweep skips what is done and never
duplicates a mission (``INSERT`` on a ``UNIQUE`` key inside the same transaction as the check).

Tables
------
``meta``
    ``(key, value)``: ``format = momp-opt-results`` and ``schema_version``; a file without them is
    refused (never silently overwritten).
``cells``
    One row per sweep cell (a scenario variant x solver x horizon): its ``config_hash``, ``label``
    and the scenario's raw TOML dict as JSON, so summaries can be rebuilt from the file alone.
``missions``
    The metrics of :meth:`momp_opt.simulation.MissionResult.summary_row`, the identification
    (sweep, cell, strategy, solver, horizon, estimator, seed, environment), ``code_version``,
    ``wall_time``, ``error`` (the traceback if the mission raised, status ``error``) and
    ``series``: the NEES/NIS time series (every :data:`momp_opt.sweep.SERIES_STRIDE` steps) as a
    compressed ``.npz`` blob.
``trajectories``
    Optional per-step records (:class:`momp_opt.simulation.StepRecord`) as compressed ``.npz``.
"""

from __future__ import annotations

import io
import json
import sqlite3
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from momp_opt.io import write_csv

FORMAT_NAME = "momp-opt-results"
SCHEMA_VERSION = 1

#: Mission columns and their SQLite types (besides ``id``, ``key`` and the blobs).
MISSION_COLUMNS: dict[str, str] = {
    "sweep": "TEXT", "cell": "TEXT", "config_hash": "TEXT", "scenario": "TEXT", "environment": "INTEGER",
    "strategy": "TEXT", "solver": "TEXT", "horizon": "INTEGER", "estimator": "TEXT", "seed": "INTEGER",
    "status": "TEXT", "declared": "INTEGER", "success": "INTEGER", "end_time": "REAL",
    "final_true_x": "REAL", "final_true_y": "REAL", "final_est_x": "REAL", "final_est_y": "REAL",
    "final_error": "REAL", "final_distance": "REAL", "final_nees": "REAL", "infeasible_steps": "INTEGER",
    "fallback_steps": "INTEGER", "steps": "INTEGER", "wall_time": "REAL", "error": "TEXT",
    "code_version": "TEXT", "finished_at": "REAL",
}
_BOOL_COLUMNS = ("declared", "success")


class StoreError(RuntimeError):
    """The file is not a momp-opt results database (or not a database at all), or is corrupt."""


def _encode_arrays(arrays: Mapping[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    return buf.getvalue()


def _decode_arrays(blob: bytes | None) -> dict[str, np.ndarray]:
    if not blob:
        return {}
    with np.load(io.BytesIO(blob)) as z:
        return {k: z[k] for k in z.files}


class ResultStore:
    """A momp-opt SQLite results database.

    Parameters
    ----------
    path : str or Path
        The database file. Created (with the schema) if it does not exist; an existing file must be
        a momp-opt results database of a known schema version, else :class:`StoreError` is raised
        and the file is left untouched.
    create : bool
        Allow creating a new file (``False``: a missing file is an error, for read-only tools).
    """

    def __init__(self, path: str | Path, create: bool = True):
        self.path = Path(path)
        exists = self.path.exists()
        if not exists and not create:
            raise StoreError(f"results database {str(self.path)!r} does not exist")
        if exists and self.path.is_dir():
            raise StoreError(f"results database {str(self.path)!r} is a directory, not a file")
        if exists:
            _check_sqlite_header(self.path)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._conn = sqlite3.connect(str(self.path), timeout=60.0)
        try:
            if exists:
                self._check_schema()
            else:
                self._create_schema()
        except sqlite3.DatabaseError as exc:
            self._conn.close()
            raise StoreError(f"{str(self.path)!r} is not a readable SQLite database: {exc}") from exc
        except StoreError:
            self._conn.close()
            raise

    # ------------------------------------------------------------------ schema

    def _create_schema(self) -> None:
        cols = ", ".join(f"{name} {kind}" for name, kind in MISSION_COLUMNS.items())
        with self._conn:
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
            self._conn.executemany("INSERT INTO meta VALUES (?, ?)",
                                   [("format", FORMAT_NAME), ("schema_version", str(SCHEMA_VERSION)),
                                    ("created_at", repr(time.time()))])
            self._conn.execute("CREATE TABLE cells (config_hash TEXT PRIMARY KEY, sweep TEXT, label TEXT, "
                               "solver TEXT, horizon INTEGER, estimator TEXT, scenario TEXT, environment INTEGER, "
                               "raw_config TEXT NOT NULL, source TEXT)")
            self._conn.execute(f"CREATE TABLE missions (id INTEGER PRIMARY KEY, key TEXT NOT NULL UNIQUE, {cols}, "
                               "series BLOB)")
            self._conn.execute("CREATE INDEX missions_cell ON missions (cell, strategy, seed)")
            self._conn.execute("CREATE TABLE trajectories (key TEXT PRIMARY KEY, record BLOB NOT NULL)")

    def _check_schema(self) -> None:
        tables = {r[0] for r in self._conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if "meta" not in tables:
            raise StoreError(f"{str(self.path)!r} is an SQLite database but not a momp-opt results database "
                             f"(tables: {sorted(tables) or 'none'}); refusing to write to it")
        meta = dict(self._conn.execute("SELECT key, value FROM meta").fetchall())
        if meta.get("format") != FORMAT_NAME:
            raise StoreError(f"{str(self.path)!r} is not a momp-opt results database "
                             f"(meta.format = {meta.get('format')!r}); refusing to write to it")
        if meta.get("schema_version") != str(SCHEMA_VERSION):
            raise StoreError(f"{str(self.path)!r} has schema version {meta.get('schema_version')!r}; "
                             f"this momp-opt reads version {SCHEMA_VERSION}")
        missing = {"cells", "missions", "trajectories"} - tables
        if missing:
            raise StoreError(f"{str(self.path)!r} is a damaged momp-opt results database (missing tables "
                             f"{sorted(missing)})")
        ok = self._conn.execute("PRAGMA quick_check").fetchone()[0]
        if ok != "ok":
            raise StoreError(f"{str(self.path)!r} is corrupt (sqlite quick_check: {ok})")

    def close(self) -> None:
        """Close the connection (rows are already committed)."""
        self._conn.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ writing

    def add_cell(self, config_hash: str, *, sweep: str, label: str, solver: str, horizon: int, estimator: str,
                 scenario: str, environment: int | None, raw_config: Mapping[str, Any], source: str = "") -> None:
        """Record a sweep cell (idempotent: an existing ``config_hash`` is kept)."""
        with self._conn:
            self._conn.execute(
                "INSERT OR IGNORE INTO cells VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (config_hash, sweep, label, solver, int(horizon), estimator, scenario, environment,
                 json.dumps(raw_config, sort_keys=True), source),
            )

    def add_mission(self, key: str, row: Mapping[str, Any], series: Mapping[str, np.ndarray] | None = None,
                    record: Mapping[str, np.ndarray] | None = None) -> bool:
        """Insert one finished mission in its own transaction.

        Parameters
        ----------
        key : str
            The mission key (:func:`momp_opt.sweep.mission_key`).
        row : mapping
            Column values (:data:`MISSION_COLUMNS`; missing ones are NULL, unknown ones are ignored).
        series : mapping of str to ndarray, optional
            NEES/NIS time series.
        record : mapping of str to ndarray, optional
            A per-step trajectory (stored in ``trajectories``).

        Returns
        -------
        bool
            ``False`` if a mission with this key was already stored (nothing is written).
        """
        values = [_sql_value(row.get(c)) for c in MISSION_COLUMNS]
        blob = _encode_arrays(series) if series else None
        with self._conn:
            cur = self._conn.execute(
                f"INSERT OR IGNORE INTO missions (key, {', '.join(MISSION_COLUMNS)}, series) "
                f"VALUES ({', '.join('?' * (len(MISSION_COLUMNS) + 2))})",
                [key, *values, blob],
            )
            inserted = cur.rowcount == 1
            if inserted and record:
                self._conn.execute("INSERT OR REPLACE INTO trajectories VALUES (?, ?)", (key, _encode_arrays(record)))
        return inserted

    # ------------------------------------------------------------------ reading

    def completed_keys(self) -> set[str]:
        """Keys of every stored mission (errors included: a raising mission is not retried)."""
        return {r[0] for r in self._conn.execute("SELECT key FROM missions")}

    def code_versions(self) -> set[str]:
        """Distinct code versions of the stored missions."""
        return {r[0] for r in self._conn.execute("SELECT DISTINCT code_version FROM missions") if r[0] is not None}

    def count(self) -> int:
        """Number of stored missions."""
        return int(self._conn.execute("SELECT COUNT(*) FROM missions").fetchone()[0])

    def cells(self) -> list[dict[str, Any]]:
        """Every cell, in insertion order, with its raw config decoded."""
        cur = self._conn.execute("SELECT * FROM cells ORDER BY rowid")
        names = [d[0] for d in cur.description]
        out = []
        for r in cur.fetchall():
            d = dict(zip(names, r, strict=True))
            d["raw_config"] = json.loads(d["raw_config"])
            out.append(d)
        return out

    def missions(self, cell: str | None = None, series: bool = False) -> list[dict[str, Any]]:
        """Mission rows, ordered by (cell, seed, strategy, id).

        Parameters
        ----------
        cell : str, optional
            Only this cell's config hash.
        series : bool
            Also decode the NEES/NIS series into ``_nees_position`` etc. (as Monte Carlo rows carry).
        """
        cols = ["key", *MISSION_COLUMNS] + (["series"] if series else [])
        query = f"SELECT {', '.join(cols)} FROM missions"
        args: tuple = ()
        if cell is not None:
            query += " WHERE config_hash = ?"
            args = (cell,)
        rows = []
        for r in self._conn.execute(query + " ORDER BY config_hash, seed, strategy, id", args):
            d = dict(zip(cols, r, strict=True))
            for c in _BOOL_COLUMNS:
                if d[c] is not None:
                    d[c] = bool(d[c])
            if series:
                for k, v in _decode_arrays(d.pop("series")).items():
                    d["_" + k] = v
            rows.append(d)
        return rows

    def trajectory(self, key: str) -> dict[str, np.ndarray] | None:
        """The stored per-step record of mission ``key``, or None."""
        r = self._conn.execute("SELECT record FROM trajectories WHERE key = ?", (key,)).fetchone()
        return None if r is None else _decode_arrays(r[0])

    # ------------------------------------------------------------------ export

    def export_csv(self, path: str | Path) -> Path:
        """All mission rows (no blobs) to CSV."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        write_csv(p, self.missions(), columns=["key", *MISSION_COLUMNS])
        return p

    def export_parquet(self, path: str | Path) -> Path:
        """All mission rows (no blobs) to Parquet (needs ``pyarrow``: ``pip install momp-opt[parquet]``)."""
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise StoreError("Parquet export needs pyarrow: pip install 'momp-opt[parquet]'") from exc
        rows = self.missions()
        columns = ["key", *MISSION_COLUMNS]
        table = pa.table({c: [r[c] for r in rows] for c in columns})
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, p)
        return p


def _sql_value(v: Any) -> Any:
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, bool):
        return int(v)
    return v


def _check_sqlite_header(path: Path) -> None:
    with open(path, "rb") as fh:
        head = fh.read(16)
    if head and head != b"SQLite format 3\x00":
        raise StoreError(f"{str(path)!r} exists and is not an SQLite database; refusing to overwrite it")
    if not head:
        raise StoreError(f"{str(path)!r} exists and is empty (not a momp-opt results database); "
                         "remove it or choose another --db")
