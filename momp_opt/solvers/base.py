"""The public base of the planners: the problem, the answer, the :class:`Planner` protocol and the factory.

Every solver of the per-step problem (40) — the built-in ``grid`` (:mod:`momp_opt.solvers.grid`),
``ipopt`` / ``sqp`` (:mod:`momp_opt.solvers.nlp`) and ``scp`` (:mod:`momp_opt.solvers.scp`), or a
user's — is a peer behind :class:`Planner`, reached by name through the registry
:data:`momp_opt.registry.PLANNERS`. A registered factory has the signature

    factory(name: str, scenario: Scenario, horizon: int, model: SystemModel | None = None) -> Planner

(``model`` is the scenario's prebuilt :class:`~momp_opt.models.SystemModel`, which a factory may use
instead of building its own). :func:`make_planner` looks the name up; :func:`register_planner` adds
one. This module imports no solver, so the solvers import it and nothing imports them but the
registry, lazily.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from momp_opt.config import Scenario
from momp_opt.registry import PLANNERS

if TYPE_CHECKING:
    from momp_opt.models import SystemModel


@dataclass(frozen=True)
class PlanningProblem:
    """One step's planning problem min w1 J1 + w2 J2 s.t. (8), eq. (40).

    Attributes
    ----------
    mean : (n,) x_hat(k|k)
    cov : (n, n) Sigma(k|k)
    anchor_state : (4,) anchor state at k+1 (known)
    w1, w2 : float cost weights of (39)
    v_limit : float speed limit of (8): v_max or v'_max of (41)
    speed_capped : bool or None
        Whether the strategy obeys the cap (41), for planners that look beyond the next step
        (None: unknown; the long-horizon planner then infers it from v_limit < v_max).
    certify : bool
        Whether the strategy stops by the certificate (42) (False for naive), so that a
        mission-level planner plans for it.
    k : int or None
        The step index (t = k T), for mission-level planners (None: not given; the loop fills it).
    strategy : Strategy or None
        The mission's strategy (weights (53), cap (41), stopping rule (42)), for planners that
        simulate it (the rollout planner); None: not given.
    belief : Gaussian or GaussianMixture or None
        The estimator's full belief x_hat(k|k) (a mixture's components, where ``mean``/``cov`` are
        its moments); None: not given.
    seed : int or None
        The mission's seed, for planners that draw random numbers per mission (the rollout planner's
        ``draws = "mission"``); None: not given (the loop fills it).
    """

    mean: np.ndarray
    cov: np.ndarray
    anchor_state: np.ndarray
    w1: float
    w2: float
    v_limit: float
    speed_capped: bool | None = None
    certify: bool = True
    k: int | None = None
    strategy: Any = None
    belief: Any = None
    seed: int | None = None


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
    """Anything that maps a :class:`PlanningProblem` to a :class:`PlanResult`.

    Optional members the mission loop and the studies use when present: ``reset()`` (forget any
    warm start between missions) and ``stats`` (counters).
    """

    name: str

    def plan(self, problem: PlanningProblem) -> PlanResult:
        """Choose u(k) for this step."""
        ...


PlannerFactory = Callable[..., Planner]
"""``factory(name, scenario, horizon, model=None) -> Planner`` (module docstring)."""


def planner_names() -> tuple[str, ...]:
    """The registered planner names: the built-ins ``grid``, ``ipopt``, ``sqp``, ``scp``, then user entries."""
    return PLANNERS.names()


def register_planner(name: str, factory: PlannerFactory | None = None, *, replace: bool = False):
    """Register a planner under ``name`` so that missions, ``momp mc`` and sweeps can fly it.

    Delegates to :meth:`momp_opt.registry.Registry.register` on :data:`momp_opt.registry.PLANNERS`;
    usable as a decorator on the factory::

        @register_planner("toy")
        def make(name, scenario, horizon=1, model=None):
            return ToyPlanner(scenario)

    Raises
    ------
    ValueError
        If the name is malformed or taken (a built-in can never be replaced).
    """
    return PLANNERS.register(name, factory, replace=replace)


def make_planner(solver: str, scenario: Scenario, horizon: int = 1, model: SystemModel | None = None) -> Planner:
    """Planner factory by registered name.

    Parameters
    ----------
    solver : str
        A name of :data:`momp_opt.registry.PLANNERS`: ``grid`` (the paper's exhaustive search, greedy
        only), ``ipopt`` or ``sqp`` (CasADi NLPs of :mod:`momp_opt.solvers.nlp`, greedy or N-step
        receding horizon; settings ``[planner.nlp]``), ``scp`` (trust-region sequential convex
        programming on cvxpy + Clarabel, :mod:`momp_opt.solvers.scp`; settings ``[planner.scp]``),
        or a name added by :func:`register_planner`.
    scenario : Scenario
    horizon : int
        Look-ahead N; 1 is the paper's greedy planner.
    model : SystemModel, optional
        The scenario's model (13) if the caller built it already; handed to the factory.

    Returns
    -------
    Planner
        With ``planner.move_block`` K > 1 the built-in grid and NLP planners come wrapped in
        :class:`momp_opt.solvers.blocking.MoveBlocking` (hold each input K steps, re-plan every K steps).

    Raises
    ------
    ValueError
        For a horizon that is not a positive integer, an unknown name (naming the registered ones),
        or what the factory rejects.
    """
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon: must be a positive integer, got {horizon!r}")
    factory = PLANNERS.get(solver)
    return factory(solver, scenario, horizon, model=model)


def __getattr__(name: str) -> Any:
    # SOLVER_NAMES: the registry's names at the time of the look-up (user planners included)
    if name == "SOLVER_NAMES":
        return planner_names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [  # noqa: F822 - SOLVER_NAMES comes from __getattr__
    "SOLVER_NAMES", "PlanResult", "Planner", "PlannerFactory", "PlanningProblem", "make_planner", "planner_names",
    "register_planner",
]
