"""The ``momp`` command line: :func:`main` sets up the process, then runs the subcommand.

Subcommands live in this package: :mod:`~momp_opt.cli.app` (the parser, ``mc``, ``run``),
:mod:`~momp_opt.cli.study` (``sweep``, ``results``), :mod:`~momp_opt.cli.plots` (``plot``,
``report``) and :mod:`~momp_opt.cli.studies` (``study``).
"""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``momp``: :func:`momp_opt.process.configure_process` before NumPy loads, then
    the command."""
    from momp_opt.process import configure_process

    configure_process()
    from momp_opt.cli.app import run

    return run(argv)

