"""Plan time per step of the NLP planners (momp_opt.solvers.nlp) on realistic beliefs.

Usage (from the repository root)::

    .venv/bin/python studies/nlp_timing.py [--config CONFIG] [--seed N] [--snapshots N]
                                           [--strategy momp] [--quick]

The script first flies one mission of ``--strategy`` in closed loop with the scenario's grid planner
(the loop of :func:`momp_opt.simulation.run_mission`: paper EKF, truth simulator, common-random-number
noise of ``--seed``) and keeps ``--snapshots`` consecutive planning problems (belief mean and
covariance, next anchor state, weights and speed limit of (8)/(41)) starting at step ``--start``.
Each planner variant is then built once (its build time is reported), warmed up on the first three
snapshots, reset, and replays all snapshots in order, so the warm start of step k is the solution of
step k-1 as in closed loop. Every ``plan`` call is timed with ``time.perf_counter`` (garbage
collector disabled). The markdown table gives the median and 95th percentile plan time per step, the
number of NLP solves per step, failures, the steps where the coarse grid won, and the mean cost
relative to the reference of its horizon (the first variant of that horizon in the table), which shows whether
the variants reach the same cost; for the greedy variants also whether every cost is <= the coarse
grid's (the planner's guarantee) and the mean relative cost against the scenario's 20 x 72 grid.
The two grid planners are timed on the same snapshots for reference. Runtime is about 1 minute
with the defaults (``--quick``: the four headline variants only, about 15 s).

Options tried for per-call overhead: ``expand=True`` is
a no-op (the NLP is built in SX already); ``calc_lam_p=False``, ``mu_strategy=adaptive``,
``mu_init``/``bound_push`` warm-start settings and ``nlp_scaling_method=none`` changed IPOPT's
time by < 5 %; JIT compilation (``jit=True``, gcc -O1) of the N = 10 functions took about 130 s
and saved about 10 % of a solve, since IPOPT's own per-iteration overhead dominates.
"""

from __future__ import annotations

import argparse
import gc
import platform
import time
from dataclasses import dataclass

import casadi
import numpy as np

from momp_opt.config import Scenario, load_scenario
from momp_opt.estimation.ekf import ExtendedKalmanFilter
from momp_opt.models import POS, SystemModel
from momp_opt.simulation import MissionNoise, TruthSimulator, initial_belief
from momp_opt.solvers.base import PlanningProblem
from momp_opt.solvers.grid import GridPlanner
from momp_opt.solvers.nlp import NLPPlanner, NLPStats
from momp_opt.strategies import Strategy

DEFAULT_CONFIG = "configs/paper_sim.toml"


@dataclass(frozen=True)
class Variant:
    """One planner configuration of the table."""

    label: str
    solver: str
    horizon: int
    hessian: str
    options: dict
    headline: bool = False
    n_starts: int = 2


VARIANTS = (
    Variant("greedy IPOPT, exact Hessian (default)", "ipopt", 1, "exact", {}, True),
    Variant("greedy IPOPT, limited-memory", "ipopt", 1, "limited-memory", {}),
    Variant("greedy IPOPT, exact, mu_strategy adaptive", "ipopt", 1, "exact", {"ipopt.mu_strategy": "adaptive"}),
    Variant("greedy IPOPT, exact, 1 grid start", "ipopt", 1, "exact", {}, n_starts=1),
    Variant("greedy SQP (qrqp), limited-memory (default)", "sqp", 1, "limited-memory", {}, True),
    Variant("greedy SQP (qrqp), exact Hessian", "sqp", 1, "exact", {}),
    Variant("N=5 IPOPT, limited-memory (default)", "ipopt", 5, "limited-memory", {}, True),
    Variant("N=5 IPOPT, exact Hessian", "ipopt", 5, "exact", {}),
    Variant("N=5 SQP (qrqp), limited-memory", "sqp", 5, "limited-memory", {}),
    Variant("N=10 IPOPT, limited-memory (default)", "ipopt", 10, "limited-memory", {}, True),
    Variant("N=10 IPOPT, limited-memory, 1 grid start", "ipopt", 10, "limited-memory", {}, n_starts=1),
    Variant("N=10 SQP (qrqp), limited-memory", "sqp", 10, "limited-memory", {}),
)


def record_problems(sc: Scenario, strategy: str, seed: int, start: int, count: int) -> list[PlanningProblem]:
    """Fly a grid-planned mission as run_mission does; keep ``count`` consecutive planning problems."""
    strat = Strategy.from_name(strategy, sc)
    planner = GridPlanner(sc)
    model = SystemModel.from_scenario(sc)
    ekf = ExtendedKalmanFilter(model, sc.measurement_variances)
    noise = MissionNoise.from_seed(seed, sc)
    truth = TruthSimulator(sc, model, noise)
    bel, _ = ekf.update(initial_belief(sc, noise), truth.measure(), truth.anchor)
    out: list[PlanningProblem] = []
    for k in range(sc.n_steps):
        Sigma_r = bel.cov[POS, POS]
        ind = strat.indicator_value(Sigma_r)
        w1, w2 = strat.weights(ind)
        anchor_next = truth.anchor.copy()
        anchor_next[2] += sc.T * anchor_next[3]
        problem = PlanningProblem(bel.mean.copy(), bel.cov.copy(), anchor_next, w1, w2,
                                  strat.velocity_limit(bel.mean[POS]))
        if k >= start:
            out.append(problem)
            if len(out) == count:
                break
        plan = planner.plan(problem)
        truth.step(plan.a, plan.theta)
        bel = ekf.predict(bel, plan.a, plan.theta)
        bel, _ = ekf.update(bel, truth.measure(), truth.anchor)
    return out


