"""Is the UAV there? Estimators, Gaussian-sum settings and stopping rules on identical seeds (issue 11).

Every *variant* is the scenario with some fields set (``--set`` syntax, validated like the file),
optionally flown by another planner (the pseudo-field ``solver=NAME``, e.g. ``solver=long-horizon``):
an estimator (``ekf``, ``ukf``, ``fej-ekf``, ``gsf`` with its component settings) and a stopping rule
(``[stopping]``). Each flies the same seeds (common random numbers) and the table reports, per
variant and strategy:

- success as Table II counts it (true final position within d, whatever the status), Wilson 95 %;
- success as Section V's text defines it (declared complete *and* within d), Wilson 95 %;
- declared precision (declared missions truly within d) with its one-sided Clopper-Pearson 95 %
  lower bound: the integrity the certificate promises is >= 1 - alpha = 95 %;
- mean time (failures at the timeout), FRMSE, NEES inside the chi-square band, the median
  certified radius d* at the end (the smallest d the certificate would grant), wall time;
- exact McNemar tests against the reference variant (the first one), on success and on wrong
  declarations, on the same seeds, the success p-values also Holm-adjusted over the variants;
- the mean time of the declared missions, and for planners that report them the median re-plan
  time and the share of missions whose certificate was predicted reachable.

Each variant is written to ``OUT/<label>/`` as soon as it finishes and reused on a rerun with the
same settings, so an interrupted study resumes.

Usage::

    momp study certificate [--config configs/paper_sim.toml] [--runs 500] [--seed 0]
        [--variant 'LABEL: estimator.kind=gsf, estimator.gsf.uav_split=1' ...] [--jobs J]
        [--out results/certificate]
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

import numpy as np

from momp_opt.config import ConfigError, Scenario, load_scenario_with
from momp_opt.io import dumps_json
from momp_opt.solvers.base import make_planner
from momp_opt.studies import HelpFormatter, check_destination, runs_problem
from momp_opt.study import (
    LABELS,
    certified_radius_coverage,
    clopper_pearson_lower,
    holm_adjust,
    mcnemar_exact,
    read_summary,
    run_monte_carlo,
    wilson_interval,
)

#: The variants of the issue's estimator study: the paper's EKF, the UKF, first-estimates
#: Jacobians, and a Gaussian-sum component-count ablation (1 component is the EKF).
DEFAULT_VARIANTS = (
    "ekf:",
    "ukf: estimator.kind=ukf",
    "fej-ekf: estimator.kind=fej-ekf",
    "gsf-1: estimator.kind=gsf, estimator.gsf.sop_split=1, estimator.gsf.uav_split=1",
    "gsf-27: estimator.kind=gsf, estimator.gsf.uav_split=1",
    "gsf-243: estimator.kind=gsf",
    "gsf-675: estimator.kind=gsf, estimator.gsf.uav_split=5",
)


def parse_variant(text: str) -> tuple[str, list[str]]:
    """``"LABEL: a.b=1, c.d=[1, 2]"`` -> ``("LABEL", ["a.b=1", "c.d=[1, 2]"])`` (assignments as ``--set``)."""
    label, sep, rest = text.partition(":")
    label = label.strip()
    if not sep or not label or "/" in label or label.startswith("."):
        raise ConfigError("--variant", "must be 'LABEL: table.field=value, ...' with a plain label", text)
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(rest):  # commas inside a list value (``[1, 2]``) do not separate assignments
        depth += (ch in "[{") - (ch in "]}")
        if ch == "," and depth == 0:
            parts.append(rest[start:i])
            start = i + 1
    parts.append(rest[start:])
    return label, [a.strip() for a in parts if a.strip()]


def _as_bool(v) -> bool:
    return v is True or str(v) == "True"


def _rows_of(path: Path) -> list[dict]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def split_solver(assignments: list[str]) -> tuple[str, list[str]]:
    """The pseudo-field ``solver=NAME`` of a variant (default ``grid``) and the other assignments."""
    solver, rest = "grid", []
    for a in assignments:
        key, _, value = a.partition("=")
        if key.strip() == "solver":
            solver = value.strip()
        else:
            rest.append(a)
    return solver, rest


def run_variant(sc: Scenario, label: str, assignments: list[str], strategies: list[str], runs: int, seed: int,
                jobs: int | None, out: Path, solver: str = "grid") -> tuple[dict, list[dict]]:
    """Fly (or reload) one variant with ``solver``; returns its summary and its per-mission rows."""
    where = out / label
    if (where / "summary.json").is_file() and (where / "runs.csv").is_file():
        summary = read_summary(where)
        if (summary.get("runs") == runs and summary.get("seed") == seed and summary.get("assignments") == assignments
                and summary.get("solver", "grid") == solver and set(strategies) <= set(summary["strategies"])):
            print(f"[{label}] reusing {where}", file=sys.stderr)
            return summary, [r for r in _rows_of(where / "runs.csv") if r["strategy"] in strategies]
    print(f"[{label}] {runs} seeds from {seed} x {strategies}: {', '.join(assignments) or 'the scenario as given'}",
          file=sys.stderr)
    started = time.perf_counter()
    res = run_monte_carlo(sc, strategies, runs=runs, seed=seed, jobs=jobs, progress=True, solver=solver)
    res.summary.update(label=label, assignments=assignments, solver=solver, estimator=sc.estimator.kind,
                       stopping_rule=sc.stopping.rule, wall_time_s=time.perf_counter() - started)
    res.write(where)
    return res.summary, [{k: v for k, v in r.items() if not k.startswith("_")} for r in res.rows]


def row_metrics(summary: dict, rows: list[dict], ref_rows: list[dict], strategy: str, d: float) -> dict:
    """The table row of one (variant, strategy), with the paired tests against the reference rows."""
    mine = [r for r in rows if r["strategy"] == strategy]
    n = len(mine)
    success = np.array([_as_bool(r["success"]) for r in mine])
    declared = np.array([r["status"] == "declared" for r in mine])
    declared_ok = success & declared
    k_dec, k_dec_ok = int(declared.sum()), int(declared_ok.sum())
    radius = np.array([float(r.get("certified_radius", "nan") or "nan") for r in mine])
    s_lo, s_hi = wilson_interval(int(success.sum()), n)
    v_lo, v_hi = wilson_interval(k_dec_ok, n)
    ref = {int(r["seed"]): r for r in ref_rows if r["strategy"] == strategy}
    by_seed = {int(r["seed"]): r for r in mine}
    common = sorted(set(ref) & set(by_seed))
    paired = mcnemar_exact([_as_bool(by_seed[s]["success"]) for s in common],
                           [_as_bool(ref[s]["success"]) for s in common])

    def wrong(r):
        return r["status"] == "declared" and not _as_bool(r["success"])

    paired_wrong = mcnemar_exact([wrong(by_seed[s]) for s in common], [wrong(ref[s]) for s in common])
    m = summary["strategies"][strategy]
    times = np.array([float(r["end_time"]) for r in mine])

    def column(key: str) -> np.ndarray:
        return np.array([float(r.get(key) if r.get(key) not in (None, "") else "nan") for r in mine])

    replan_ms, reachable = column("replan_median_ms"), column("reach_certifiable")
    coverage = certified_radius_coverage(mine)
    components = column("components_mean")
    return {
        "variant": summary.get("label", ""),
        "strategy": strategy,
        "runs": n,
        "success": float(success.mean()) if n else math.nan,
        "success_lo": s_lo, "success_hi": s_hi,
        "declared_success": k_dec_ok / n if n else math.nan,
        "declared_success_lo": v_lo, "declared_success_hi": v_hi,
        "declared": k_dec,
        "declared_precision": k_dec_ok / k_dec if k_dec else math.nan,
        "declared_precision_lower95": clopper_pearson_lower(k_dec_ok, k_dec),
        "mean_time_s": m["mean_time_s"],
        "mean_declared_time_s": float(times[declared].mean()) if k_dec else math.nan,
        "frmse_m": m["frmse_m"],
        "nees_in_band_fraction": m.get("nees_in_band_fraction", math.nan),
        "timeouts": int(sum(r["status"] == "timeout" for r in mine)),
        "diverged": int(sum(r["status"] == "diverged" for r in mine)),
        "median_certified_radius_m": float(np.nanmedian(radius)) if np.isfinite(radius).any() else math.nan,
        "d_star_coverage": coverage["rate"],
        "d_star_coverage_lo": coverage["ci95"][0], "d_star_coverage_hi": coverage["ci95"][1],
        "components_mean": float(np.nanmean(components)) if np.isfinite(components).any() else math.nan,
        "wall_time_s": summary.get("wall_time_s", math.nan),
        "solver": summary.get("solver", "grid"),
        "replan_median_ms": float(np.nanmedian(replan_ms)) if np.isfinite(replan_ms).any() else math.nan,
        "reach_certifiable_share": float(np.nanmean(reachable)) if np.isfinite(reachable).any() else math.nan,
        "vs_ref_success": f"+{paired['only_first']}/-{paired['only_second']}",
        "vs_ref_success_p": paired["p_value"],
        "vs_ref_success_p_holm": math.nan,  # filled by add_holm over the table
        "vs_ref_wrong_declarations": f"+{paired_wrong['only_first']}/-{paired_wrong['only_second']}",
        "vs_ref_wrong_p": paired_wrong["p_value"],
        "d": d,
    }


def add_holm(table: list[dict], reference: str) -> list[dict]:
    """Fill ``vs_ref_success_p_holm``: Holm over the non-reference rows of each strategy."""
    for strategy in dict.fromkeys(r["strategy"] for r in table):
        rows = [r for r in table if r["strategy"] == strategy and r["variant"] != reference]
        for r, p in zip(rows, holm_adjust([r["vs_ref_success_p"] for r in rows]), strict=True):
            r["vs_ref_success_p_holm"] = p
    return table


def to_markdown(table: list[dict], config: str, runs: int, seed: int, reference: str,
                title: str = "Certificate study") -> str:
    lines = [
        f"{title}: `{config}`, {runs} seeds from {seed} (common random numbers); paired exact McNemar "
        f"against `{reference}` on the same seeds. Success (II): within d at the end, as Table II counts it; "
        "success (V): declared and within d, Section V's definition. Precision: declared missions truly within d, "
        "with its one-sided Clopper-Pearson 95 % lower bound. Coverage: missions (declared or not) truly within "
        "their final certified radius d*, Wilson 95 %. Components: live mixture components (particles) per "
        "update, mean over missions.",
        "",
        "| variant | strategy | success (II) [95 % CI] | success (V) [95 % CI] | declared | precision (lower 95 %) | "
        "mean time [s] | mean declared time [s] | FRMSE [m] | NEES in band | timeouts | median d* [m] | "
        "coverage [95 % CI] | components | re-plan median [ms] | reachable | wall [s] | vs ref: success, p (Holm) | "
        "vs ref: wrong declarations, p |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in table:
        lines.append(
            f"| {r['variant']} | {LABELS.get(r['strategy'], r['strategy'])} | {100 * r['success']:.1f} % "
            f"[{100 * r['success_lo']:.1f}, {100 * r['success_hi']:.1f}] | {100 * r['declared_success']:.1f} % "
            f"[{100 * r['declared_success_lo']:.1f}, {100 * r['declared_success_hi']:.1f}] | {r['declared']} | "
            f"{100 * r['declared_precision']:.1f} % ({100 * r['declared_precision_lower95']:.1f}) | "
            f"{r['mean_time_s']:.1f} | {r['mean_declared_time_s']:.1f} | {r['frmse_m']:.1f} | "
            f"{100 * r['nees_in_band_fraction']:.0f} % | {r['timeouts']} | {r['median_certified_radius_m']:.1f} | "
            f"{_maybe(100 * r['d_star_coverage'], '.1f', ' %')} [{_maybe(100 * r['d_star_coverage_lo'], '.1f')}, "
            f"{_maybe(100 * r['d_star_coverage_hi'], '.1f')}] | {_maybe(r['components_mean'], '.0f')} | "
            f"{_maybe(r['replan_median_ms'], '.0f')} | {_maybe(100 * r['reach_certifiable_share'], '.0f', ' %')} | "
            f"{r['wall_time_s']:.0f} | {r['vs_ref_success']}, {r['vs_ref_success_p']:.2g} "
            f"({_maybe(r['vs_ref_success_p_holm'], '.2g')}) | {r['vs_ref_wrong_declarations']}, "
            f"{r['vs_ref_wrong_p']:.2g} |"
        )
    return "\n".join(lines) + "\n"


def _maybe(x: float, fmt: str, unit: str = "") -> str:
    return "-" if not math.isfinite(x) else f"{x:{fmt}}{unit}"


def main(argv: list[str] | None = None, *, name: str = "certificate", doc: str | None = None,
         default_variants: tuple[str, ...] = DEFAULT_VARIANTS, default_runs: int = 500,
         default_out: str = "results/certificate") -> int:
    """``momp study certificate`` (and, with other defaults, studies built on it: ``horizon-v2``)."""
    p = argparse.ArgumentParser(prog=f"momp study {name}", description=doc or __doc__, formatter_class=HelpFormatter)
    p.add_argument("--config", default="configs/paper_sim.toml", help="scenario TOML")
    p.add_argument("--runs", type=int, default=default_runs, help="seeds per variant")
    p.add_argument("--seed", type=int, default=0, help="first seed (run i uses seed + i)")
    p.add_argument("--variant", action="append", default=None,
                   help="'LABEL: table.field=value, solver=NAME, ...' (repeatable; default: the study's own "
                        "list); the first is the reference of the paired tests")
    p.add_argument("--strategies", default="adaptive", help="comma-separated strategies")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--out", default=default_out, help="results directory (one folder per variant)")
    args = p.parse_args(argv)
    strategies = [s.strip() for s in args.strategies.split(",") if s.strip()]
    try:
        variants = [parse_variant(v) for v in (args.variant or default_variants)]
        if len({label for label, _ in variants}) != len(variants):
            raise ConfigError("--variant", "two variants have the same label")
        solvers = [split_solver(assignments)[0] for _, assignments in variants]
        scenarios = [load_scenario_with(args.config, split_solver(assignments)[1]) for _, assignments in variants]
        for solver, sc in zip(solvers, scenarios, strict=True):
            make_planner(solver, sc)  # an unknown solver or bad planner settings fail here, before any work
        # an existing --out is reused (its variants' folders are reloaded), so only whether it can be written
        problem = runs_problem(args.runs, seed=args.seed) or check_destination(args.out, "", force=True)
        if problem:
            raise ValueError(problem)
    except (ConfigError, ValueError) as exc:
        print(f"momp study {name}: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for (label, assignments), sc, solver in zip(variants, scenarios, solvers, strict=True):
        results[label] = run_variant(sc, label, assignments, strategies, args.runs, args.seed, args.jobs, out,
                                     solver=solver)
    reference = variants[0][0]
    table = add_holm([row_metrics(summary, rows, results[reference][1], s, scenarios[0].d)
                      for summary, rows in results.values() for s in strategies if s in summary["strategies"]],
                     reference)
    (out / "table.json").write_text(dumps_json({"config": args.config, "runs": args.runs, "seed": args.seed,
                                                "variants": [list(v) for v in variants], "rows": table}))
    md = to_markdown(table, args.config, args.runs, args.seed, reference,
                     title="Certificate study" if name == "certificate" else f"Study {name}")
    (out / "table.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
