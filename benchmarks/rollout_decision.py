"""Wall time of one decision of the rollout planner (issue 25) on one core.

Flies the grid planner's mission (``--strategy``, seeds ``--seed`` .. ``--seed + --runs - 1``) and
keeps the planning problem (40) of every ``planner.rollout.epoch_steps``-th step, then times
:meth:`momp_opt.mission.rollout.RolloutPlanner.decide` on each — the K scenarios x C candidates
stacked rollouts with their on-board EKF (13)-(14), the coarse greedy grid of (40) and the
certificate (42) — and prints the median, 90th percentile and maximum decision time, wall and
the process's CPU time (what a free core would take, the number to read on a shared machine), with
the rollout settings and the machine's load (``os.getloadavg``). BLAS is held to one thread
(:func:`momp_opt.process.configure_process`).

Usage::

    .venv/bin/python benchmarks/rollout_decision.py [--config configs/paper_sim.toml] [--runs 2] [--seed 10000]
        [--strategy adaptive] [--set TABLE.FIELD=VALUE ...] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import time

from momp_opt.process import configure_process


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/paper_sim.toml")
    parser.add_argument("--runs", type=int, default=2, help="missions whose decisions are timed (default: 2)")
    parser.add_argument("--seed", type=int, default=10000, help="first seed (default: 10000, a calibration seed)")
    parser.add_argument("--strategy", default="adaptive")
    parser.add_argument("--set", action="append", default=[], metavar="TABLE.FIELD=VALUE")
    parser.add_argument("--profile", action="store_true", help="also print the functions with the most own time")
    args = parser.parse_args(argv)
    configure_process()
    import numpy as np

    from momp_opt.config import load_scenario_with
    from momp_opt.mission import run_mission
    from momp_opt.mission.rollout import RolloutPlanner

    sc = load_scenario_with(args.config, args.set)
    s = sc.planner.rollout
    problems = []
    for i in range(args.runs):
        run_mission(sc, args.strategy, args.seed + i, record=False,
                    on_step=lambda e: problems.append((e.problem, e.k)) if e.k % s.epoch_steps == 0 else None)
    planner = RolloutPlanner(sc)
    planner.decide(*problems[0])  # first call: imports, compiled kernels' first run
    profile = cProfile.Profile() if args.profile else None
    seconds, cpu = [], []
    for problem, k in problems:
        if profile is not None:
            profile.enable()
        t, c = time.perf_counter(), time.process_time()
        planner.decide(problem, k)
        seconds.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)  # this process's CPU time: what one free core would take
        if profile is not None:
            profile.disable()
    ms = 1e3 * np.asarray(seconds)
    cpu_ms = 1e3 * np.asarray(cpu)
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"{sc.name}, {args.strategy}, estimator {sc.estimator.kind}: {len(ms)} decisions of {args.runs} mission(s)")
    print(f"rollout: K = {s.scenarios}, candidates = {len(planner.candidates)} "
          f"({', '.join(c.name for c in planner.candidates)}), horizon {s.horizon:g} s, stride {s.stride} "
          f"(T_r = {planner.sc_r.T:g} s), coarse grid {s.coarse_grid[0]} x {s.coarse_grid[1]}")
    print(f"decision wall time: median {np.median(ms):.1f} ms, p90 {np.percentile(ms, 90):.1f} ms, "
          f"max {ms.max():.1f} ms (load average {load})")
    print(f"decision CPU time (one core, independent of the other processes): median {np.median(cpu_ms):.1f} ms, "
          f"p90 {np.percentile(cpu_ms, 90):.1f} ms, max {cpu_ms.max():.1f} ms")
    if profile is not None:
        stats = pstats.Stats(profile)
        stats.sort_stats("tottime").print_stats(15)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
