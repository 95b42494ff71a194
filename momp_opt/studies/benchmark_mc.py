"""Wall time of the Table II Monte Carlo: per-mission process pool against lockstep batches.

Usage (from the repository root)::

    .venv/bin/python studies/benchmark_mc.py [CONFIG] [--runs N] [--seed S]
        [--modes pool1,pool2,lock1,lock2] [--batch B] [--strategies naive,momp,adaptive]
        [--before-src DIR] [--out results/benchmark_mc]

It flies the missions of ``momp mc CONFIG --runs N --seed S`` (runs N x strategies, seed S + i for
run i) in each mode and times them with ``time.perf_counter`` (plus the CPU time of this process
and its workers):

* ``poolJ`` — one task per mission (:func:`momp_opt.mission.run_mission` with a fresh grid
  planner, as ``momp mc --jobs J`` does) on a pool of J worker processes;
* ``lockW`` — the missions split into batches of at most ``--batch`` missions (strategies and seeds
  interleaved), each batch flown by :func:`momp_opt.mission.run_lockstep` in one of W worker
  processes (W = 1 runs in this process).

Every mode must return the same results: the script checks that each mode's rows (all fields but
the wall time) equal the first mode's and says so. ``--before-src DIR`` also times ``pool2`` in a
subprocess that imports ``momp_opt`` from DIR (e.g. an export of an older commit, made with
``git archive``), for a before/after comparison on the same missions (``--before-jobs`` workers).

Output: a markdown table on stdout and ``benchmark.md`` / ``benchmark.csv`` in ``--out`` with, per
mode, wall time, CPU time, missions/s, mission-steps/s and the extrapolation to the full
1,500-mission Table II workload (steps per mission measured here, per strategy, times 500 runs,
divided by the mode's mission-steps/s). Timings on a shared machine are only indicative: the
script records the load average before and after each mode.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from momp_opt.config import STRATEGY_NAMES, ConfigError, Scenario, load_scenario
from momp_opt.mission import MissionResult, run_mission
from momp_opt.mission.lockstep import run_lockstep
from momp_opt.solvers.base import make_planner
from momp_opt.studies import HelpFormatter, check_destination, runs_problem

DEFAULT_CONFIG = "configs/paper_sim.toml"
TABLE2_RUNS = 500


def _one(args: tuple[Scenario, str, int]) -> MissionResult:
    sc, strategy, seed = args
    return run_mission(sc, strategy, seed, planner=make_planner("grid", sc), record=False)


def _batch(args: tuple[Scenario, list[tuple[str, int]]]) -> list[MissionResult]:
    sc, missions = args
    return run_lockstep(sc, missions)


def _cpu_children() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def make_batches(missions: list[tuple[str, int]], batch: int, workers: int) -> list[list[tuple[str, int]]]:
    """Split missions into ceil(len / batch) (at least ``workers``) batches, dealt round-robin.

    Dealing interleaves strategies and seeds, so every batch carries a similar mix of short
    (naive) and long (MOMP) missions and the workers finish together.
    """
    n_batches = max(workers, -(-len(missions) // batch))
    return [b for b in (missions[i::n_batches] for i in range(n_batches)) if b]


def run_mode(sc: Scenario, missions: list[tuple[str, int]], mode: str, batch: int) -> tuple[list[MissionResult], dict]:
    """Fly ``missions`` in ``mode`` (poolJ or lockW); returns the results (input order) and timings."""
    kind, n = mode[:4], int(mode[4:])
    load0 = os.getloadavg()[0]
    cpu0 = _cpu_children()
    t0 = time.perf_counter()
    if kind == "pool":
        with ProcessPoolExecutor(max_workers=n) as ex:
            results = list(ex.map(_one, [(sc, s, seed) for s, seed in missions], chunksize=1))
    elif kind == "lock":
        batches = make_batches(missions, batch, n)
        if n == 1:
            out = [_batch((sc, b)) for b in batches]
        else:
            with ProcessPoolExecutor(max_workers=n) as ex:
                out = list(ex.map(_batch, [(sc, b) for b in batches], chunksize=1))
        by_key = {(r.strategy, r.seed): r for part in out for r in part}
        results = [by_key[m] for m in missions]
    else:
        raise ValueError(f"mode: unknown {mode!r} (poolJ or lockW)")
    wall = time.perf_counter() - t0
    cpu = _cpu_children() - cpu0
    steps = sum(r.steps for r in results)
    return results, {"mode": mode, "wall_s": wall, "cpu_s": cpu, "missions": len(results), "steps": steps,
                     "missions_per_s": len(results) / wall, "steps_per_s": steps / wall,
                     "load_before": load0, "load_after": os.getloadavg()[0],
                     "batch": batch if kind == "lock" else None}


def run_before(src: str, config: str, runs: int, seed: int, strategies: list[str], jobs: int = 2) -> dict:
    """Time poolJ with the momp_opt found in ``src`` (a subprocess with PYTHONPATH=src)."""
    code = f"""
import json, sys, time, os
from concurrent.futures import ProcessPoolExecutor
from momp_opt.config import load_scenario
from momp_opt.mission import run_mission
from momp_opt.solvers.base import make_planner
def one(a):
    sc, s, seed = a
    r = run_mission(sc, s, seed, planner=make_planner("grid", sc), record=False)
    return r.steps
