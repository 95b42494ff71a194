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
import functools
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from momp_opt.cli.types import integer_in
from momp_opt.cli.types import nonnegative as _nonnegative
from momp_opt.cli.types import positive as _positive
from momp_opt.cli.types import strategies as _strategies
from momp_opt.config import ConfigError, load_scenario

DEFAULT_DPI = 130
# Print resolution. The image is rasterised in memory: a 20-inch-wide study figure at 1,200 dpi is
# already 24,000 x 5,200 pixels (0.5 GB); 100,000 dpi would need terabytes.
MAX_DPI = 1200
# Covariances per evaluated step of ``plot bounds`` (the paper draws 20); each is an array row.
MAX_BOUND_SAMPLES = 1000
# Missions of ``plot experiment --runs``, as ``momp mc --runs`` (study.MAX_SEEDS_PER_SWEEP).
MAX_EXPERIMENT_RUNS = 1_000_000

_dpi_type = integer_in(1, MAX_DPI, "the image is drawn in memory")


class HelpFormatter(argparse.HelpFormatter):
    """Help showing every option's default: ``(default: X)`` appended unless the help states it, ``(required)``
    for required options, nothing for flags."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if not action.option_strings or "(default" in text or action.default is argparse.SUPPRESS:
            return text
        if action.required:
            return f"{text} (required)"
        if isinstance(action, argparse._StoreTrueAction | argparse._StoreFalseAction):
            return f"{text} (default: off)" if action.default is False else text
        return f"{text} (default: %(default)s)"


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


class _Strict(Exception):
    """--strict and some data missing: exit 2 after the warnings."""


# Figures whose --out is a directory (several files); every other figure's --out is one image file.
_DIRECTORY_OUTPUTS = ("figures", "study")
_IMAGE_SUFFIXES = (".png", ".svg", ".pdf")
_FIGURES_WITH_OUT = ("mission", "indicator", "bounds", "figures", "study", "nees", "solvers")


def _destination_problem(args: Any) -> str | None:
    """Why a figure's destination cannot be written (None if it can), checked before any work."""
    figure = getattr(args, "figure", None)
    out = getattr(args, "out", None)
    if figure not in _FIGURES_WITH_OUT or not out:
        return None  # (``plot experiment`` names its image with --figure, checked by savefig)
    out = Path(out)
    if figure in _DIRECTORY_OUTPUTS:
        if out.exists() and not out.is_dir():
            return f"--out {out}: exists and is not a directory"
    elif out.suffix.lower() not in _IMAGE_SUFFIXES:
        return f"--out {out}: name an image file ending in {', '.join(_IMAGE_SUFFIXES)} (the suffix sets its type)"
    elif out.is_dir():
        return f"--out {out}: is a directory; name the image file"
    blocked = next((p for p in out.parents if p.exists() and not p.is_dir()), None)
    if blocked is not None:
        return f"--out {out}: {blocked} is a file, not a directory"
    return None


def _command(func: Callable[[Any], int]) -> Callable[[Any], int]:
    """Run a subcommand: each :class:`~momp_opt.plots._common.MissingDataWarning` becomes one
    ``momp: warning: ...`` line on stderr; damaged input (a ResultsError, ConfigError or missing file)
    exactly one ``momp: ...`` line and exit status 2; with ``--strict`` any warning also gives exit
    status 2."""

    @functools.wraps(func)
    def run(args: Any) -> int:
        # here, not at parser build: matplotlib costs every other command 0.4 s of start-up
        from momp_opt.plots._common import MissingDataWarning, ResultsError

        problem = _destination_problem(args)
        if problem:  # before any mission is flown or any file read
            print(f"momp: {problem}", file=sys.stderr)
            return 2
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", MissingDataWarning)
            try:
                code, error = func(args), None
            except (ResultsError, ConfigError, FileNotFoundError) as exc:
                code, error = 2, exc
            except OSError as exc:  # the destination failed after all (disk full, permissions)
                code, error = 2, f"cannot write the figure: {exc}"
        if error is not None:  # the one line that matters; what would have been drawn without is moot
            print(f"momp: {error}", file=sys.stderr)
            return code
        seen = set()
        for w in caught:
            if issubclass(w.category, MissingDataWarning):
                if str(w.message) not in seen:
                    seen.add(str(w.message))
                    print(f"momp: warning: {w.message}", file=sys.stderr)
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        if seen and getattr(args, "strict", False):
            print(f"momp: --strict: {len(seen)} data {'problem' if len(seen) == 1 else 'problems'} above; "
                  "exit status 2", file=sys.stderr)
            return 2
        return code

    return run


def _scenario(args):
    return load_scenario(args.config)


def _say(path: Path) -> None:
    print(f"wrote {path}", file=sys.stderr)


