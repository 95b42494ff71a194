"""What the filter navigated on, against the same history re-linearised, along one flown mission (§ (l)).

Flies one adaptive mission (``ieks``, the solver of ``--solver``), then replays its inputs through
a fresh ``ieks`` filter on the same noise (the mission's seed fixes the truth and every
pseudorange, :class:`momp_opt.mission.truth.MissionNoise`) and, every ``--every`` seconds, calls
:func:`momp_opt.estimation.smoother.relinearise` on the history up to that step (a copy: the
replayed filter never continues from it). Per row: the filter's position error, the re-linearised
one, the radius sqrt(eta_alpha lambda_max) of each, and the true distance to the waypoint. The
replayed filter is the flown one when the mission made no call in flight (the first line says how
many it made; ``--set estimator.smoother.at_end=false`` keeps the flown belief at the end).

Usage::

    .venv/bin/python benchmarks/relinearised_history.py --seed 1001 [--solver planned-arrival] [--every 20]
        [--set estimator.smoother.at_end=false ...]
"""

from __future__ import annotations

import argparse
import copy
import math

import numpy as np

from momp_opt import criteria
from momp_opt.config import load_scenario_with
from momp_opt.estimation import make_estimator
from momp_opt.estimation.smoother import relinearise
from momp_opt.mission import run_mission
from momp_opt.mission.truth import MissionNoise, TruthSimulator, initial_belief
from momp_opt.models import POS, SystemModel
from momp_opt.solvers.base import make_planner


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/paper_experiment.toml")
    p.add_argument("--seed", type=int, default=1001)
    p.add_argument("--solver", default="planned-arrival")
    p.add_argument("--every", type=float, default=20.0, help="seconds between re-linearisations of the replay")
    p.add_argument("--set", action="append", default=[], metavar="TABLE.FIELD=VALUE")
    args = p.parse_args()
    sc = load_scenario_with(args.config, ['estimator.kind="ieks"', *args.set])
    model = SystemModel.from_scenario(sc)
    res = run_mission(sc, "adaptive", args.seed, planner=make_planner(args.solver, sc, model=model), model=model)
    calls = res.planner_report.get("smoother_calls", math.nan)
    print(f"flown ({args.solver}, seed {args.seed}): {res.status}, {calls:.0f} smoother calls (the end's included); "
          f"d* {res.certified_radius:.1f} m, true final distance {res.final_distance:.1f} m, "
          f"final error {res.final_error:.1f} m")

    ekf = make_estimator(sc.estimator, model, sc.measurement_variances)
    noise = MissionNoise.from_seed(args.seed, sc)
    truth = TruthSimulator(sc, model, noise)
    bel = ekf.initialize(initial_belief(sc, noise))
    bel, _ = ekf.update(bel, truth.measure(), truth.anchor)
    eta = criteria.eta_alpha(sc.alpha)
    every = max(1, round(args.every / sc.T))
    inputs = res.record.input

    def radius(cov: np.ndarray) -> float:
        return math.sqrt(eta * criteria.lambda_max(cov[POS, POS]))

    print("    t [s]  filter error [m]  radius [m]  re-linearised error [m]  radius [m]  distance to waypoint [m]")
    for k in range(inputs.shape[0]):
        if (k > 0 and k % every == 0) or k == inputs.shape[0] - 1:
            history = copy.deepcopy(ekf.history)
            out = relinearise(ekf.arrays, history, 0, ekf.k, ekf.settings, bel.mean, bel.cov)
            r = truth.x[POS]
            print(f"{k * sc.T:9.1f}  {np.linalg.norm(bel.mean[POS] - r):16.1f}  {radius(bel.cov):10.1f}"
                  f"  {np.linalg.norm(out.mean[POS] - r):23.1f}  {radius(out.cov):10.1f}"
                  f"  {np.linalg.norm(r - np.asarray(sc.waypoint)):24.1f}", flush=True)
        if k == inputs.shape[0] - 1 or not np.all(np.isfinite(inputs[k])):
            break
        a, theta = inputs[k]
        truth.step(a, theta)
        z = truth.measure()
        bel = ekf.predict(bel, a, theta)
        bel, _ = ekf.update(bel, z, truth.anchor)


if __name__ == "__main__":
    main()
