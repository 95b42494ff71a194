"""Open a results database and analyse its missions with pyarrow and matplotlib.

A results database (``momp sweep``, ``momp mc --db``) holds one row per mission. This script reads
the rows with :class:`momp_opt.study.ResultStore`, puts them in a ``pyarrow.Table``, aggregates
success, declarations and mission time per (estimator, strategy) with ``pyarrow.compute`` and
saves a figure: the final distance to the waypoint against the mission time, one colour per
strategy. Without a database it first flies a small sweep into ``--db`` (Table I, EKF and UKF, all
three strategies); ``--runs 2 --timeout 5`` makes that a seconds-long smoke run.

    .venv/bin/python examples/analyse_results.py --db results/example.sqlite --png results/example.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.compute as pc  # noqa: E402

from momp_opt.study import ResultStore, run_sweep, sweep_from_dict  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def fly_small_sweep(db: Path, runs: int, timeout: float, jobs: int) -> None:
    spec = sweep_from_dict({"sweep": {
        "name": "example", "scenario": "configs/paper_sim.toml",
        "strategies": ["naive", "momp", "adaptive"], "estimators": ["ekf", "ukf"],
        "seeds": {"start": 0, "count": runs}, "vary": {"scenario.timeout": [timeout]},
    }}, base_dir=ROOT)
    outcome = run_sweep(spec, store=db, jobs=jobs, progress=False)
    print(f"flew {outcome.ran} missions into {db} ({outcome.skipped} already stored)")


def main(argv: list[str] | None = None) -> pa.Table:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", default="results/example.sqlite", help="a results database (flown first if absent)")
    ap.add_argument("--png", default="results/example.png")
    ap.add_argument("--runs", type=int, default=20, help="seeds per cell of the sweep flown when --db is absent")
    ap.add_argument("--timeout", type=float, default=200.0)
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args(argv)

    db = Path(args.db)
    if not db.exists():
        db.parent.mkdir(parents=True, exist_ok=True)
        fly_small_sweep(db, args.runs, args.timeout, args.jobs)
    with ResultStore(db) as store:
        rows = [r for r in store.missions() if not r.get("error")]
        radii = {c["raw_config"].get("mission", {}).get("d") for c in store.cells()}
    table = pa.Table.from_pylist(rows)
    table = table.append_column("success_f", pc.cast(table["success"], pa.float64()))
    table = table.append_column("declared_f", pc.cast(table["declared"], pa.float64()))

    per_group = (table.group_by(["estimator", "strategy"])
                 .aggregate([("success_f", "mean"), ("declared_f", "mean"), ("end_time", "mean"),
                             ("final_distance", "approximate_median"), ("key", "count")])
                 .sort_by([("estimator", "ascending"), ("strategy", "ascending")]))
    print(f"{'estimator':<10}{'strategy':<10}{'missions':>9}{'success':>9}{'declared':>9}"
          f"{'mean time':>11}{'median dist':>13}")
    for r in per_group.to_pylist():
        print(f"{r['estimator']:<10}{r['strategy']:<10}{r['key_count']:>9}{100 * r['success_f_mean']:>8.1f}%"
              f"{100 * r['declared_f_mean']:>8.1f}%{r['end_time_mean']:>10.1f}s"
              f"{r['final_distance_approximate_median']:>12.1f}m")

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for strategy in sorted(set(table["strategy"].to_pylist())):
        sel = table.filter(pc.equal(table["strategy"], strategy))
        ax.scatter(sel["end_time"].to_numpy(), np.maximum(sel["final_distance"].to_numpy(), 0.1),
                   s=14, alpha=0.7, label=strategy)
    for d in sorted(r for r in radii if r is not None):
        ax.axhline(d, color="k", lw=0.8, ls="--", label=f"d = {d:g} m")
    ax.set(xlabel="mission time [s]", ylabel="final distance to the waypoint [m]", yscale="log",
           title=f"{db.name}: {table.num_rows} missions")
    ax.legend(fontsize=8)
    fig.tight_layout()
    Path(args.png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.png)
    print(f"wrote {args.png}")
    return per_group


if __name__ == "__main__":
    main()
