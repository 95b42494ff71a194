"""Why the particle filter over positions is over-confident: weight collapse and the NEES it leaves (issue 26).

Flies adaptive MOMP with the greedy grid on ``configs/paper_sim.toml`` for a few calibration seeds,
with ``rbpf`` at the particle counts given and with ``gsf`` for reference, and reports per filter:

- the effective-sample-size ratio ESS_after / ESS_before of the first update and the mean of
  log(ESS ratio) per update over the first 30 s (how fast the weights collapse);
- the mean position NEES of the UAV (2 dof) and of the unknown SOPs (2 m dof) at t = 5, 15, 30, 60 s
  of the missions still flying (a consistent filter averages 2 and 2 m).

Usage::

    .venv/bin/python benchmarks/rbpf_degeneracy.py [--seeds 10000:10010] [--particles 1000,10000]
        [--move liu-west|mh] [--no-gsf]
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from momp_opt.config import load_scenario
from momp_opt.estimation import rbpf as rbpf_module
from momp_opt.mission.loop import run_mission
from momp_opt.mission.record import sop_position_index

TIMES = (5.0, 15.0, 30.0, 60.0)


def _nees(err: np.ndarray, cov: np.ndarray) -> float:
    return float(err @ np.linalg.solve(cov, err))


def fly(sc, seeds: list[int]) -> dict:
    """NEES at TIMES and the weight-collapse statistics of ``sc``'s estimator over ``seeds``."""
    idx = sop_position_index(sc.n_sops).reshape(-1)
    steps = {round(t / sc.T): t for t in TIMES}
    nees_uav = {t: [] for t in TIMES}
    nees_sop = {t: [] for t in TIMES}
    first, early = [], []
    original = rbpf_module.rbpf_update

    def update(model, belief, z, anchor, R, settings, rng):
        out, nis = original(model, belief, z, anchor, R, settings, rng)
        if out.resamples == belief.resamples:  # the ratio is of the reweighting, before any resampling
            ratio = out.ess / belief.ess
        else:
            w = rbpf_module.reweight(model, belief, z, anchor, R)[4]
            ratio = (1.0 / np.sum(w * w)) / belief.ess
        (first if belief.updates == 0 else early).append((belief.updates, ratio))
        return out, nis

    rbpf_module.rbpf_update = update
    try:
        for seed in seeds:
            def observe(ev):
                t = steps.get(ev.k)
                if t is not None:
                    bel = ev.belief
                    nees_uav[t].append(_nees(ev.truth[:2] - bel.mean[:2], bel.cov[:2, :2]))
                    nees_sop[t].append(_nees(ev.truth[idx] - bel.mean[idx], bel.cov[np.ix_(idx, idx)]))
            run_mission(sc, "adaptive", seed, record=False, on_step=observe)
    finally:
        rbpf_module.rbpf_update = original
    early_log = [math.log(max(q, 1e-300)) for u, q in early if u * sc.T <= 30.0]
    return {
        "first": float(np.mean([q for _, q in first])) if first else math.nan,
        "early_log_ratio": float(np.mean(early_log)) if early_log else math.nan,
        "nees_uav": {t: (float(np.mean(v)), len(v)) for t, v in nees_uav.items()},
        "nees_sop": {t: (float(np.mean(v)), len(v)) for t, v in nees_sop.items()},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/paper_sim.toml")
    ap.add_argument("--seeds", default="10000:10010", help="first:stop (calibration seeds)")
    ap.add_argument("--particles", default="1000,10000")
    ap.add_argument("--move", default="liu-west", choices=("liu-west", "mh"), help="estimator.rbpf.move")
    ap.add_argument("--no-gsf", action="store_true", help="leave out the gsf reference row")
    args = ap.parse_args(argv)
    lo, hi = (int(x) for x in args.seeds.split(":"))
    seeds = list(range(lo, hi))
    base = load_scenario(args.config)
    filters = [] if args.no_gsf else [("gsf", base.with_estimator(kind="gsf"))]
    for n in (int(x) for x in args.particles.split(",")):
        label = f"rbpf-{n}" + ("" if args.move == "liu-west" else f"-{args.move}")
        filters.append((label, base.with_estimator(kind="rbpf", rbpf={"particles": n, "move": args.move})))
    print(f"{args.config}, adaptive MOMP, greedy grid, seeds {lo}-{hi - 1}; "
          f"NEES means over the missions still flying (expected 2 for the UAV, {2 * base.n_sops} for the SOPs)")
    head = " | ".join(f"UAV / SOPs at {t:.0f} s" for t in TIMES)
    print(f"| filter | first update ESS ratio | mean log ESS ratio per update, first 30 s | {head} | CPU [s] |")
    print("|---|---|---|" + "---|" * len(TIMES) + "---|")
    for label, sc in filters:
        started = time.process_time()
        out = fly(sc, seeds)
        cells = " | ".join(f"{out['nees_uav'][t][0]:.1f} / {out['nees_sop'][t][0]:.1f} (n={out['nees_uav'][t][1]})"
                           for t in TIMES)
        first = "-" if math.isnan(out["first"]) else f"{out['first']:.3f}"
        early = "-" if math.isnan(out["early_log_ratio"]) else f"{out['early_log_ratio']:.3f}"
        print(f"| {label} | {first} | {early} | {cells} | {time.process_time() - started:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
