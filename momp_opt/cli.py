"""The ``momp`` command: ``momp mc`` (Monte Carlo, Table II), ``momp run`` (one mission) and the
subcommands of :data:`COMMAND_MODULES`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from momp_opt.config import STRATEGY_NAMES, ConfigError, load_scenario
from momp_opt.solvers.base import SOLVER_NAMES


def _strategies(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in names if s not in STRATEGY_NAMES]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"--strategies: unknown {bad or text!r}; choose from {','.join(STRATEGY_NAMES)}"
        )
    return names


def _integer_at_least(minimum: int):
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


_positive = _integer_at_least(1)
_nonnegative = _integer_at_least(0)


# Modules that contribute subcommands: each has ``add_commands(subparsers)``, which adds its parsers
# and sets ``func`` (``args -> exit code``) on each.
COMMAND_MODULES: tuple[str, ...] = ("momp_opt.study_cli", "momp_opt.plots.cli")


def build_parser() -> argparse.ArgumentParser:
    """Argument parser of the ``momp`` command."""
    import importlib

    p = argparse.ArgumentParser(prog="momp", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    mc = sub.add_parser("mc", help="Monte Carlo of strategies on common random numbers (Table II)")
    mc.add_argument("config", help="scenario TOML, e.g. configs/paper_sim.toml")
    mc.add_argument("--strategies", type=_strategies, default=list(STRATEGY_NAMES),
                    help="comma-separated subset of naive,momp,adaptive (default: all)")
    mc.add_argument("--runs", type=_positive, default=500, help="missions per strategy (default 500)")
    mc.add_argument("--seed", type=_nonnegative, default=0, help="base seed; run i uses seed+i (default 0)")
    mc.add_argument("--jobs", type=_positive, default=None, help="worker processes (default: all cores)")
    mc.add_argument("--solver", default="grid", choices=list(SOLVER_NAMES), help="planner (default grid)")
    mc.add_argument("--horizon", type=_positive, default=1, help="look-ahead N (default 1, greedy)")
    mc.add_argument("--out", default="results/mc", help="output directory (default results/mc)")
    mc.add_argument("--no-progress", action="store_true", help="no progress bar")
    mc.add_argument("--db", default=None,
                    help="results database: store every mission as it ends and skip stored ones (resume)")
    mc.add_argument("--executor", choices=["local", "dask"], default="local", help="process pool or Dask")
    mc.add_argument("--scheduler", default=None, help="address of a running Dask scheduler, tcp://HOST:PORT")

    run = sub.add_parser("run", help="one mission and its per-step record")
    run.add_argument("config")
    run.add_argument("--strategy", required=True, choices=list(STRATEGY_NAMES))
    run.add_argument("--seed", type=_nonnegative, default=0)
    run.add_argument("--solver", default="grid", choices=list(SOLVER_NAMES))
    run.add_argument("--horizon", type=_positive, default=1)
    run.add_argument("--out", default=None, help="directory for mission.json and steps.csv")
    mc.set_defaults(func=_with_scenario(_cmd_mc))
    run.set_defaults(func=_with_scenario(_cmd_run))
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub)
    return p


def _with_scenario(command):
    """Wrap ``command(args, scenario)`` as ``func(args)``: load and validate ``args.config`` first."""

    def run(args) -> int:
        try:
            scenario = load_scenario(args.config)
        except ConfigError as exc:
            print(f"momp: {exc}", file=sys.stderr)
            return 2
        return command(args, scenario)

    return run


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``momp``."""
    args = build_parser().parse_args(argv)
    return int(args.func(args))


def _cmd_mc(args, scenario) -> int:
    from momp_opt.montecarlo import format_table, run_monte_carlo
    from momp_opt.solvers.base import make_planner

    try:
        make_planner(args.solver, scenario, args.horizon)
    except ValueError as exc:
        print(f"momp: {exc}", file=sys.stderr)
        return 2
    from momp_opt.store import StoreError
    from momp_opt.sweep import SweepInterrupted

    try:
        res = run_monte_carlo(scenario, args.strategies, runs=args.runs, seed=args.seed, jobs=args.jobs,
                              solver=args.solver, progress=not args.no_progress, horizon=args.horizon, db=args.db,
                              executor=args.executor, scheduler=args.scheduler)
    except StoreError as exc:
        print(f"momp: --db: {exc}", file=sys.stderr)
        return 2
    except SweepInterrupted as exc:
        print(f"momp: {exc}", file=sys.stderr)
        return 130
    res.summary["wall_time_s"] = res.wall_time
    out = res.write(args.out)
    print(f"{scenario.name}: {args.runs} runs x {len(args.strategies)} strategies, seed {args.seed}, "
          f"solver {args.solver}, horizon {args.horizon}, {res.wall_time:.1f} s wall")
    print(format_table(res.summary))
    print(f"\nwrote {out / 'summary.json'} and {out / 'runs.csv'}")
    return 0


def _cmd_run(args, scenario) -> int:
    from momp_opt.montecarlo import write_csv
    from momp_opt.simulation import run_mission
    from momp_opt.solvers.base import make_planner

    try:
        planner = make_planner(args.solver, scenario, args.horizon)
    except ValueError as exc:
        print(f"momp: {exc}", file=sys.stderr)
        return 2
    res = run_mission(scenario, args.strategy, args.seed, planner=planner)
    row = res.summary_row()
    print(json.dumps(row, indent=2))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "mission.json").write_text(json.dumps(row, indent=2))
        cols = res.record.as_columns()
        n = len(cols["t"])
        write_csv(out / "steps.csv", ({k: float(v[i]) for k, v in cols.items()} for i in range(n)))
        print(f"wrote {out / 'mission.json'} and {out / 'steps.csv'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
