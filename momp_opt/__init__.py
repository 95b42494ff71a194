"""momp-opt: multiobjective motion planning for UAV waypoint navigation with signals of opportunity."""

import os as _os

# Everything here multiplies tiny matrices (at most 18 x 18, or thousands of 4 x 4 in a batch), and
# Monte Carlo parallelism is over processes: threaded BLAS only adds overhead and oversubscribes
# the cores (measured: 0.90 vs 1.45 ms per 20 x 72 grid step on 2 cores). An explicit user setting
# wins; this only takes effect when numpy is first imported through this package.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

from momp_opt.config import ConfigError, Scenario, load_scenario  # noqa: E402
from momp_opt.simulation import MissionResult, run_mission  # noqa: E402

__all__ = ["ConfigError", "MissionResult", "Scenario", "load_scenario", "run_mission"]
__version__ = "0.1.0"
