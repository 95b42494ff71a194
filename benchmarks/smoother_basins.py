"""Wrong basins of the re-linearising smoother: is a declared solution the batch objective's minimum? (issue 33)

Flies adaptive MOMP with ``ieks`` (greedy grid, ``configs/paper_sim.toml``) on the seeds given and,
at the last step of each mission, compares the batch MAP objective of the estimator's re-linearised
trajectory with two other Gauss-Newton runs over the same history:

- from the *true* trajectory (a diagnostic: where the minimum nearest the truth is);
- from the estimator's trajectory with every unknown SOP at its prior mean (the second start a real UAV can run).

A declared solution whose objective is above the one reached from the truth sits in a local
minimum (a wrong basin); the restart finds the lower one when its objective matches.

Usage::

    .venv/bin/python benchmarks/smoother_basins.py [--seeds 45,104,473,108,0,1,2]
        [--restart none|declaration|every-call]
"""

from __future__ import annotations

import argparse

import numpy as np

import momp_opt.mission.loop as loop
from momp_opt.config import SmootherSettings, load_scenario
from momp_opt.estimation import make_estimator
from momp_opt.estimation.smoother import MissionHistory, prior_sop_start, relinearise, trajectory_cost


def _copy(hist: MissionHistory) -> MissionHistory:
    out = MissionHistory(1, 1, 1, 1)
    for name in vars(hist):
        setattr(out, name, getattr(hist, name).copy())
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/paper_sim.toml")
    p.add_argument("--seeds", default="45,104,473,108,0,1,2")
    p.add_argument("--restart", default="none", help="the estimator's own estimator.smoother.restart")
    args = p.parse_args(argv)
    sc = load_scenario(args.config).with_estimator(kind="ieks", smoother={"restart": args.restart})
    made = []

    def capture(*a, **k):
        made.append(make_estimator(*a, **k))
        return made[-1]

    loop.make_estimator = capture  # keep the estimator to read its history after the mission
    settings = SmootherSettings(max_iterations=30, restart="none")
    print("seed | status | final distance [m] | objective: estimator | from the truth | prior's SOPs | "
          "worst SOP error: estimator -> from the truth [m]")
    for seed in (int(s) for s in args.seeds.split(",")):
        truths: list[np.ndarray] = []
        res = loop.run_mission(sc, "adaptive", seed, record=False,
                               on_step=lambda ev, t=truths: t.append(ev.truth.copy()))
        est = made[-1]
        k, arr, hist = est.k, est.arrays, est.history
        X = hist.lin[0, : k + 1].copy()
        Xt = np.vstack([np.array(truths), X[-1:]])[: k + 1]  # x(0..k-1) from the loop, the last step at the estimate
        J = trajectory_cost(arr, hist, 0, k, X)
        out = {}
        for name, start in (("truth", Xt), ("prior", prior_sop_start(arr, hist, 0, X))):
            h = _copy(hist)
            o = relinearise(arr, h, 0, k, settings, X[-1], np.eye(X.shape[1]), lin=start)
            out[name] = (o.costs[-1] if o.costs else float("nan"), h.lin[0, k])
        err = [np.linalg.norm(v[6 + 4 * j : 8 + 4 * j] - Xt[-2, 6 + 4 * j : 8 + 4 * j])
               for v in (X[-1], out["truth"][1]) for j in range(sc.n_sops)]
        m = sc.n_sops
        print(f"{seed} | {res.status} | {res.final_distance:.1f} | {J:.1f} | {out['truth'][0]:.1f} | "
              f"{out['prior'][0]:.1f} | {max(err[:m]):.1f} -> {max(err[m:]):.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
