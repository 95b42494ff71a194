"""Compare two estimators on the same seeds and test the difference with a paired McNemar test.

Every mission of run ``i`` uses seed ``seed + i`` whatever the estimator, so the two Monte Carlos
see the same truth, initial estimate and noise (common random numbers): the missions pair up and
the exact McNemar test on the discordant pairs is the right test of "which estimator succeeds
more often". The defaults compare the paper's EKF with the Gaussian-sum filter (the recommended
estimator) on 50 seeds of Table I; ``--runs 2 --timeout 5`` is a seconds-long smoke run.

    .venv/bin/python examples/compare_estimators.py --runs 50 --jobs 2
"""

from __future__ import annotations

import argparse
from pathlib import Path

from momp_opt.config import load_scenario_with
from momp_opt.study import mcnemar_exact, run_monte_carlo

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "paper_sim.toml"))
    ap.add_argument("--estimators", default="ekf,gsf", help="two estimator kinds, e.g. ekf,gsf or ekf,ukf")
    ap.add_argument("--strategy", default="adaptive")
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=None, help="mission timeout [s] (default: the config's)")
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args(argv)
    first, second = args.estimators.split(",")

    overrides = [] if args.timeout is None else [f"scenario.timeout={args.timeout}"]
    scenario = load_scenario_with(args.config, overrides)
    results = {}
    for kind in (first, second):
        mc = run_monte_carlo(scenario.with_estimator(kind=kind), [args.strategy], runs=args.runs,
                             seed=args.seed, jobs=args.jobs, progress=False)
        results[kind] = {row["seed"]: row for row in mc.rows}  # one strategy: one row per seed
        m = mc.summary["strategies"][args.strategy]
        print(f"{kind:>6}: success {100 * m['success_rate']:5.1f} %  declared {100 * m['declared_rate']:5.1f} %  "
              f"mean time {m['mean_time_s']:6.1f} s  ({mc.wall_time:.1f} s wall)")

    seeds = sorted(results[first])
    tests = {}
    for column in ("success", "declared_success"):
        tests[column] = mcnemar_exact([bool(results[first][s][column]) for s in seeds],
                                      [bool(results[second][s][column]) for s in seeds])
        t = tests[column]
        print(f"McNemar on {column} ({len(seeds)} paired seeds): only {first} {t['only_first']}, "
              f"only {second} {t['only_second']}, p = {t['p_value']:.3g}")
    return tests


if __name__ == "__main__":
    main()
