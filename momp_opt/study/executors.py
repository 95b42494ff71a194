"""Executors: run work units in-process, on a local process pool or on a Dask cluster.

Each mission is a pure function of (scenario, strategy, solver, horizon, seed) on common random
numbers, so the executor and the worker count do not change any result.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import threading
import time
import traceback
import warnings
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from momp_opt.process import BLAS_THREAD_ENV, configure_process, init_worker
from momp_opt.registry import EXECUTORS  # noqa: F401  (re-exported: study.EXECUTORS)
from momp_opt.study.store import WORKER_DIED
from momp_opt.study.units import (
    MissionOutput,
    WorkUnit,
    execute_unit,
    lost_unit_outputs,
    unit_error_outputs,
)


def run_units(units: Sequence[WorkUnit], jobs: int, executor: str, scheduler: str | None,
              on_done: Callable[[list[MissionOutput]], None],
              on_note: Callable[[str], None] | None = None) -> None:
    """Run ``units`` with ``executor`` on ``jobs`` workers, calling ``on_done(outputs)`` as each finishes.

    Units are started in the order given (:func:`momp_opt.study.units.make_units` gives them longest
    first) as workers become free. ``on_done`` runs in this process (where the results store is), in
    completion order. A unit that raises outside its missions (a plugin that fails to import in a
    worker, say) comes back as error rows for its missions; the others go on.

    A local worker that dies (the out-of-memory killer, a ``kill -9``) breaks the process pool: the
    units in flight at that moment are re-flown afterwards one at a time, each in a fresh worker, so
    that only the unit that kills its worker alone is charged; its missions come back as error rows
    starting with :data:`momp_opt.study.store.WORKER_DIED` (a rerun flies them again). ``on_note``
    gets one line per such event. On Ctrl-C or SIGTERM the workers are killed before the
    interruption propagates: nothing flies on after the command has stopped.
    """
    note = on_note or (lambda message: None)
    if executor == "dask":
        _run_dask(units, jobs, scheduler, on_done)
        return
    if jobs == 1:
        for u in units:
            on_done(_execute_guarded(u))
        return
    lost = _run_pool(list(units), jobs, window=jobs, on_done=on_done)
    if not lost:
        return
    note(f"{lost[0][1]}; re-flying the {len(lost)} unit(s) in flight one at a time, each in a fresh worker")
    for unit, reason in _run_pool([u for u, _ in lost], 1, window=1, on_done=on_done):
        outputs = lost_unit_outputs(unit, f"{reason}, twice: the second time flying this unit alone")
        note(f"{reason} flying {_unit_label(unit)} alone: its {len(unit.missions)} mission(s) are recorded "
             "as errors (a rerun flies them again)")
        on_done(outputs)


def _execute_guarded(unit: WorkUnit) -> list[MissionOutput]:
    """:func:`execute_unit`, with a unit-level exception turned into error rows (in-process path)."""
    try:
        return execute_unit(unit)
    except Exception:
        return unit_error_outputs(unit, traceback.format_exc())


def _run_pool(units: list[WorkUnit], jobs: int, window: int,
              on_done: Callable[[list[MissionOutput]], None]) -> list[tuple[WorkUnit, str]]:
    """Fly ``units`` on a process pool of ``jobs`` workers with at most ``window`` units in flight.

    Returns the units that were in flight when a worker died, each with the reason; the others are
    finished (``on_done`` called). A broken pool is replaced by a fresh one for the units not yet
    started. Keeping the window at the worker count bounds who is in flight, hence who is suspect.
    """
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    queue = deque(units)
    lost: list[tuple[WorkUnit, str]] = []
    while queue:
        pool = ProcessPoolExecutor(max_workers=min(jobs, len(queue)), initializer=init_worker,
                                   initargs=(os.getpid(),))
        inflight: dict[Any, WorkUnit] = {}
        workers: dict[int, Any] = {}
        try:
            broken = False
            while (queue or inflight) and not broken:
                while queue and len(inflight) < window:
                    unit = queue.popleft()
                    with _sigint_blocked():  # the first submit forks the workers
                        fut = pool.submit(execute_unit, unit)
                    inflight[fut] = unit
                    workers.update(pool._processes or {})  # to name a dead worker's signal afterwards
                done, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for fut in done:
                    unit = inflight.pop(fut)
                    try:
                        outputs = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        inflight[fut] = unit
                        continue
                    except Exception as exc:  # raised outside the missions, e.g. unpicklable
                        outputs = unit_error_outputs(unit, "".join(traceback.format_exception(exc)))
                    on_done(outputs)
            if broken:
                wait(inflight)  # the pool fails the rest at once; any that finished first are kept
                reason = _death_reason(workers)
                for fut, unit in inflight.items():
                    if fut.exception() is None:
                        on_done(fut.result())
                    else:
                        lost.append((unit, reason))
        except BaseException:
            _kill_workers(pool)
            raise
        pool.shutdown(wait=True, cancel_futures=True)
    return lost


def _kill_workers(pool: Any) -> None:
    """SIGKILL every worker of ``pool`` and reap them: they hold nothing that is not stored."""
    procs = list((pool._processes or {}).values())
    for proc in procs:
        with contextlib.suppress(OSError, AttributeError, ValueError):
            proc.kill()
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        with contextlib.suppress(OSError, AttributeError, ValueError, AssertionError):
            proc.join(timeout=5)


def _death_reason(workers: dict[int, Any]) -> str:
    """``"a worker process died (SIGKILL: ...)"`` from the exit codes of the pool's workers."""

    codes = []
    for proc in workers.values():
        # The pool's own thread may reap the process first; this join then sees no status until that
        # thread has stored it, so poll briefly (a dead process's code comes within milliseconds).
        deadline = time.monotonic() + 2.0
        while getattr(proc, "exitcode", None) is None and time.monotonic() < deadline:
            with contextlib.suppress(OSError, AttributeError, ValueError, AssertionError):
                proc.join(timeout=0.05)
        code = getattr(proc, "exitcode", None)
        if code not in (None, 0):
            codes.append(code)
    if not codes:
        return WORKER_DIED
    # a broken pool SIGTERMs its surviving workers itself: the one that died first is the other code
    code = min(codes, key=lambda c: (c == -signal.SIGTERM, c != -signal.SIGKILL))
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        what = f"{name}: killed, e.g. by the out-of-memory killer" if -code == signal.SIGKILL else name
    else:
        what = f"exit status {code}"
    return f"{WORKER_DIED} ({what})"