def time_variant(sc: Scenario, v: Variant, problems: list[PlanningProblem]) -> dict:
    """Build, warm up and time one variant over the snapshots (in order, warm-started)."""
    t0 = time.perf_counter()
    planner = NLPPlanner(sc, v.solver, v.horizon, hessian=v.hessian, solver_options=v.options, n_starts=v.n_starts)
    build = time.perf_counter() - t0
    for p in problems[:3]:
        planner.plan(p)
    planner.reset()
    planner.stats = NLPStats()
    times, costs, fallback = [], [], 0
    gc.disable()
    try:
        for p in problems:
            t = time.perf_counter()
            res = planner.plan(p)
            times.append(time.perf_counter() - t)
            costs.append(res.cost)
            fallback += res.fallback
    finally:
        gc.enable()
    t = np.array(times) * 1e3
    s = planner.stats
    return {
        "build_s": build,
        "median_ms": float(np.median(t)),
        "p95_ms": float(np.percentile(t, 95)),
        "solves_per_step": s.solves / max(s.steps, 1),
        "failures": s.failures,
        "grid_wins": s.grid_wins,
        "fallbacks": fallback,
        "costs": np.array(costs),
    }


def time_grid(planner: GridPlanner, problems: list[PlanningProblem], repeat: int = 3) -> np.ndarray:
    """Plan times (ms) of a grid planner over the snapshots, ``repeat`` passes after one warm-up pass."""
    for p in problems:
        planner.plan(p)
    times = []
    gc.disable()
    try:
        for _ in range(repeat):
            for p in problems:
                t = time.perf_counter()
                planner.plan(p)
                times.append(time.perf_counter() - t)
    finally:
        gc.enable()
    return np.array(times) * 1e3


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=DEFAULT_CONFIG)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--strategy", default="momp")
    ap.add_argument("--start", type=int, default=10)
    ap.add_argument("--snapshots", type=int, default=50)
    ap.add_argument("--quick", action="store_true", help="only the four headline variants")
    args = ap.parse_args(argv)

    sc = load_scenario(args.config)
    problems = record_problems(sc, args.strategy, args.seed, args.start, args.snapshots)
    grid_coarse = GridPlanner(sc, 5, 24)
    grid_cost = np.array([grid_coarse.plan(p).cost for p in problems])
    fine_cost = np.array([GridPlanner(sc).plan(p).cost for p in problems])
    variants = [v for v in VARIANTS if v.headline or not args.quick]
    rows, ref = [], {}
    for v in variants:
        r = time_variant(sc, v, problems)
        rows.append((v, r))
        ref.setdefault(v.horizon, r["costs"])  # the first variant of each horizon is the reference

    grid_rows = [(f"GridPlanner {na}x{nh}" + (" (scenario)" if (na, nh) == (sc.planner.n_accel, sc.planner.n_heading)
                  else ""), time_grid(GridPlanner(sc, na, nh), problems))
                 for na, nh in ((5, 24), (sc.planner.n_accel, sc.planner.n_heading))]

    print(f"casadi {casadi.__version__}, python {platform.python_version()}, {platform.machine()}; "
          f"{len(problems)} consecutive snapshots of a '{args.strategy}' mission (seed {args.seed}, "
          f"steps {args.start}..{args.start + len(problems) - 1}), warm-started\n")
    print("| planner | build [s] | median [ms/step] | p95 [ms/step] | solves/step | failures | grid wins "
          "| fallbacks | mean cost / reference - 1 | greedy cost <= coarse grid | greedy cost vs 20x72 grid |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|")
    for label, t in grid_rows:
        print(f"| {label} | - | {np.median(t):.2f} | {np.percentile(t, 95):.2f} | - | - | - | - | - | - | - |")
    for v, r in rows:
        ok = np.isfinite(r["costs"]) & np.isfinite(ref[v.horizon])
        rel = float(np.mean(r["costs"][ok] / ref[v.horizon][ok] - 1.0))
        vs_fine = "n/a"
        if v.horizon > 1:
            beats = "n/a (horizon cost)"
        else:
            okf = np.isfinite(r["costs"]) & np.isfinite(fine_cost)
            vs_fine = f"{np.mean(r['costs'][okf] / fine_cost[okf] - 1.0):+.1e}"
            g = np.where(np.isnan(grid_cost), np.inf, grid_cost)  # NaN: no coarse candidate satisfies (8)
            c = r["costs"]
            beats = "yes" if np.all((c <= g + 1e-9) | (np.isnan(c) & np.isinf(g))) else "NO"
        print(f"| {v.label} | {r['build_s']:.2f} | {r['median_ms']:.2f} | {r['p95_ms']:.2f} | "
              f"{r['solves_per_step']:.2f} | {r['failures']} | {r['grid_wins']} | {r['fallbacks']} | "
              f"{rel:+.1e} | {beats} | {vs_fine} |")


if __name__ == "__main__":
    main()
