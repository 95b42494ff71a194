"""Sweep throughput per executor and worker count, on identical missions.

Usage (from the repository root)::

    .venv/bin/python studies/benchmark_executors.py [--config configs/paper_sim.toml] [--runs 20]
        [--strategies naive,momp,adaptive] [--jobs 1,2] [--executors local,dask] [--batch-size 25]
        [--out results/benchmark_executors]

Runs the same one-cell sweep (``runs`` seeds x strategies of the scenario, the paper's grid
planner) into a fresh results database for every executor x worker count, checks that every run
gives the identical summary, and prints wall time, missions/s and mission-steps/s. The table goes
to ``OUT/table.md`` and ``OUT/table.csv``. Dask runs use a LocalCluster of ``jobs`` worker
processes (scheduler and workers on loopback); its start-up is included in the wall time.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import time
from pathlib import Path

from momp_opt.config import load_scenario
from momp_opt.studies import HelpFormatter
from momp_opt.study import ResultStore, cell_summaries, run_sweep, single_cell_sweep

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
    p.add_argument("--out", default=str(REPO / "results" / "benchmark_executors"))
    args = p.parse_args(argv)

    scenario = load_scenario(args.config)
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
            db = out / f"{executor}-{jobs}.sqlite"
            t0 = time.perf_counter()
            run_sweep(spec, store=db, jobs=jobs, executor=executor, progress=False)
            wall = time.perf_counter() - t0
            with ResultStore(db) as st:
                (res,) = cell_summaries(st)
                steps = sum(r["steps"] or 0 for r in res.rows)
                errors = sum(r["status"] == "error" for r in res.rows)
            summary = json.dumps(res.summary, sort_keys=True, default=str)
            reference = reference or summary
            row = {"executor": executor, "jobs": jobs, "missions": spec.n_missions, "mission_steps": steps,
                   "wall_s": round(wall, 2), "missions_per_s": round(spec.n_missions / wall, 2),
                   "steps_per_s": round(steps / wall), "errors": errors, "identical_summary": summary == reference}
            rows.append(row)
            print(row, file=sys.stderr)
    with open(out / "table.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = ["| executor | workers | missions | wall [s] | missions/s | mission-steps/s | identical summary |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['executor']} | {r['jobs']} | {r['missions']} | {r['wall_s']:.1f} | {r['missions_per_s']:.2f} | "
              f"{r['steps_per_s']:,} | {'yes' if r['identical_summary'] else 'NO'} |" for r in rows]
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0 if all(r["identical_summary"] and not r["errors"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
