"""momp-opt: multiobjective motion planning for UAV waypoint navigation with signals of opportunity.

Importing the package has no side effects: the names below are loaded on first use, and process
tuning (BLAS threads, allocator) happens only in :func:`momp_opt.process.configure_process`, which
the ``momp`` command and its worker processes call.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "ConfigError": "momp_opt.config",
    "Scenario": "momp_opt.config",
    "load_scenario": "momp_opt.config",
    "MissionResult": "momp_opt.mission",
    "run_mission": "momp_opt.mission",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'momp_opt' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
