"""The three strategies of Section V: what is wanted, independent of how it is solved.

A strategy fixes (i) the weights (w1, w2) of w1 J1 + w2 J2 at the current belief, (ii) the
stopping rule and (iii) whether the adaptive speed cap (41) applies (a scenario setting).

- ``naive``: w = (1, 0), minimise the predicted distance; declares done at ||r_hat - r_t|| <= 5 m.
- ``momp``: w = (1, 1), J_Markov of (17)/(38); stops by the certificate (42).
- ``adaptive``: w = (1(Sigma), 1 - 1(Sigma)) with the indicator (53), eq. (40); stops by (42).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from momp_opt import criteria
from momp_opt.config import Scenario
from momp_opt.registry import STRATEGIES


@dataclass(frozen=True)
class StopDecision:
    """Outcome of a stopping test.

    Attributes
    ----------
    done : bool
    bound : float
        The certificate 1 - F(...) of (42) when it was evaluated, else NaN (it is skipped when the
        necessary condition (48) fails, since then it exceeds alpha by Lemma IV.2).
    """

    done: bool
    bound: float


@dataclass(frozen=True)
class Strategy:
    """A strategy bound to a scenario.

    Attributes
    ----------
    name : str
        One of ``naive``, ``momp``, ``adaptive``.
    speed_capped : bool
        Whether v'_max of (41) replaces v_max in (8).
    """

    name: str
    scenario: Scenario
    speed_capped: bool

    @classmethod
    def from_name(cls, name: str, scenario: Scenario) -> Strategy:
        """Build a registered strategy by name (:func:`make_strategy`)."""
        return make_strategy(name, scenario)

    def indicator_value(self, Sigma_r: np.ndarray, weights: np.ndarray | None = None) -> float:
        """eta_alpha kappa lambda_max - d^2, the condition (48) on the (possibly inflated) covariance.

        With ``weights`` (C,), ``Sigma_r`` is the (C, 2, 2) stack of a mixture's components and the
        value is that of the mixture's necessary condition
        (:func:`momp_opt.criteria.mixture_indicator_condition`), in the same units: <= 0 iff it holds.
        """
        sc = self.scenario
        if weights is not None:
            return float(criteria.mixture_indicator_condition(weights, Sigma_r, sc.d, sc.alpha,
                                                               sc.planner.stop_inflation))
        return criteria.indicator_condition(Sigma_r, sc.d, sc.alpha, sc.planner.stop_inflation)

    def weights(self, indicator_value: float) -> tuple[float, float]:
        """(w1, w2) of the cost w1 J1 + w2 J2, given s = eta_alpha lambda_max - d^2 of (48).

        Adaptive MOMP: w1 = 1(s <= 0) of (53) (``planner.weight_mode = "indicator"``), or the smooth
        w1 = 1 / (1 + exp(s / planner.weight_width)) (``"sigmoid"``); w2 = 1 - w1.
        """
        if self.name == "naive":
            return 1.0, 0.0
        if self.name == "momp":
            return 1.0, 1.0
        if self.scenario.planner.weight_mode == "sigmoid":
            z = indicator_value / self.scenario.planner.weight_width
            # numerically stable logistic 1 / (1 + e^z); exactly 0 or 1 only in the far tails
            w = 1.0 / (1.0 + math.exp(z)) if z <= 0.0 else math.exp(-z) / (1.0 + math.exp(-z))
            return w, 1.0 - w
        w = criteria.indicator_weight(indicator_value)
        return w, 1.0 - w

    def velocity_limit(self, r_hat: np.ndarray) -> float:
        """v'_max of (41) if this strategy is capped, else v_max."""
        sc = self.scenario
        if self.speed_capped:
            return criteria.speed_cap(r_hat, sc.waypoint, sc.a_max, sc.v_max)
        return sc.v_max

    def stop(
        self, r_hat: np.ndarray, Sigma_r: np.ndarray, indicator_value: float,
        components: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> StopDecision:
        """Apply the strategy's stopping rule at the current posterior.

        ``indicator_value`` is :meth:`indicator_value` of ``Sigma_r``. With ``stop_inflation``
        kappa > 1 the test (42) must hold on both Sigma_r and kappa Sigma_r, so this rule never
        declares at a step where the paper's rule would not.

        ``components`` = (w (C,), r_hat_i (C, 2), Sigma_r,i (C, 2, 2)) of a mixture belief (then
        ``r_hat``/``Sigma_r`` are its moment-matched position and ``indicator_value`` the mixture's):
        the certificate is the mixture's, 1 - sum_i w_i F_i <= alpha
        (:func:`momp_opt.criteria.mixture_stopping_bound`), a bound of Theorem IV.2 on the mixture.
        Point-mass components (a particle filter's, :func:`momp_opt.criteria.is_particle_set`) are
        certified by :func:`momp_opt.criteria.particle_miss_bound` at ``estimator.rbpf.confidence``.
        """
        sc = self.scenario
        if self.name == "naive":
            return StopDecision(bool(criteria.distance_to(r_hat, sc.waypoint) <= sc.planner.naive_declare_radius),
                                float("nan"))
        kappa = sc.planner.stop_inflation
        if components is not None and criteria.is_particle_set(components[2]):
            # point masses: (48) on the particles' spread is no necessary condition, so no shortcut
            w, r_i, _ = components
            bound = criteria.particle_miss_bound(w, r_i, sc.waypoint, sc.d, sc.estimator.rbpf.confidence, kappa)
            return StopDecision(bound <= sc.alpha, bound)
        if indicator_value > 0.0:  # (48) fails, so (42) cannot hold (Lemma IV.2)
            return StopDecision(False, float("nan"))
        if components is not None:
            w, r_i, S_i = components
            bound = float(criteria.mixture_stopping_bound(w, r_i, S_i, sc.waypoint, sc.d))
            if kappa != 1.0 and bound <= sc.alpha:
                bound = max(bound, float(criteria.mixture_stopping_bound(w, r_i, kappa * S_i, sc.waypoint, sc.d)))
            return StopDecision(bound <= sc.alpha, bound)
        bound = criteria.stopping_bound(r_hat, Sigma_r, sc.waypoint, sc.d)
        if kappa != 1.0 and bound <= sc.alpha:
            bound = max(bound, criteria.stopping_bound(r_hat, kappa * Sigma_r, sc.waypoint, sc.d))
        return StopDecision(bound <= sc.alpha, bound)


def make_strategy(name: str, scenario: Scenario) -> Strategy:
    """The strategy registered as ``name`` (:data:`momp_opt.registry.STRATEGIES`), bound to ``scenario``.

    A registered :class:`Strategy` subclass is built as ``cls(name, scenario, capped)`` with the cap
    scope from ``planner.speed_cap_strategies``; any other factory is called as
    ``factory(name, scenario)`` and must return an object with the methods of :class:`Strategy`.

    Raises
    ------
    ValueError
        For a name that is not registered.
    """
    factory = STRATEGIES.get(name)
    if isinstance(factory, type) and issubclass(factory, Strategy):
        return factory(name, scenario, name in scenario.planner.speed_cap_strategies)
    return factory(name, scenario)


def register_strategy(name: str, factory=None, *, replace: bool = False):
    """Register a strategy under ``name`` so that missions, ``momp mc`` and sweeps can fly it.

    Usable as a class decorator on a :class:`Strategy` subclass; a subclass inherits adaptive
    MOMP's weights and the certificate (42) as its stopping rule unless it overrides them::

        @register_strategy("uncertainty-first")
        class UncertaintyFirst(Strategy):
            def weights(self, indicator_value):
                return (0.0, 1.0) if indicator_value > 0.0 else (1.0, 0.0)
    """
    return STRATEGIES.register(name, factory, replace=replace)
