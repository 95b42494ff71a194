"""A probe planner: the ``planned-arrival`` planner until terminal arrival's window opens, then the rollout.

Registered as ``planned-then-rollout`` by importing this file (``--plugin``). Until
``planner.rollout.terminal_horizon`` seconds before the timeout it flies
:class:`~momp_opt.solvers.planned_arrival.PlannedArrivalPlanner` (the arrival at the timeout with the
smallest d* (42), searched on the belief every ``planner.planned_arrival.replan`` s and tracked);
from then on :class:`~momp_opt.mission.rollout.RolloutPlanner` with ``arrival_planned = true``, whose
terminal decisions score that planner's path (on the same search schedule) beside the tours.
Measured in docs/results/arrival.md § (j)::

    momp mc configs/paper_experiment.toml --solver planned-then-rollout \\
        --plugin benchmarks/planned_then_rollout.py --strategies adaptive --runs 20 --seed 1000 \\
        --estimator ieks --jobs 2 --no-progress
"""

from __future__ import annotations

from momp_opt.config import Scenario
from momp_opt.mission.rollout import RolloutPlanner
from momp_opt.models import SystemModel
from momp_opt.solvers.base import PlanningProblem, PlanResult, register_planner


class PlannedThenRollout:
    """The planned-arrival planner outside terminal arrival's window, the rollout inside it (module docstring)."""

    name = "planned-then-rollout"

    def __init__(self, scenario: Scenario, model: SystemModel | None = None):
        self.scenario = scenario.with_planner(rollout={"arrival_planned": True})
        self.rollout = RolloutPlanner(self.scenario, model=model)

    @property
    def stats(self):
        """The rollout's statistics (its decisions: the record's ``replans``)."""
        return self.rollout.stats

    @property
    def reachability(self):
        """The last search's prediction at the timeout (the ``reach_*`` columns)."""
        return self.rollout.reachability

    def rollout_report(self, end_time: float) -> dict:
        """The rollout's ``rollout_*`` columns."""
        return self.rollout.rollout_report(end_time)

    def plan(self, problem: PlanningProblem) -> PlanResult:
        """u(k): the planned-arrival planner's before the window, the rollout's in it."""
        sc = self.scenario
        k = int(problem.k or 0)
        if k == 0:
            self.rollout.reset()
        if not self.rollout._in_terminal_window(sc.timeout - k * sc.T):
            return self.rollout.planned.plan(problem)
        return self.rollout.plan(problem)


@register_planner("planned-then-rollout", replace=True)
def make(name: str, scenario: Scenario, horizon: int = 1, model: SystemModel | None = None) -> PlannedThenRollout:
    """Registry factory (``--horizon`` is ignored: both planners plan to the timeout)."""
    return PlannedThenRollout(scenario, model=model)