def _unit_label(unit: WorkUnit) -> str:
    seeds = [seed for _, _, seed in unit.missions]
    strategies = sorted({s for _, s, _ in unit.missions})
    span = f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {min(seeds)}-{max(seeds)}"
    return f"{unit.scenario.name} {'/'.join(strategies)} {unit.solver} N{unit.horizon} {span}"


SCHEDULER_TIMEOUT_S = 10
_SCHEDULER_ADDRESS = re.compile(r"^(?:(?:tcp|tls|ws|wss|ucx|inproc)://)?(?:\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})$")


def scheduler_problem(address: str) -> str | None:
    """Why ``address`` is no Dask scheduler address (None if it looks like one), before connecting.

    ``[PROTOCOL://]HOST:PORT`` with a port in 1-65535: Dask would otherwise spend its whole connect
    timeout before saying so.
    """
    m = _SCHEDULER_ADDRESS.match(address.strip())
    if m is None or not 1 <= int(m.group(1)) <= 65535:
        return (f"--scheduler {address!r}: not a scheduler address; expected [tcp://]HOST:PORT, "
                "e.g. tcp://127.0.0.1:8786")
    return None


class SchedulerUnreachable(RuntimeError):
    """The Dask scheduler given with ``--scheduler`` could not be reached (before any mission ran)."""


def _run_dask(units: Sequence[WorkUnit], jobs: int, scheduler: str | None,
              on_done: Callable[[list[MissionOutput]], None]) -> None:
    try:
        from distributed import Client, LocalCluster, as_completed
        from distributed.scheduler import KilledWorker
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
        # Its processes ignore Ctrl-C (inherited through their exec: a terminal's SIGINT reaches the whole
        # process group, and each Dask process would print its traceback); closing the cluster stops them.
        # Its logs below CRITICAL and its warnings (a dashboard port in use) are no concern of a sweep's user:
        # a mission's own error reaches the sweep through its future, while a worker's ERROR log can be a
        # heartbeat in flight when the cluster closes ("Failed to communicate with scheduler"), about one
        # stop in 50.
        with warnings.catch_warnings(), _sigint_ignored():
            warnings.simplefilter("ignore")
            cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None,
                                   env=BLAS_THREAD_ENV, silence_logs=logging.CRITICAL)
        client = Client(cluster)
    try:
        # Workers of a running cluster were started by someone else: their BLAS is already loaded,
        # but the allocator setting still applies (run on every worker before any mission).
        client.run(configure_process)
        # Longest first, as make_units orders them (its LPT schedule): the scheduler hands out the
        # highest priority first, and without one it would break ties between submissions its own way.
        futures = {client.submit(execute_unit, u, pure=False, priority=len(units) - i): u
                   for i, u in enumerate(units)}
        for fut in as_completed(futures):
            unit = futures[fut]
            try:
                outputs = fut.result()
            except KilledWorker as exc:  # Dask retried it on other workers already
                outputs = lost_unit_outputs(unit, f"{WORKER_DIED} (Dask gave up on it: {str(exc).splitlines()[0]})")
            except Exception as exc:  # raised outside the missions
                outputs = unit_error_outputs(unit, "".join(traceback.format_exception(exc)))
            on_done(outputs)
    finally:
        with _quiet_logs("distributed"):  # workers removed while tasks ran: warnings on a stop
            client.close()
            if cluster is not None:
                cluster.close()


@contextlib.contextmanager
def _sigint_blocked() -> Iterator[None]:
    """SIGINT held back while inside: a Ctrl-C between a worker's fork and its initializer would find
    the parent's Python handler there and print a KeyboardInterrupt traceback from the worker. A
    forked worker inherits the blocked mask, ignores SIGINT in :func:`momp_opt.process.init_worker`,
    then unblocks it; the parent gets its Ctrl-C as soon as it unblocks here."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored while inside (for processes started meanwhile), in the main thread only."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def _quiet_logs(name: str) -> Iterator[None]:
    """Logger ``name`` at ERROR while inside, its level restored after."""
    logger = logging.getLogger(name)
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)
