"""Receding-horizon length N of adaptive MOMP: success, time and accuracy vs the greedy grid, on identical seeds.

Usage (from the repository root)::

    .venv/bin/python studies/horizon_length.py [--config configs/paper_sim.toml] [--runs 200] [--seed 0]
        [--horizons 1,2,3,5,8,10] [--solver ipopt] [--settings SPEC,SPEC,...] [--jobs J]
        [--timeout SECONDS] [--available-only] [--out results/horizon_length]

Each setting flies the adaptive strategy on seeds ``seed .. seed + runs - 1`` through
:func:`momp_opt.study.run_monte_carlo` (common random numbers: every setting sees the same truth,
noise and initial estimates); the paper's greedy grid planner with the indicator weights (53) on the
same seeds is the reference row ``grid``. A setting is ``<solver>[-N<n>][-K<k>][-sig<width>]``:
solver ``grid``, ``ipopt`` or ``sqp`` (:class:`momp_opt.solvers.nlp.NLPPlanner`, N-step receding
horizon, N = 1 the greedy NLP), move blocking ``planner.move_block = k`` (hold each input k steps,
re-plan every k steps, :mod:`momp_opt.solvers.blocking`) and the sigmoid weights
``planner.weight_mode = "sigmoid"`` of width ``width`` m^2. Without ``--settings`` the settings are
``<--solver>-N<n>`` for every n in ``--horizons``. With ``MOMP_NLP_JIT=1`` in the environment the NLP
objectives are compiled C (cached; see :func:`momp_opt.solvers.nlp.compiled_function`).

Per setting: success with its Wilson 95 % interval, mean mission time (a timeout counts at the
timeout), FRMSE, FRMSD, declared rate and precision, the plan-loop time per step (total mission wall
time / total steps of the rows, i.e. planning plus EKF and simulation), the steps where a solver
failure fell back to the grid, the exact McNemar test of success against the grid on the same
seeds, and two Wilcoxon signed-rank tests (:func:`scipy.stats.wilcoxon`) of the mission time against
the grid: on the seeds where both declared the mission complete, and on all seeds (a timeout at the
timeout; the mean of these paired differences is the difference of the mean times).

Each setting's Monte Carlo is written to ``OUT/<label>/`` (``summary.json``, ``runs.csv``,
``consistency.npz``) as soon as it finishes and reused on a rerun with the same config, runs, seed,
timeout and planner overrides, so an interrupted study resumes; ``--available-only`` builds the
table from the settings already on disk. The table is written to ``OUT/table.md``, ``OUT/table.csv``
and ``OUT/table.json`` and the plot (success with Wilson error bars and mean time per setting) to
``OUT/horizon_length.png``.

Cost: a mission has ~1000 steps, about 70 % of them in the J2 phase where the N-step NLP is
expensive; check the pipeline first with e.g. ``--runs 2 --horizons 1,2 --timeout 5 --jobs 1``.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from momp_opt.config import ConfigError, Scenario, load_scenario
from momp_opt.studies import HelpFormatter, check_destination, runs_problem
from momp_opt.study import mcnemar_exact, read_summary, run_monte_carlo, scenario_sha256

REPO = Path(__file__).resolve().parents[2]  # the checkout holding configs/ and results/
DEFAULT_CONFIG = REPO / "configs" / "paper_sim.toml"
STRATEGY = "adaptive"
REFERENCE = "grid"
TABLE_COLUMNS = (
    "label", "solver", "horizon", "move_block", "weight_width", "runs", "success", "ci_lo", "ci_hi", "mean_time_s",
    "mean_declared_time_s",
    "frmse_m", "frmsd_m", "declared_rate", "declared_precision", "timeout_rate", "diverged", "errors",
    "plan_ms_per_step", "fallback_steps", "mcnemar_only_this", "mcnemar_only_grid", "mcnemar_p",
    "wilcoxon_n", "median_time_diff_s", "wilcoxon_p", "mean_time_diff_all_s", "wilcoxon_all_p", "wall_time_s",
)


def parse_horizons(text: str) -> list[int]:
    """Horizons from ``"1,2,3"``.

    Parameters
    ----------
    text : str

    Returns
    -------
    list of int, each >= 1, without duplicates.
    """
    out = [int(x) for x in text.split(",") if x.strip()]
    if not out or min(out) < 1:
        raise ValueError(f"--horizons: positive integers expected, got {text!r}")
    return list(dict.fromkeys(out))


@dataclass(frozen=True)
class Setting:
    """One row of the study: a planner and its planner-table overrides.

    Attributes
    ----------
    label : str
        ``<solver>-N<n>[-K<k>][-sig<width>]`` (``grid`` for the reference).
    solver : str
    horizon : int
    move_block : int
        ``planner.move_block`` (hold each input K steps, re-plan every K steps).
    weight_width : float or None
        ``planner.weight_width`` with ``weight_mode = "sigmoid"``; None = the indicator (53).
    """

    label: str
    solver: str
    horizon: int
    move_block: int = 1
    weight_width: float | None = None

    def scenario(self, sc: Scenario) -> Scenario:
        """The scenario with this setting's planner overrides (validated)."""
        changes: dict[str, Any] = {"move_block": self.move_block}
        if self.weight_width is not None:
            changes.update(weight_mode="sigmoid", weight_width=self.weight_width)
        return sc.with_planner(**changes)

    def variant(self) -> dict[str, Any]:
        """The overrides as stored in ``summary.json`` (to decide whether a saved run can be reused)."""
        return {"move_block": self.move_block, "weight_width": self.weight_width}


