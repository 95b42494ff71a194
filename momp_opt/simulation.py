"""Kept for compatibility: the closed loop of Fig. 4 now lives in :mod:`momp_opt.mission`.

Import from :mod:`momp_opt.mission` in new code; this module only re-exports its names.
"""

from __future__ import annotations

from momp_opt.mission.loop import StepEvent, run_mission
from momp_opt.mission.record import (
    STATUS_DECLARED,
    STATUS_DIVERGED,
    STATUS_TIMEOUT,
    MissionResult,
    StepRecord,
    mission_result,
    nees_stacked,
)
from momp_opt.mission.truth import (
    MissionNoise,
    TruthSimulator,
    initial_belief,
    initial_truth,
    prior_covariance,
)

__all__ = [
    "STATUS_DECLARED",
    "STATUS_DIVERGED",
    "STATUS_TIMEOUT",
    "MissionNoise",
    "MissionResult",
    "StepEvent",
    "StepRecord",
    "TruthSimulator",
    "initial_belief",
    "initial_truth",
    "mission_result",
    "nees_stacked",
    "prior_covariance",
    "run_mission",
]
