"""The ``momp`` parser and its ``mc`` (Monte Carlo, Table II) and ``run`` (one mission) commands;
the subcommands of :data:`COMMAND_MODULES` add theirs."""



from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
from pathlib import Path

from momp_opt.cli import plots, studies, study
from momp_opt.cli.destinations import check_destination, empty_path_problem
from momp_opt.cli.types import nonnegative as _nonnegative
from momp_opt.cli.types import positive as _positive
from momp_opt.cli.types import strategies as _strategies
from momp_opt.cli.types import unknown_strategies
from momp_opt.config import ESTIMATOR_KINDS, STRATEGY_NAMES, ConfigError, load_scenario_with
from momp_opt.io import dumps_json
from momp_opt.registry import PLANNERS, PluginError, absolute_plugins, load_plugins

DESCRIPTION = """Multiobjective motion planning for UAV waypoint navigation with signals of opportunity:
run the paper's Monte Carlo (mc), one mission (run), sweeps into a results database (sweep, results),
figures (plot) and an HTML report (report). Every command validates its inputs before any work and
exits with status 2 and one line naming the file or field on bad input."""


class HelpFormatter(argparse.HelpFormatter):
    """Help that states every option's default (unless its text already does, or it has none)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if ("default" in text or action.default is None or action.default is False
                or action.default == argparse.SUPPRESS or action.default == [] or not action.option_strings):
            return text
        default = ",".join(map(str, action.default)) if isinstance(action.default, list) else action.default
        return f"{text} (default: {default})"


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with :class:`HelpFormatter`, for ``momp`` and all its subcommands."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        """One line naming the argument and the value, exit status 2 (argparse would print the usage block first)."""
        self.exit(2, f"{self.prog}: error: {message} ({self.prog} -h lists the options)\n")




def build_parser() -> argparse.ArgumentParser:
    """Argument parser of the ``momp`` command."""
    from momp_opt import __version__

    p = ArgumentParser(prog="momp", description=DESCRIPTION)
    p.add_argument("--version", action="version", version=f"momp-opt {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)

    mc = sub.add_parser("mc", help="Monte Carlo of strategies on common random numbers (Table II)",
                        description="Fly --runs missions per strategy; run i uses seed --seed + i for every "
                        "strategy. Writes summary.json, runs.csv and consistency.npz into --out.")
    mc.add_argument("config", help="scenario TOML, e.g. configs/paper_sim.toml")
    mc.add_argument("--strategies", type=_strategies, default=list(STRATEGY_NAMES),
                    help="comma-separated subset of naive,momp,adaptive")
    mc.add_argument("--runs", type=_positive, default=500, help="missions per strategy")
    mc.add_argument("--seed", type=_nonnegative, default=0, help="base seed; run i uses seed+i")
    mc.add_argument("--jobs", type=_positive, default=None, help="worker processes (default: all cores)")
    _planning_options(mc)
    mc.add_argument("--out", default="results/mc",
                    help="results directory to create (refused if it already holds results, unless --force)")
    mc.add_argument("--force", action="store_true", help="replace the results already in --out")
    mc.add_argument("--no-progress", action="store_true", help="no progress bar")
    mc.add_argument("--db", default=None,
                    help="results database: store every mission as its work unit ends (a lockstep batch of up to "
                         "100 missions, or one) and skip stored ones (resume)")
    mc.add_argument("--executor", choices=["local", "dask"], default="local", help="process pool or Dask")
    mc.add_argument("--scheduler", default=None, help="address of a running Dask scheduler, tcp://HOST:PORT")

    run = sub.add_parser("run", help="one mission and its per-step record",
                         description="Fly one mission; with --out, write mission.json and steps.csv there.")
    run.add_argument("config", help="scenario TOML, e.g. configs/paper_sim.toml")
    run.add_argument("--strategy", required=True,
                     help=f"which strategy flies: {', '.join(STRATEGY_NAMES)} or one a --plugin registers")
    run.add_argument("--seed", type=_nonnegative, default=0, help="mission seed (run i of a Monte Carlo: seed+i)")
    _planning_options(run)
    run.add_argument("--out", default=None,
                     help="directory to create for mission.json and steps.csv (refused if it already holds a "
                     "mission, unless --force)")
    run.add_argument("--force", action="store_true", help="replace the mission already in --out")
    mc.set_defaults(func=_with_scenario(_cmd_mc))
    run.set_defaults(func=_with_scenario(_cmd_run))
    # each adds its parsers and sets ``func`` (``args -> exit code``) on each
    study.add_commands(sub)
    plots.add_commands(sub)
    studies.add_commands(sub)
    return p


def _planning_options(p: argparse.ArgumentParser) -> None:
    """Options that choose what flies: solver, horizon, estimator and any scenario field."""
    p.add_argument("--solver", default="grid",
                   help=f"planner: {', '.join(PLANNERS.names())} or one a --plugin registers "
                        "(momp_opt.registry.PLANNERS)")
    p.add_argument("--horizon", type=_positive, default=1, help="look-ahead N (1 = greedy)")
    p.add_argument("--estimator", default=None, choices=list(ESTIMATOR_KINDS),
                   help="estimator (default: the config's estimator.kind); same as --set estimator.kind=NAME")
    p.add_argument("--plugin", dest="plugins", action="append", default=[], metavar="MODULE",
                   help="import MODULE first (repeatable): it may register strategies or planners "
                   "(momp_opt.registry); workers import it too")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.FIELD=VALUE",
                   help="override one scenario field, validated like the file (repeatable), e.g. "
                   "--set planner.n_accel=10 --set 'sop[0].measurement_variance=200'")


def _with_scenario(command):
    """Wrap ``command(args, scenario)`` as ``func(args)``: load and validate ``args.config`` (with
    ``--estimator`` and ``--set`` applied) first."""

    def run(args) -> int:
        try:
            args.plugins = absolute_plugins(args.plugins)
            load_plugins(args.plugins)
        except PluginError as exc:
            return fail(str(exc))
        names = args.strategies if hasattr(args, "strategies") else [args.strategy]
        problem = unknown_strategies(names, "--strategies" if hasattr(args, "strategies") else "--strategy")
        if problem:
            return fail(problem)
        if args.solver not in PLANNERS:
            return fail(f"--solver: unknown {args.solver}; registered: {', '.join(PLANNERS.names())}")
        overrides = list(args.overrides)
        if args.estimator:
            overrides.insert(0, f"estimator.kind={args.estimator}")
        try:
            scenario = load_scenario_with(args.config, overrides)
        except ConfigError as exc:
            print(f"momp: {exc.line(args.config)}", file=sys.stderr)
            return 2
        return command(args, scenario)

    return run


def fail(message: str, status: int = 2) -> int:
    """Print ``momp: message`` on stderr and return ``status`` (2: bad input)."""
    print(f"momp: {message}", file=sys.stderr)
    return status


def run(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the subcommand (:func:`momp_opt.cli.main` sets up the process first)."""
    args = build_parser().parse_args(argv)
    return int(args.func(args))


