"""Kept for compatibility: the lockstep engine now lives in :mod:`momp_opt.mission.lockstep`.

Import from :mod:`momp_opt.mission` in new code; this module only re-exports its names.
"""

from __future__ import annotations

from momp_opt.mission.lockstep import SOLVER, run_lockstep, supports

__all__ = ["SOLVER", "run_lockstep", "supports"]
