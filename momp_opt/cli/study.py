"""``momp sweep`` (run a sweep file into a results database) and ``momp results`` (read one)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from momp_opt.config import ConfigError
from momp_opt.io import dumps_json
from momp_opt.registry import PluginError, absolute_plugins, load_plugins


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add the ``sweep`` and ``results`` subcommands to the ``momp`` parser."""
    from momp_opt.cli.types import positive
    from momp_opt.registry import EXECUTORS

    sw = sub.add_parser("sweep", help="run a sweep file (strategies x solvers x horizons x ... x seeds), resumable")
    sw.add_argument("sweep", help="sweep TOML, e.g. configs/sweeps/table2.toml")
    sw.add_argument("--jobs", type=positive, default=None, help="worker processes (default: all cores)")
    sw.add_argument("--executor", choices=list(EXECUTORS), default="local",
                    help="local process pool (default) or a Dask cluster (LocalCluster unless --scheduler)")
    sw.add_argument("--scheduler", default=None, help="address of a running Dask scheduler, tcp://HOST:PORT")
    sw.add_argument("--db", default=None, help="results database (default results/<sweep name>.sqlite)")
    sw.add_argument("--plugin", dest="plugins", action="append", default=[], metavar="MODULE",
                    help="import MODULE first and in every worker (repeatable); adds to the sweep file's plugins")
    sw.add_argument("--dry-run", action="store_true", help="validate and print the cells and counts, run nothing")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    sw.set_defaults(func=cmd_sweep)

    rs = sub.add_parser("results", help="summary tables of a results database; export CSV / Parquet / directories")
    rs.add_argument("db", help="results database written by momp sweep or momp mc --db")
    rs.add_argument("--csv", default=None, help="write every mission row to this CSV file")
    rs.add_argument("--parquet", default=None, help="write every mission row to this Parquet file")
    rs.add_argument("--export", default=None,
                    help="write one Monte Carlo directory (summary.json, runs.csv, consistency.npz) per cell here")
    rs.add_argument("--json", action="store_true", help="print the summaries as JSON instead of tables")
    rs.add_argument("--compare", default=None, metavar="AXIS",
                    help="instead of per-cell tables: pool the missions per solver, estimator or horizon over the "
                         "environments and test each against the reference on paired missions (McNemar, Holm)")
    rs.add_argument("--reference", default=None, metavar="LEVEL",
                    help="with --compare: the level the others are tested against (default: the first stored)")
    rs.set_defaults(func=cmd_results)


def cmd_sweep(args: argparse.Namespace) -> int:
    """``momp sweep``: validate everything, then run what is not yet stored."""
    from momp_opt.cli.destinations import empty_path_problem
    from momp_opt.study import ResultStore, SchedulerUnreachable, StoreError, SweepInterrupted, load_sweep, run_sweep
    from momp_opt.study.executors import scheduler_problem

    try:
        args.plugins = absolute_plugins(args.plugins)
        load_plugins(args.plugins)
        spec = load_sweep(args.sweep)
    except PluginError as exc:
        print(f"momp: {exc}", file=sys.stderr)
        return 2
    except ConfigError as exc:
        print(f"momp: {exc.line(args.sweep)}", file=sys.stderr)
        return 2
    if args.plugins:
        spec = dataclasses.replace(spec, plugins=tuple(dict.fromkeys([*spec.plugins, *args.plugins])))
    problem = (scheduler_problem(args.scheduler) if args.scheduler else None) or empty_path_problem(
        args.db, "--db", "results database (omit --db for results/<sweep name>.sqlite)")
    if problem:  # before the database is created
        print(f"momp: {problem}", file=sys.stderr)
        return 2
    db_path = Path(args.db) if args.db else Path("results") / f"{spec.name}.sqlite"
    print(f"sweep {spec.name}: {len(spec.cells)} cells x {len(spec.strategies)} strategies x {len(spec.seeds)} "
          f"seeds = {spec.n_missions} missions -> {db_path}", file=sys.stderr)
    for note in spec.skipped:
        print(f"  skipped: {note}", file=sys.stderr)
    if args.dry_run:
        for c in spec.cells:
            print(f"  {c.config_hash}  {c.label}")
        return 0
    try:
        store = ResultStore(db_path)
    except StoreError as exc:
        print(f"momp: --db: {exc}", file=sys.stderr)
        return 2
    with store:
        try:
            _warn_code_versions(store)
            outcome = run_sweep(spec, store=store, jobs=args.jobs, executor=args.executor, scheduler=args.scheduler,
                                progress=not args.no_progress)
            print(f"{outcome.skipped} missions already stored, {outcome.ran} run now ({outcome.errors} raised), "
                  f"{outcome.wall_time:.1f} s wall", file=sys.stderr)
            _print_tables(store)
        except SweepInterrupted as exc:
            print(f"momp: {exc}", file=sys.stderr)
            return exc.status
        except (StoreError, SchedulerUnreachable) as exc:  # a full disk can show on any read or write
            print(f"momp: {exc}", file=sys.stderr)
            return 2
    return 0