def _cmd_mc(args, scenario) -> int:
    from momp_opt.solvers.base import make_planner
    from momp_opt.studies import runs_problem
    from momp_opt.study import SchedulerUnreachable, StoreError, SweepInterrupted, format_table, run_monte_carlo
    from momp_opt.study.engine import environment_info
    from momp_opt.study.executors import scheduler_problem

    problem = runs_problem(args.runs, seed=args.seed)  # the rule every study's --runs shares
    if problem:
        return fail(problem)
    try:
        make_planner(args.solver, scenario, args.horizon)
    except ValueError as exc:
        return fail(str(exc))
    problem = ((scheduler_problem(args.scheduler) if args.scheduler else None)
               or empty_path_problem(args.db, "--db", "results database")
               or check_destination(args.out, "summary.json", args.force))
    out = Path(args.out)
    if problem:
        return fail(problem)
    try:
        res = run_monte_carlo(scenario, args.strategies, runs=args.runs, seed=args.seed, jobs=args.jobs,
                              solver=args.solver, progress=not args.no_progress, horizon=args.horizon, db=args.db,
                              executor=args.executor, scheduler=args.scheduler, plugins=args.plugins)
    except StoreError as exc:
        return fail(f"--db: {exc}")
    except SchedulerUnreachable as exc:
        return fail(str(exc))
    except SweepInterrupted as exc:
        return fail(str(exc), exc.status)
    res.summary["wall_time_s"] = res.wall_time
    res.summary["environment"] = environment_info()
    print(f"{scenario.name}: {args.runs} runs x {len(args.strategies)} strategies, seed {args.seed}, "
          f"solver {args.solver}, horizon {args.horizon}, estimator {scenario.estimator.kind}, "
          f"{res.wall_time:.1f} s wall")
    print(format_table(res.summary))
    raised = {s: m["errors"] for s, m in res.summary["strategies"].items() if m.get("errors")}
    if raised:  # the run goes on and writes its results; say so where a script's log will show it
        print(f"momp: {sum(raised.values())} of {args.runs * len(args.strategies)} missions raised ("
              + ", ".join(f"{s} {n}" for s, n in raised.items()) + "); their rows in runs.csv carry the traceback",
              file=sys.stderr)
    try:
        res.write(out)
    except OSError as exc:
        kept = f"; the missions are stored in {args.db}" if args.db else ""
        return fail(f"--out {out}: writing failed after the run ({exc.strerror or exc}); "
                    f"{_rescue(res.write, 'momp-mc-')}{kept}", 1)
    print(f"\nwrote {out / 'summary.json'}, {out / 'runs.csv'} and {out / 'consistency.npz'}")
    return 0


