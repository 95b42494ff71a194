"""Embedded results store: one SQLite file, one row per finished mission.

A sweep (:mod:`momp_opt.study.engine`) writes each mission's row in its own transaction as soon as the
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
    The metrics of :meth:`momp_opt.mission.MissionResult.summary_row`, the identification
    (sweep, cell, strategy, solver, horizon, estimator, seed, environment), ``code_version``,
    ``wall_time``, ``error`` (the traceback if the mission raised, status ``error``) and
    ``series``: the NEES/NIS time series (every :data:`momp_opt.study.spec.SERIES_STRIDE` steps) as a
    compressed ``.npz`` blob. Columns added since a database was created (:data:`ADDED_COLUMNS`:
    ``declared_success``, ``certified_radius``) are added to it when it is opened for writing; read
    only, a database without them gives NULL (None) there.
``trajectories``
    Optional per-step records (:class:`momp_opt.mission.StepRecord`) as compressed ``.npz``.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import io
import json
import os
import socket
import sqlite3
import time
import urllib.parse
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from momp_opt.io import write_csv, write_file
from momp_opt.process import keep_from_workers, release_from_workers

FORMAT_NAME = "momp-opt-results"
SCHEMA_VERSION = 1

#: Mission columns and their SQLite types (besides ``id``, ``key`` and the blobs).
MISSION_COLUMNS: dict[str, str] = {
    "sweep": "TEXT", "cell": "TEXT", "config_hash": "TEXT", "scenario": "TEXT", "environment": "INTEGER",
    "strategy": "TEXT", "solver": "TEXT", "horizon": "INTEGER", "estimator": "TEXT", "seed": "INTEGER",
    "status": "TEXT", "declared": "INTEGER", "success": "INTEGER", "declared_success": "INTEGER",
    "end_time": "REAL", "final_true_x": "REAL", "final_true_y": "REAL", "final_est_x": "REAL", "final_est_y": "REAL",
    "final_error": "REAL", "final_distance": "REAL", "final_nees": "REAL", "certified_radius": "REAL",
    "reach_certifiable": "REAL", "reach_radius": "REAL", "reach_unreachable_since": "REAL",
    "reach_lambda_lower_bound": "REAL", "replans": "REAL", "replan_median_ms": "REAL",
    "rollout_deviation_share": "REAL", "rollout_arrival_share": "REAL", "rollout_predicted_time": "REAL",
    "rollout_prediction_error": "REAL", "rollout_tour_share": "REAL", "rollout_detour_share": "REAL",
    "rollout_planned_share": "REAL",
    "smoother_calls": "REAL",
    "smoother_iterations": "REAL",
    "smoother_unconverged": "REAL", "smoother_fallbacks": "REAL", "smoother_restarts": "REAL",
    "smoother_median_ms": "REAL", "smoother_max_ms": "REAL", "components_mean": "REAL", "components_max": "REAL",
    "infeasible_steps": "INTEGER", "fallback_steps": "INTEGER", "steps": "INTEGER", "wall_time": "REAL",
    "error": "TEXT", "code_version": "TEXT", "finished_at": "REAL",
}
#: Mission columns a database of the same schema version may lack (it was created before they existed).
ADDED_COLUMNS: tuple[str, ...] = ("declared_success", "certified_radius", "reach_certifiable", "reach_radius",
                                   "reach_unreachable_since", "reach_lambda_lower_bound", "replans",
                                   "replan_median_ms", "rollout_deviation_share", "rollout_arrival_share",
                                   "rollout_predicted_time", "rollout_prediction_error", "components_mean",
                                   "components_max", "smoother_calls", "smoother_iterations",
                                   "smoother_unconverged", "smoother_fallbacks", "smoother_restarts",
                                   "smoother_median_ms",
                                   "smoother_max_ms", "rollout_tour_share", "rollout_detour_share",
                                   "rollout_planned_share")
_BOOL_COLUMNS = ("declared", "success", "declared_success")
#: How the error of a mission lost with its worker process starts. Such a row is not a result of the
#: mission (it may fly fine with more memory), so a rerun flies it again and replaces the row.
WORKER_DIED = "worker process died"
_LOST_ROW = f"status = 'error' AND error LIKE '{WORKER_DIED}%'"  # SQL condition of such a row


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


def _sqlite_errors(method: Callable) -> Callable:
    """Turn an ``sqlite3.Error`` of a store method into one :class:`StoreError` line naming the database.

    A full disk may first show as "disk I/O error" on a read (SQLite cannot extend its WAL index).
    """

    @functools.wraps(method)
    def wrapper(self: ResultStore, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, *args, **kwargs)
        except sqlite3.Error as exc:
            raise StoreError(_sqlite_problem(self.path, exc)) from exc

    return wrapper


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
        self._absent: list[str] = []  # ADDED_COLUMNS this (read-only) database lacks
        self._writing = create
        if self.path.is_dir():
            raise StoreError(f"results database {str(self.path)!r} is a directory, not a file")
        exists = self.path.exists()
        if not exists and not create:
            raise StoreError(f"results database {str(self.path)!r} does not exist")
        fresh = not exists or self.path.stat().st_size == 0
        if fresh and not create:
            raise StoreError(f"results database {str(self.path)!r} is an empty file, not a momp-opt results database")
        if not fresh:
            _check_sqlite_header(self.path, writing=create)
        if create:
            _check_writable(self.path)
        if not create:
            self._open_for_reading()
            return
        try:
            self._conn = sqlite3.connect(str(self.path), timeout=60.0)
        except sqlite3.Error as exc:
            raise StoreError(_sqlite_problem(self.path, exc)) from exc
        try:
            self._open_for_writing(fresh)
        except sqlite3.DatabaseError as exc:
            self._conn.close()
            raise StoreError(_sqlite_problem(self.path, exc)) from exc
        except StoreError:
            self._conn.close()
            raise

    def _open_for_reading(self) -> None:
        """Open read-only (``mode=ro``): a reader never creates, changes or locks out anything.

        A database in WAL mode needs its ``-shm`` index, which SQLite cannot create on a read-only
        filesystem or a full disk ("unable to open database file", "disk I/O error"). There nobody
        can be writing the file either, so it is then read as immutable.
        """
        uri = f"file:{urllib.parse.quote(str(self.path.resolve()))}"
        problem: sqlite3.Error | None = None
        for mode in ("?mode=ro", "?mode=ro&immutable=1"):
            try:
                self._conn = sqlite3.connect(uri + mode, uri=True, timeout=60.0)
            except sqlite3.Error as exc:
                problem = exc
                continue
            try:
                self._check_schema()
                return
            except StoreError:
                self._conn.close()
                raise
            except sqlite3.OperationalError as exc:  # the -shm index could not be made: try immutable
                self._conn.close()
                problem = exc
            except sqlite3.DatabaseError as exc:
                self._conn.close()
                raise StoreError(_sqlite_problem(self.path, exc)) from exc
        raise StoreError(_sqlite_problem(self.path, problem)) from problem

    # ------------------------------------------------------------------ schema

    def _open_for_writing(self, fresh: bool) -> None:
        """Create the schema in a new (or zero-length) file, or check an existing one.

        The check and the creation happen in one ``BEGIN IMMEDIATE`` transaction: two processes
        opening the same new file at once serialise on SQLite's own lock, and the second finds the
        schema the first created (instead of an empty file it would refuse).
        """
        self._conn.execute("BEGIN IMMEDIATE")
        try:
            tables = {r[0] for r in self._conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            if tables or not fresh:
                self._check_schema()
                for name in self._absent:  # a database created before these columns existed
                    self._conn.execute(f"ALTER TABLE missions ADD COLUMN {name} {MISSION_COLUMNS[name]}")
                self._absent = []
            else:
                self._create_tables()
        except BaseException:
            self._conn.rollback()
            raise
        self._conn.commit()
        # WAL lets readers (momp results, momp report) work while a sweep writes; persistent in the file.
        self._conn.execute("PRAGMA journal_mode=WAL")

    def _create_tables(self) -> None:
        cols = ", ".join(f"{name} {kind}" for name, kind in MISSION_COLUMNS.items())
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

    @contextlib.contextmanager
    def writer_lock(self, on_wait: Callable[[str], None] | None = None) -> Iterator[None]:
        """Hold the database's writer lock: one sweep at a time writes missions into it.

        A second ``momp sweep`` (or ``momp mc --db``) on the same database waits here until the
        first finishes, then finds the first's missions stored and runs only what is left, so two
        processes started together never fly the same mission twice. The lock is an advisory
        ``flock`` on ``<db>.lock``, released by the kernel when its holder exits, even on SIGKILL.

        Parameters
        ----------
        on_wait : callable, optional
            Called once with a message naming the holder if the lock is taken.
        """
        lock_path = self.path.with_name(self.path.name + ".lock")
        try:
            fh = open(lock_path, "a+")
        except OSError as exc:
            raise StoreError(f"cannot create the lock file {str(lock_path)!r}: {exc.strerror}") from exc
        keep_from_workers(fh.fileno())  # a forked worker closes it: the lock ends with this process
        try:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                fh.seek(0)
                if on_wait is not None:
                    on_wait(f"{self.path} is being written by {_describe_holder(fh.read().strip(), lock_path)}; "
                            "waiting for it to finish (its missions will then be skipped here)")
                fcntl.flock(fh, fcntl.LOCK_EX)
            fh.seek(0)
            fh.truncate()
            fh.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
            fh.flush()
            yield
        finally:
            release_from_workers(fh.fileno())
            fh.close()

    def _refusal(self) -> str:
        """What a schema error adds when the store was opened to write (a reader only reports)."""
        return "; refusing to write to it" if self._writing else ""

    def _check_schema(self) -> None:
        tables = {r[0] for r in self._conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if "meta" not in tables:
            raise StoreError(f"{str(self.path)!r} is an SQLite database but not a momp-opt results database "
                             f"(tables: {sorted(tables) or 'none'}){self._refusal()}")
        meta = dict(self._conn.execute("SELECT key, value FROM meta").fetchall())
        if meta.get("format") != FORMAT_NAME:
            raise StoreError(f"{str(self.path)!r} is not a momp-opt results database "
                             f"(meta.format = {meta.get('format')!r}){self._refusal()}")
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
        have = {r[1] for r in self._conn.execute("PRAGMA table_info(missions)")}
        lacking = [c for c in MISSION_COLUMNS if c not in have]
        if any(c not in ADDED_COLUMNS for c in lacking):
            raise StoreError(f"{str(self.path)!r} is a damaged momp-opt results database (table missions lacks "
                             f"columns {lacking})")
        self._absent = lacking

    def close(self) -> None:
        """Close the connection (rows are already committed)."""
        self._conn.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ writing

    @_sqlite_errors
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
            The mission key (:func:`momp_opt.study.spec.mission_key`).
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
        try:
            with self._conn:
                # a mission lost with its worker is not a result: a rerun's row replaces it
                self._conn.execute(f"DELETE FROM missions WHERE key = ? AND {_LOST_ROW}", (key,))
                cur = self._conn.execute(
                    f"INSERT OR IGNORE INTO missions (key, {', '.join(MISSION_COLUMNS)}, series) "
                    f"VALUES ({', '.join('?' * (len(MISSION_COLUMNS) + 2))})",
                    [key, *values, blob],
                )
                inserted = cur.rowcount == 1
                if inserted and record:
                    self._conn.execute("INSERT OR REPLACE INTO trajectories VALUES (?, ?)",
                                       (key, _encode_arrays(record)))
        except sqlite3.Error as exc:
            try:
                kept = f"the {self.count()} stored before it are kept"
            except StoreError:  # the same fault may refuse the count too
                kept = "those stored before it are kept"
            raise StoreError(f"{_sqlite_problem(self.path, exc)}; mission {key} was not stored, {kept} — "
                             "rerun to resume") from exc
        return inserted

    # ------------------------------------------------------------------ reading

    @_sqlite_errors
    def completed_keys(self) -> set[str]:
        """Keys of every stored mission (errors included: a raising mission is not retried).

        Missions lost with their worker process (:data:`WORKER_DIED`) are left
        out: they did not fail, they were not flown to the end, so a rerun flies them again.
        """
        return {r[0] for r in self._conn.execute(f"SELECT key FROM missions WHERE NOT ({_LOST_ROW})")}

    @_sqlite_errors
    def code_versions(self) -> set[str]:
        """Distinct code versions of the stored missions."""
        return {r[0] for r in self._conn.execute("SELECT DISTINCT code_version FROM missions") if r[0] is not None}

    @_sqlite_errors
    def count(self) -> int:
        """Number of stored missions."""
        return int(self._conn.execute("SELECT COUNT(*) FROM missions").fetchone()[0])

    @_sqlite_errors
    def cells(self) -> list[dict[str, Any]]:
        """Every cell, in insertion order, with its raw config decoded."""
        cur = self._conn.execute("SELECT * FROM cells ORDER BY rowid")
        names = [d[0] for d in cur.description]
        out = []
        for r in cur.fetchall():
            d = dict(zip(names, r, strict=True))
            try:
                d["raw_config"] = json.loads(d["raw_config"])
            except (ValueError, RecursionError) as exc:  # written by momp it is neither; a damaged file may be
                raise StoreError(f"{str(self.path)!r}: cell {d['config_hash']}: its stored scenario is not "
                                 f"readable JSON ({type(exc).__name__})") from exc
            out.append(d)
        return out

    @_sqlite_errors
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
        query = f"SELECT {', '.join(f'NULL AS {c}' if c in self._absent else c for c in cols)} FROM missions"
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

    @_sqlite_errors
    def trajectory(self, key: str) -> dict[str, np.ndarray] | None:
        """The stored per-step record of mission ``key``, or None."""
        r = self._conn.execute("SELECT record FROM trajectories WHERE key = ?", (key,)).fetchone()
        return None if r is None else _decode_arrays(r[0])

    # ------------------------------------------------------------------ export

    def export_csv(self, path: str | Path) -> Path:
        """All mission rows (no blobs) to CSV, whole or not at all (:func:`momp_opt.io.write_file`)."""
        rows = self.missions()
        return write_file(path, lambda p: write_csv(p, rows, columns=["key", *MISSION_COLUMNS]))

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
        return write_file(path, lambda p: pq.write_table(table, p))


def _sql_value(v: Any) -> Any:
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, bool):
        return int(v)
    return v


def _describe_holder(written: str, lock_path: Path) -> str:
    """Who holds the writer lock: the line its holder wrote, checked against the processes alive.

    A holder that has exited cannot hold a ``flock``; if the lock is taken anyway, the processes that
    keep it (orphaned workers of a killed sweep of an older momp-opt, which kept the descriptor) are
    found in ``/proc`` and named, so the user knows what to stop.
    """
    parts = written.split()
    holder = written or "another process"
    if len(parts) >= 4 and parts[0] == "pid" and parts[1].isdigit() and parts[3] == socket.gethostname():
        pid = int(parts[1])
        if not _alive(pid):
            keepers = [p for p in _processes_with_open(lock_path) if p != os.getpid()]
            listed = ", ".join(map(str, keepers)) if keepers else "unknown processes"
            holder = (f"processes {listed}, left running by pid {pid} which has exited "
                      f"(stop them with kill {' '.join(map(str, keepers))})" if keepers else
                      f"{listed} (pid {pid}, which wrote the lock, has exited)")
    return holder


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _processes_with_open(path: Path) -> list[int]:
    """PIDs of the processes with ``path`` open (Linux ``/proc``; empty elsewhere or if unreadable)."""
    target = str(path.resolve())
    found = []
    for entry in Path("/proc").glob("[0-9]*"):
        try:
            if any(os.readlink(fd) == target for fd in (entry / "fd").iterdir()):
                found.append(int(entry.name))
        except OSError:
            continue
    return sorted(found)


def _check_sqlite_header(path: Path, writing: bool = True) -> None:
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        raise StoreError(f"results database {str(path)!r} cannot be read: {exc.strerror}") from exc
    if head != b"SQLite format 3\x00":
        raise StoreError(f"{str(path)!r} exists and is not an SQLite database"
                         + ("; refusing to overwrite it" if writing else " (not a momp-opt results database)"))


def _check_writable(path: Path) -> None:
    """Refuse, before any work, a database that could be read but never written."""
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StoreError(f"cannot create the directory {str(parent)!r} for results database "
                         f"{str(path)!r}: {exc.strerror}") from exc
    # SQLite writes a journal (-wal, -shm) beside the file, so the directory must be writable too.
    if not os.access(parent, os.W_OK | os.X_OK):
        raise StoreError(f"results database {str(path)!r}: directory {str(parent)!r} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise StoreError(f"results database {str(path)!r} is read-only; choose another --db")


def _sqlite_problem(path: Path, exc: sqlite3.Error) -> str:
    """One line on what SQLite refused, naming the database."""
    text = str(exc)
    if "readonly" in text:
        return f"results database {str(path)!r} is read-only ({text}); choose another --db"
    if "disk is full" in text or "database or disk is full" in text:
        return f"results database {str(path)!r}: the disk is full ({text})"
    if "disk I/O error" in text:
        return f"results database {str(path)!r}: {text} (is the disk full?)"
    if "unable to open" in text:
        return f"results database {str(path)!r} cannot be opened ({text})"
    return f"{str(path)!r} is not a readable SQLite database: {text}"