def _warn_code_versions(store) -> None:
    from momp_opt.study import code_version

    stored = store.code_versions()
    now = code_version()
    if stored and stored != {now}:
        print(f"momp: note: the database holds missions from code version(s) {sorted(stored)}; "
              f"new missions are run with {now} (mission keys do not include the code version)", file=sys.stderr)


def _print_tables(store) -> None:
    from momp_opt.study import cell_summaries, format_table

    for res in cell_summaries(store):
        print(f"\n== {res.summary['label']}  ({res.summary['missions']} missions, config {res.summary['config_hash']})")
        print(format_table(res.summary))


def cmd_results(args: argparse.Namespace) -> int:
    """``momp results``: print per-cell tables and optionally export."""
    from momp_opt.study import (
        CompareError,
        ResultStore,
        StoreError,
        cell_summaries,
        check_axis,
        compare_missions,
        export_cells,
        format_comparison,
    )

    try:
        if args.compare is not None:
            check_axis(args.compare)  # before the store is opened
    except CompareError as exc:
        print(f"momp: {exc}", file=sys.stderr)
        return 2
    if args.reference is not None and args.compare is None:
        print("momp: --reference needs --compare AXIS", file=sys.stderr)
        return 2
    problem = _export_problem(args)
    if problem:
        print(f"momp: {problem}", file=sys.stderr)
        return 2
    try:
        store = ResultStore(args.db, create=False)
    except StoreError as exc:
        print(f"momp: {exc}", file=sys.stderr)
        return 2
    with store:
        if store.count() == 0:
            print(f"momp: {args.db}: the database holds no missions yet (nothing to show or export)",
                  file=sys.stderr)
            return 1
        if args.compare is not None:
            try:
                rank = {c["config_hash"]: i for i, c in enumerate(store.cells())}
                rows = sorted(store.missions(), key=lambda r: rank.get(r["config_hash"], len(rank)))  # sweep order
                doc = compare_missions(rows, args.compare, args.reference)
            except CompareError as exc:
                print(f"momp: {exc}", file=sys.stderr)
                return 2
            print(dumps_json(doc) if args.json else format_comparison(doc))
        elif args.json:
            print(dumps_json([res.summary for res in cell_summaries(store)]))
        else:
            _print_tables(store)
        option = ""
        try:
            if args.csv:
                option = f"--csv {args.csv}"
                print(f"wrote {store.export_csv(args.csv)}", file=sys.stderr)
            if args.parquet:
                option = f"--parquet {args.parquet}"
                print(f"wrote {store.export_parquet(args.parquet)}", file=sys.stderr)
            if args.export:
                option = f"--export {args.export}"
                for p in export_cells(store, args.export):
                    print(f"wrote {p}", file=sys.stderr)
        except StoreError as exc:
            print(f"momp: {exc}", file=sys.stderr)
            return 2
        except OSError as exc:  # checked before, but a disk can fill meanwhile; the file is not left half-written
            print(f"momp: {option}: writing failed ({exc.strerror or exc}); nothing was written there",
                  file=sys.stderr)
            return 1
    return 0


def _export_problem(args: argparse.Namespace) -> str | None:
    """Why an export target of ``momp results`` cannot be written (None if all can), before any work."""
    from momp_opt.cli.destinations import check_destination, check_output_file

    for option, path in (("--csv", args.csv), ("--parquet", args.parquet)):
        if path is not None:
            problem = check_output_file(path, option)
            if problem:
                return problem
    if args.export is not None:
        problem = check_destination(args.export, "", force=True, option="--export")
        if problem:
            return problem
    return None
