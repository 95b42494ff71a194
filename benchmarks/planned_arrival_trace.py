"""Every search of one planned-arrival mission: what it predicts at the timeout, and the end (issue 35, § (k)).

Flies one adaptive mission of the ``planned-arrival`` planner and prints, at each search, the
radius sqrt(eta_alpha lambda_max) its plan predicts at the timeout (``reach_radius``), the belief's
own radius at that moment and the search's wall time; then the mission's final d* (42) and true
final distance. With ``--set estimator.smoother.at_end=false`` the final d* is that of the belief
the UAV flew on (the same flight: the re-linearisation at the end happens after it).

Usage::

    .venv/bin/python benchmarks/planned_arrival_trace.py --seed 1001 [--config configs/paper_experiment.toml]
        [--estimator ieks] [--set planner.planned_arrival.tours=8 ...]
"""

from __future__ import annotations

import argparse
import math

from momp_opt import criteria
from momp_opt.config import load_scenario_with
from momp_opt.mission import run_mission
from momp_opt.models import SystemModel
from momp_opt.solvers.base import make_planner


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/paper_experiment.toml")
    p.add_argument("--seed", type=int, default=1001)
    p.add_argument("--estimator", default="ieks")
    p.add_argument("--set", action="append", default=[], metavar="TABLE.FIELD=VALUE")
    args = p.parse_args()
    sc = load_scenario_with(args.config, [f'estimator.kind="{args.estimator}"', *args.set])
    model = SystemModel.from_scenario(sc)
    planner = make_planner("planned-arrival", sc, model=model)
    eta = criteria.eta_alpha(sc.alpha)
    seen = [0]

    def observe(ev) -> None:
        if planner.stats.replans > seen[0]:
            seen[0] = planner.stats.replans
            now = math.sqrt(eta * criteria.lambda_max(ev.problem.cov[:2, :2]))
            predicted = planner.reachability.predicted_radius
            print(f"t = {ev.t:6.1f} s, search {seen[0]}: the plan predicts {predicted:6.1f} m at the timeout;"
                  f" the belief's radius now {now:6.1f} m; {planner.stats.plan_seconds[-1]:.1f} s",
                  flush=True)

    res = run_mission(sc, "adaptive", args.seed, planner=planner, on_step=observe, model=model)
    print(f"end ({res.status}): d* = {res.certified_radius:.1f} m, true final distance {res.final_distance:.1f} m, "
          f"final error {res.final_error:.1f} m")


if __name__ == "__main__":
    main()
