"""Receding-horizon length N of adaptive MOMP: success, time and accuracy vs the greedy grid, on identical seeds.

Usage (from the repository root)::

    .venv/bin/python studies/horizon_length.py [--config configs/paper_sim.toml] [--runs 200] [--seed 0]
        [--horizons 1,2,3,5,8,10] [--solver ipopt] [--jobs J] [--timeout SECONDS]
        [--out results/horizon_length]

For every N in ``--horizons`` the adaptive strategy is flown with the NLP planner ``--solver``
(:class:`momp_opt.solvers.nlp.NLPPlanner`, N-step receding horizon; N = 1 is the greedy NLP) on
seeds ``seed .. seed + runs - 1`` through :func:`momp_opt.montecarlo.run_monte_carlo` (common random
numbers: every setting sees the same truth, noise and initial estimates); the paper's greedy grid
planner on the same seeds is the reference row. Per setting: success with its Wilson 95 % interval,
mean mission time (a timeout counts at the timeout), FRMSE, FRMSD, declared rate and precision, the
plan-loop time per step (total mission wall time / total steps of the rows, i.e. planning plus
EKF and simulation), the exact McNemar test of success against the grid on the same seeds, and a
Wilcoxon signed-rank test (:func:`scipy.stats.wilcoxon`) of the mission time against the grid on the
seeds where both declared the mission complete.

Each setting's Monte Carlo is written to ``OUT/<label>/`` (``summary.json``, ``runs.csv``,
``consistency.npz``; label ``grid`` or ``<solver>-N<N>``) as soon as it finishes and reused on a
rerun with the same config, runs, seed and timeout, so an interrupted study resumes. The table is
written to ``OUT/table.md`` and ``OUT/table.csv`` and the plot (success with Wilson error bars and
mean time vs N) to ``OUT/horizon_length.png``.

Cost: the defaults are many CPU hours (N = 10 plans in tens of ms per step, and a mission has
~1000 steps); check the pipeline first with e.g. ``--runs 2 --horizons 1,2 --timeout 5 --jobs 1``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from momp_opt.config import Scenario, load_scenario
from momp_opt.montecarlo import mcnemar_exact, read_summary, run_monte_carlo

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "configs" / "paper_sim.toml"
STRATEGY = "adaptive"
REFERENCE = "grid"
TABLE_COLUMNS = (
    "label", "solver", "horizon", "runs", "success", "ci_lo", "ci_hi", "mean_time_s", "mean_declared_time_s",
    "frmse_m", "frmsd_m", "declared_rate", "declared_precision", "timeout_rate", "diverged", "errors",
    "plan_ms_per_step", "fallback_steps", "mcnemar_only_this", "mcnemar_only_grid", "mcnemar_p",
    "wilcoxon_n", "median_time_diff_s", "wilcoxon_p", "wall_time_s",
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


def run_setting(sc: Scenario, label: str, solver: str, horizon: int, runs: int, seed: int, jobs: int | None,
                out: Path) -> tuple[dict, list[dict]]:
    """Run (or reload) one setting's Monte Carlo of the adaptive strategy.

    Parameters
    ----------
    sc : Scenario
    label : str
        Output sub-directory name.
    solver : str
    horizon : int
    runs, seed : int
    jobs : int or None
    out : Path

    Returns
    -------
    (summary, rows)
    """
    where = out / label
    if (where / "summary.json").is_file() and (where / "runs.csv").is_file():
        s = read_summary(where)
        same = (s.get("runs") == runs and s.get("seed") == seed and s.get("solver") == solver
                and s.get("horizon") == horizon and s.get("timeout") == sc.timeout
                and s.get("config") == sc.source and STRATEGY in s.get("strategies", {}))
        if same:
            print(f"[{label}] reusing {where}", file=sys.stderr)
            return s, [r for r in read_rows(where / "runs.csv") if r["strategy"] == STRATEGY]
        print(f"[{label}] settings changed, rerunning", file=sys.stderr)
    print(f"[{label}] running {runs} seeds from {seed} ({solver}, N = {horizon})", file=sys.stderr)
    res = run_monte_carlo(sc, [STRATEGY], runs=runs, seed=seed, jobs=jobs, solver=solver, horizon=horizon,
                          progress=True)
    res.summary.update({"label": label, "timeout": sc.timeout, "wall_time_s": res.wall_time})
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


def paired_time_test(rows: list[dict], ref_rows: list[dict]) -> dict[str, float]:
    """Wilcoxon signed-rank test of mission time against the reference, on seeds both declared.

    Parameters
    ----------
    rows, ref_rows : list of dict
        ``runs.csv`` rows of this setting and of the reference.

    Returns
    -------
    dict with ``n`` (paired seeds), ``median_diff_s`` (this - reference) and ``p_value`` (NaN if n = 0;
    1 when every difference is zero).
    """
    mine = {r["seed"]: float(r["end_time"]) for r in rows if r.get("status") == "declared"}
    ref = {r["seed"]: float(r["end_time"]) for r in ref_rows if r.get("status") == "declared"}
    common = sorted(set(mine) & set(ref))
    if not common:
        return {"n": 0, "median_diff_s": float("nan"), "p_value": float("nan")}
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
    return {"n": len(common), "median_diff_s": float(np.median(d)), "p_value": p}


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
        is_ref = label == REFERENCE
        table.append({
            "label": label, "solver": summary["solver"], "horizon": summary["horizon"], "runs": m["runs"],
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
        f"(common random numbers), timeout {sc.timeout:g} s; NLP solver `{args.solver}`, reference = greedy "
        f"grid {sc.planner.n_accel}x{sc.planner.n_heading}. McNemar (exact) on success and Wilcoxon signed-rank "
        "on mission time (seeds both declared) against the grid; plan time = total mission wall time / steps.",
        "",
        "| setting | N | success [95 % CI] | mean time [s] | FRMSE [m] | FRMSD [m] | declared | decl. precision | "
        "plan time [ms/step] | McNemar vs grid (+this/-grid, p) | time vs grid (n, median diff, p) |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for r in table:
        mc = ("-" if r["mcnemar_p"] == "" else
              f"+{r['mcnemar_only_this']}/-{r['mcnemar_only_grid']}, p = {float(r['mcnemar_p']):.2g}")
        wt = ("-" if r["wilcoxon_n"] == "" else
              f"n = {r['wilcoxon_n']}, {_f(r['median_time_diff_s'], '+.1f')} s, p = {_f(r['wilcoxon_p'], '.2g')}")
        lines.append(
            f"| {r['label']} | {r['horizon']} | {_pct(r['success'])} "
            f"[{_f(r['ci_lo'], '.1f', 100)}, {_f(r['ci_hi'], '.1f', 100)}] | {_f(r['mean_time_s'], '.1f')} | "
            f"{_f(r['frmse_m'], '.1f')} | {_f(r['frmsd_m'], '.1f')} | {_pct(r['declared_rate'])} | "
            f"{_pct(r['declared_precision'])} | {_f(r['plan_ms_per_step'], '.2f')} | {mc} | {wt} |")
    return "\n".join(lines) + "\n"


def plot(table: list[dict], path: Path) -> None:
    """Success (Wilson 95 % error bars) and mean mission time vs N, the grid as a reference band.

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
    nlp = [r for r in table if r["label"] != REFERENCE]
    N = np.array([r["horizon"] for r in nlp], dtype=float)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    if nlp:
        s = np.array([r["success"] for r in nlp]) * 100
        lo = np.array([r["ci_lo"] for r in nlp]) * 100
        hi = np.array([r["ci_hi"] for r in nlp]) * 100
        a1.errorbar(N, s, yerr=[s - lo, hi - s], fmt="o-", capsize=4, label=f"{nlp[0]['solver']} N-step")
        a2.plot(N, [r["mean_time_s"] for r in nlp], "o-", label=f"{nlp[0]['solver']} N-step")
    a1.axhline(100 * ref["success"], color="k", ls="--", lw=1, label="greedy grid")
    a1.axhspan(100 * ref["ci_lo"], 100 * ref["ci_hi"], color="k", alpha=0.1)
    a2.axhline(ref["mean_time_s"], color="k", ls="--", lw=1, label="greedy grid")
    a1.set_ylabel("success [%] (Wilson 95 % CI)")
    a2.set_ylabel("mean mission time [s]")
    for ax in (a1, a2):
        ax.set_xlabel("horizon N")
        if N.size:
            ax.set_xticks(N)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Adaptive MOMP vs horizon length ({ref['runs']} seeds, common random numbers)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(DEFAULT_CONFIG))
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--horizons", default="1,2,3,5,8,10")
    p.add_argument("--solver", default="ipopt", choices=("ipopt", "sqp"))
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
    args = build_parser().parse_args(argv)
    horizons = parse_horizons(args.horizons)
    sc = load_scenario(args.config)
    if args.timeout is not None:
        sc = sc.replace(timeout=float(args.timeout))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    results: dict[str, tuple[dict, list[dict]]] = {
        REFERENCE: run_setting(sc, REFERENCE, "grid", 1, args.runs, args.seed, args.jobs, out)}
    for n in horizons:
        label = f"{args.solver}-N{n}"
        results[label] = run_setting(sc, label, args.solver, n, args.runs, args.seed, args.jobs, out)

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