def _seed_from(source: str, strategies: list[str], scenario) -> int:
    """The seed ``--seed-from`` picks (see :func:`~momp_opt.plots.mission.modal_seed`)."""
    from momp_opt.plots._common import RUNS_CSV, ResultsError, load_cell
    from momp_opt.plots.mission import modal_seed
    from momp_opt.study import scenario_sha256

    cell = load_cell(source)
    runs_csv = cell.path / RUNS_CSV
    if RUNS_CSV in cell.missing:
        raise ResultsError(f"{runs_csv}: missing; --seed-from picks the seed from its per-mission rows")
    recorded = cell.summary.get("config_sha256")
    if recorded and recorded != scenario_sha256(scenario):
        from momp_opt.plots._common import warn_missing

        warn_missing(f"{cell.path / 'summary.json'}: config_sha256 {str(recorded)[:12]}... is not the scenario "
                     "given; the seed is picked from missions of another scenario")
    try:
        seed = modal_seed(cell.runs, strategies)
    except ValueError as exc:
        raise ResultsError(f"{runs_csv}: {str(exc).removeprefix('runs: ')}") from exc
    print(f"seed {seed}: the first on which every strategy had its most common outcome in {source}",
          file=sys.stderr)
    return seed


def _missions(args, scenario) -> dict:
    from momp_opt.plots.mission import fly_missions, load_runs

    if getattr(args, "steps", None):
        return load_runs(args.steps)
    seed = args.seed
    if getattr(args, "seed_from", None):
        seed = _seed_from(args.seed_from, args.strategies, scenario)
    return fly_missions(scenario, args.strategies, seed)


def _cmd_mission(args) -> int:
    from momp_opt.plots._common import save_figure
    from momp_opt.plots.mission import mission_figure

    sc = _scenario(args)
    _say(save_figure(mission_figure(sc, _missions(args, sc), inset=not args.no_inset), args.out, dpi=args.dpi))
    return 0


def _cmd_indicator(args) -> int:
    from momp_opt.plots._common import save_figure
    from momp_opt.plots.indicator import indicator_figure

    sc = _scenario(args)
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
    _say(save_figure(_bounds_figure(args, sc), args.out, dpi=args.dpi))
    return 0


def _cmd_figures(args) -> int:
    from momp_opt.plots._common import save_figure
    from momp_opt.plots.indicator import indicator_figure
    from momp_opt.plots.mission import mission_figure

    sc = _scenario(args)
    out = Path(args.out)
    missions = _missions(args, sc)
    _say(save_figure(mission_figure(sc, missions), out / "fig5-7_missions.png", dpi=args.dpi))
    _say(save_figure(indicator_figure(missions, d=sc.d), out / "fig8_indicator.png", dpi=args.dpi))
    _say(save_figure(_bounds_figure(args, sc), out / "fig3_cost_bounds.png", dpi=args.dpi))
    return 0


def _cmd_study(args) -> int:
    from momp_opt.plots._common import load_results, missing_file_notes, save_figure, warn_missing
    from momp_opt.plots.study import (
        alpha_targets,
        declared_precision_figure,
        frmsd_figure,
        integrity_figure,
        mission_time_figure,
        nees_figure,
        success_figure,
    )

    cells = load_results(args.source)
    for note in missing_file_notes(cells):
        warn_missing(note)
    out = Path(args.out)
    _say(save_figure(success_figure(cells), out / "success.png", dpi=args.dpi))
    _say(save_figure(declared_precision_figure(cells, alpha_targets(cells)), out / "declared_precision.png",
                     dpi=args.dpi))
    _say(save_figure(frmsd_figure(cells), out / "frmsd.png", dpi=args.dpi))
    if any(c.runs for c in cells):
        _say(save_figure(mission_time_figure(cells), out / "mission_time.png", dpi=args.dpi))
    if any(c.consistency for c in cells):
        _say(save_figure(nees_figure(cells), out / "nees.png", dpi=args.dpi))
    if any(c.runs and any(r.get("certified_radius") not in (None, "") for r in c.runs) for c in cells):
        _say(save_figure(integrity_figure(cells), out / "integrity.png", dpi=args.dpi))
    return 0


def _cmd_nees(args) -> int:
    from momp_opt.plots._common import load_results, save_figure
    from momp_opt.plots.study import nees_figure

    cells = load_results(args.source)
    _say(save_figure(nees_figure(cells, stat=args.stat, dof=args.dof), args.out, dpi=args.dpi))
    return 0