_SPEC = re.compile(r"^(grid|ipopt|sqp|scp)(?:-N(\d+))?(?:-K(\d+))?(?:-sig([0-9.eE+]+))?$")


def parse_setting(text: str) -> Setting:
    """A :class:`Setting` from ``<solver>[-N<n>][-K<k>][-sig<width>]``, e.g. ``ipopt-N10-K5``, ``grid-sig300``.

    Parameters
    ----------
    text : str

    Returns
    -------
    Setting
    """
    m = _SPEC.match(text.strip())
    if not m:
        raise ValueError(f"--settings: cannot parse {text!r} "
                         "(expected <grid|ipopt|sqp|scp>[-N<n>][-K<k>][-sig<width>])")
    solver, n, k, width = m.groups()
    horizon, block = int(n or 1), int(k or 1)
    if horizon < 1 or block < 1:
        raise ValueError(f"--settings: N and K must be >= 1 in {text!r}")
    if solver == "grid" and horizon != 1:
        raise ValueError(f"--settings: the grid is greedy (N = 1), got {text!r}")
    return Setting(text.strip(), solver, horizon, block, float(width) if width else None)


def _parse_row(r: dict[str, str]) -> dict[str, Any]:
    """Types of a ``runs.csv`` row read back as strings."""
    out: dict[str, Any] = dict(r)
    for k in ("seed", "steps", "infeasible_steps", "fallback_steps"):
        if r.get(k, "") != "":
            out[k] = int(float(r[k]))
    for k in ("end_time", "final_error", "final_distance", "final_nees", "wall_time"):
        if r.get(k, "") != "":
            out[k] = float(r[k])
    for k in ("success", "declared"):
        if k in r:
            out[k] = r[k] == "True"
    return out


