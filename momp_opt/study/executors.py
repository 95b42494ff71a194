"""Executors: run work units in-process, on a local process pool or on a Dask cluster.

Each mission is a pure function of (scenario, strategy, solver, horizon, seed) on common random
numbers, so the executor and the worker count do not change any result.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from momp_opt.process import BLAS_THREAD_ENV, configure_process
from momp_opt.study.units import MissionOutput, WorkUnit, execute_unit

EXECUTORS = ("local", "dask")


def run_units(units: Sequence[WorkUnit], jobs: int, executor: str, scheduler: str | None,
              on_done: Callable[[list[MissionOutput]], None]) -> None:
    """Run ``units`` with ``executor`` on ``jobs`` workers, calling ``on_done(outputs)`` as each finishes.

    ``on_done`` runs in this process (where the results store is), in completion order.
    """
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
