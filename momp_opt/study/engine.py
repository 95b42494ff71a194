"""The sweep engine: run every mission of a spec not yet in the results store.

Each finished mission is written in its own transaction (:class:`momp_opt.study.store.ResultStore`),
so an interrupted sweep (Ctrl-C, SIGKILL, a crash) loses at most the missions in flight, and a
rerun skips what is stored. The store's writer lock serialises concurrent sweeps on one database.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from momp_opt.config import (
    scenario_to_dict,
)
from momp_opt.process import stop_name, stop_status
from momp_opt.study import executors
from momp_opt.study.executors import EXECUTORS, SchedulerUnreachable
from momp_opt.study.spec import SweepSpec, mission_key
from momp_opt.study.store import ResultStore
from momp_opt.study.units import MissionOutput, make_units


class SweepInterrupted(RuntimeError):
    """Raised when a sweep is interrupted (Ctrl-C, SIGTERM, SIGHUP); every finished mission is already stored.

    Attributes
    ----------
    status : int
        The exit status a command stopping for it returns: 128 + the signal (130 for Ctrl-C).
    """

    def __init__(self, message: str, status: int = 130):
        super().__init__(message)
        self.status = status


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


def environment_info() -> dict[str, str]:
    """What a result's last bits depend on besides the code: the interpreter, the numerical packages, the CPU.

    A closed loop amplifies a last-bit difference in the arithmetic (another CPU's instructions for the
    same compiled kernel, another BLAS) into another mission, so a results directory records these
    beside :func:`code_version` (``summary.json``'s ``environment``).
    """
    import importlib.metadata
    import platform

    info = {"code_version": code_version(), "python": platform.python_version(), "platform": platform.platform(),
            "machine": platform.machine(), "cpu": _cpu_model()}
    for name in ("numpy", "scipy", "numba", "llvmlite", "casadi"):
        try:
            info[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            info[name] = "not installed"
    return info


def _cpu_model() -> str:
    import platform

    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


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

    if executor not in EXECUTORS:
        raise ValueError(f"executor: must be one of {list(EXECUTORS)}, got {executor!r}")
    if scheduler:
        problem = executors.scheduler_problem(scheduler)
        if problem:
            raise SchedulerUnreachable(problem)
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

    def on_note(message: str) -> None:
        bar(f"momp: {message}")

    try:
        executors.run_units(units, jobs, executor, scheduler, on_done, on_note)
    except KeyboardInterrupt as exc:
        bar(None)
        if db is None:
            kept = "nothing is stored without a results database (--db makes a run resumable)"
        else:
            kept = (f"those and the {len(tasks) - len(pending)} stored before are kept in {db.path} — rerun the same "
                    "command to resume")
        raise SweepInterrupted(f"stopped by {stop_name(exc)} after {len(rows)} of {len(pending)} pending "
                               f"missions; {kept}", stop_status(exc)) from exc
    bar(None)
    return SweepOutcome(spec, len(tasks), len(tasks) - len(pending), len(rows), errors,
                        time.perf_counter() - started, rows)


def _progress(progress: bool | Callable[[int, int], None], total: int) -> Callable[[int | str | None], None]:
    """``update(done)``: progress; ``update(None)``: close the bar; ``update(text)``: a line on stderr."""

    def plain(done: int | str | None) -> None:
        if isinstance(done, str):
            print(done, file=sys.stderr)
        elif done is not None and callable(progress):
            progress(done, total)

    if callable(progress) or not progress or total == 0:
        return plain
    from tqdm import tqdm

    bar = tqdm(total=total, unit="mission", file=sys.stderr, dynamic_ncols=True)

    def update(done: int | str | None) -> None:
        if isinstance(done, str):
            bar.write(done, file=sys.stderr)  # above the bar, which is redrawn below it
        elif done is None:
            bar.close()
        else:
            bar.update(done - bar.n)

    return update