def read_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of a ``runs.csv`` with numeric and boolean fields converted.

    Parameters
    ----------
    path : Path

    Returns
    -------
    list of dict
    """
    with open(path, newline="") as fh:
        return [_parse_row(r) for r in csv.DictReader(fh)]


def run_setting(sc: Scenario, setting: Setting, runs: int, seed: int, jobs: int | None,
                out: Path) -> tuple[dict, list[dict]]:
    """Run (or reload) one setting's Monte Carlo of the adaptive strategy.

    Parameters
    ----------
    sc : Scenario
        The base scenario; the setting's planner overrides are applied to it.
    setting : Setting
    runs, seed : int
    jobs : int or None
    out : Path
        The run is written to ``out / setting.label``.

    Returns
    -------
    (summary, rows)
    """
    label, solver, horizon = setting.label, setting.solver, setting.horizon
    where = out / label
    if (where / "summary.json").is_file() and (where / "runs.csv").is_file():
        s = read_summary(where)
        same = (s.get("runs") == runs and s.get("seed") == seed and s.get("solver") == solver
                and s.get("horizon") == horizon and s.get("timeout") == sc.timeout
                and s.get("config_sha256") == scenario_sha256(setting.scenario(sc))
                and STRATEGY in s.get("strategies", {})
                and s.get("variant", Setting(label, solver, horizon).variant()) == setting.variant())
        if same:
            print(f"[{label}] reusing {where}", file=sys.stderr)
            return s, [r for r in read_rows(where / "runs.csv") if r["strategy"] == STRATEGY]
        print(f"[{label}] settings changed, rerunning", file=sys.stderr)
    print(f"[{label}] running {runs} seeds from {seed} ({solver}, N = {horizon})", file=sys.stderr)
    res = run_monte_carlo(setting.scenario(sc), [STRATEGY], runs=runs, seed=seed, jobs=jobs, solver=solver,
                          horizon=horizon, progress=True)
    res.summary.update({"label": label, "timeout": sc.timeout, "wall_time_s": res.wall_time,
                        "variant": setting.variant()})
    res.write(where)
    return res.summary, [{k: v for k, v in r.items() if not k.startswith("_")} for r in res.rows]


def plan_time_per_step(rows: list[dict]) -> float:
    """Total mission wall time / total steps over the rows (ms per closed-loop step).

    Parameters
    ----------
    rows : list of dict

    Returns
    -------
    float (NaN when no row has steps)
    """
    ok = [r for r in rows if r.get("status") != "error" and int(r.get("steps", 0) or 0) > 0]
    steps = sum(int(r["steps"]) for r in ok)
    return 1e3 * sum(float(r["wall_time"]) for r in ok) / steps if steps else float("nan")


def paired_time_test(rows: list[dict], ref_rows: list[dict], all_seeds: bool = False) -> dict[str, float]:
    """Wilcoxon signed-rank test of mission time against the reference, on seeds both declared.

    Parameters
    ----------
    rows, ref_rows : list of dict
        ``runs.csv`` rows of this setting and of the reference.
    all_seeds : bool
        Pair every seed both ran without error instead, a timeout counting at its end time (the
        timeout), i.e. the paired version of the mean mission time.

    Returns
    -------
    dict with ``n`` (paired seeds), ``median_diff_s`` and ``mean_diff_s`` (this - reference) and
    ``p_value`` (NaN if n = 0; 1 when every difference is zero).
    """
    keep = ("declared", "timeout") if all_seeds else ("declared",)
    mine = {r["seed"]: float(r["end_time"]) for r in rows if r.get("status") in keep}
    ref = {r["seed"]: float(r["end_time"]) for r in ref_rows if r.get("status") in keep}
    common = sorted(set(mine) & set(ref))
    if not common:
        return {"n": 0, "median_diff_s": float("nan"), "mean_diff_s": float("nan"), "p_value": float("nan")}
    x = np.array([mine[k] for k in common])
    y = np.array([ref[k] for k in common])
    d = x - y
    if np.all(d == 0.0):
        p = 1.0
    else:
        try:
            p = float(stats.wilcoxon(x, y).pvalue)
        except ValueError:
            p = float("nan")
    return {"n": len(common), "median_diff_s": float(np.median(d)), "mean_diff_s": float(np.mean(d)), "p_value": p}


def build_table(results: dict[str, tuple[dict, list[dict]]]) -> list[dict]:
    """One row per setting, with the paired tests against the grid reference.

    Parameters
    ----------
    results : dict label -> (summary, rows)
        Must contain :data:`REFERENCE`.

    Returns
    -------
    list of dict with the :data:`TABLE_COLUMNS` keys.
    """
    ref_rows = results[REFERENCE][1]
    ref_success = {r["seed"]: bool(r.get("success", False)) for r in ref_rows}
    table = []
    for label, (summary, rows) in results.items():
        m = summary["strategies"][STRATEGY]
        success = {r["seed"]: bool(r.get("success", False)) for r in rows}
        common = sorted(set(success) & set(ref_success))
        mc = mcnemar_exact([success[k] for k in common], [ref_success[k] for k in common])
        wt = paired_time_test(rows, ref_rows)
        wa = paired_time_test(rows, ref_rows, all_seeds=True)
        is_ref = label == REFERENCE
        variant = summary.get("variant", {})
        table.append({
            "label": label, "solver": summary["solver"], "horizon": summary["horizon"],
            "move_block": variant.get("move_block", 1), "weight_width": variant.get("weight_width"),
            "runs": m["runs"],
            "success": m["success_rate"], "ci_lo": m["success_ci95"][0], "ci_hi": m["success_ci95"][1],
            "mean_time_s": m["mean_time_s"], "mean_declared_time_s": m["mean_declared_time_s"],
            "frmse_m": m["frmse_m"], "frmsd_m": m["frmsd_m"], "declared_rate": m["declared_rate"],
            "declared_precision": m["declared_precision"], "timeout_rate": m["timeout_rate"],
            "diverged": m["diverged"], "errors": m["errors"], "plan_ms_per_step": plan_time_per_step(rows),
            "fallback_steps": m["fallback_steps"],
            "mcnemar_only_this": "" if is_ref else mc["only_first"],
            "mcnemar_only_grid": "" if is_ref else mc["only_second"],
            "mcnemar_p": "" if is_ref else mc["p_value"],
            "wilcoxon_n": "" if is_ref else wt["n"],
            "median_time_diff_s": "" if is_ref else wt["median_diff_s"],
            "wilcoxon_p": "" if is_ref else wt["p_value"],
            "mean_time_diff_all_s": "" if is_ref else wa["mean_diff_s"],
            "wilcoxon_all_p": "" if is_ref else wa["p_value"],
            "wall_time_s": summary.get("wall_time_s", float("nan")),
        })
    return table


def _f(x: Any, fmt: str, scale: float = 1.0) -> str:
    if x == "" or x is None:
        return "-"
    x = float(x)
    return "-" if not np.isfinite(x) else format(scale * x, fmt)


def _pct(x: Any) -> str:
    v = _f(x, ".1f", 100)
    return v if v == "-" else f"{v} %"


def to_markdown(table: list[dict], args: argparse.Namespace, sc: Scenario) -> str:
    """The markdown table.

    Parameters
    ----------
    table : list of dict
        From :func:`build_table`.
    args : argparse.Namespace
    sc : Scenario

    Returns
    -------
    str
    """
    lines = [
        f"Horizon-length study: adaptive MOMP on `{Path(args.config).name}`, {args.runs} seeds from {args.seed} "
        f"(common random numbers), timeout {sc.timeout:g} s; reference = greedy grid "
        f"{sc.planner.n_accel}x{sc.planner.n_heading} with the indicator (53). Setting `<solver>-N<n>[-K<k>]"
        "[-sig<w>]`: N-step receding horizon, move blocking K (hold each input K steps, re-plan every K steps), "
        "sigmoid weights of width w m^2. McNemar (exact) on success; Wilcoxon signed-rank on mission time, on "
        "the seeds both declared (median difference) and on all seeds with a timeout at 200 s (mean "
        "difference = paired difference of the mean time); plan time = total mission wall time / steps "
        "(planning + EKF + simulation, one core shared with other work).",
        "",
        "| setting | N | K | success [95 % CI] | mean time [s] | FRMSE [m] | FRMSD [m] | declared | decl. precision "
        "| plan time [ms/step] | fallback steps | McNemar vs grid (+this/-grid, p) | time, both declared (n, median "
        "diff, p) | time, all seeds (mean diff, p) |",
        "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---|---|---|",
    ]
    for r in table:
        mc = ("-" if r["mcnemar_p"] == "" else
              f"+{r['mcnemar_only_this']}/-{r['mcnemar_only_grid']}, p = {float(r['mcnemar_p']):.2g}")
        wt = ("-" if r["wilcoxon_n"] == "" else
              f"n = {r['wilcoxon_n']}, {_f(r['median_time_diff_s'], '+.1f')} s, p = {_f(r['wilcoxon_p'], '.2g')}")
        wa = ("-" if r["wilcoxon_all_p"] == "" else
              f"{_f(r['mean_time_diff_all_s'], '+.1f')} s, p = {_f(r['wilcoxon_all_p'], '.2g')}")
        lines.append(
            f"| {r['label']} | {r['horizon']} | {r['move_block']} | {_pct(r['success'])} "
            f"[{_f(r['ci_lo'], '.1f', 100)}, {_f(r['ci_hi'], '.1f', 100)}] | {_f(r['mean_time_s'], '.1f')} | "
            f"{_f(r['frmse_m'], '.1f')} | {_f(r['frmsd_m'], '.1f')} | {_pct(r['declared_rate'])} | "
            f"{_pct(r['declared_precision'])} | {_f(r['plan_ms_per_step'], '.2f')} | {r['fallback_steps']} | "
            f"{mc} | {wt} | {wa} |")
    return "\n".join(lines) + "\n"


def plot(table: list[dict], path: Path) -> None:
    """Success (Wilson 95 % error bars) and mean mission time per setting, the grid as a reference band.

    Parameters
    ----------
    table : list of dict
    path : Path
        PNG file to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = next(r for r in table if r["label"] == REFERENCE)
    y = np.arange(len(table))[::-1]
    labels = [r["label"] for r in table]
    s = np.array([r["success"] for r in table]) * 100
    lo = np.array([r["ci_lo"] for r in table]) * 100
    hi = np.array([r["ci_hi"] for r in table]) * 100
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 0.45 * len(table) + 1.6), sharey=True)
    a1.errorbar(s, y, xerr=[s - lo, hi - s], fmt="o", capsize=4)
    a1.axvline(100 * ref["success"], color="k", ls="--", lw=1, label="greedy grid")
    a1.axvspan(100 * ref["ci_lo"], 100 * ref["ci_hi"], color="k", alpha=0.1)
    a2.barh(y, [r["mean_time_s"] for r in table], color="C0", alpha=0.7)
    a2.axvline(ref["mean_time_s"], color="k", ls="--", lw=1, label="greedy grid")
    a1.set_xlabel("success [%] (Wilson 95 % CI)")
    a2.set_xlabel("mean mission time [s] (timeout = 200 s)")
    a1.set_yticks(y)
    a1.set_yticklabels(labels, fontsize=8)
    for ax in (a1, a2):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Adaptive MOMP: horizon, move blocking and weights ({ref['runs']} seeds, common random numbers)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--config", default=str(DEFAULT_CONFIG))
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--horizons", default="1,2,3,5,8,10")
    p.add_argument("--solver", default="ipopt", choices=("ipopt", "sqp", "scp"))
    p.add_argument("--settings", default=None,
                   help="comma-separated settings <solver>[-N<n>][-K<k>][-sig<width>] (e.g. sqp-N1,ipopt-N10-K5,"
                        "grid-sig300), run in this order after the grid; overrides --horizons/--solver")
    p.add_argument("--available-only", action="store_true",
                   help="build the table from the settings already on disk, run nothing")
    p.add_argument("--timeout", type=float, default=None, help="override the scenario timeout [s]")
    p.add_argument("--out", default="results/horizon_length")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the study.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.settings:
        settings = [parse_setting(t) for t in args.settings.split(",") if t.strip()]
    else:
        settings = [Setting(f"{args.solver}-N{n}", args.solver, n) for n in parse_horizons(args.horizons)]
    settings = [Setting(REFERENCE, "grid", 1)] + [x for x in settings if x.label != REFERENCE]
    try:  # checked before any mission flies
        sc = load_scenario(args.config)
        # an existing --out is reused (its settings' folders are reloaded), so only whether it can be written
        problem = runs_problem(args.runs, seed=args.seed) or check_destination(args.out, "", force=True)
        if problem:
            raise ValueError(problem)
    except (ConfigError, ValueError) as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    if args.timeout is not None:
        sc = sc.replace(timeout=float(args.timeout))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    results: dict[str, tuple[dict, list[dict]]] = {}
    for st in settings:
        if args.available_only and not (out / st.label / "summary.json").is_file():
            print(f"[{st.label}] not on disk, skipped", file=sys.stderr)
            continue
        results[st.label] = run_setting(sc, st, args.runs, args.seed, args.jobs, out)

    table = build_table(results)
    md = to_markdown(table, args, sc)
    (out / "table.md").write_text(md)
    (out / "table.json").write_text(json.dumps(table, indent=2))
    with open(out / "table.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(TABLE_COLUMNS))
        w.writeheader()
        w.writerows(table)
    plot(table, out / "horizon_length.png")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
