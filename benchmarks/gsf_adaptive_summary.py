"""Table of docs/results/gsf_adaptive.md: Monte Carlo runs.csv files paired on seeds, against a reference.

Usage::

    .venv/bin/python benchmarks/gsf_adaptive_summary.py REF_LABEL=DIR [LABEL=DIR ...]

Each DIR is a ``momp mc`` results directory (its ``runs.csv``, one strategy). Per label: success as
Table II counts it (within d at the end) with its Wilson 95 % interval, declared missions, declared
precision (declared and within d, over declared) with its one-sided Clopper-Pearson 95 % lower
bound, d* coverage (final distance within the final certified radius), timeouts, mean declared
time, the mean over missions of each mission's mean live components and the largest count any
mission reached, the summed per-mission wall time, and exact McNemar tests against the first label
on success and on wrong declarations (declared and outside d), on the seeds both have.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

from momp_opt.study import certified_radius_coverage, clopper_pearson_lower, wilson_interval
from momp_opt.study.metrics import mcnemar_exact


def _rows(directory: str) -> dict[int, dict[str, str]]:
    with open(Path(directory) / "runs.csv", newline="") as f:
        return {int(r["seed"]): r for r in csv.DictReader(f)}


def _flag(row: dict[str, str], key: str) -> bool:
    return row[key] in ("True", "true", "1")


def summary(rows: dict[int, dict[str, str]]) -> dict[str, float]:
    """The table's columns of one label's missions."""
    r = list(rows.values())
    n = len(r)
    success = sum(_flag(x, "success") for x in r)
    declared = [x for x in r if _flag(x, "declared")]
    good = sum(_flag(x, "success") for x in declared)
    cov = certified_radius_coverage(r)
    comp_mean = np.array([float(x["components_mean"]) for x in r])
    comp_max = np.array([float(x["components_max"]) for x in r])
    return {
        "n": n, "success": success / n, "ci": wilson_interval(success, n), "declared": len(declared),
        "precision": good / len(declared) if declared else float("nan"),
        "precision_lower": clopper_pearson_lower(good, len(declared)), "coverage": cov["rate"],
        "timeouts": sum(x["status"] == "timeout" for x in r),
        "declared_time": float(np.mean([float(x["end_time"]) for x in declared])) if declared else float("nan"),
        "components_mean": float(np.nanmean(comp_mean)), "components_max": float(np.nanmax(comp_max)),
        "wall": float(sum(float(x["wall_time"]) for x in r)),
    }


def main(argv: list[str]) -> int:
    if not argv or any("=" not in a for a in argv):
        print("usage: gsf_adaptive_summary.py REF_LABEL=DIR [LABEL=DIR ...]", file=sys.stderr)
        return 2
    runs = {a.split("=", 1)[0]: _rows(a.split("=", 1)[1]) for a in argv}
    ref_label = next(iter(runs))
    ref = runs[ref_label]
    print("| variant | missions | success (II) [95 % CI] | declared | precision (CP lower 95 %) | d* covers | "
          "timeouts | mean declared time [s] | live components: mean / max | wall, summed [s] | "
          f"vs {ref_label}: success +won/−lost, p | vs {ref_label}: wrong declarations +/−, p |")
    print("|" + "---|" * 12)
    for label, rows in runs.items():
        s = summary(rows)
        seeds = sorted(set(rows) & set(ref))
        if label == ref_label:
            paired = wrong = "—"
        else:
            m = mcnemar_exact([_flag(rows[k], "success") for k in seeds], [_flag(ref[k], "success") for k in seeds])
            paired = f"+{m['only_first']}/−{m['only_second']}, {m['p_value']:.2g}"

            def wrong_of(x):
                return _flag(x, "declared") and not _flag(x, "success")

            w = mcnemar_exact([wrong_of(rows[k]) for k in seeds], [wrong_of(ref[k]) for k in seeds])
            wrong = f"+{w['only_first']}/−{w['only_second']}, {w['p_value']:.2g}"
        print(f"| {label} | {s['n']} | {100 * s['success']:.1f} % [{100 * s['ci'][0]:.1f}, {100 * s['ci'][1]:.1f}] | "
              f"{s['declared']} | {100 * s['precision']:.1f} % ({100 * s['precision_lower']:.1f} %) | "
              f"{100 * s['coverage']:.1f} % | {s['timeouts']} | {s['declared_time']:.1f} | "
              f"{s['components_mean']:.1f} / {s['components_max']:.0f} | {s['wall']:.0f} | {paired} | {wrong} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
