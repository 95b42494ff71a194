"""How much the arrival NLP's start decides: the best arrival from each greedy tour alone (issue 35, § (k)).

For each seed of ``--seeds`` it flies greedy adaptive MOMP with ``oracle-ekf`` (the reachability
study's ``--greedy-seeds`` paths, :func:`momp_opt.studies.reachability.greedy_paths`) and runs
:func:`momp_opt.studies.reachability.best_arrival` with that one path as the only start
(``starts = 0``), so each row is what one start of the NLP reaches. Prints, per seed, the best d*
(42) at the arrival and the median true distance of a consistent estimate ending there, then the
spread over the seeds.

Usage::

    .venv/bin/python benchmarks/reachability_per_start.py [--config configs/paper_experiment.toml]
        [--seeds 0-15] [--arrival 400] [--iterations 120] [--block 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from momp_opt.config import load_scenario
from momp_opt.models import SystemModel
from momp_opt.studies.reachability import best_arrival, greedy_paths


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/paper_experiment.toml")
    p.add_argument("--seeds", default="0-15", help="first-last greedy seeds (default: %(default)s)")
    p.add_argument("--arrival", type=float, default=400.0, help="arrival time, s (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=120, help="SQP iterations (default: %(default)s)")
    p.add_argument("--block", type=float, default=5.0, help="block length, s (default: %(default)s)")
    args = p.parse_args()
    first, _, last = args.seeds.partition("-")
    seeds = list(range(int(first), int(last or first) + 1))
    sc = load_scenario(args.config)
    model = SystemModel.from_scenario(sc)
    print("| greedy seed | best d* [m] | median distance [m] | seconds |")
    print("|---:|---:|---:|---:|")
    d_star, median = [], []
    for seed in seeds:
        started = time.perf_counter()
        row = best_arrival(sc, args.arrival, starts=0, iterations=args.iterations, block=args.block, model=model,
                           paths=greedy_paths(sc, [seed], model))
        d_star.append(row["d_star"])
        median.append(row["median_distance"])
        print(f"| {seed} | {row['d_star']:.1f} | {row['median_distance']:.1f} | {time.perf_counter() - started:.1f} |",
              flush=True)
    print(f"d* over {len(seeds)} starts: min {min(d_star):.1f}, median {np.median(d_star):.1f}, "
          f"max {max(d_star):.1f} m; median distance: min {min(median):.1f}, median {np.median(median):.1f}, "
          f"max {max(median):.1f} m")


if __name__ == "__main__":
    main()
