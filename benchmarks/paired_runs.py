"""Missions of several runs paired on the same (environment, strategy, seed), against the first run.

Each argument is ``LABEL=PATH``, PATH a ``runs.csv`` of ``momp mc`` or a results database of
``momp mc --db`` / ``momp sweep``; ``PATH::SOLVER`` keeps one solver's missions, and
``PATH::solver=rollout,estimator=ieks`` filters on those columns. A run with two missions for one
(environment, strategy, seed) is refused: filter it.
Missions that raised are left out; only keys every run has are compared. Per run it prints:
missions, success (II) (true final position within d) with its Wilson 95 % interval and the exact
McNemar test against the first run, success (V) (declared and within d) likewise, declarations and
the declared precision with its one-sided Clopper-Pearson 95 % lower bound, wrong declarations with
their McNemar test, the mean declared time (and paired on the keys both declared), timeouts, the
median and mean true final distance (and the paired median difference with the sign test), the
median final error, d* coverage over all missions and over the timeouts (Wilson), and the mean wall
time per mission.

Usage::

    .venv/bin/python benchmarks/paired_runs.py today=results/t3_today/runs.csv new=results/t3_new/runs.csv
"""

from __future__ import annotations

import csv
import math
import sqlite3
import sys
from pathlib import Path

import numpy as np
from scipy import stats

from momp_opt.study.metrics import clopper_pearson_lower, mcnemar_exact, wilson_interval

FILTERABLE = ("solver", "estimator", "strategy")
FIELDS = ("status", "declared", "success", "declared_success", "end_time", "final_distance", "final_error",
          "certified_radius", "wall_time")


def _flag(v: object) -> bool:
    return str(v).strip().lower() in ("1", "true")


def load(path: str) -> dict[tuple, dict]:
    """The missions of ``path`` (runs.csv, or a database with an optional ``::solver``).

    Keyed by (environment, strategy, seed).
    """
    want: dict[str, str] = {}
    if "::" in path:
        path, spec = path.split("::", 1)
        for part in spec.split(","):
            name, _, value = part.partition("=")
            if not value:  # a bare name is the solver
                name, value = "solver", name
            if name not in FILTERABLE:
                raise ValueError(f"{path}: can filter on {list(FILTERABLE)}, not {name!r}")
            want[name] = value
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    if p.suffix == ".csv":
        with p.open(newline="") as f:
            rows = list(csv.DictReader(f))
    else:
        con = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
        con.row_factory = sqlite3.Row
        sql = "SELECT environment, strategy, seed, solver, estimator, " + ", ".join(FIELDS) + " FROM missions"
        rows = [dict(r) for r in con.execute(sql)]
    rows = [r for r in rows if all(r.get(k) == v for k, v in want.items())]
    out: dict[tuple, dict] = {}
    for r in rows:
        if r["status"] == "error":
            continue
        env = r.get("environment")
        key = ("" if env in (None, "") else str(int(float(env))), r["strategy"], int(float(r["seed"])))
        if key in out:
            raise ValueError(f"{path}: two missions for environment {key[0] or '-'}, {key[1]}, seed {key[2]}; "
                             f"keep one solver and estimator with ::solver=...,estimator=...")
        out[key] = {"status": r["status"], "declared": _flag(r["declared"]), "success": _flag(r["success"]),
                    "declared_success": _flag(r["declared_success"]),
                    **{k: float(r[k]) if r[k] not in (None, "") else math.nan
                       for k in ("end_time", "final_distance", "final_error", "certified_radius", "wall_time")}}
    return out


def _pct(k: int, n: int) -> str:
    if n == 0:
        return "-"
    lo, hi = wilson_interval(k, n)
    return f"{100 * k / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


