"""The pieces of one closed-loop step (Fig. 4) shared by the one-mission loop and the lockstep engine.

:func:`next_anchor_state` is the known anchor's clock mean one interval ahead, :func:`stop_test`
the strategy's stopping test on the current posterior (the necessary condition (48), then the
certificate (42)), and :func:`planning_terms` the weights of the cost w1 J1 + w2 J2 of (40) and
the speed limit of (8)/(41) the planner is given. :func:`momp_opt.mission.loop.run_mission` and
:func:`momp_opt.mission.lockstep.run_lockstep` both call these, so the two paths cannot drift apart.
"""

from __future__ import annotations

import math

import numpy as np

from momp_opt import criteria
from momp_opt.config import StoppingSettings
from momp_opt.strategies import StopDecision, Strategy


def next_anchor_state(anchor: np.ndarray, T: float) -> np.ndarray:
    """The anchor's deterministic state one interval T later: clock bias + T clock drift.

    The mean of the anchor's clock model (11) (its position is fixed). The planner is given it as
    the anchor state at k + 1 (the anchor is known at all times), and the truth adds the clock
    noise to it.

    Parameters
    ----------
    anchor : (..., 4) ndarray
        Anchor state(s) [r_x, r_y, c dt, c dt_dot] at step k; one mission (4,) or stacked (B, 4).
    T : float
        Sampling interval, s.

    Returns
    -------
    ndarray
        A new array of the same shape (``anchor`` is not modified).
    """
    out = anchor.copy()
    out[..., 2] += T * out[..., 3]
    return out


def stop_test(
    strategy: Strategy, r_hat: np.ndarray, Sigma_r: np.ndarray,
    components: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    indicator: float | None = None,
) -> tuple[float, StopDecision]:
    """The strategy's stopping test at the posterior x_hat(k|k), Sigma(k|k) (top of the loop of Fig. 4).

    Parameters
    ----------
    strategy : Strategy
    r_hat : (2,) estimated position (a mixture's moment-matched one)
    Sigma_r : (2, 2) its covariance Sigma_r(k|k)
    components : (w (C,), r_hat_i (C, 2), Sigma_r,i (C, 2, 2)), optional
        A mixture belief's position components: the indicator is then the mixture's necessary
        condition and the certificate the mixture's (:meth:`Strategy.stop`).
    indicator : float, optional
        The strategy's :meth:`~Strategy.indicator_value` of this belief, if already computed (the
        lockstep engine evaluates it for all its missions at once, with the same bits).

    Returns
    -------
    indicator : float
        s = eta_alpha kappa lambda_max(Sigma_r) - d^2, the condition (48) (s <= 0 is necessary for (42)).
    decision : StopDecision
        ``done`` when the rule fires: the certificate 1 - F(...) <= alpha of (42) (MOMP, adaptive
        MOMP), or ||r_hat - r_t|| <= the declare radius (naive); ``bound`` is (42) where evaluated.
    """
    if components is None:
        if indicator is None:
            indicator = strategy.indicator_value(Sigma_r)
        return indicator, strategy.stop(r_hat, Sigma_r, indicator)
    if indicator is None:
        if criteria.is_particle_set(components[2]):  # point masses: (48) of the particles' moment-matched spread
            indicator = strategy.indicator_value(Sigma_r)
        else:
            indicator = strategy.indicator_value(components[2], weights=components[0])
    return indicator, strategy.stop(r_hat, Sigma_r, indicator, components=components)


def _test_level(level: float, alpha: float) -> float:
    """``stopping.level`` where it is set below alpha, else alpha."""
    return level if 0.0 < level < alpha else alpha


def certificate_level(scenario) -> float:
    """The level the certificate (42) is tested at: ``stopping.level``, or ``mission.alpha`` when 0."""
    return _test_level(scenario.stopping.level, scenario.alpha)


def planning_terms(strategy: Strategy, r_hat: np.ndarray, indicator: float) -> tuple[float, float, float]:
    """Weights and speed limit of the planning problem of a step that did not stop.

    Parameters
    ----------
    strategy : Strategy
    r_hat : (2,) estimated position
    indicator : float
        The indicator of (48) returned by :func:`stop_test`.

    Returns
    -------
    w1, w2 : float
        Weights of w1 J1 + w2 J2 in (40): (1, 0) naive, (1, 1) MOMP, (1(Sigma), 1 - 1(Sigma)) of (53)
        for adaptive MOMP.
    v_limit : float
        The speed limit of (8): v_max, or v'_max of (41) for a capped strategy.
    """
    w1, w2 = strategy.weights(indicator)
    return w1, w2, strategy.velocity_limit(r_hat)


class StoppingRule:
    """When a mission declares: the paper's first passage, a confirmation window, or alpha spending.

    One object per mission (it remembers how many steps in a row the certificate has held).
    :meth:`declare` turns the strategy's test of a step (:func:`stop_test`) into the decision.

    - ``paper``: declare when the certificate holds (Section IV-E): ``decision.done`` (with
      ``stopping.level`` alpha' < alpha, also its bound <= alpha').
    - ``confirm``: declare when it has held at each of the last ``confirm_steps`` steps.
    - ``spending``: test only at the epochs k = 0, I, 2I, ... (I = ``spending_interval``) and at
      each against alpha / J, J = floor(K / I) + 1 the number of epochs up to the timeout step K:
      by the union bound, the probability that any declaration of the mission is wrong is at most
      sum_j alpha / J = alpha whenever each epoch's certificate is a valid bound, whatever the
      declaration time.

    ``confirm`` applies to any strategy's test; ``spending`` to the certificate (a strategy without
    one, ``naive``, whose ``decision.bound`` is NaN, declares as its test says).

    Parameters
    ----------
    settings : StoppingSettings
    alpha : float
        The scenario's alpha of (15).
    n_steps : int
        K, the timeout in steps.
    """

    def __init__(self, settings: StoppingSettings, alpha: float, n_steps: int):
        self.settings = settings
        self.alpha = alpha
        self.epochs = n_steps // settings.spending_interval + 1
        self.streak = 0
        self.test_level = _test_level(settings.level, alpha)

    @property
    def level(self) -> float:
        """The per-test level: alpha / J of ``spending``, else ``stopping.level`` (alpha when 0)."""
        return self.alpha / self.epochs if self.settings.rule == "spending" else self.test_level

    def passes(self, decision: StopDecision) -> bool:
        """The strategy's test at ``stopping.level``: ``decision.done``, and its certificate <= the level."""
        if self.test_level == self.alpha or math.isnan(decision.bound):
            return decision.done
        return decision.done and decision.bound <= self.test_level

    def declare(self, k: int, decision: StopDecision) -> bool:
        """Whether the mission declares at step k, given its test ``decision`` there."""
        rule = self.settings.rule
        if rule == "paper":
            return self.passes(decision)
        if rule == "confirm":
            self.streak = self.streak + 1 if self.passes(decision) else 0
            return self.streak >= self.settings.confirm_steps
        if math.isnan(decision.bound):  # no certificate evaluated: (48) failed, or naive's radius test
            return decision.done
        return k % self.settings.spending_interval == 0 and decision.bound <= self.level
