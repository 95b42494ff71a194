"""One mission: the closed loop of Fig. 4, its truth, its record, and many missions in lockstep.

Modules
-------
truth
    Common random numbers (:class:`MissionNoise`), the truth simulator of Section III, the prior.
step
    The pieces of one step both loops share: the stopping test ((48), (42)), the weights and speed
    limit of (40)/(8)/(41), and the anchor's next state.
record
    Per-step record, mission result and the NEES/NIS metrics.
loop
    :func:`run_mission`, the one closed loop, with the ``on_step`` observer (:class:`StepEvent`).
lockstep
    :func:`run_lockstep`, many missions of one scenario as stacked arrays (bit-identical results).

Importing this package has no side effects.
"""

from __future__ import annotations

from momp_opt.mission.lockstep import run_lockstep, supports
from momp_opt.mission.loop import StepEvent, StepObserver, run_mission
from momp_opt.mission.record import (
    STATUS_DECLARED,
    STATUS_DIVERGED,
    STATUS_TIMEOUT,
    MissionResult,
    StepRecord,
    mission_result,
    nees_stacked,
)
from momp_opt.mission.step import next_anchor_state, planning_terms, stop_test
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
    "StepObserver",
    "StepRecord",
    "TruthSimulator",
    "initial_belief",
    "initial_truth",
    "mission_result",
    "nees_stacked",
    "next_anchor_state",
    "planning_terms",
    "prior_covariance",
    "run_lockstep",
    "run_mission",
    "stop_test",
    "supports",
]
