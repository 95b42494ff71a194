"""Sweep throughput per executor and worker count, on identical missions.

Usage (from the repository root)::

    .venv/bin/python studies/benchmark_executors.py [--config configs/paper_sim.toml] [--runs 20]
        [--strategies naive,momp,adaptive] [--jobs 1,2] [--executors local,dask] [--batch-size 25]
        [--repeat 1] [--out results/benchmark_executors]

Runs the same one-cell sweep (``runs`` seeds x strategies of the scenario, the paper's grid
planner) into a fresh results database for every executor x worker count, checks that every run
gives the identical summary, and prints wall time, missions/s and mission-steps/s, the number of
work units the engine made for that worker count (:func:`momp_opt.study.make_units`) and the
1-minute load average before the run (other processes on the machine slow it down). With
``--repeat R`` each executor x worker count runs R times and the fastest counts. The table goes
to ``OUT/table.md`` and ``OUT/table.csv``. Dask runs use a LocalCluster of ``jobs`` worker
processes (scheduler and workers on loopback). By default it is started once per worker count,
its start-up timed on its own (the ``startup_s`` column), and every repeat sweeps on that running
cluster (``--scheduler`` of ``momp sweep``): the wall time is the sweep's, as the local pool's is
(whose process start is inside it, a few tens of ms). ``--cold-dask`` starts a new cluster inside
every timed run instead, as ``momp sweep --executor dask`` without ``--scheduler`` does: with a
workload of a few seconds the cluster's start then dominates the ratio.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

from momp_opt.config import ConfigError, load_scenario
from momp_opt.studies import HelpFormatter, check_destination, runs_problem
from momp_opt.study import ResultStore, cell_summaries, make_units, run_sweep, single_cell_sweep

REPO = Path(__file__).resolve().parents[2]  # the checkout holding configs/ and results/


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--config", default=str(REPO / "configs" / "paper_sim.toml"))
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--strategies", default="naive,momp,adaptive")
    p.add_argument("--jobs", default="1,2")
    p.add_argument("--executors", default="local,dask")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--repeat", type=int, default=1, help="runs per executor x worker count; the fastest counts")
    p.add_argument("--cold-dask", action="store_true",
                   help="start the Dask cluster inside every timed run (default: once, timed on its own)")
    p.add_argument("--out", default=str(REPO / "results" / "benchmark_executors"))
    args = p.parse_args(argv)

    try:  # checked before any mission flies
        scenario = load_scenario(args.config)
        problem = runs_problem(args.runs, seed=0) or check_destination(args.out, "", force=True)
        if problem:
            raise ValueError(problem)
    except (ConfigError, ValueError) as exc:
        print(f"{p.prog}: error: {exc}", file=sys.stderr)
        return 2
    strategies = args.strategies.split(",")
    kw = {} if args.batch_size is None else {"batch_size": args.batch_size}
    spec = single_cell_sweep(scenario, strategies, range(args.runs), name="bench", **kw)
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    rows, reference = [], None
    for executor in args.executors.split(","):
        for jobs in (int(j) for j in args.jobs.split(",")):
            walls, loads, identical, errors = [], [], True, 0
            cluster, startup = None, math.nan
            if executor == "dask" and not args.cold_dask:
                t0 = time.perf_counter()
                cluster = _local_cluster(jobs)
                startup = time.perf_counter() - t0
            for rep in range(max(1, args.repeat)):
                db = out / f"{executor}-{jobs}-{rep}.sqlite"
                loads.append(os.getloadavg()[0])
                t0 = time.perf_counter()
                run_sweep(spec, store=db, jobs=jobs, executor=executor, progress=False,
                          scheduler=None if cluster is None else cluster.scheduler_address)
                walls.append(time.perf_counter() - t0)
                with ResultStore(db) as st:
                    (res,) = cell_summaries(st)
                    steps = sum(r["steps"] or 0 for r in res.rows)
                    errors += sum(r["status"] == "error" for r in res.rows)
                summary = json.dumps(res.summary, sort_keys=True, default=str)
                reference = reference or summary
                identical &= summary == reference
            if cluster is not None:
                cluster.close()
            wall = min(walls)
            row = {"executor": executor, "jobs": jobs, "missions": spec.n_missions, "mission_steps": steps,
                   "units": len(make_units(spec, spec.tasks(), workers=jobs)),
                   "startup_s": "" if math.isnan(startup) else round(startup, 2),
                   "wall_s": round(wall, 2), "missions_per_s": round(spec.n_missions / wall, 2),
                   "steps_per_s": round(steps / wall), "load_1min": round(loads[walls.index(wall)], 2),
                   "walls_s": " ".join(f"{w:.2f}" for w in walls), "errors": errors, "identical_summary": identical}
            rows.append(row)
            print(row, file=sys.stderr)
    with open(out / "table.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = ["| executor | workers | missions | units | cluster start [s] | wall [s] | missions/s | mission-steps/s "
             "| load before | identical summary |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['executor']} | {r['jobs']} | {r['missions']} | {r['units']} | {r['startup_s'] or '—'} | "
              f"{r['wall_s']:.1f} | "
              f"{r['missions_per_s']:.2f} | {r['steps_per_s']:,} | {r['load_1min']:.2f} | "
              f"{'yes' if r['identical_summary'] else 'NO'} |" for r in rows]
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0 if all(r["identical_summary"] and not r["errors"] for r in rows) else 1


def _local_cluster(jobs: int):
    """A running Dask LocalCluster of ``jobs`` single-threaded worker processes, set up as the sweep's own."""
    import logging
    import warnings

    from distributed import LocalCluster

    from momp_opt.process import BLAS_THREAD_ENV

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None,
                            env=BLAS_THREAD_ENV, silence_logs=logging.CRITICAL)


if __name__ == "__main__":
    raise SystemExit(main())
