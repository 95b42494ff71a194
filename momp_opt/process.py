"""Process-wide tuning for running missions: one policy, applied only where a process is set up.

Nothing here runs on import. :func:`configure_process` is called by the ``momp`` command before
NumPy is loaded, by the process-pool initializer and on every Dask worker, so notebooks, tests and
other importers of the library keep their own settings.
"""

from __future__ import annotations

import os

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
