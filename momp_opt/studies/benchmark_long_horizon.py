"""Benchmark of the long-horizon planner's re-plan: wall and CPU time per re-plan, warm, in closed loop.

Usage::

    momp study benchmark-long-horizon [--config configs/paper_sim.toml] [--horizons 5,10,20,40]
        [--block 1] [--seeds 0,1] [--timeout 60] [--set planner.long_horizon.FIELD=VALUE ...] [--json PATH]

For each horizon it flies adaptive-MOMP missions (the given seeds, cut at ``--timeout`` seconds) with
``solver = long-horizon`` and times every re-plan (:meth:`LongHorizonPlanner.replan`: the route
primitives, the NLP solve warm started from the shifted previous plan, the exact feasibility
check and repair, the phase and reachability updates) with ``time.perf_counter`` and
``time.process_time``. The first re-plan of the first mission, which builds the CasADi functions, is
reported apart (``build``) and left out of the statistics. The target of the issue is a median
warm re-plan of at most 50 ms at a 20 s horizon, so that the planner runs in real time at T = 0.1 s
(one re-plan per 1 s block). Numbers depend on the machine and its load (the JSON records the
platform and the load average).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

from momp_opt.config import ConfigError, load_scenario_with
from momp_opt.io import dumps_json
from momp_opt.mission import run_mission
from momp_opt.solvers.long_horizon import LongHorizonPlanner
from momp_opt.studies import HelpFormatter, check_output_file, write_output


class _Timed(LongHorizonPlanner):
    """The planner, its re-plans timed in wall and CPU time."""

    def replan(self, problem, t: float = 0.0) -> bool:  # noqa: D102 - LongHorizonPlanner.replan, timed
        w0, c0 = time.perf_counter(), time.process_time()
        ok = super().replan(problem, t)
        self.timings.append((time.perf_counter() - w0, time.process_time() - c0))
        return ok


def replan_times(config: str, horizon: float, block: float, seeds: list[int], timeout: float,
                 assignments: list[str]) -> dict:
    """Re-plan timings of one horizon over the seeds (module docstring)."""
    sc = load_scenario_with(config, [*assignments, f"planner.long_horizon.horizon={horizon}",
                                     f"planner.long_horizon.block={block}", f"scenario.timeout={timeout}"])
    walls, cpus, build = [], [], float("nan")
    for i, seed in enumerate(seeds):
        p = _Timed(sc)
        p.timings = []
        run_mission(sc, "adaptive", seed, planner=p, record=False)
        got = p.timings[1:] if i == 0 else p.timings
        if i == 0:
            build = p.timings[0][0]
        walls += [w for w, _ in got]
        cpus += [c for _, c in got]
    w, c = 1e3 * np.array(walls), 1e3 * np.array(cpus)
    return {"horizon_s": horizon, "block_s": block, "replans": int(w.size), "build_s": build,
            "wall_median_ms": float(np.median(w)), "wall_p95_ms": float(np.percentile(w, 95)),
            "cpu_median_ms": float(np.median(c)), "cpu_p95_ms": float(np.percentile(c, 95))}


def main(argv: list[str] | None = None) -> int:
    """``momp study benchmark-long-horizon`` (options: ``--help``)."""
    p = argparse.ArgumentParser(prog="momp study benchmark-long-horizon", description=__doc__,
                                formatter_class=HelpFormatter)
    p.add_argument("--config", default="configs/paper_sim.toml", help="scenario TOML (default: %(default)s)")
    p.add_argument("--horizons", default="5,10,20,40", help="horizons in seconds (default: %(default)s)")
    p.add_argument("--block", type=float, default=1.0, help="block length, s (default: %(default)s)")
    p.add_argument("--seeds", default="0,1", help="mission seeds (default: %(default)s)")
    p.add_argument("--timeout", type=float, default=60.0, help="mission length, s (default: %(default)s)")
    p.add_argument("--set", action="append", default=[], metavar="TABLE.FIELD=VALUE",
                   help="other scenario fields, e.g. planner.long_horizon.max_iter=20 (repeatable)")
    p.add_argument("--json", default=None, help="also write the numbers to this file")
    args = p.parse_args(argv)
    try:
        horizons = [float(h) for h in args.horizons.split(",") if h.strip()]
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
        for h in horizons:  # every setting is checked before any mission flies
            LongHorizonPlanner(load_scenario_with(args.config, [*args.set, f"planner.long_horizon.horizon={h}",
                                                                f"planner.long_horizon.block={args.block}"]))
        problem = None if args.json is None else check_output_file(args.json, "--json")
        if problem:  # before any mission flies, not when the numbers are written
            raise ValueError(problem)
    except (ConfigError, ValueError) as exc:
        print(f"momp study benchmark-long-horizon: error: {exc}", file=sys.stderr)
        return 2
    rows = [replan_times(args.config, h, args.block, seeds, args.timeout, args.set) for h in horizons]
    print("| horizon [s] | block [s] | re-plans | build [s] | wall median [ms] | wall p95 | CPU median [ms] | "
          "CPU p95 |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['horizon_s']:g} | {r['block_s']:g} | {r['replans']} | {r['build_s']:.2f} | "
              f"{r['wall_median_ms']:.1f} | {r['wall_p95_ms']:.1f} | {r['cpu_median_ms']:.1f} | "
              f"{r['cpu_p95_ms']:.1f} |")
    if args.json is not None:
        problem = write_output(args.json, dumps_json({"rows": rows, "platform": platform.platform(),
                                                      "python": sys.version.split()[0], "loadavg": os.getloadavg(),
                                                      "settings": args.set, "seeds": seeds,
                                                      "timeout_s": args.timeout}), "--json")
        if problem:
            print(f"momp study benchmark-long-horizon: error: {problem}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
