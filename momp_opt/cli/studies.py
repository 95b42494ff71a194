"""``momp study NAME [OPTIONS]``: run one of the studies of :mod:`momp_opt.studies`."""

from __future__ import annotations

import argparse
import importlib
import sys

from momp_opt.studies import STUDIES


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add the ``study`` subcommand."""
    p = sub.add_parser("study", help="run a study behind the README's tables (momp study NAME --help)",
                       description="Run a named study; every option after NAME is the study's own "
                       "(momp study NAME --help lists them).")
    p.add_argument("name", choices=list(STUDIES), help="which study")
    p.add_argument("args", nargs=argparse.REMAINDER, help="the study's options")
    p.set_defaults(func=cmd_study)


def cmd_study(args: argparse.Namespace) -> int:
    """Import the study's module and run its ``main`` on the remaining arguments."""
    module = importlib.import_module(STUDIES[args.name])
    saved = sys.argv[0]
    sys.argv[0] = f"momp study {args.name}"  # the study's own parser names itself after sys.argv[0]
    try:
        return int(module.main(args.args) or 0)
    finally:
        sys.argv[0] = saved
