"""The ``momp`` command line: :func:`main` sets up the process, then runs the subcommand.

Subcommands live in this package: :mod:`~momp_opt.cli.app` (the parser, ``mc``, ``run``),
:mod:`~momp_opt.cli.study` (``sweep``, ``results``), :mod:`~momp_opt.cli.plots` (``plot``,
``report``) and :mod:`~momp_opt.cli.studies` (``study``).
"""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``momp``: :func:`momp_opt.process.configure_process` before NumPy loads, then
    the command.

    SIGTERM and SIGHUP stop the command as Ctrl-C does (:func:`momp_opt.process.stop_handlers`);
    a stop outside a sweep (while importing, validating or writing) prints one line and returns
    128 + the signal, never a traceback. A sweep's own stop says what it kept.
    """
    from momp_opt.process import configure_process, stop_handlers, stop_name, stop_status

    try:
        with stop_handlers():
            configure_process()
            from momp_opt.cli.app import run

            return run(argv)
    except KeyboardInterrupt as exc:
        import sys

        print(f"momp: stopped by {stop_name(exc)}", file=sys.stderr)
        return stop_status(exc)

