"""Does the certificate keep its promise on this scenario? An estimator beside the oracle (issue 33).

Theorem IV.2 promises that a declared mission is within d of the waypoint with probability at least
1 - alpha, and that the final certified radius d* covers the truth as often. Whether a real
estimator keeps that promise is a property of the scenario, not of the method: this study flies
calibration seeds (common random numbers) with the chosen estimator and with ``oracle-ekf``, the EKF
linearised at the simulated truth (honest whenever the models match the simulation; no UAV can run
it), and prints, per strategy:

- declared precision (declared missions truly within d) with its one-sided Clopper-Pearson 95 %
  lower bound and the exact upper bound;
- d* coverage (missions, declared or not, truly within their final d*), Wilson 95 %;
- the final position NEES: the share of missions inside the chi-square(2) 95 % quantile (an honest
  covariance: 95 %) and the median (chi-square(2): 1.39);
- success, timeouts, mean declared time, and the paired exact McNemar tests against the oracle on
  success and on wrong declarations;

and a verdict in words: **keeps its promise** when the lower bound on precision is at least 1 - alpha,
**breaks it** when the upper bound is below, otherwise **not decided** on these seeds (more seeds are
needed). The verdict reads the declared precision; d* coverage is stated beside it.

With ``--calibrate L1,L2,...`` it also flies the estimator with the certificate tested at each level
alpha' (``stopping.level``) and picks a calibrated stopping level (Learn-then-Test, Angelopoulos et
al. 2021): going up from the smallest level, each is accepted while the one-sided 95 % Clopper-Pearson
upper bound on its wrong-declaration share (wrong declarations over declarations, per strategy,
the largest over the strategies) is at most alpha; the calibrated level is the largest accepted
(fixed-sequence testing, so the family of tests keeps its 95 %). It is fitted on these seeds:
evaluate it on others (``--set stopping.level=VALUE``).

Each variant is written to ``OUT/<label>/`` (``momp study certificate``'s layout) and reused on a
rerun with the same settings.

Usage::

    momp study honesty CONFIG [--estimator ieks] [--solver grid] [--runs 200] [--seed 10000]
        [--strategies adaptive] [--set TABLE.FIELD=VALUE ...] [--calibrate 0.05,0.04,0.03,0.02]
        [--jobs J] [--out results/honesty]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from scipy import stats

from momp_opt.config import ESTIMATOR_KINDS, ConfigError, load_scenario_with
from momp_opt.io import dumps_json
from momp_opt.registry import STRATEGIES
from momp_opt.solvers.base import make_planner
from momp_opt.studies import HelpFormatter, check_destination, runs_problem
from momp_opt.studies.certificate import row_metrics, run_variant
from momp_opt.study import LABELS, clopper_pearson_lower

ORACLE = "oracle-ekf"


def clopper_pearson_upper(successes: int, n: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson upper confidence bound for a proportion (1 at successes = n, NaN at n = 0)."""
    if n == 0:
        return float("nan")
    if successes == n:
        return 1.0
    return float(stats.beta.ppf(confidence, successes + 1, n - successes))


def verdict(declared_ok: int, declared: int, alpha: float) -> str:
    """``keeps`` / ``breaks`` / ``undecided``: the promise P(within d | declared) >= 1 - alpha at 95 % confidence."""
    if declared == 0:
        return "undecided"
    if clopper_pearson_lower(declared_ok, declared) >= 1.0 - alpha:
        return "keeps"
    if clopper_pearson_upper(declared_ok, declared) < 1.0 - alpha:
        return "breaks"
    return "undecided"


def nees_summary(rows: list[dict]) -> dict:
    """Final position NEES of the missions: share inside chi2(2)'s 95 % quantile, and the median."""
    nees = np.array([float(r.get("final_nees") or "nan") for r in rows], dtype=float)
    nees = nees[np.isfinite(nees)]
    q95 = float(stats.chi2.ppf(0.95, 2))
    return {"n": int(nees.size), "inside_95": float(np.mean(nees <= q95)) if nees.size else math.nan,
            "median": float(np.median(nees)) if nees.size else math.nan}