def _cmd_solvers(args) -> int:
    from momp_opt.plots._common import ResultsError, save_figure
    from momp_opt.plots.study import read_solver_comparison, solver_gap_figure

    try:
        rows = read_solver_comparison(args.csv)
        fig = solver_gap_figure(rows)
    except (OSError, ValueError) as exc:
        raise ResultsError(str(exc)) from exc
    _say(save_figure(fig, args.out, dpi=args.dpi))
    return 0


def _cmd_experiment(args) -> int:
    from momp_opt.io import write_csv
    from momp_opt.plots._common import save_figure
    from momp_opt.plots.experiment import experiment_figure, experiment_rows, experiment_table, mission_row
    from momp_opt.plots.mission import fly_missions

    sc = _scenario(args)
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
    from momp_opt.plots._common import ResultsError
    from momp_opt.report import report_path, write_report

    src = Path(args.source)
    try:
        report_path(args.out)
    except ValueError as exc:
        raise ResultsError(str(exc)) from exc
    if src.is_file():
        return _report_from_database(src, args)
    if not src.is_dir():
        raise ResultsError(f"report source {str(src)!r}: expected a results database (momp sweep / momp mc --db) "
                           "or a results directory (one Monte Carlo, or a parent of several)")
    path = write_report(src, args.out, title=args.title, solver_csv=args.solver_csv)
    print(f"wrote {path}")
    return 0


def _report_from_database(db: Path, args) -> int:
    """``momp report DB``: the report of every cell of a results database, read from the store."""
    from momp_opt.report import write_report
    from momp_opt.study import ResultStore, StoreError

    try:
        with ResultStore(db, create=False) as store:
            empty = store.count() == 0
    except StoreError as exc:
        print(f"momp: {exc}", file=sys.stderr)
        return 2
    if empty:  # as momp results says it: a valid database with nothing in it yet is no bad input
        print(f"momp: {db}: the database holds no missions yet (nothing to show or export)", file=sys.stderr)
        return 1

    path = write_report(db, args.out, title=args.title or f"momp-opt results: {db.name}",
                        solver_csv=args.solver_csv)
    print(f"wrote {path}")
    return 0


def _dpi(p: argparse.ArgumentParser) -> None:
    """``--dpi`` after the figure type too (``momp plot study DIR --dpi 90``); it overrides one given before."""
    p.add_argument("--dpi", type=_dpi_type, default=argparse.SUPPRESS,
                   help=f"image resolution, dots per inch, at most {MAX_DPI:,} (default: {DEFAULT_DPI}, or the "
                        "value given before the figure type)")


def _mission_source(p: argparse.ArgumentParser, default_strategies: str = "naive,momp,adaptive") -> None:
    p.add_argument("config", help="scenario TOML, e.g. configs/paper_sim.toml")
    p.add_argument("--seed", type=_nonnegative, default=0, help="mission seed, the same for every strategy")
    p.add_argument("--seed-from", default=None, metavar="MC_DIR",
                   help="instead of --seed: the first seed on which every strategy had its most common outcome "
                        "in this Monte Carlo directory's runs.csv (default: off, use --seed)")
    p.add_argument("--strategies", type=_strategies, default=_strategies(default_strategies),
                   help=f"comma-separated (default: {default_strategies})")
    p.add_argument("--steps", nargs="+", default=None, metavar="RUN_DIR",
                   help="draw stored 'momp run --out' directories (steps.csv, mission.json) instead of flying "
                        "missions (default: off, fly them)")


def _bounds_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--eps", type=_positive_float, default=1e-4,
                   help="epsilon of the target N(r_t, eps^2 I), eq. (19), as in Section IV-B")
    p.add_argument("--p-lower", type=_positive_float, default=1e-4,
                   help="p of (29), the covariance floor, as in Section IV-B")
    p.add_argument("--samples", type=integer_in(1, MAX_BOUND_SAMPLES), default=20, help="covariances per step")
    p.add_argument("--stride", type=_positive, default=10, help="evaluate every N steps")
    p.add_argument("--bounds-seed", type=_nonnegative, default=0, help="seed of the covariance samples")


def _strict(p: argparse.ArgumentParser) -> None:
    p.add_argument("--strict", action="store_true",
                   help="exit status 2 if any datum is missing (runs.csv, consistency.npz, the recorded "
                        "scenario); without it each is one warning line and the rest is drawn")


def _sub(sub, name: str, help_text: str, func: Callable[[Any], int]) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=HelpFormatter)
    p.set_defaults(func=_command(func))
    return p


