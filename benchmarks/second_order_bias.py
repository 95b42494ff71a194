"""Why the Gaussian second-order update moves no declared precision (docs/estimators.md §7).

Two diagnostics on ``configs/paper_sim.toml``, adaptive MOMP, greedy grid:

``bias``: along the flights of a Gaussian-sum mc run's wrong declarations and of as many of its
correct ones, every ``--every`` steps, the per-component range nonlinearity eta of (14) (the bias
v_perp / (2 rho) that the second-order update removes, over the pseudorange noise;
:func:`momp_opt.estimation.gsf.range_nonlinearity_stacked`) weight-averaged over the components
(each component's worst pseudorange), the mixture's moment-matched position error and the number
of live components. Reads the seeds from ``--runs-csv`` (an ``momp mc --estimator gsf`` output).

``variants``: ``ekf2`` with one half of its second-order update switched off, in lockstep on seeds
``0 .. --missions - 1``: ``bias-only`` (the innovation less diag(V)/2, S without (V o V)/2) and
``cov-only`` (S with (V o V)/2, no bias). It replaces
:func:`momp_opt.estimation.second_order.second_order_terms_stacked`, the one function
:func:`~momp_opt.estimation.second_order.ekf2_update_stacked` calls for them.

Usage::

    .venv/bin/python benchmarks/second_order_bias.py bias --runs-csv results/ekf2/gsf/runs.csv \
        --out results/ekf2/why.json
    .venv/bin/python benchmarks/second_order_bias.py variants --variant bias-only --missions 500
"""

from __future__ import annotations

import argparse
import csv
import json
import time

import numpy as np
from scipy.stats import beta

import momp_opt.estimation.second_order as second_order
from momp_opt import load_scenario
from momp_opt.estimation.gsf import range_nonlinearity_stacked
from momp_opt.estimation.mixture import moment_match
from momp_opt.mission import run_lockstep, run_mission
from momp_opt.models import SystemModel

CONFIG = "configs/paper_sim.toml"


def bias_along_flights(runs_csv: str, every: int, out: str | None) -> None:
    """Print eta, error and components over time for the wrong declarations and as many correct ones."""
    sc = load_scenario(CONFIG).with_estimator(kind="gsf")
    model = SystemModel.from_scenario(sc)
    R_diag = np.asarray(sc.measurement_variances, dtype=float)
    rows = {int(r["seed"]): r for r in csv.DictReader(open(runs_csv))}
    wrong = [s for s, r in rows.items() if r["declared"] == "True" and r["success"] != "True"]
    right = [s for s, r in rows.items() if r["declared"] == "True" and r["success"] == "True"][: len(wrong)]
    flights = []
    for label, seeds in (("wrong", wrong), ("right", right)):
        for seed in seeds:
            events = []
            run_mission(sc, "adaptive", seed, record=False,
                        on_step=lambda ev, keep=events.append: keep(ev) if ev.k % every == 0 else None)
            series = []
            for ev in events:
                b = ev.belief
                anchor = np.repeat(np.asarray(ev.next_anchor, dtype=float)[None], b.n_components, axis=0)
                eta = range_nonlinearity_stacked(model, R_diag, b.means, b.covs, anchor)  # (C, m+1)
                mean, _ = moment_match(b.weights[None], b.means[None], b.covs[None])
                series.append((ev.t, b.n_components, float((b.weights * eta.max(axis=1)).sum()),
                               float(np.linalg.norm(mean[0, :2] - ev.truth[:2]))))
            flights.append({"label": label, "seed": seed, "final_nees": float(rows[seed]["final_nees"]),
                            "final_distance": float(rows[seed]["final_distance"]), "series": series})
    for label in ("wrong", "right"):
        group = [f for f in flights if f["label"] == label]
        print(f"{label} declarations: {len(group)}")
        for t in sorted({s[0] for f in group for s in f["series"]}):
            at = [s for f in group for s in f["series"] if s[0] == t]
            if len(at) < len(group):  # only times every flight of the group reached
                break
            print(f"  t = {t:6.1f} s: eta median {np.median([s[2] for s in at]):.3f}, position error median "
                  f"{np.median([s[3] for s in at]):.1f} m, components median {np.median([s[1] for s in at]):.0f}")
        last = [f["series"][-1] for f in group]
        print(f"  last logged step: eta median {np.median([s[2] for s in last]):.4f}, components median "
              f"{np.median([s[1] for s in last]):.0f}")
    if out:
        with open(out, "w") as fh:
            json.dump(flights, fh)


def ekf2_variant(variant: str, missions: int) -> None:
    """Fly ``ekf2`` with half its second-order terms off; print one table row."""
    full = second_order.second_order_terms_stacked

    def terms(model, mean, cov, anchor_state):
        bias, delta = full(model, mean, cov, anchor_state)
        return (bias, np.zeros_like(delta)) if variant == "bias-only" else (np.zeros_like(bias), delta)

    second_order.second_order_terms_stacked = terms
    sc = load_scenario(CONFIG).with_estimator(kind="ekf2")
    started = time.perf_counter()
    res = []
    for s in range(0, missions, 100):
        res += run_lockstep(sc, [("adaptive", k) for k in range(s, min(missions, s + 100))])
    declared = [r for r in res if r.status == "declared"]
    ok = sum(r.success for r in declared)
    lower = beta.ppf(0.05, ok, len(declared) - ok + 1)
    covers = np.mean([r.final_distance <= r.certified_radius for r in res if r.status != "diverged"])
    print(f"ekf2 {variant}: success {np.mean([r.success for r in res]):.1%}, declared {len(declared)}, precision "
          f"{ok / len(declared):.1%} ({lower:.1%}), d* covers {covers:.1%}, timeouts "
          f"{sum(r.status == 'timeout' for r in res)}, mean declared time "
          f"{np.mean([r.end_time for r in declared]):.1f} s, wall {time.perf_counter() - started:.0f} s (1 process)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    b = sub.add_parser("bias")
    b.add_argument("--runs-csv", required=True)
    b.add_argument("--every", type=int, default=50, help="steps between samples (default 50 = 5 s)")
    b.add_argument("--out", default=None, help="write the flights as JSON here")
    v = sub.add_parser("variants")
    v.add_argument("--variant", choices=("bias-only", "cov-only"), required=True)
    v.add_argument("--missions", type=int, default=500)
    args = p.parse_args()
    if args.what == "bias":
        bias_along_flights(args.runs_csv, args.every, args.out)
    else:
        ekf2_variant(args.variant, args.missions)


if __name__ == "__main__":
    main()