def _cmd_run(args, scenario) -> int:
    from momp_opt.io import write_csv, write_files
    from momp_opt.mission import run_mission
    from momp_opt.solvers.base import make_planner

    try:
        planner = make_planner(args.solver, scenario, args.horizon)
    except ValueError as exc:
        return fail(str(exc))
    out = Path(args.out) if args.out is not None else None
    if out is not None:
        problem = check_destination(args.out, "mission.json", args.force)
        if problem:
            return fail(problem)
    res = run_mission(scenario, args.strategy, args.seed, planner=planner)
    row = res.summary_row()
    print(dumps_json(row))
    print(run_verdict(row, scenario), file=sys.stderr)
    if out is None:
        return 0

    cols = res.record.as_columns()
    steps = [{k: float(v[i]) for k, v in cols.items()} for i in range(len(cols["t"]))]

    def write(where: Path) -> None:  # both files or neither (write_files)
        write_files(where, {"mission.json": lambda p: p.write_text(dumps_json(row)),
                            "steps.csv": lambda p: write_csv(p, steps)})

    try:
        write(out)
    except OSError as exc:
        return fail(f"--out {out}: writing failed after the run ({exc.strerror or exc}); "
                    f"{_rescue(write, 'momp-run-')}", 1)
    print(f"wrote {out / 'mission.json'} and {out / 'steps.csv'}", file=sys.stderr)
    return 0


def run_verdict(row: dict, scenario) -> str:
    """One line on how close a flown mission is, in the certificate's words first (Theorem IV.2, (42)).

    A declaration says the UAV is within d of the waypoint with probability at least 1 - alpha. Without
    one, the honest answer is the final belief's certified radius d*: the smallest distance the
    certificate (42) grants at 1 - alpha. The simulated true distance follows, marked as what no UAV
    knows. ``row`` is :meth:`MissionResult.summary_row`.
    """
    level = f"1 - alpha = {1 - scenario.alpha:.3g}"
    d_star = row.get("certified_radius")
    radius = "no certified radius" if d_star is None or not math.isfinite(d_star) else f"d* = {d_star:.1f} m"
    truth = f"(simulated truth: {row['final_distance']:.1f} m from the waypoint)"
    t = row["end_time"]
    if row["status"] == "declared":
        return (f"declared at {t:.1f} s: within d = {scenario.d:g} m of the waypoint with probability >= {level} "
                f"by the certificate; {radius} {truth}")
    if row["status"] == "timeout":
        return f"no declaration by the timeout ({t:.1f} s): {radius} at {level} {truth}"
    return f"{row['status']} at {t:.1f} s: {radius} {truth}"


def _rescue(write, prefix: str) -> str:
    """Write the results into a new temporary directory instead; say where (or why not, the last resort)."""
    try:
        rescue = Path(tempfile.mkdtemp(prefix=prefix))
    except OSError as exc:
        return f"no temporary directory could be made either ({exc.strerror or exc}): the results are lost"
    try:
        write(rescue)
    except OSError as exc:
        shutil.rmtree(rescue, ignore_errors=True)
        return f"writing them to {rescue} failed too ({exc.strerror or exc}): the results are lost"
    return f"the results were saved to {rescue} instead"