WORDS = {
    "keeps": "keeps its promise (the 95 % lower bound on declared precision is at least 1 - alpha)",
    "breaks": "breaks its promise (the 95 % upper bound on declared precision is below 1 - alpha)",
    "undecided": "is not decided on these seeds (1 - alpha lies inside the precision's 95 % bounds: fly more seeds)",
}


def main(argv: list[str] | None = None) -> int:
    """``momp study honesty``."""
    p = argparse.ArgumentParser(prog="momp study honesty", description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("config", nargs="?", default="configs/paper_sim.toml", help="scenario TOML")
    p.add_argument("--estimator", default="ieks", help=f"the estimator to check, one of {', '.join(ESTIMATOR_KINDS)}")
    p.add_argument("--solver", default="grid", help="planner of both variants (e.g. rollout)")
    p.add_argument("--runs", type=int, default=200, help="calibration seeds")
    p.add_argument("--seed", type=int, default=10000, help="first seed (run i uses seed + i)")
    p.add_argument("--strategies", default="adaptive", help="comma-separated strategies")
    p.add_argument("--set", dest="assignments", action="append", default=[], metavar="TABLE.FIELD=VALUE",
                   help="override a scenario field for both variants (repeatable)")
    p.add_argument("--no-oracle", action="store_true", help="fly the estimator alone (no paired oracle)")
    p.add_argument("--calibrate", default="", metavar="LEVELS",
                   help="comma-separated stopping levels alpha' <= alpha to calibrate (Learn-then-Test)")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--out", default="results/honesty", help="results directory (one folder per variant)")
    args = p.parse_args(argv)
    strategies = [s.strip() for s in args.strategies.split(",") if s.strip()]
    try:
        if args.estimator not in ESTIMATOR_KINDS:
            raise ConfigError("--estimator", f"must be one of {list(ESTIMATOR_KINDS)}", args.estimator)
        problem = runs_problem(args.runs, seed=args.seed)  # momp mc --runs's rule
        if problem:
            raise ValueError(problem)
        if not Path(args.config).is_file():
            raise ConfigError("config", "no such file", args.config)
        kinds = [args.estimator] + ([] if args.no_oracle or args.estimator == ORACLE else [ORACLE])
        variants = [(k, [*args.assignments, f"estimator.kind={k}"]) for k in kinds]
        scenarios = [load_scenario_with(args.config, a) for _, a in variants]
        levels = _levels(args.calibrate, scenarios[0].alpha)
        calibration = [(f"{args.estimator}@{lv:g}", [*args.assignments, f"estimator.kind={args.estimator}",
                                                     f"stopping.level={lv!r}"]) for lv in levels]
        calibration_scenarios = [load_scenario_with(args.config, a) for _, a in calibration]
        unknown = [s for s in strategies if s not in STRATEGIES]
        if unknown or not strategies:
            raise ConfigError("--strategies", "unknown strategy", ",".join(unknown) or args.strategies)
        for sc in scenarios:
            make_planner(args.solver, sc)  # an unknown solver or bad planner settings fail here, before any work
        # an existing --out is reused (its variants' folders are reloaded), so only whether it can be written
        problem = check_destination(args.out, "", force=True)
        if problem:
            raise ValueError(problem)
    except (ConfigError, ValueError) as exc:
        print(f"momp study honesty: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for (label, assignments), sc in zip(variants, scenarios, strict=True):
        results[label] = run_variant(sc, label, assignments, strategies, args.runs, args.seed, args.jobs, out,
                                     solver=args.solver)
    reference = kinds[-1]  # the oracle, when flown: every paired test is against it
    alpha = scenarios[0].alpha
    table, lines = [], []
    for label, (summary, rows) in results.items():
        for s in strategies:
            r = row_metrics(summary, rows, results[reference][1], s, scenarios[0].d)
            mine = [x for x in rows if x["strategy"] == s]
            k = sum(x["status"] == "declared" and str(x["success"]) == "True" for x in mine)
            r.update(declared_precision_upper95=clopper_pearson_upper(k, r["declared"]),
                     verdict=verdict(k, r["declared"], alpha), nees=nees_summary(mine), label=label)
            table.append(r)
    header = (f"Honesty of the certificate: `{args.config}`, {args.solver} planner, {args.runs} calibration seeds "
              f"from {args.seed}, alpha = {alpha:g}; paired exact McNemar against `{reference}`.")
    lines += [header, "",
              "| estimator | strategy | declared | precision [95 % bounds] | d* coverage [95 % CI] | final NEES "
              "inside chi2(2) 95 % (median) | success (II) | timeouts | mean declared time [s] | vs oracle: success, "
              "p | vs oracle: wrong declarations, p |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        lines.append(
            f"| {r['label']} | {LABELS.get(r['strategy'], r['strategy'])} | {r['declared']} | "
            f"{_pct(r['declared_precision'])} [{_pct(r['declared_precision_lower95'])}, "
            f"{_pct(r['declared_precision_upper95'])}] | {_pct(r['d_star_coverage'])} "
            f"[{_pct(r['d_star_coverage_lo'])}, {_pct(r['d_star_coverage_hi'])}] | {_pct(r['nees']['inside_95'])} "
            f"({r['nees']['median']:.2f}) | {_pct(r['success'])} | {r['timeouts']} | {r['mean_declared_time_s']:.1f} | "
            + ("-" if r["label"] == reference else f"{r['vs_ref_success']}, {r['vs_ref_success_p']:.2g}") + " | "
            + ("-" if r["label"] == reference else f"{r['vs_ref_wrong_declarations']}, {r['vs_ref_wrong_p']:.2g}")
            + " |")
    lines.append("")
    for r in table:
        lines.append(f"- `{r['label']}`, {LABELS.get(r['strategy'], r['strategy'])}: the certificate "
                     f"{WORDS[r['verdict']]}; d* covers the truth in {_pct(r['d_star_coverage'])} of the missions.")
    chosen = None
    if levels:
        lines += ["", f"Calibrated stopping level (Learn-then-Test, fixed sequence from the smallest level; "
                      f"accepted while the 95 % upper bound on the wrong-declaration share is <= alpha = {alpha:g}):",
                  "", "| stopping.level | strategy | declared | wrong | upper 95 % bound | accepted |",
                  "|---|---|---|---|---|---|"]
        going = True
        for (label, assignments), sc, lv in zip(calibration, calibration_scenarios, levels, strict=True):
            summary, rows = run_variant(sc, label, assignments, strategies, args.runs, args.seed, args.jobs, out,
                                        solver=args.solver)
            uppers = []
            for st in strategies:
                mine = [x for x in rows if x["strategy"] == st and x["status"] == "declared"]
                wrong = sum(str(x["success"]) != "True" for x in mine)
                upper = 1.0 - clopper_pearson_lower(len(mine) - wrong, len(mine)) if mine else math.nan
                uppers.append(upper)
                lines.append(f"| {lv:g} | {LABELS.get(st, st)} | {len(mine)} | {wrong} | {_pct(upper)} | "
                             f"{'yes' if going and upper <= alpha else 'no'} |")
            going = going and all(math.isfinite(u) and u <= alpha for u in uppers)
            if going:
                chosen = lv
        lines += ["", "- calibrated level: " + (f"`stopping.level = {chosen:g}`, fitted on seeds {args.seed}-"
                                                 f"{args.seed + args.runs - 1}: evaluate it on other seeds "
                                                 f"(`--set stopping.level={chosen:g}`)." if chosen is not None else
                                                 "none of the levels is accepted on these seeds.")]
    md = "\n".join(lines) + "\n"
    (out / "honesty.md").write_text(md)
    (out / "honesty.json").write_text(dumps_json({"config": args.config, "solver": args.solver, "runs": args.runs,
                                                  "seed": args.seed, "alpha": alpha, "rows": table,
                                                  "calibrated_level": chosen}))
    print(md)
    return 0


def _levels(text: str, alpha: float) -> list[float]:
    """``--calibrate``'s levels, ascending; each in (0, alpha]."""
    levels = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        try:
            lv = float(part)
        except ValueError:
            raise ConfigError("--calibrate", "must be comma-separated numbers", text) from None
        if not 0.0 < lv <= alpha:
            raise ConfigError("--calibrate", f"each level must be in (0, alpha = {alpha:g}]", part)
        levels.append(lv)
    return sorted(set(levels))


def _pct(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{100 * x:.1f} %"


if __name__ == "__main__":
    raise SystemExit(main())
