"""argparse value types shared by every subcommand: one error line naming the option's value."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from momp_opt.registry import STRATEGIES


def strategies(text: str) -> list[str]:
    """``--strategies``: a comma-separated, non-empty list of names, without repeats.

    Whether each is registered is checked by :func:`unknown_strategies` after ``--plugin``
    modules are loaded (a plugin may register one).
    """
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"--strategies: expected a comma-separated list of distinct names, got "
                                         f"{text!r}")
    return names


def unknown_strategies(names: list[str], option: str = "--strategies") -> str | None:
    """The error line for names that are not registered strategies, or None."""
    bad = [s for s in names if s not in STRATEGIES]
    if bad:
        return f"{option}: unknown {', '.join(bad)}; registered: {', '.join(STRATEGIES.names())}"
    return None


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


def integer_in(minimum: int, maximum: int, why: str = "") -> Callable[[str], int]:
    """argparse type: an integer in [``minimum``, ``maximum``], with an error naming the value and the range.

    Parameters
    ----------
    minimum, maximum : int
        The accepted range, inclusive.
    why : str, optional
        What the upper bound protects, appended to the error (e.g. ``"a larger image exhausts memory"``).
    """

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = minimum - 1
        if not minimum <= v <= maximum:
            reason = f" ({why})" if why else ""
            raise argparse.ArgumentTypeError(f"expected an integer from {minimum:,} to {maximum:,}{reason}, got "
                                             f"{text!r}")
        return v

    return parse


positive = integer_at_least(1)
nonnegative = integer_at_least(0)