sc = load_scenario({config!r})
missions = [(s, {seed} + i) for i in range({runs}) for s in {strategies!r}]
t0 = time.perf_counter()
with ProcessPoolExecutor(max_workers={jobs}) as ex:
    steps = sum(ex.map(one, [(sc, s, q) for s, q in missions], chunksize=1))
wall = time.perf_counter() - t0
t = os.times()
print(json.dumps({{"wall_s": wall, "cpu_s": t.children_user + t.children_system + t.user + t.system,
                  "steps": steps, "missions": len(missions)}}))
"""
    env = dict(os.environ, PYTHONPATH=str(Path(src).resolve()))
    load0 = os.getloadavg()[0]
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    info = json.loads(out.stdout.strip().splitlines()[-1])
    info.update(mode=f"before-pool{jobs}", missions_per_s=info["missions"] / info["wall_s"],
                steps_per_s=info["steps"] / info["wall_s"], load_before=load0, load_after=os.getloadavg()[0],
                batch=None)
    return info


def _same(a: MissionResult, b: MissionResult) -> bool:
    for name in a.__dataclass_fields__:
        if name == "wall_time":
            continue
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if not (x.shape == y.shape and np.array_equal(x, y, equal_nan=True)):
                return False
        elif isinstance(x, float) and np.isnan(x) and isinstance(y, float) and np.isnan(y):
            continue
        elif x != y:
            return False
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=HelpFormatter)
    ap.add_argument("config", nargs="?", default=DEFAULT_CONFIG)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--strategies", default=",".join(STRATEGY_NAMES))
    ap.add_argument("--modes", default="pool1,pool2,lock1,lock2")
    ap.add_argument("--batch", type=int, default=75, help="lockstep missions per batch (at most)")
    ap.add_argument("--before-src", default=None, help="also time pool2 with the momp_opt in this directory")
    ap.add_argument("--before-jobs", type=int, default=2, help="worker processes of the --before-src pool")
    ap.add_argument("--out", default="results/benchmark_mc")
    args = ap.parse_args(argv)
    # one line each, before any mission flies; an existing --out is written over (benchmark.csv / .md)
    problem = runs_problem(args.runs, seed=args.seed)
    if args.batch < 1:
        ap.error(f"--batch: must be a positive integer, got {args.batch}")
    strategies = [s for s in args.strategies.split(",") if s]
    for s in strategies:
        if s not in STRATEGY_NAMES:
            ap.error(f"--strategies: unknown {s!r}")
    try:
        sc = load_scenario(args.config)
        problem = problem or check_destination(args.out, "", force=True)
        if problem:
            raise ValueError(problem)
    except (ConfigError, ValueError) as exc:
        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 2
    missions = [(s, args.seed + i) for i in range(args.runs) for s in strategies]
    rows, reference, checks = [], None, {}
    if args.before_src:
        rows.append(run_before(args.before_src, args.config, args.runs, args.seed, strategies, args.before_jobs))
        print(f"{rows[-1]['mode']}: {rows[-1]['wall_s']:.1f} s", flush=True)
    for mode in [m for m in args.modes.split(",") if m]:
        results, info = run_mode(sc, missions, mode, args.batch)
        if reference is None:
            reference = results
        else:
            checks[mode] = all(_same(a, b) for a, b in zip(results, reference, strict=True))
        rows.append(info)
        print(f"{mode}: {info['wall_s']:.1f} s wall, {info['cpu_s']:.1f} s CPU, {info['steps_per_s']:.0f} steps/s",
              flush=True)
    # Extrapolation to Table II: 500 runs x strategies, steps per mission as measured here.
    assert reference is not None
    per_strategy = {s: float(np.mean([r.steps for r in reference if r.strategy == s])) for s in strategies}
    full_steps = TABLE2_RUNS * sum(per_strategy.values())
    for r in rows:
        r["table2_extrapolated_s"] = full_steps / r["steps_per_s"]
        r["identical_to_first"] = checks.get(r["mode"], None)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    keys = ["mode", "batch", "missions", "steps", "wall_s", "cpu_s", "missions_per_s", "steps_per_s",
            "table2_extrapolated_s", "identical_to_first", "load_before", "load_after"]
    with open(out / "benchmark.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k) for k in keys})
    lines = [
        f"`{' '.join(['studies/benchmark_mc.py', *(argv if argv is not None else sys.argv[1:])])}` — "
        f"{len(missions)} missions ({args.runs} runs x {', '.join(strategies)}), mean steps per mission "
        + ", ".join(f"{s} {v:.0f}" for s, v in per_strategy.items())
        + f"; Table II extrapolation: {full_steps:,.0f} mission-steps.",
        "",
        "| mode | batch | wall [s] | CPU [s] | missions/s | mission-steps/s | Table II extrapolated [s] "
        "| identical results | load avg before/after |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        same = {True: "yes", False: "NO", None: "(reference)" if not r["mode"].startswith("before") else "—"}[
            r["identical_to_first"]]
        lines.append(
            f"| {r['mode']} | {r['batch'] or ''} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | {r['missions_per_s']:.3f} "
            f"| {r['steps_per_s']:.0f} | {r['table2_extrapolated_s']:.0f} | {same} "
            f"| {r['load_before']:.1f} / {r['load_after']:.1f} |"
        )
    text = "\n".join(lines) + "\n"
    (out / "benchmark.md").write_text(text)
    print(text)
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
