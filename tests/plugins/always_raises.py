"""A user strategy whose every mission raises (fault injection for tests/test_faults.py).

Its weights raise on the first planning step, so each of its missions ends as an error row with the
traceback, while the other strategies of the same run fly on.
"""

from momp_opt.strategies import Strategy, register_strategy


class PluginFault(RuntimeError):
    """The failure this plugin injects."""


@register_strategy("always-raises", replace=True)
class AlwaysRaises(Strategy):
    def weights(self, indicator_value: float) -> tuple[float, float]:
        raise PluginFault("injected: this strategy's missions always raise")
