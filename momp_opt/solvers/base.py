"""The planner interface: a new solver is one new module implementing :class:`Planner`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from momp_opt.config import Scenario


@dataclass(frozen=True)
class PlanningProblem:
    """One step's planning problem min w1 J1 + w2 J2 s.t. (8), eq. (40).

    Attributes
    ----------
    mean : (n,) x_hat(k|k)
    cov : (n, n) Sigma(k|k)
    anchor_state : (4,) anchor state at k+1 (known)
    w1, w2 : float cost weights
    v_limit : float speed limit of (8): v_max or v'_max of (41)
    """

    mean: np.ndarray
    cov: np.ndarray
    anchor_state: np.ndarray
    w1: float
    w2: float
    v_limit: float


@dataclass(frozen=True)
class PlanResult:
    """A planner's answer.

    Attributes
    ----------
    a, theta : float
        The input u(k) = (a, theta).
    cost : float
        w1 J1 + w2 J2 at that input (NaN if no feasible input existed).
    feasible : bool
        False when no input satisfies (8); the planner then applied the braking input.
    fallback : bool
        True when the solver failed and a fallback produced the input.
    """

    a: float
    theta: float
    cost: float
    feasible: bool = True
    fallback: bool = False


class Planner(Protocol):
    """Anything that maps a :class:`PlanningProblem` to a :class:`PlanResult`."""

    name: str

    def plan(self, problem: PlanningProblem) -> PlanResult:
        """Choose u(k) for this step."""
        ...


SOLVER_NAMES = ("grid", "ipopt", "sqp", "scp")


def _with_move_blocking(planner: Planner, scenario: Scenario) -> Planner:
    """``planner`` wrapped in MoveBlocking when ``planner.move_block`` > 1, else unchanged."""
    K = scenario.planner.move_block
    if K == 1:
        return planner
    from momp_opt.solvers.blocking import MoveBlocking

    return MoveBlocking(planner, K, scenario.T, scenario.a_max)


def make_planner(solver: str, scenario: Scenario, horizon: int = 1) -> Planner:
    """Planner factory by solver name.

    Parameters
    ----------
    solver : str
        ``grid`` (the paper's exhaustive search, greedy only), ``ipopt`` or ``sqp`` (CasADi NLPs of
        :mod:`momp_opt.solvers.nlp`, greedy or N-step receding horizon) or ``scp`` (trust-region
        sequential convex programming on cvxpy + Clarabel, :mod:`momp_opt.solvers.scp`).
    scenario : Scenario
    horizon : int
        Look-ahead N; 1 is the paper's greedy planner.

    With ``planner.move_block`` K > 1 the grid and NLP planners are wrapped in
    :class:`momp_opt.solvers.blocking.MoveBlocking` (hold each input K steps, re-plan every K steps).
    """
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon: must be a positive integer, got {horizon!r}")
    if solver == "grid":
        if horizon != 1:
            raise ValueError(f"horizon: the grid solver is greedy (horizon 1), got {horizon}")
        from momp_opt.solvers.grid import GridPlanner

        return _with_move_blocking(GridPlanner(scenario), scenario)
    if solver in ("ipopt", "sqp"):
        from momp_opt.solvers.nlp import NLPPlanner

        planner = NLPPlanner(scenario, solver, horizon=horizon, move_block=scenario.planner.move_block)
        return _with_move_blocking(planner, scenario)
    if solver == "scp":
        from momp_opt.solvers.scp import SCPPlanner

        return SCPPlanner(scenario, horizon=horizon)
    raise ValueError(f"solver: unknown name {solver!r} (available: {', '.join(SOLVER_NAMES)})")