def summary(label: str, runs: list[dict], ref: list[dict] | None, ref_label: str = "") -> list[str]:
    """The lines of one run, paired row by row with ``ref`` (run ``ref_label``: the same keys in the same order)."""
    ref_name = ref_label
    n = len(runs)
    col = {k: np.array([r[k] for r in runs]) for k in runs[0]}
    dec, ok = col["declared"], col["declared_success"]
    wrong = dec & ~ok
    timeouts = col["status"] == "timeout"
    fd, ds = col["final_distance"].astype(float), col["certified_radius"].astype(float)
    cover = fd <= ds
    lines = [f"{label}: {n} missions"]
    line = f"  success (II) {_pct(int(col['success'].sum()), n)}"
    if ref is not None:
        t = mcnemar_exact(col["success"], [r["success"] for r in ref])
        line += f", vs {ref_name}: +{t['only_first']}/-{t['only_second']}, McNemar p = {t['p_value']:.2g}"
    lines.append(line)
    line = f"  success (V) {_pct(int(ok.sum()), n)}"
    if ref is not None:
        t = mcnemar_exact(ok, [r["declared_success"] for r in ref])
        line += f", vs {ref_name}: +{t['only_first']}/-{t['only_second']}, McNemar p = {t['p_value']:.2g}"
    lines.append(line)
    nd = int(dec.sum())
    prec = f"{100 * ok.sum() / nd:.1f} % (lower 95 % {100 * clopper_pearson_lower(int(ok.sum()), nd):.1f} %)" if nd \
        else "-"
    line = f"  declared {nd}, precision {prec}, wrong declarations {int(wrong.sum())}"
    if ref is not None:
        t = mcnemar_exact(wrong, [r["declared"] and not r["declared_success"] for r in ref])
        line += f" (vs {ref_name}: +{t['only_first']}/-{t['only_second']}, p = {t['p_value']:.2g})"
    lines.append(line)
    t_dec = col["end_time"][dec].astype(float)
    line = f"  mean declared time {t_dec.mean():.1f} s" if nd else "  mean declared time -"
    if ref is not None:
        both = dec & np.array([r["declared"] for r in ref])
        if both.sum() > 1:
            d = col["end_time"][both].astype(float) - np.array([r["end_time"] for r in ref])[both]
            line += (f"; paired on the {int(both.sum())} both declared: {d.mean():+.1f} s "
                     f"(SE {d.std(ddof=1) / math.sqrt(d.size):.1f})")
    lines.append(line + f"; timeouts {int(timeouts.sum())}")
    line = (f"  final distance: median {np.nanmedian(fd):.1f} m, mean {np.nanmean(fd):.1f} m; median final error "
            f"{np.nanmedian(col['final_error'].astype(float)):.1f} m")
    if ref is not None:
        d = fd - np.array([r["final_distance"] for r in ref])
        d = d[np.isfinite(d)]
        closer, farther = int((d < 0).sum()), int((d > 0).sum())
        p = stats.binomtest(closer, closer + farther, 0.5).pvalue if closer + farther else 1.0
        line += (f"; paired vs {ref_name}: median difference {np.median(d):+.1f} m, closer in {closer}, farther in "
                 f"{farther} (sign test p = {p:.2g})")
    lines.append(line)
    line = f"  d* covers the truth: {_pct(int(cover.sum()), n)}"
    if timeouts.any():
        line += (f"; at the timeouts {_pct(int(cover[timeouts].sum()), int(timeouts.sum()))}, median d* there "
                 f"{np.nanmedian(ds[timeouts]):.1f} m")
    lines.append(line)
    lines.append(f"  mean wall per mission {np.nanmean(col['wall_time'].astype(float)):.2f} s")
    return lines


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or any("=" not in a for a in argv):
        print("usage: paired_runs.py LABEL=PATH[::SOLVER] [LABEL=PATH ...] (PATH: runs.csv or results database)",
              file=sys.stderr)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    labelled = [a.split("=", 1) for a in argv]
    try:
        loaded = [(label, load(path)) for label, path in labelled]
    except (OSError, sqlite3.Error, KeyError, ValueError) as exc:
        print(f"paired_runs.py: {exc}", file=sys.stderr)
        return 2
    keys = sorted(set.intersection(*(set(m) for _, m in loaded)))
    if not keys:
        print("paired_runs.py: the runs have no (environment, strategy, seed) in common", file=sys.stderr)
        return 2
    ref = [loaded[0][1][k] for k in keys]
    dropped = {label: len(m) - len(keys) for label, m in loaded if len(m) != len(keys)}
    print(f"{len(keys)} paired missions" + (f" (left out, not in every run: {dropped})" if dropped else ""))
    for i, (label, m) in enumerate(loaded):
        print("\n".join(summary(label, [m[k] for k in keys], None if i == 0 else ref, loaded[0][0])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
