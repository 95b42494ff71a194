"""Register a strategy and a planner of one's own and fly them in a sweep beside the paper's.

A strategy is a subclass of :class:`momp_opt.strategies.Strategy` registered by name; a planner is
any class with ``plan(problem) -> PlanResult`` registered with
:func:`momp_opt.solvers.base.register_planner`. Both then fly through ``run_mission``,
``run_monte_carlo``, sweeps and ``momp ... --plugin THIS_FILE`` like the built-in ones.
``--runs 2 --timeout 5`` is a seconds-long smoke run.

    .venv/bin/python examples/own_strategy_sweep.py --runs 20
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from momp_opt import criteria
from momp_opt.solvers.base import PlanningProblem, PlanResult, register_planner
from momp_opt.strategies import Strategy, register_strategy
from momp_opt.study import mcnemar_exact, run_sweep, sweep_from_dict

ROOT = Path(__file__).resolve().parents[1]


@register_strategy("uncertainty-first", replace=True)
class UncertaintyFirst(Strategy):
    """Adaptive MOMP with a hard switch: J2 only until the indicator (53) is met, then J1 only."""

    def weights(self, indicator_value: float) -> tuple[float, float]:
        return (0.0, 1.0) if indicator_value > 0.0 else (1.0, 0.0)


class CompassPlanner:
    """Coast or full acceleration along eight headings: the input satisfying (8) whose predicted
    position is nearest the waypoint (J1 only, whatever the weights); brake when none does."""

    name = "compass"

    def __init__(self, scenario, model=None):
        self.scenario = scenario
        headings = np.arange(8) * (math.pi / 4) - math.pi
        self.a = np.concatenate([[0.0], np.full(8, scenario.a_max)])
        self.theta = np.concatenate([[0.0], headings])
        self.accel = np.stack([self.a * np.cos(self.theta), self.a * np.sin(self.theta)], axis=-1)

    def plan(self, problem: PlanningProblem) -> PlanResult:
        sc = self.scenario
        ok = criteria.satisfies_constraints(self.a, self.accel, problem.mean[2:4], sc.T, sc.a_max, problem.v_limit)
        if not ok.any():
            a, theta = criteria.braking_input(problem.mean[2:4], sc.T, sc.a_max)
            return PlanResult(a, theta, float("nan"), feasible=False)
        r_next = problem.mean[0:2] + sc.T * problem.mean[2:4] + 0.5 * sc.T**2 * self.accel
        j1 = np.where(ok, np.sum((r_next - sc.waypoint) ** 2, axis=1), np.inf)
        best = int(np.argmin(j1))
        return PlanResult(float(self.a[best]), float(self.theta[best]), float(problem.w1 * j1[best]))


@register_planner("compass", replace=True)
def make_compass(name, scenario, horizon=1, model=None):
    """The factory a planner registers: called once per mission (or batch) with the scenario."""
    if horizon != 1:
        raise ValueError(f"horizon: the compass planner is greedy (horizon 1), got {horizon}")
    return CompassPlanner(scenario, model)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20, help="seeds per cell")
    ap.add_argument("--timeout", type=float, default=200.0, help="mission timeout [s]")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--db", default=None, help="results database (default: in memory only)")
    args = ap.parse_args(argv)

    spec = sweep_from_dict({"sweep": {
        "name": "own-strategy",
        "scenario": "configs/paper_sim.toml",
        "strategies": ["adaptive", "uncertainty-first"],
        "solvers": ["grid", "compass"],
        "seeds": {"start": 0, "count": args.runs},
        "plugins": [__file__],  # worker processes import this file too (needed with --jobs > 1)
        "vary": {"scenario.timeout": [args.timeout]},
    }}, base_dir=ROOT)
    outcome = run_sweep(spec, store=args.db, jobs=args.jobs, progress=False)
    print(f"{outcome.ran} missions in {outcome.wall_time:.1f} s ({outcome.errors} raised)")

    success: dict[tuple[str, str], dict[int, bool]] = {}
    for row in outcome.rows:
        success.setdefault((row["solver"], row["strategy"]), {})[row["seed"]] = bool(row["success"])
    reference = success[("grid", "adaptive")]
    seeds = sorted(reference)
    tests = {}
    for (solver, strategy), by_seed in sorted(success.items()):
        rate = 100 * np.mean([by_seed[s] for s in seeds])
        line = f"{solver:>8} {strategy:<18} success {rate:5.1f} %"
        if (solver, strategy) != ("grid", "adaptive"):
            t = mcnemar_exact([by_seed[s] for s in seeds], [reference[s] for s in seeds])
            tests[(solver, strategy)] = t
            line += f"   vs grid/adaptive: +{t['only_first']}/-{t['only_second']}, p = {t['p_value']:.3g}"
        print(line)
    return tests


if __name__ == "__main__":
    main()
