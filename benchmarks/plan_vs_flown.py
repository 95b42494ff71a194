"""Each search's plan against the path flown after it, in one planned-arrival mission (issue 35, § (m)).

Flies one adaptive mission of the ``planned-arrival`` planner and, for every search, rolls the
per-step covariance recursion (13)-(14) (:func:`~momp_opt.solvers.planned_arrival.exact_rollout`)
from that search's belief Sigma(k|k) to the timeout, four ways, and prints the radius
sqrt(eta_alpha lambda_max(Sigma_r)) each reaches there:

- ``plan``: the stored plan from the belief's mean, what the search predicts (``reach_radius``);
- ``plan, true SOPs``: the same inputs, with every unknown SOP's position moved to the truth
  shifted by the UAV's position error, x_s + (r_hat - r): the geometry the UAV really sees along
  the planned path. A plan chosen for an error in the estimated geometry (the optimiser's curse)
  shows up here as a larger radius;
- ``flown``, ``flown, true SOPs``: the inputs the UAV applied from that step to the end (the
  tracking law's corrections and every later search included), block-averaged as the plan is.

Also the mean ||U_plan - U_flown|| over the blocks, m/s^2, and the mission's end: its d* (42), the
true final distance, the final error and the final estimate's distance to the waypoint.

With ``--seeds A-B`` it flies every mission of those seeds and prints one row each for its last
search: the plan, the plan on the true SOPs, the flown inputs on the true SOPs, the radius of the
belief the mission ends with (``estimator.smoother.at_end`` applied where the estimator has it),
its d*, the final estimate's distance to the waypoint and the true final distance. With
``oracle-ekf`` (the default; linearised at the truth, a diagnostic) the belief at the end is that
of the true path, so the row splits the prediction's loss into the geometry the plan saw, what the
flight changed, and the estimate's offset from the waypoint at the end.

Usage::

    .venv/bin/python benchmarks/plan_vs_flown.py --seed 1 [--estimator oracle-ekf]
        [--config configs/paper_experiment.toml] [--set planner.planned_arrival.replan=25 ...]
    .venv/bin/python benchmarks/plan_vs_flown.py --seeds 0-19
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np

from momp_opt import criteria
from momp_opt.config import load_scenario_with
from momp_opt.mission import run_mission
from momp_opt.mission.tours import applied_accelerations
from momp_opt.models import POS, SystemModel, sop_slice
from momp_opt.solvers.base import make_planner
from momp_opt.solvers.planned_arrival import block_average, exact_rollout


def true_geometry(mean: np.ndarray, truth: np.ndarray, n_sops: int) -> np.ndarray:
    """The belief's mean with each unknown SOP's position at the truth shifted by the UAV's error."""
    out = mean.copy()
    error = mean[POS] - truth[POS]
    for j in range(n_sops):
        s = sop_slice(j).start
        out[s:s + 2] = truth[s:s + 2] + error
    return out


def trace(sc, seed: int) -> tuple[list[dict], object]:
    """Fly one mission; per search the belief, the plan, the planner and the truth at that step."""
    model = SystemModel.from_scenario(sc)
    planner = make_planner("planned-arrival", sc, model=model)
    searches: list[dict] = []
    search = planner.search

    def recorded_search(problem, k):
        found = search(problem, k)
        if found is not None and found.feasible:
            searches.append({"k": k, "problem": problem, "plan": found.inputs[found.best],
                             "planner": planner.long_horizon(planner.blocks_left(k))})
        return found

    planner.search = recorded_search

    def observe(ev) -> None:
        if searches and searches[-1]["k"] == ev.k and "truth" not in searches[-1]:
            searches[-1]["truth"] = np.array(ev.truth, dtype=float)

    return searches, run_mission(sc, "adaptive", seed, planner=planner, on_step=observe, model=model)


def radii(sc, searches: list[dict], res) -> list[dict]:
    """Per search: the radius now, of the plan, of the plan on the true SOPs, of the flown inputs (both ways)."""
    eta = criteria.eta_alpha(sc.alpha)
    applied = applied_accelerations(res.record)  # past its end block_average pads with no acceleration

    def radius(lh, problem, U: np.ndarray) -> float:
        _, Sig = exact_rollout(lh, problem, U[None])
        return math.sqrt(eta * criteria.lambda_max(Sig[0, -1]))

    rows = []
    for s in searches:
        lh, problem, U, k = s["planner"], s["problem"], s["plan"], s["k"]
        flown = block_average(applied[k:k + lh.M * lh.K], lh.K, lh.M)
        shifted = dataclasses.replace(problem, mean=true_geometry(problem.mean, s["truth"], sc.n_sops))
        rows.append({"t": k * sc.T, "now": math.sqrt(eta * criteria.lambda_max(problem.cov[POS, POS])),
                     "plan": radius(lh, problem, U), "plan_true": radius(lh, shifted, U),
                     "flown": radius(lh, problem, flown), "flown_true": radius(lh, shifted, flown),
                     "du": float(np.linalg.norm(U - flown, axis=1).mean())})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/paper_experiment.toml")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--seeds", default=None, help="A-B: one row per mission, its last search (instead of --seed)")
    p.add_argument("--estimator", default="oracle-ekf")
    p.add_argument("--set", action="append", default=[], metavar="TABLE.FIELD=VALUE")
    args = p.parse_args()
    sc = load_scenario_with(args.config, [f'estimator.kind="{args.estimator}"', *args.set])
    eta = criteria.eta_alpha(sc.alpha)
    waypoint = np.asarray(sc.waypoint)
    if args.seeds is not None:
        lo, hi = (int(v) for v in args.seeds.split("-"))
        print(f"{sc.name}, {args.estimator}, the last search of each mission: radius sqrt(eta_alpha lambda_max) at "
              "the timeout [m]")
        print("| seed | t [s] | plan | plan, true SOPs | flown, true SOPs | flown's belief at the end | "
              "its d* | estimate to waypoint [m] | final distance [m] |")
        print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for seed in range(lo, hi + 1):
            searches, res = trace(sc, seed)
            last = radii(sc, searches[-1:], res)[0]
            end = math.sqrt(eta * criteria.lambda_max(res.record.position_cov[-1]))
            off = float(np.linalg.norm(res.final_estimated_position - waypoint))
            print(f"| {seed} | {last['t']:g} | {last['plan']:.1f} | {last['plan_true']:.1f} | {last['flown_true']:.1f} "
                  f"| {end:.1f} | {res.certified_radius:.1f} | {off:.1f} | {res.final_distance:.1f} |", flush=True)
        return
    searches, res = trace(sc, args.seed)
    print(f"{sc.name}, seed {args.seed}, {args.estimator}: the radius sqrt(eta_alpha lambda_max) at the timeout [m], "
          "the inputs [m/s^2]")
    print("| t [s] | the belief's now | plan | plan, true SOPs | flown | flown, true SOPs | mean ||U - U_flown|| |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in radii(sc, searches, res):
        print(f"| {r['t']:g} | {r['now']:.1f} | {r['plan']:.1f} | {r['plan_true']:.1f} | {r['flown']:.1f} | "
              f"{r['flown_true']:.1f} | {r['du']:.3f} |", flush=True)
    offset = float(np.linalg.norm(res.final_estimated_position - waypoint))
    print(f"end ({res.status}): d* = {res.certified_radius:.1f} m, true final distance {res.final_distance:.1f} m, "
          f"final error {res.final_error:.1f} m, final estimate {offset:.1f} m from the waypoint")


if __name__ == "__main__":
    main()
