"""The ``momp`` command line: :func:`main` sets up the process, then runs the subcommand.

Subcommands live in this package: :mod:`~momp_opt.cli.app` (the parser, ``mc``, ``run``),
:mod:`~momp_opt.cli.study` (``sweep``, ``results``) and ``momp_opt.plots.cli`` (``plot``,
``report``).
"""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``momp``: :func:`momp_opt.process.configure_process` before NumPy loads, then
    the command."""
    from momp_opt.process import configure_process

    configure_process()
    from momp_opt.cli.app import run

    return run(argv)


def __getattr__(name: str):
    # The argparse types under their former private names, for modules that still use them.
    import importlib

    types = importlib.import_module("momp_opt.cli.types")
    legacy = {"_positive": types.positive, "_nonnegative": types.nonnegative, "_strategies": types.strategies}
    if name in legacy:
        return legacy[name]
    raise AttributeError(f"module 'momp_opt.cli' has no attribute {name!r}")
