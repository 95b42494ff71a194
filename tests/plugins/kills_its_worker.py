"""A user strategy whose missions kill the process flying them (fault injection for tests/test_faults.py).

Its weights SIGKILL their own process on the first planning step, as the out-of-memory killer would:
in a worker of the local pool that breaks the pool. Never fly it in-process (``--jobs 1``): it would
kill the command itself.
"""

import os
import signal

from momp_opt.strategies import Strategy, register_strategy


@register_strategy("kills-its-worker", replace=True)
class KillsItsWorker(Strategy):
    def weights(self, indicator_value: float) -> tuple[float, float]:
        os.kill(os.getpid(), signal.SIGKILL)
        return (1.0, 0.0)  # never reached
