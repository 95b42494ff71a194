"""Solvers of the per-step planning problem, all behind :class:`~momp_opt.solvers.base.Planner`."""

from momp_opt.solvers.base import Planner, PlanningProblem, PlanResult, make_planner
from momp_opt.solvers.grid import GridPlanner

__all__ = ["GridPlanner", "PlanResult", "Planner", "PlanningProblem", "make_planner"]
