"""Move blocking: hold each planned input K steps and re-plan every K steps.

:class:`MoveBlocking` wraps any :class:`momp_opt.solvers.base.Planner`. On a planning step it asks
the wrapped planner for u(k) and then applies the same (a, theta) for the next K - 1 steps without
planning, unless the held input is no longer admissible:

- it would violate (8) under the *current* belief and speed limit (||v_hat + T g_r(u)|| > v_limit,
  e.g. because v'_max of (41) shrinks as the UAV nears the waypoint or the velocity estimate
  jumped; checked by :func:`momp_opt.criteria.satisfies_constraints`), or
- the cost weights (w1, w2) moved by more than :data:`REPLAN_WEIGHT_CHANGE` since the plan (the
  switch of the indicator (53), or a large move of the sigmoid weight),

in which case it re-plans at once and starts a new block. Braking results (no feasible input) are
never held. The closed loop (:func:`momp_opt.mission.run_mission`) still runs the EKF and the
stopping test at every step; only the planning is skipped, so K divides the planning cost by up
to K. With the N-step NLP planners the same K also makes the planned inputs piecewise constant
over blocks of K steps (:class:`momp_opt.solvers.nlp.NLPPlanner`, ``move_block``), so the held
input is the plan's own first block. With the greedy grid the held input is the greedy optimum
of the step it was planned at.
"""

from __future__ import annotations

import math

import numpy as np

from momp_opt import criteria
from momp_opt.config import Scenario
from momp_opt.solvers.base import Planner, PlanningProblem, PlanResult

#: Re-plan before the block ends when w1 (hence w2 = 1 - w1) changed by more than this.
REPLAN_WEIGHT_CHANGE = 0.1


class MoveBlocking:
    """Hold the wrapped planner's input for ``block`` steps (see the module docstring).

    Parameters
    ----------
    planner : Planner
        Plans on the re-planning steps.
    block : int
        K >= 1 (K = 1 re-plans every step, i.e. the wrapped planner unchanged).
    T : float
        Sampling interval of (3), s.
    a_max : float
        Acceleration bound of (8), m/s^2.

    Attributes
    ----------
    name : str
        The wrapped planner's name with ``-K<block>`` appended.
    plans, holds, early_replans : int
        Planning calls of the wrapped planner, steps served by a held input, and re-plans forced
        before the end of a block.
    """

    def __init__(self, planner: Planner, block: int, T: float, a_max: float):
        if not isinstance(block, int) or block < 1:
            raise ValueError(f"move_block must be a positive integer (got {block!r})")
        self.planner = planner
        self.block = block
        self.T = float(T)
        self.a_max = float(a_max)
        self.name = f"{planner.name}-K{block}"
        self.plans = 0
        self.holds = 0
        self.early_replans = 0
        self._held: PlanResult | None = None
        self._left = 0
        self._w1 = 0.0

    @property
    def stats(self):
        """The wrapped planner's ``stats`` (NLP planners), if any."""
        return getattr(self.planner, "stats", None)

    def reset(self) -> None:
        """Drop the held input and the wrapped planner's warm start (between missions)."""
        self._held, self._left = None, 0
        if hasattr(self.planner, "reset"):
            self.planner.reset()

    def _admissible(self, problem: PlanningProblem) -> bool:
        """Whether the held input still satisfies (8) and the weights did not move."""
        held = self._held
        if held is None or abs(problem.w1 - self._w1) > REPLAN_WEIGHT_CHANGE:
            return False
        u = np.array([held.a * math.cos(held.theta), held.a * math.sin(held.theta)])
        return bool(criteria.satisfies_constraints(held.a, u, problem.mean[2:4], self.T, self.a_max, problem.v_limit))

    def plan(self, problem: PlanningProblem) -> PlanResult:
        """The held input while admissible and the block lasts, else a new plan (module docstring).

        On a hold step the result carries the held (a, theta) and the cost of the plan it belongs
        to, as evaluated when it was planned; ``fallback`` is False.
        """
        if self._left > 0 and self._held is not None:
            if self._admissible(problem):
                self._left -= 1
                self.holds += 1
                h = self._held
                return PlanResult(h.a, h.theta, h.cost, feasible=True, fallback=False)
            self.early_replans += 1
        res = self.planner.plan(problem)
        self.plans += 1
        if res.feasible and self.block > 1:
            self._held, self._left, self._w1 = res, self.block - 1, problem.w1
        else:
            self._held, self._left = None, 0
        return res


def with_move_blocking(planner: Planner, scenario: Scenario) -> Planner:
    """``planner`` wrapped in :class:`MoveBlocking` when ``planner.move_block`` K > 1, else unchanged.

    Used by the grid and NLP factories (:func:`momp_opt.solvers.grid.make`, :func:`momp_opt.solvers.nlp.make`);
    a user planner's factory may call it too.
    """
    K = scenario.planner.move_block
    if K == 1:
        return planner
    return MoveBlocking(planner, K, scenario.T, scenario.a_max)


__all__ = ["MoveBlocking", "REPLAN_WEIGHT_CHANGE", "with_move_blocking"]
