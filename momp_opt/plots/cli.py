"""``momp plot ...`` and ``momp report``: figures and the HTML study report.

Subcommands of ``momp plot``:

- ``mission CONFIG --seed S --out PNG`` — Figs. 5-7 for one seed, strategies side by side;
- ``indicator CONFIG --seed S --out PNG`` — Fig. 8;
- ``bounds CONFIG --out PNG`` — Fig. 3 (Theorem IV.1);
- ``figures CONFIG --seed S --out DIR`` — the Table II figure set: the three above in one go;
- ``study SOURCE --out DIR`` — success, declared precision, FRMSD, mission times, NEES of a Monte Carlo
  directory or a parent of several;
- ``nees SOURCE --out PNG`` — NEES over time with its chi-square band;
- ``solvers CSV --out PNG`` — solver cost gap against solve time;
- ``experiment CONFIG`` — the Table III experiment simulated: Table IV equivalent and Fig. 10 equivalent.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from momp_opt.cli import _nonnegative, _positive, _strategies
from momp_opt.config import ConfigError, load_scenario


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _scenario(args):
    try:
        return load_scenario(args.config)
    except ConfigError as exc:
        print(f"momp: {exc}", file=sys.stderr)
        return None


def _say(path: Path) -> None:
    print(f"wrote {path}", file=sys.stderr)


def _missions(args, scenario) -> dict:
    from momp_opt.plots.mission import fly_missions, modal_seed, record_from_steps_csv

    if getattr(args, "steps", None):
        return {Path(p).name: record_from_steps_csv(Path(p) / "steps.csv" if Path(p).is_dir() else p)
                for p in args.steps}
    seed = args.seed
    if getattr(args, "seed_from", None):
        from momp_opt.plots._common import load_cell

        seed = modal_seed(load_cell(args.seed_from).runs, args.strategies)
        print(f"seed {seed}: the first on which every strategy had its most common outcome in {args.seed_from}",
              file=sys.stderr)
    return fly_missions(scenario, args.strategies, seed)


def _cmd_mission(args) -> int:
    from momp_opt.plots._common import save_figure
    from momp_opt.plots.mission import mission_figure

    sc = _scenario(args)
    if sc is None:
        return 2
    _say(save_figure(mission_figure(sc, _missions(args, sc), inset=not args.no_inset), args.out, dpi=args.dpi))
    return 0


def _cmd_indicator(args) -> int:
    from momp_opt.plots._common import save_figure
    from momp_opt.plots.indicator import indicator_figure

    sc = _scenario(args)
    if sc is None:
        return 2
    _say(save_figure(indicator_figure(_missions(args, sc), d=sc.d), args.out, dpi=args.dpi))
    return 0


def _bounds_figure(args, sc):
    from momp_opt.plots.bounds import cost_bound_samples, cost_bounds_figure

    data = cost_bound_samples(sc, args.eps, args.p_lower, samples=args.samples, stride=args.stride,
                              seed=args.bounds_seed)
    return cost_bounds_figure(data)


def _cmd_bounds(args) -> int:
    from momp_opt.plots._common import save_figure

    sc = _scenario(args)
    if sc is None:
        return 2
    _say(save_figure(_bounds_figure(args, sc), args.out, dpi=args.dpi))
    return 0


def _cmd_figures(args) -> int:
    from momp_opt.plots._common import save_figure
    from momp_opt.plots.indicator import indicator_figure
    from momp_opt.plots.mission import mission_figure

    sc = _scenario(args)
    if sc is None:
        return 2
    out = Path(args.out)
    missions = _missions(args, sc)
    _say(save_figure(mission_figure(sc, missions), out / "fig5-7_missions.png", dpi=args.dpi))
    _say(save_figure(indicator_figure(missions, d=sc.d), out / "fig8_indicator.png", dpi=args.dpi))
    _say(save_figure(_bounds_figure(args, sc), out / "fig3_cost_bounds.png", dpi=args.dpi))
    return 0


def _cells(args):
    from momp_opt.plots._common import load_results

    try:
        return load_results(args.source)
    except (FileNotFoundError, ValueError) as exc:
        print(f"momp: {exc}", file=sys.stderr)
        return None


def _cmd_study(args) -> int:
    from momp_opt.plots._common import save_figure
    from momp_opt.plots.study import (
        declared_precision_figure,
        frmsd_figure,
        mission_time_figure,
        nees_figure,
        success_figure,
    )
    from momp_opt.report import _alpha_target

    cells = _cells(args)
    if cells is None:
        return 2
    out = Path(args.out)
    _say(save_figure(success_figure(cells), out / "success.png", dpi=args.dpi))
    _say(save_figure(declared_precision_figure(cells, _alpha_target(cells)), out / "declared_precision.png",
                     dpi=args.dpi))
    _say(save_figure(frmsd_figure(cells), out / "frmsd.png", dpi=args.dpi))
    if any(c.runs for c in cells):
        _say(save_figure(mission_time_figure(cells), out / "mission_time.png", dpi=args.dpi))
    if any(c.consistency for c in cells):
        _say(save_figure(nees_figure(cells), out / "nees.png", dpi=args.dpi))
    return 0


def _cmd_nees(args) -> int:
    from momp_opt.plots._common import save_figure
    from momp_opt.plots.study import nees_figure

    cells = _cells(args)
    if cells is None:
        return 2
    try:
        fig = nees_figure(cells, stat=args.stat, dof=args.dof)
    except ValueError as exc:
        print(f"momp: {exc}", file=sys.stderr)
        return 2
    _say(save_figure(fig, args.out, dpi=args.dpi))
    return 0


def _cmd_solvers(args) -> int:
    from momp_opt.plots._common import save_figure
    from momp_opt.plots.study import read_solver_comparison, solver_gap_figure

    try:
        rows = read_solver_comparison(args.csv)
        fig = solver_gap_figure(rows)
    except (OSError, ValueError) as exc:
        print(f"momp: {exc}", file=sys.stderr)
        return 2
    _say(save_figure(fig, args.out, dpi=args.dpi))
    return 0


def _cmd_experiment(args) -> int:
    from momp_opt.io import write_csv
    from momp_opt.plots._common import save_figure
    from momp_opt.plots.experiment import experiment_figure, experiment_rows, experiment_table, mission_row
    from momp_opt.plots.mission import fly_missions

    sc = _scenario(args)
    if sc is None:
        return 2
    missions = fly_missions(sc, args.strategies, args.seed)
    single = [mission_row(m) for m in missions.values()]
    _say(save_figure(experiment_figure(sc, missions), args.figure, dpi=args.dpi))
    rows = None
    if args.runs:
        def progress(done: int, total: int) -> None:
            print(f"\r{done}/{total} missions", end="", file=sys.stderr, flush=True)

        rows = experiment_rows(sc, range(args.mc_seed, args.mc_seed + args.runs), args.strategies, progress)
        print(file=sys.stderr)
        Path(args.csv).parent.mkdir(parents=True, exist_ok=True)
        write_csv(Path(args.csv), rows)
        _say(Path(args.csv))
    table = experiment_table(single, rows)
    print(table)
    if args.table:
        Path(args.table).parent.mkdir(parents=True, exist_ok=True)
        Path(args.table).write_text(table)
        _say(Path(args.table))
    return 0


def _cmd_report(args) -> int:
    from momp_opt.report import write_report

    src = Path(args.source)
    if src.is_file():
        return _report_from_database(src, args)
    if not src.is_dir():
        print(f"momp: report source {str(src)!r}: expected a results database (momp sweep / momp mc --db) or a "
              "results directory (one Monte Carlo, or a parent of several)", file=sys.stderr)
        return 2
    try:
        path = write_report(src, args.out, title=args.title, solver_csv=args.solver_csv)
    except (FileNotFoundError, ValueError) as exc:
        print(f"momp: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


def _report_from_database(db: Path, args) -> int:
    """``momp report DB``: export every cell to a temporary results tree, then report on it."""
    import tempfile

    from momp_opt.report import write_report
    from momp_opt.study import ResultStore, StoreError, export_cells

    try:
        store = ResultStore(db, create=False)
    except StoreError as exc:
        print(f"momp: {exc}", file=sys.stderr)
        return 2
    with store, tempfile.TemporaryDirectory(prefix="momp-report-") as tmp:
        cells = export_cells(store, tmp)
        if not cells:
            print(f"momp: {str(db)!r} holds no missions yet", file=sys.stderr)
            return 2
        source = cells[0] if len(cells) == 1 else Path(tmp)
        try:
            path = write_report(source, args.out, title=args.title or f"momp-opt results: {db.name}",
                                solver_csv=args.solver_csv)
        except (FileNotFoundError, ValueError) as exc:
            print(f"momp: {exc}", file=sys.stderr)
            return 2
        # The page names its source: the database, not the temporary export.
        path.write_text(path.read_text().replace(str(source), str(db)))
    print(f"wrote {path}")
    return 0


def _mission_source(p: argparse.ArgumentParser, default_strategies: str = "naive,momp,adaptive") -> None:
    p.add_argument("config", help="scenario TOML, e.g. configs/paper_sim.toml")
    p.add_argument("--seed", type=_nonnegative, default=0, help="mission seed, the same for every strategy")
    p.add_argument("--seed-from", default=None, metavar="MC_DIR",
                   help="instead of --seed: the first seed on which every strategy had its most common outcome "
                        "in this Monte Carlo directory's runs.csv")
    p.add_argument("--strategies", type=_strategies, default=_strategies(default_strategies),
                   help=f"comma-separated (default {default_strategies})")
    p.add_argument("--steps", nargs="+", default=None, metavar="RUN_DIR",
                   help="draw stored 'momp run --out' directories (steps.csv) instead of flying missions")


def _bounds_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--eps", type=_positive_float, default=1e-4,
                   help="epsilon of the target N(r_t, eps^2 I), eq. (19) (default 1e-4, Section IV-B)")
    p.add_argument("--p-lower", type=_positive_float, default=1e-4,
                   help="p of (29), the covariance floor (default 1e-4, Section IV-B)")
    p.add_argument("--samples", type=_positive, default=20, help="covariances per step (default 20)")
    p.add_argument("--stride", type=_positive, default=10, help="evaluate every N steps (default 10)")
    p.add_argument("--bounds-seed", type=_nonnegative, default=0, help="seed of the covariance samples")


def add_commands(subparsers) -> None:
    """Add ``momp plot`` (with its subcommands) and ``momp report`` to the ``momp`` parser."""
    plot = subparsers.add_parser("plot", help="figures of the paper and of the studies (PNG)")
    plot.add_argument("--dpi", type=_positive, default=130, help="image resolution (default 130)")
    sub = plot.add_subparsers(dest="figure", required=True)

    p = sub.add_parser("mission", help="Figs. 5-7: one seed, strategies side by side")
    _mission_source(p)
    p.add_argument("--no-inset", action="store_true", help="no zoomed inset at the waypoint")
    p.add_argument("--out", required=True, help="output image (PNG, SVG, PDF by suffix)")
    p.set_defaults(func=_cmd_mission)

    p = sub.add_parser("indicator", help="Fig. 8: indicator condition (48) over time per strategy")
    _mission_source(p)
    p.add_argument("--out", required=True)
    p.set_defaults(func=_cmd_indicator)

    p = sub.add_parser("bounds", help="Fig. 3: J_KL, J_W minus J_Markov with the bounds of Theorem IV.1")
    p.add_argument("config")
    _bounds_options(p)
    p.add_argument("--out", required=True)
    p.set_defaults(func=_cmd_bounds)

    p = sub.add_parser("figures", help="the Table II figure set: Figs. 3, 5-7 and 8 into a directory")
    _mission_source(p)
    _bounds_options(p)
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=_cmd_figures)

    p = sub.add_parser("study", help="study plots of a Monte Carlo directory or a parent of several")
    p.add_argument("source", help="results directory (summary.json) or a parent of several")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=_cmd_study)

    p = sub.add_parser("nees", help="run-averaged NEES (or NIS) over time with its chi-square band")
    p.add_argument("source")
    p.add_argument("--stat", default="nees_position", choices=["nees_position", "nees_state", "nis"])
    p.add_argument("--dof", type=_positive, default=2, help="degrees of freedom of one run (default 2)")
    p.add_argument("--out", required=True)
    p.set_defaults(func=_cmd_nees)

    p = sub.add_parser("solvers", help="solver cost gap against solve time (studies/solver_comparison.py)")
    p.add_argument("csv", help="results.csv of studies/solver_comparison.py")
    p.add_argument("--out", required=True)
    p.set_defaults(func=_cmd_solvers)

    p = sub.add_parser("experiment", help="Table III experiment simulated: Table IV and Fig. 10 equivalents")
    p.add_argument("config", help="e.g. configs/paper_experiment.toml")
    p.add_argument("--seed", type=_nonnegative, default=0, help="seed of the mission drawn in the figure")
    p.add_argument("--strategies", type=_strategies, default=_strategies("naive,adaptive"))
    p.add_argument("--runs", type=_nonnegative, default=0, help="also a Monte Carlo over this many seeds")
    p.add_argument("--mc-seed", type=_nonnegative, default=0, help="first Monte Carlo seed (default 0)")
    p.add_argument("--figure", default="results/experiment/fig10_experiment.png")
    p.add_argument("--table", default=None, help="also write the markdown table here")
    p.add_argument("--csv", default="results/experiment/runs.csv", help="per-mission rows of the Monte Carlo")
    p.set_defaults(func=_cmd_experiment)

    p = subparsers.add_parser("report", help="self-contained HTML report of a Monte Carlo or sweep")
    p.add_argument("source", help="results database, results directory (summary.json) or a parent of several")
    p.add_argument("--out", required=True, help="output directory (report.html)")
    p.add_argument("--title", default=None)
    p.add_argument("--solver-csv", default=None, help="studies/solver_comparison.py results.csv to include")
    p.set_defaults(func=_cmd_report)
