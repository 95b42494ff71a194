"""A user planner, registered from outside the package (what ``--plugin`` imports).

"Toy": of the coast and full acceleration a_max along eight headings, pick the input satisfying (8)
whose predicted position r_hat(k+1|k) is nearest the waypoint (J1 only, whatever the weights); brake
when none does. It builds nothing from the scenario but what it needs, and uses the prebuilt model
if the mission hands it one.
"""

from __future__ import annotations

import math

import numpy as np

from momp_opt import criteria
from momp_opt.solvers.base import PlanningProblem, PlanResult, register_planner


class ToyPlanner:
    name = "toy"

    def __init__(self, scenario, model=None):
        self.scenario = scenario
        self.model = model
        headings = np.arange(8) * (math.pi / 4) - math.pi
        self.a = np.concatenate([[0.0], np.full(8, scenario.a_max)])
        self.theta = np.concatenate([[0.0], headings])
        self.accel = np.stack([self.a * np.cos(self.theta), self.a * np.sin(self.theta)], axis=-1)

    def plan(self, problem: PlanningProblem) -> PlanResult:
        sc = self.scenario
        ok = criteria.satisfies_constraints(self.a, self.accel, problem.mean[2:4], sc.T, sc.a_max, problem.v_limit)
        if not ok.any():
            a, theta = criteria.braking_input(problem.mean[2:4], sc.T, sc.a_max)
            return PlanResult(a, theta, float("nan"), feasible=False)
        r_next = problem.mean[0:2] + sc.T * problem.mean[2:4] + 0.5 * sc.T**2 * self.accel
        j1 = np.where(ok, np.sum((r_next - sc.waypoint) ** 2, axis=1), np.inf)
        best = int(np.argmin(j1))
        return PlanResult(float(self.a[best]), float(self.theta[best]), float(problem.w1 * j1[best]))


@register_planner("toy", replace=True)
def make(name, scenario, horizon=1, model=None):
    if horizon != 1:
        raise ValueError(f"horizon: the toy planner is greedy (horizon 1), got {horizon}")
    return ToyPlanner(scenario, model)
