"""Solvers of the per-step planning problem (40), all peers behind :class:`~momp_opt.solvers.base.Planner`.

- :mod:`~momp_opt.solvers.base` — the public base: :class:`PlanningProblem`, :class:`PlanResult`,
  :class:`Planner`, :func:`make_planner` (by registered name) and :func:`register_planner`;
- :mod:`~momp_opt.solvers.grid` — the paper's exhaustive grid search (Section IV-C);
- :mod:`~momp_opt.solvers.multistart` — the step logic of the local-solver planners (starts from the
  coarse grid, projection onto (8), grid safety net and fallback, braking);
- :mod:`~momp_opt.solvers.nlp` (IPOPT / SQP) and :mod:`~momp_opt.solvers.scp` (trust-region SCP) —
  the local solvers, peers on :class:`~momp_opt.solvers.multistart.MultiStartPlanner`;
- :mod:`~momp_opt.solvers.jit` — compiled objectives of the NLPs;
- :mod:`~momp_opt.solvers.blocking` — move blocking around any planner.
"""

from momp_opt.solvers.base import (
    Planner,
    PlanningProblem,
    PlanResult,
    make_planner,
    planner_names,
    register_planner,
)
from momp_opt.solvers.grid import GridPlanner

__all__ = [
    "GridPlanner", "PlanResult", "Planner", "PlanningProblem", "make_planner", "planner_names", "register_planner",
]
