"""Wall time of one lockstep batch of Table II missions in one process (the study engine's unit of work).

Flies naive, MOMP and adaptive MOMP on seeds ``--seed`` .. ``--seed + --runs - 1`` of the scenario as
one :func:`momp_opt.mission.lockstep.run_lockstep` batch (the grid planner) and prints the wall time,
the time per mission, the mission-steps, and a fingerprint of every mission's outcome (status, step
count, final distance), so that two versions of the code can be compared back to back: the same
fingerprint means every mission ended exactly as before.

With ``--profile`` it also prints where the time went (cProfile, the functions with the most own
time, as a share of the batch). With ``estimator.kind = "gsf"`` it also prints how many components
the missions keep alive over time (the mean over the missions still flying, and the mean over all
mission-steps), and how many padded component slots the batch held per mission meanwhile.

Usage::

    .venv/bin/python benchmarks/lockstep_batch.py [--config configs/paper_sim.toml] [--runs 34] [--seed 0]
        [--set TABLE.FIELD=VALUE ...] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import hashlib
import pstats
import time

from momp_opt.process import configure_process


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/paper_sim.toml")
    parser.add_argument("--runs", type=int, default=34, help="seeds per strategy (default: 34)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default: 0)")
    parser.add_argument("--set", action="append", default=[], metavar="TABLE.FIELD=VALUE")
    parser.add_argument("--profile", action="store_true", help="also print the functions with the most own time")
    args = parser.parse_args(argv)
    configure_process()
    from momp_opt.config import load_scenario_with
    from momp_opt.mission import lockstep

    sc = load_scenario_with(args.config, args.set)
    missions = [(s, args.seed + i) for i in range(args.runs) for s in ("naive", "momp", "adaptive")]
    live: list = []
    slots: list = []  # the padded slot count C of the batch after each step
    if sc.estimator.kind == "gsf":  # observe the component slots after every step (reads only)
        commit = lockstep._GSFBank.commit

        def observed(bank, keep):
            commit(bank, keep)
            live.append(bank.A.sum(axis=1))
            slots.append(bank.A.shape[1])

        lockstep._GSFBank.commit = observed
    profiler = cProfile.Profile() if args.profile else None
    started = time.perf_counter()
    if profiler is not None:
        profiler.enable()
    results = lockstep.run_lockstep(sc, missions)
    if profiler is not None:
        profiler.disable()
    wall = time.perf_counter() - started
    outcome = repr([(r.status, r.steps, r.final_distance) for r in results]).encode()
    print(f"{len(results)} missions ({sc.estimator.kind}): wall {wall:.2f} s, {wall / len(results):.3f} s per "
          f"mission, {sum(r.steps for r in results)} mission-steps, outcome {hashlib.sha1(outcome).hexdigest()[:12]}")
    if live:
        at = [k for k in (0, 50, 100, 200, 400, 600, 1000, 1500) if k < len(live)]
        print("live components (mean over the missions flying) at", ", ".join(
            f"{k * sc.T:g} s: {live[k].mean():.0f}" for k in at))
        held = sum(c * a.size for c, a in zip(slots, live, strict=True)) / sum(a.size for a in live)
        print(f"mean over all mission-steps: {sum(a.sum() for a in live) / sum(a.size for a in live):.1f} live "
              f"in {held:.1f} slots")
    if profiler is not None:
        stats = pstats.Stats(profiler)
        total = sum(row[2] for row in stats.stats.values())
        top = sorted(stats.stats.items(), key=lambda item: -item[1][2])[:12]
        for (file, line, name), row in top:
            print(f"  {100 * row[2] / total:5.1f} %  {name}  ({file.rsplit('/', 1)[-1]}:{line})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
