"""Process-wide tuning for running missions: one policy, applied only where a process is set up.

Nothing here runs on import. :func:`configure_process` is called by the ``momp`` command before
NumPy is loaded, by the process-pool initializer and on every Dask worker, so notebooks, tests and
other importers of the library keep their own settings.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator

# Everything here multiplies tiny matrices (at most 18 x 18, or thousands of 4 x 4 in a batch), and
# Monte Carlo parallelism is over processes: threaded BLAS only adds overhead and oversubscribes
# the cores (measured: 0.90 vs 1.45 ms per 20 x 72 grid step on 2 cores).
BLAS_THREAD_ENV: dict[str, str] = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def configure_process() -> None:
    """Single-threaded BLAS (unless the user set it) and glibc malloc that keeps freed memory.

    The BLAS setting takes effect only if NumPy is not loaded yet in this process (it is read when
    OpenBLAS starts) and is inherited by every child process. An explicit user setting wins.
    Idempotent.
    """
    for var, value in BLAS_THREAD_ENV.items():
        os.environ.setdefault(var, value)
    keep_freed_memory()


def keep_freed_memory() -> None:
    """Ask glibc's malloc to reuse freed blocks instead of returning them to the kernel.

    The grid search of a lockstep batch allocates and frees many temporaries of a few hundred kB;
    above glibc's mmap threshold each one is a fresh mmap whose pages fault in zeroed. Raising the
    mmap and trim thresholds removes that cost (measured on 40 adaptive missions in lockstep: system
    time 8.4 -> 0.0 s, 5.6 M -> 8 k page faults, total CPU -37 %, identical results). The process keeps
    its peak heap instead of shrinking. Linux/glibc only; ``MOMP_MALLOC_TUNING=0`` switches it off.
    """
    if os.environ.get("MOMP_MALLOC_TUNING", "1") == "0":
        return
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3  # mallopt parameters of <malloc.h>
        libc.mallopt(m_mmap_threshold, 512 * 1024 * 1024)
        libc.mallopt(m_trim_threshold, 1024 * 1024 * 1024)
    except (OSError, AttributeError):  # not glibc: nothing to tune
        pass


# ---------------------------------------------------------------------- stopping and worker processes

class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP (a batch scheduler's stop, a closed terminal), raised where Ctrl-C would be.

    A subclass of :class:`KeyboardInterrupt`, so every path that stops cleanly on Ctrl-C (keep what
    is stored, kill the workers, one line) stops the same way on a scheduler's SIGTERM.
    """

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def stop_status(exc: BaseException) -> int:
    """The shell's exit status for a stop by ``exc``: 128 + the signal (130 for Ctrl-C, 143 for SIGTERM)."""
    return 128 + (exc.signum if isinstance(exc, Terminated) else signal.SIGINT)


def stop_name(exc: BaseException) -> str:
    """``"Ctrl-C"`` or the signal's name (``"SIGTERM"``), for the one line a stopped command prints."""
    return signal.Signals(exc.signum).name if isinstance(exc, Terminated) else "Ctrl-C"


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated(signum)


@contextlib.contextmanager
def stop_handlers() -> Iterator[None]:
    """While inside, SIGTERM and SIGHUP raise :class:`Terminated` in the main thread (the ``momp`` command).

    Without this, Python dies of SIGTERM at once (status 143, no message) while its worker processes
    fly on, orphaned. The previous handlers are put back on leaving, so calling the command
    in-process (tests, notebooks) leaves the caller's handlers as they were. Outside the main thread
    (where Python allows no handler) it does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {signum: signal.signal(signum, _raise_terminated) for signum in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


#: File descriptors of this process that a forked worker must not keep open (the results store's
#: writer lock: a flock is held as long as any process has the descriptor, so an orphaned worker
#: would hold it after its parent died).
_PARENT_ONLY_FDS: set[int] = set()


def keep_from_workers(fd: int) -> None:
    """Register ``fd`` to be closed in every worker forked while it is open (:func:`init_worker`)."""
    _PARENT_ONLY_FDS.add(fd)


def release_from_workers(fd: int) -> None:
    """Forget ``fd`` (call before closing it)."""
    _PARENT_ONLY_FDS.discard(fd)


def die_with_parent(parent_pid: int) -> None:
    """Ask the kernel to SIGKILL this process when its parent dies (Linux ``PR_SET_PDEATHSIG``).

    The parent may already have died between the fork and this call: then exit at once. Elsewhere
    than Linux only that check runs.
    """
    try:
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):  # not Linux/glibc
        pass
    if os.getppid() != parent_pid:
        os._exit(1)


def init_worker(parent_pid: int) -> None:
    """Set up a worker process of the local pool: the pool initializer.

    - it dies with its parent (:func:`die_with_parent`), so a killed sweep leaves no orphan flying on;
    - it closes the parent's writer-lock descriptor (:func:`keep_from_workers`), so the lock ends
      with the process that took it;
    - it ignores SIGINT (Ctrl-C in a terminal reaches the whole process group: the parent stops the
      workers itself, instead of each printing a traceback) and takes SIGTERM's default action (the
      parent's handler, inherited through fork, would raise inside a mission);
    - :func:`configure_process`.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # the parent blocked it across the fork
    for signum in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, signal.SIG_DFL)
    die_with_parent(parent_pid)
    if _PARENT_ONLY_FDS:
        # /dev/null over the descriptor rather than close(): the number stays taken, so the copy of
        # the parent's file object this process holds can never close somebody else's file
        null = os.open(os.devnull, os.O_RDONLY)
        for fd in list(_PARENT_ONLY_FDS):
            with contextlib.suppress(OSError):
                os.dup2(null, fd)
        os.close(null)
        _PARENT_ONLY_FDS.clear()
    configure_process()
