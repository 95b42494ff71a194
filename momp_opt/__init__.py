"""momp-opt: multiobjective motion planning for UAV waypoint navigation with signals of opportunity."""

import os as _os

# Everything here multiplies tiny matrices (at most 18 x 18, or thousands of 4 x 4 in a batch), and
# Monte Carlo parallelism is over processes: threaded BLAS only adds overhead and oversubscribes
# the cores (measured: 0.90 vs 1.45 ms per 20 x 72 grid step on 2 cores). An explicit user setting
# wins; this only takes effect when numpy is first imported through this package.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")


def _keep_freed_memory() -> None:
    """Ask glibc's malloc to reuse freed blocks instead of returning them to the kernel.

    The grid search of a lockstep batch allocates and frees many temporaries of a few hundred kB;
    above glibc's mmap threshold each one is a fresh mmap whose pages fault in zeroed. Raising the
    mmap and trim thresholds removes that cost (measured on 40 adaptive missions in lockstep: system
    time 8.4 -> 0.0 s, 5.6 M -> 8 k page faults, total CPU -37 %, identical results). The process keeps
    its peak heap instead of shrinking. Linux/glibc only; ``MOMP_MALLOC_TUNING=0`` switches it off.
    """
    if _os.environ.get("MOMP_MALLOC_TUNING", "1") == "0":
        return
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3  # mallopt parameters of <malloc.h>
        libc.mallopt(m_mmap_threshold, 512 * 1024 * 1024)
        libc.mallopt(m_trim_threshold, 1024 * 1024 * 1024)
    except (OSError, AttributeError):  # not glibc: nothing to tune
        pass


_keep_freed_memory()

from momp_opt.config import ConfigError, Scenario, load_scenario  # noqa: E402
from momp_opt.simulation import MissionResult, run_mission  # noqa: E402

__all__ = ["ConfigError", "MissionResult", "Scenario", "load_scenario", "run_mission"]
__version__ = "0.1.0"
