"""A user strategy, registered from outside the package (what ``--plugin`` imports).

"Uncertainty first": shrink the position covariance (J2 only) until the indicator (53) says the
certificate is within reach, then fly to the waypoint (J1 only) — adaptive MOMP's weights with a
hard switch, written by a user as a subclass of :class:`momp_opt.strategies.Strategy`.
"""

from momp_opt.strategies import Strategy, register_strategy


@register_strategy("uncertainty-first", replace=True)
class UncertaintyFirst(Strategy):
    def weights(self, indicator_value: float) -> tuple[float, float]:
        return (0.0, 1.0) if indicator_value > 0.0 else (1.0, 0.0)