def add_commands(subparsers) -> None:
    """Add ``momp plot`` (with its subcommands) and ``momp report`` to the ``momp`` parser."""
    plot = subparsers.add_parser("plot", help="figures of the paper and of the studies (PNG)",
                                 description="Figures of the paper and of the studies. 'momp plot FIGURE -h' "
                                             "lists a figure's options.", formatter_class=HelpFormatter)
    plot.add_argument("--dpi", type=_dpi_type, default=DEFAULT_DPI,
                      help=f"image resolution, dots per inch, at most {MAX_DPI:,}")
    sub = plot.add_subparsers(dest="figure", required=True, metavar="FIGURE")

    p = _sub(sub, "mission", "Figs. 5-7: one seed, strategies side by side", _cmd_mission)
    _mission_source(p)
    p.add_argument("--no-inset", action="store_true", help="no zoomed inset at the waypoint")
    p.add_argument("--out", required=True, help="output image (PNG, SVG, PDF by suffix)")
    _dpi(p)

    p = _sub(sub, "indicator", "Fig. 8: indicator condition (48) over time per strategy", _cmd_indicator)
    _mission_source(p)
    p.add_argument("--out", required=True, help="output image (PNG, SVG, PDF by suffix)")
    _dpi(p)

    p = _sub(sub, "bounds", "Fig. 3: J_KL, J_W minus J_Markov with the bounds of Theorem IV.1", _cmd_bounds)
    p.add_argument("config", help="scenario TOML, e.g. configs/paper_sim.toml")
    _bounds_options(p)
    p.add_argument("--out", required=True, help="output image (PNG, SVG, PDF by suffix)")
    _dpi(p)

    p = _sub(sub, "figures", "the Table II figure set: Figs. 3, 5-7 and 8 into a directory", _cmd_figures)
    _mission_source(p)
    _bounds_options(p)
    p.add_argument("--out", required=True, help="output directory")
    _dpi(p)

    p = _sub(sub, "study", "study plots of a Monte Carlo directory or a parent of several", _cmd_study)
    p.add_argument("source", help="results directory (summary.json) or a parent of several")
    p.add_argument("--out", required=True, help="output directory")
    _strict(p)
    _dpi(p)

    p = _sub(sub, "nees", "run-averaged NEES (or NIS) over time with its chi-square band", _cmd_nees)
    p.add_argument("source", help="results directory (summary.json, consistency.npz) or a parent of several")
    p.add_argument("--stat", default="nees_position", choices=["nees_position", "nees_state", "nis"],
                   help="statistic")
    p.add_argument("--dof", type=_positive, default=None,
                   help="degrees of freedom of one run's statistic (default: as summary.json records it: 2 for "
                        "nees_position, state_dof for nees_state, nis_dof for nis)")
    p.add_argument("--out", required=True, help="output image (PNG, SVG, PDF by suffix)")
    _strict(p)
    _dpi(p)

    p = _sub(sub, "solvers", "solver cost gap against solve time (studies/solver_comparison.py)", _cmd_solvers)
    p.add_argument("csv", help="results.csv of studies/solver_comparison.py")
    p.add_argument("--out", required=True, help="output image (PNG, SVG, PDF by suffix)")
    _dpi(p)

    p = _sub(sub, "experiment", "Table III experiment simulated: Table IV and Fig. 10 equivalents", _cmd_experiment)
    p.add_argument("config", help="e.g. configs/paper_experiment.toml")
    p.add_argument("--seed", type=_nonnegative, default=0, help="seed of the mission drawn in the figure")
    p.add_argument("--strategies", type=_strategies, default=_strategies("naive,adaptive"),
                   help="comma-separated (default: naive,adaptive)")
    p.add_argument("--runs", type=integer_in(0, MAX_EXPERIMENT_RUNS), default=0,
                   help="also a Monte Carlo over this many seeds")
    p.add_argument("--mc-seed", type=_nonnegative, default=0, help="first Monte Carlo seed")
    p.add_argument("--figure", default="results/experiment/fig10_experiment.png", help="output image")
    p.add_argument("--table", default=None, help="also write the markdown table here (default: stdout only)")
    p.add_argument("--csv", default="results/experiment/runs.csv",
                   help="per-mission rows of the Monte Carlo (with --runs)")
    _dpi(p)

    p = subparsers.add_parser(
        "report", help="self-contained HTML report of a Monte Carlo or sweep", formatter_class=HelpFormatter,
        description="One self-contained HTML page (tables, embedded figures, no network) of a results database, a "
                    "Monte Carlo directory or a parent of several.")
    p.add_argument("source", help="results database, results directory (summary.json) or a parent of several")
    p.add_argument("--out", required=True,
                   help="the page if it ends in .html or .htm; otherwise a directory (existing, or created) that "
                        "receives report.html")
    p.add_argument("--title", default=None, help="page title (default: from the scenario names)")
    p.add_argument("--solver-csv", default=None,
                   help="studies/solver_comparison.py results.csv to include (default: none)")
    _strict(p)
    p.set_defaults(func=_command(_cmd_report))
