"""The rollout planner's own columns in a results database, paired with the grid on the same seeds.

Reads a database written by ``momp mc --db`` with ``--solver grid`` and ``--solver rollout`` cells
(one strategy, one estimator; in a ``momp sweep`` database missions pair by environment and seed)
and prints per solver: declarations, declarations within d, success (II), timeouts, declared
precision with its one-sided 95 % Clopper-Pearson lower bound, mean declared and end time, the
median final distance and the undeclared missions' median d*; the grid once more on the rollout's
seeds; for the rollout the share of deviating and arrival decisions, the first decision's predicted
declaration time against the realised end time, the mean of (predicted - realised) over each
mission's decisions, the decision count and time, and the paired declared-time and end-time
differences against the grid.

Usage::

    .venv/bin/python benchmarks/rollout_summary.py results/rollout.sqlite
"""

from __future__ import annotations

import math
import sqlite3
import sys

import numpy as np
from scipy import stats

COLUMNS = ("solver, seed, status, declared, declared_success, end_time, final_distance, rollout_deviation_share, "
           "rollout_arrival_share, rollout_predicted_time, rollout_prediction_error, replans, replan_median_ms, "
           "wall_time, success, certified_radius, environment, rollout_tour_share")


def _mean(x: np.ndarray) -> float:
    """The mean of the finite entries (NaN, and no warning, where there are none)."""
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or argv[0].startswith("-"):
        print("usage: rollout_summary.py DB", file=sys.stderr)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    try:
        con = sqlite3.connect(f"file:{argv[0]}?mode=ro", uri=True)
        con.execute("SELECT 1 FROM missions LIMIT 1")
    except sqlite3.Error as exc:
        print(f"rollout_summary.py: {argv[0]}: not a readable results database ({exc})", file=sys.stderr)
        return 2
    by: dict[str, dict[int, tuple]] = {}
    for r in con.execute(f"SELECT {COLUMNS} FROM missions WHERE status != 'error'"):
        by.setdefault(r[0], {})[(r[16] if r[16] is not None else -1, r[1])] = r  # (environment, seed)
    ref = by.get("grid", {})
    if "rollout" in by and ref:
        by["grid (same seeds)"] = {s: r for s, r in ref.items() if s in by["rollout"]}
    for solver, m in by.items():
        seeds = sorted(m)
        dec = [m[s] for s in seeds if m[s][3]]
        n_ok = sum(r[4] for r in dec)
        lower = stats.beta.ppf(0.05, n_ok, len(dec) - n_ok + 1) if n_ok else 0.0  # one-sided Clopper-Pearson
        envs = sorted({s[0] for s in seeds})
        where = (f"seeds {seeds[0][1]}-{seeds[-1][1]}" if len(envs) == 1
                 else f"{len(envs)} environments x seeds {min(s[1] for s in seeds)}-{max(s[1] for s in seeds)}")
        undeclared = [m[s][15] for s in seeds if not m[s][3]]
        print(f"{solver}: {len(seeds)} missions ({where}), declared {len(dec)}, declared within d "
              f"{n_ok}, success (II) {sum(bool(m[s][14]) for s in seeds)}, timeouts "
              f"{sum(m[s][2] == 'timeout' for s in seeds)}, precision {n_ok / max(len(dec), 1):.3f} (lower 95 % "
              f"{lower:.3f}), mean declared time {np.mean([r[5] for r in dec]) if dec else math.nan:.1f} s, mean end "
              f"time {np.mean([m[s][5] for s in seeds]):.1f} s")
        print(f"   median final distance {np.median([m[s][6] for s in seeds]):.1f} m (of the undeclared: "
              f"{np.median([m[s][6] for s in seeds if not m[s][3]]) if undeclared else math.nan:.1f} m); median d* "
              f"of the undeclared {np.nanmedian(undeclared) if undeclared else math.nan:.1f} m")
        wrong = [round(r[6], 1) for r in dec if not r[4]]
        print(f"   wrong declarations at final distance [m]: {wrong if len(wrong) <= 30 else sorted(wrong)[:30]}")
        if solver != "rollout":
            continue
        col = {name: np.array([m[s][i] for s in seeds], dtype=float)
               for i, name in enumerate(COLUMNS.split(", ")) if i >= 5}
        pred, end = col["rollout_predicted_time"], col["end_time"]
        ok = np.isfinite(pred)
        print(f"   deviating decisions: mean share {_mean(col['rollout_deviation_share']):.3f}; arrival share "
              f"{_mean(col['rollout_arrival_share']):.3f} (missions with any: "
              f"{int(np.sum(col['rollout_arrival_share'] > 0))}); terminal arrival's touring share "
              f"{_mean(col['rollout_tour_share']):.3f}")
        varies = ok.sum() > 1 and np.std(pred[ok]) > 0 and np.std(end[ok]) > 0
        r = np.corrcoef(pred[ok], end[ok])[0, 1] if varies else math.nan
        print(f"   first decision's predicted declaration time: mean {_mean(pred[ok]):.1f} s vs realised end "
              f"{_mean(end[ok]):.1f} s (correlation {r:.2f}); mean over missions "
              f"of mean (predicted - realised) over the decisions {_mean(col['rollout_prediction_error']):.1f} s")
        med = col["replan_median_ms"][np.isfinite(col["replan_median_ms"])]
        print(f"   decisions with rollouts per mission {np.mean(col['replans']):.1f}; median of the missions' median "
              f"decision time {np.median(med) if med.size else math.nan:.0f} ms; mean wall per mission "
              f"{np.mean(col['wall_time']):.1f} s")
        both = [s for s in seeds if s in ref and m[s][3] and ref[s][3]]
        if len(both) > 1:
            d = np.array([m[s][5] - ref[s][5] for s in both])
            print(f"   paired declared time vs grid, {len(both)} seeds both declared: mean {d.mean():+.1f} s (SE "
                  f"{d.std(ddof=1) / math.sqrt(d.size):.1f}); {int((d < -20).sum())} > 20 s faster, "
                  f"{int((d > 20).sum())} > 20 s slower")
        common = [s for s in seeds if s in ref]
        if len(common) > 1:
            e = np.array([m[s][5] - ref[s][5] for s in common])
            print(f"   paired end time vs grid (a timeout ends at the timeout), {len(common)} seeds: mean "
                  f"{e.mean():+.1f} s (SE {e.std(ddof=1) / math.sqrt(e.size):.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
