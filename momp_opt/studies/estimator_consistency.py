"""Estimators x strategies on the same seeds: is the Theorem IV.2 certificate honest?

For each estimator (the paper's EKF, the iterated EKF, the UKF, the CKF) and each strategy,
runs the Monte Carlo of ``configs/paper_sim.toml`` on the *same* seeds (common random numbers)
and reports success (Wilson 95 % CI), declared precision (share of declared missions truly within
d), mean time, FRMSE, FRMSD, position NEES (final and over time, with the share of time inside the
chi-square band) and exact McNemar tests of each estimator against the paper's EKF.

Optionally (``--calibrate EST,...``) it measures a covariance inflation kappa for the conservative stopping
rule (``planner.stop_inflation``) from the consistency of each estimator on a *separate* block of
calibration seeds (never the evaluation seeds): kappa = q95(NEES at declaration) / chi2_2^-1(0.95),
i.e. the factor by which the filter's position covariance must grow for its 95th-percentile
declared NEES to match a consistent filter's. The conservative rule is then evaluated on the
evaluation seeds.

Each configuration's result is written to ``OUT/<label>/`` as soon as it finishes and reused on a
rerun, so an interrupted study resumes where it stopped.

Usage::

    python studies/estimator_consistency.py [--config configs/paper_sim.toml] [--runs 500]
        [--estimators ekf,iekf,ukf] [--strategies adaptive] [--calibrate ekf,ukf] [--jobs J]
        [--out results/estimator_consistency]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
from scipy import stats

from momp_opt.config import ConfigError, Scenario, load_scenario
from momp_opt.studies import HelpFormatter, check_destination, runs_problem
from momp_opt.study import LABELS, mcnemar_exact, read_summary, run_monte_carlo

CALIBRATION_SEED_OFFSET = 1_000_000  # calibration seeds never overlap evaluation seeds


def run_config(sc: Scenario, label: str, strategies: list[str], runs: int, seed: int, jobs: int | None,
               out: Path) -> tuple[dict, list[dict]]:
    """Run (or reload) one configuration's Monte Carlo; returns (summary, rows)."""
    where = out / label
    if (where / "summary.json").is_file() and (where / "runs.csv").is_file():
        summary = read_summary(where)
        if summary["runs"] == runs and summary["seed"] == seed and set(strategies) <= set(summary["strategies"]):
            print(f"[{label}] reusing {where}", file=sys.stderr)
            rows = [r for r in _read_rows(where / "runs.csv") if r["strategy"] in strategies]
            return summary, rows
    print(f"[{label}] running {runs} seeds x {strategies}", file=sys.stderr)
    res = run_monte_carlo(sc, strategies, runs=runs, seed=seed, jobs=jobs, progress=True)
    res.summary["label"] = label
    res.summary["estimator"] = sc.estimator.kind
    res.summary["stop_inflation"] = sc.planner.stop_inflation
    res.summary["wall_time_s"] = res.wall_time
    res.write(where)
    return res.summary, [{k: v for k, v in r.items() if not k.startswith("_")} for r in res.rows]


def _read_rows(path: Path) -> list[dict]:
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        r["seed"] = int(r["seed"])
        r["success"] = r["success"] == "True"
        r["final_nees"] = float(r["final_nees"]) if r["final_nees"] != "" else float("nan")  # NaN is written empty
    return rows


