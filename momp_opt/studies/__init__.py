"""The studies behind the README's tables and figures, as ``momp study NAME``.

Each module has ``main(argv) -> int`` with its own options (``momp study NAME --help``); the
scripts in the repository's ``studies/`` folder forward to them. Their parsers share
:class:`HelpFormatter`.
"""

from __future__ import annotations

import argparse
import copy


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every study's help: the description as written, and each option's default stated once.

    ``(default: X)`` is appended unless the help already states a default (its text mentions
    "default", e.g. ``(default: all cores)``) or there is none to state (None, False, an empty
    string or list); an option without help text shows just its default. argparse's
    ``ArgumentDefaultsHelpFormatter`` appended one even after a default the text gave, so help
    read ``(default 0) (default: 0)``.
    """

    def _format_action(self, action: argparse.Action) -> str:
        shown = self._default_text(action)
        if not (action.help and action.help.strip()) and shown:
            action = copy.copy(action)  # argparse prints no help line at all for an option without help text
            action.help = f"(default: {shown})"
        return super()._format_action(action)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        shown = self._default_text(action)
        return text if not shown or "default" in text else f"{text} (default: {shown})"

    @staticmethod
    def _default_text(action: argparse.Action) -> str | None:
        """The default as the help shows it (``%`` escaped for argparse's expansion), or None for none."""
        default = action.default
        if not (action.option_strings or action.nargs in ("?", "*")):
            return None  # a required positional has no default
        if default is None or default is False or default is argparse.SUPPRESS or default in ("", [], ()):
            return None
        text = ",".join(map(str, default)) if isinstance(default, list | tuple) else str(default)
        return text.replace("%", "%%")


STUDIES: dict[str, str] = {
    "estimator-consistency": "momp_opt.studies.estimator_consistency",
    "certificate": "momp_opt.studies.certificate",
    "honesty": "momp_opt.studies.honesty",
    "solver-comparison": "momp_opt.studies.solver_comparison",
    "horizon-length": "momp_opt.studies.horizon_length",
    "horizon-v2": "momp_opt.studies.horizon_v2",
    "benchmark-mc": "momp_opt.studies.benchmark_mc",
    "benchmark-executors": "momp_opt.studies.benchmark_executors",
    "nlp-timing": "momp_opt.studies.nlp_timing",
    "benchmark-step": "momp_opt.studies.benchmark_step",
    "benchmark-gsf": "momp_opt.studies.benchmark_gsf",
    "benchmark-long-horizon": "momp_opt.studies.benchmark_long_horizon",
    "reachability": "momp_opt.studies.reachability",
    "rollout-terminal": "momp_opt.studies.rollout_terminal",
}
"""``momp study`` names -> modules."""
