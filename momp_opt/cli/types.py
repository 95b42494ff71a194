"""argparse value types shared by every subcommand: one error line naming the option's value."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from momp_opt.config import STRATEGY_NAMES


def strategies(text: str) -> list[str]:
    """``--strategies``: a comma-separated, non-empty subset of the strategy names."""
    names = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in names if s not in STRATEGY_NAMES]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"--strategies: unknown {bad or text!r}; choose from {','.join(STRATEGY_NAMES)}"
        )
    return names


def integer_at_least(minimum: int) -> Callable[[str], int]:
    """argparse type: an integer >= ``minimum``, with an error naming the value."""
    kind = "positive" if minimum == 1 else "non-negative" if minimum == 0 else f">= {minimum}"

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = minimum - 1
        if v < minimum:
            raise argparse.ArgumentTypeError(f"expected a {kind} integer, got {text!r}")
        return v

    return parse


positive = integer_at_least(1)
nonnegative = integer_at_least(0)