def calibrate_inflation(rows: list[dict], strategy: str) -> float:
    """kappa = q95(position NEES at declaration) / chi2_2^-1(0.95), at least 1."""
    nees = np.array([r["final_nees"] for r in rows if r["strategy"] == strategy and r["status"] == "declared"],
                    dtype=float)
    nees = nees[np.isfinite(nees)]
    if nees.size < 20:
        return 1.0
    return max(1.0, float(np.quantile(nees, 0.95) / stats.chi2.ppf(0.95, 2)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--config", default="configs/paper_sim.toml")
    p.add_argument("--runs", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--estimators", default="ekf,iekf,ukf")
    p.add_argument("--strategies", default="adaptive")
    p.add_argument("--calibrate", default="",
                   help="comma-separated estimators for which to measure kappa and evaluate the conservative rule")
    p.add_argument("--calibration-runs", type=int, default=200)
    p.add_argument("--run-measured", default=None,
                   help="estimators whose measured kappa is evaluated on --runs seeds (default: all of --calibrate)")
    p.add_argument("--kappas", default="",
                   help="also evaluate these fixed inflations (comma-separated) for the --calibrate estimators")
    p.add_argument("--kappa-runs", type=int, default=None, help="seeds for the --kappas runs (default: --runs)")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--out", default="results/estimator_consistency")
    p.add_argument("--reuse-ekf", default=None,
                   help="a finished `momp mc` output directory on the same config and seeds to use as the EKF rows")
    args = p.parse_args(argv)

    try:  # everything is checked before any mission flies
        base = load_scenario(args.config)
        calibration_seed = args.seed + CALIBRATION_SEED_OFFSET
        problem = (runs_problem(args.runs, seed=args.seed)
                   or runs_problem(args.calibration_runs, "--calibration-runs", seed=calibration_seed,
                                   seed_option=f"--seed {args.seed} + {CALIBRATION_SEED_OFFSET:,} =")
                   or (args.kappa_runs is not None and runs_problem(args.kappa_runs, "--kappa-runs", seed=args.seed))
                   # an existing --out is reused (its runs' folders are reloaded), so only whether it can be written
                   or check_destination(args.out, "", force=True))
        if problem:
            raise ValueError(problem)
    except (ConfigError, ValueError) as exc:
        print(f"{p.prog}: error: {exc}", file=sys.stderr)
        return 2
    estimators = [e.strip() for e in args.estimators.split(",") if e.strip()]
    strategies = [s.strip() for s in args.strategies.split(",") if s.strip()]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    results: dict[str, tuple[dict, list[dict]]] = {}
    if args.reuse_ekf and not (out / "ekf" / "summary.json").is_file():
        import shutil

        shutil.copytree(args.reuse_ekf, out / "ekf", dirs_exist_ok=True)
    for est in estimators:
        sc = base.with_estimator(kind=est)
        results[est] = run_config(sc, est, strategies, args.runs, args.seed, args.jobs, out)

    kappas: dict[str, float] = {}
    # The inflation only changes the certificate's strategies; naive's 5 m rule ignores it.
    certified = [s for s in strategies if s != "naive"] or ["adaptive"]
    for est in [e.strip() for e in args.calibrate.split(",") if e.strip()]:
        sc = base.with_estimator(kind=est)
        _, cal_rows = run_config(sc, f"{est}-calibration", ["adaptive"], args.calibration_runs,
                                 args.seed + CALIBRATION_SEED_OFFSET, args.jobs, out)
        kappas[est] = calibrate_inflation(cal_rows, "adaptive")
        run_measured = args.run_measured is None or est in args.run_measured.split(",")
        if kappas[est] > 1.0 and run_measured:
            label = f"{est}-conservative"
            results[label] = run_config(sc.with_planner(stop_inflation=round(kappas[est], 3)), label, certified,
                                        args.runs, args.seed, args.jobs, out)
        # The trade-off curve: a fixed kappa between the paper's rule (1) and the measured one.
        for kappa in [float(k) for k in args.kappas.split(",") if k.strip()]:
            label = f"{est}-kappa{kappa:g}"
            results[label] = run_config(sc.with_planner(stop_inflation=kappa), label, certified,
                                        args.kappa_runs or args.runs, args.seed, args.jobs, out)

    table = build_table(results, strategies, reference="ekf" if "ekf" in results else estimators[0])
    (out / "table.json").write_text(json.dumps({"rows": table, "kappa": kappas}, indent=2))
    md = to_markdown(table, kappas, args)
    (out / "table.md").write_text(md)
    with open(out / "table.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    print(md)
    return 0


def build_table(results: dict[str, tuple[dict, list[dict]]], strategies: list[str], reference: str) -> list[dict]:
    """One row per (configuration, strategy) with the paired test against ``reference``."""
    table = []
    for label, (summary, rows) in results.items():
        for s in strategies:
            if s not in summary["strategies"]:
                continue
            m = summary["strategies"][s]
            ref_rows = {r["seed"]: r["success"] for r in results[reference][1] if r["strategy"] == s}
            mine = {r["seed"]: r["success"] for r in rows if r["strategy"] == s}
            common = sorted(set(ref_rows) & set(mine))
            test = mcnemar_exact([mine[k] for k in common], [ref_rows[k] for k in common])
            table.append({
                "config": label,
                "strategy": s,
                "success": m["success_rate"],
                "ci_lo": m["success_ci95"][0],
                "ci_hi": m["success_ci95"][1],
                "declared_rate": m["declared_rate"],
                "declared_precision": m["declared_precision"],
                "mean_time_s": m["mean_time_s"],
                "frmse_m": m["frmse_m"],
                "frmsd_m": m["frmsd_m"],
                "median_final_nees": m["median_final_nees"],
                "mean_nees_position": m.get("mean_nees_position", float("nan")),
                "nees_in_band_fraction": m.get("nees_in_band_fraction", float("nan")),
                "diverged": m["diverged"],
                "vs_ref_only_this": test["only_first"],
                "vs_ref_only_ref": test["only_second"],
                "vs_ref_p": test["p_value"],
            })
    return table


def to_markdown(table: list[dict], kappas: dict[str, float], args) -> str:
    lines = [
        f"Estimator consistency study: `{args.config}`, {args.runs} seeds from {args.seed} "
        "(common random numbers); McNemar against the paper's EKF on the same seeds.",
        "",
        "| configuration | strategy | success [95 % CI] | declared | declared precision | mean time [s] | "
        "FRMSE [m] | FRMSD [m] | median final NEES | mean NEES(t) | NEES in band | diverged | McNemar vs EKF |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in table:
        lines.append(
            f"| {r['config']} | {LABELS.get(r['strategy'], r['strategy'])} | {100 * r['success']:.1f} % "
            f"[{100 * r['ci_lo']:.1f}, {100 * r['ci_hi']:.1f}] | {100 * r['declared_rate']:.1f} % | "
            f"{100 * r['declared_precision']:.1f} % | {r['mean_time_s']:.1f} | {r['frmse_m']:.1f} | "
            f"{r['frmsd_m']:.1f} | {r['median_final_nees']:.2f} | {r['mean_nees_position']:.2f} | "
            f"{100 * r['nees_in_band_fraction']:.0f} % | {r['diverged']} | "
            f"+{r['vs_ref_only_this']}/-{r['vs_ref_only_ref']}, p = {r['vs_ref_p']:.2g} |"
        )
    if kappas:
        lines += ["", "Measured inflation (calibration seeds, disjoint from evaluation): "
                  + ", ".join(f"{k}: kappa = {v:.2f}" for k, v in kappas.items())]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
