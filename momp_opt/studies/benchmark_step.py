"""Micro-benchmark of one closed-loop step: grid planning, EKF, stopping test and truth simulation.

Usage (from the repository root)::

    .venv/bin/python studies/benchmark_step.py [CONFIG] [--seed N] [--beliefs N]
                                               [--budget SECONDS] [--json PATH]

``CONFIG`` defaults to ``configs/paper_sim.toml``. The script first flies one adaptive-MOMP
mission with :func:`momp_opt.mission.run_mission` (grid planner of the scenario, the paper's EKF
whatever ``estimator.kind`` says, truth simulator, common-random-number noise of ``--seed``),
subscribing to its steps with ``on_step``, and keeps about
``--beliefs`` evenly spaced snapshots of the full belief (mean, covariance), the anchor state, the
speed limit, the applied input and the measurement. Every benchmark then replays those realistic
states, cycling through the snapshots:

(a) ``GridPlanner.plan`` for grids n_accel x n_heading = 5x24, 10x36, 20x72, 40x144, once with
    (w1, w2) = (1, 1) (J1 + the batched J2 belief update) and once with (1, 0) (J1 only); the speed
    limit is the one the adaptive strategy used at that snapshot, so only the candidates
    satisfying (8) are evaluated ("feasible" column, mean over snapshots);
(b) one EKF step, ``ExtendedKalmanFilter.predict`` + ``update`` (also each alone);
(c) the stopping certificate ``criteria.stopping_bound`` of eq. (42) (and the strategy's full
    ``Strategy.stop``, which skips (42) when the indicator condition (48) fails);
(d) ``TruthSimulator.step`` (and ``TruthSimulator.measure``).

Each call is timed individually with ``time.perf_counter`` after a warm-up pass over all
snapshots, with the garbage collector disabled; a benchmark stops after ``--budget`` seconds or a
sample cap, whichever comes first. The result is a markdown table (median and 95th percentile per
call) on stdout; ``--json PATH`` also writes the numbers (in microseconds) and the environment.
Total runtime is about 30-40 s with the defaults.
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy

from momp_opt import criteria
from momp_opt.config import ConfigError, Scenario, load_scenario
from momp_opt.estimation.ekf import ExtendedKalmanFilter, Gaussian
from momp_opt.mission import MissionNoise, StepEvent, TruthSimulator, run_mission
from momp_opt.models import POS, SystemModel
from momp_opt.solvers.base import PlanningProblem
from momp_opt.solvers.grid import GridPlanner
from momp_opt.strategies import Strategy
from momp_opt.studies import HelpFormatter, check_output_file, write_output

DEFAULT_CONFIG = "configs/paper_sim.toml"
GRIDS = ((5, 24), (10, 36), (20, 72), (40, 144))


@dataclass(frozen=True)
class Snapshot:
    """One step of the recorded mission: the state before planning and what followed."""

    k: int
    belief: Gaussian  # x(k|k), Sigma(k|k)
    anchor_next: np.ndarray  # anchor state at k+1 as given to the planner
    v_limit: float
    indicator: float  # eta_alpha lambda_max - d^2 of (48)
    a: float
    theta: float
    z_next: np.ndarray  # measurement at k+1
    anchor_meas: np.ndarray  # anchor state at k+1 (truth) used by the update


def record_mission(
    sc: Scenario, seed: int, n_keep: int, model: SystemModel | None = None
) -> tuple[list[Snapshot], dict]:
    """Fly one adaptive mission with run_mission and keep ~n_keep evenly spaced snapshots.

    The loop is :func:`momp_opt.mission.run_mission` (grid planner of the scenario, the paper's EKF);
    its ``on_step`` observer collects one :class:`Snapshot` per planning step.
    """
    steps: list[Snapshot] = []

    def keep(ev: StepEvent) -> None:
        steps.append(Snapshot(ev.k, ev.belief, ev.problem.anchor_state, ev.problem.v_limit, float(ev.indicator),
                              ev.plan.a, ev.plan.theta, ev.next_measurement, ev.next_anchor.copy()))

    res = run_mission(sc.with_estimator(kind="ekf"), "adaptive", seed, planner=GridPlanner(sc), record=False,
                      on_step=keep, model=model)
    if not steps:
        raise SystemExit("benchmark_step: the mission ended before the first planning step")
    keep_idx = np.unique(np.linspace(0, len(steps) - 1, min(n_keep, len(steps))).round().astype(int))
    info = {
        "strategy": "adaptive",
        "seed": seed,
        "status": res.status,
        "mission_steps": len(steps),
        "mission_time_s": sc.T * len(steps),
        "snapshot_steps": [int(steps[i].k) for i in keep_idx],
        "snapshots_with_w2_positive": int(sum(steps[i].indicator > 0.0 for i in keep_idx)),
    }
    return [steps[i] for i in keep_idx], info


def time_calls(
    calls: Sequence[Callable[[], object]],
    budget: float,
    max_samples: int,
    min_samples: int = 20,
    setup: Callable[[], None] | None = None,
) -> np.ndarray:
    """Per-call wall time (s) of ``calls`` cycled in order, after one warm-up pass.

    ``setup`` (untimed) runs before each pass over ``calls``.
    """
    if setup is not None:
        setup()
    for fn in calls:  # warm-up: caches, lazy imports, allocator
        fn()
    out: list[float] = []
    clock = time.perf_counter
    gc.collect()
    gc.disable()
    try:
        start = clock()
        while len(out) < max_samples:
            if setup is not None:
                setup()
            for fn in calls:
                t0 = clock()
                fn()
                out.append(clock() - t0)
            if len(out) >= min_samples and clock() - start > budget:
                break
    finally:
        gc.enable()
    return np.asarray(out)


def fmt(seconds: float) -> str:
    """Human-readable duration in us or ms."""
    us = seconds * 1e6
    if us < 1000.0:
        return f"{us:.1f} us"
    return f"{us / 1000.0:.2f} ms"


def summarise(name: str, samples: np.ndarray, **extra: object) -> dict:
    med, p95 = np.percentile(samples, [50, 95])
    return {"benchmark": name, "calls": int(samples.size), "median_us": med * 1e6, "p95_us": p95 * 1e6, **extra}


def bench_planner(sc: Scenario, snaps: list[Snapshot], budget: float) -> list[dict]:
    rows = []
    for n_a, n_h in GRIDS:
        planner = GridPlanner(sc, n_accel=n_a, n_heading=n_h)
        n_feasible = float(np.mean([_n_feasible(planner, _problem(s, 1.0, 1.0)) for s in snaps]))
        for label, w1, w2 in (("J1 + J2 (w2 = 1)", 1.0, 1.0), ("J1 only (w2 = 0)", 1.0, 0.0)):
            problems = [_problem(s, w1, w2) for s in snaps]
            calls = [lambda p=p, pl=planner: pl.plan(p) for p in problems]
            t = time_calls(calls, budget, max_samples=20 * len(calls))
            med = float(np.median(t))
            rows.append(
                summarise(
                    f"GridPlanner.plan, {label}",
                    t,
                    grid=f"{n_a}x{n_h}",
                    candidates=planner.n_candidates,
                    feasible_mean=n_feasible,
                    median_us_per_feasible=med * 1e6 / max(n_feasible, 1.0),
                )
            )
    return rows


def _n_feasible(planner: GridPlanner, problem: PlanningProblem) -> int:
    """Number of candidates satisfying (8); ``feasible`` returns a boolean mask or an index array."""
    f = np.asarray(planner.feasible(problem))
    return int(np.count_nonzero(f)) if f.dtype == bool else int(f.size)


def _problem(s: Snapshot, w1: float, w2: float) -> PlanningProblem:
    return PlanningProblem(s.belief.mean, s.belief.cov, s.anchor_next, w1, w2, s.v_limit)


def bench_ekf(sc: Scenario, snaps: list[Snapshot], budget: float, model: SystemModel | None = None) -> list[dict]:
    ekf = ExtendedKalmanFilter(model or SystemModel.from_scenario(sc), sc.measurement_variances)
    predicted = [ekf.predict(s.belief, s.a, s.theta) for s in snaps]
    cap = 200 * len(snaps)

    def step(s: Snapshot):
        return ekf.update(ekf.predict(s.belief, s.a, s.theta), s.z_next, s.anchor_meas)

    both = time_calls([lambda s=s: step(s) for s in snaps], budget, cap)
    pred = time_calls([lambda s=s: ekf.predict(s.belief, s.a, s.theta) for s in snaps], budget / 2, cap)
    upd = time_calls(
        [lambda b=b, s=s: ekf.update(b, s.z_next, s.anchor_meas) for b, s in zip(predicted, snaps, strict=True)],
        budget / 2,
        cap,
    )
    return [
        summarise("EKF predict + update", both),
        summarise("EKF predict", pred),
        summarise("EKF update (Joseph)", upd),
    ]


def bench_stopping(sc: Scenario, snaps: list[Snapshot], budget: float) -> list[dict]:
    strat = Strategy.from_name("adaptive", sc)
    args = [(s.belief.mean[POS].copy(), s.belief.cov[POS, POS].copy()) for s in snaps]
    cap = 200 * len(snaps)
    bound = time_calls(
        [lambda r=r, P=P: criteria.stopping_bound(r, P, sc.waypoint, sc.d) for r, P in args], budget, cap
    )
    inds = [s.indicator for s in snaps]
    stop = time_calls(
        [lambda r=r, P=P, i=i: strat.stop(r, P, i) for (r, P), i in zip(args, inds, strict=True)], budget / 2, cap
    )
    return [
        summarise("criteria.stopping_bound (42)", bound),
        summarise("Strategy.stop, adaptive (48) then (42)", stop, evaluates_42=int(sum(i <= 0 for i in inds))),
    ]


def bench_truth(
    sc: Scenario, snaps: list[Snapshot], seed: int, budget: float, model: SystemModel | None = None
) -> list[dict]:
    model = model or SystemModel.from_scenario(sc)
    noise = MissionNoise.from_seed(seed, sc)
    sim: list[TruthSimulator] = []

    def fresh() -> None:  # the noise stream has n_steps rows: restart before running out
        if not sim or sim[0].k + len(snaps) >= sc.n_steps:
            sim[:] = [TruthSimulator(sc, model, noise)]

    cap = 200 * len(snaps)
    step = time_calls([lambda s=s: sim[0].step(s.a, s.theta) for s in snaps], budget, cap, setup=fresh)
    meas = time_calls([lambda: sim[0].measure() for _ in snaps], budget / 2, cap, setup=fresh)
    return [summarise("TruthSimulator.step", step), summarise("TruthSimulator.measure", meas)]


def markdown(rows: list[dict]) -> str:
    head = "| benchmark | grid | candidates | feasible (mean) | calls | median | p95 | median / feasible |"
    lines = [head, "|" + "---|" * 8]
    for r in rows:
        grid = r.get("grid", "")
        cand = str(r.get("candidates", ""))
        feas = f"{r['feasible_mean']:.0f}" if "feasible_mean" in r else ""
        per = f"{r['median_us_per_feasible']:.3f} us" if "median_us_per_feasible" in r else ""
        lines.append(
            f"| {r['benchmark']} | {grid} | {cand} | {feas} | {r['calls']} | "
            f"{fmt(r['median_us'] * 1e-6)} | {fmt(r['p95_us'] * 1e-6)} | {per} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=HelpFormatter)
    ap.add_argument("config", nargs="?", default=DEFAULT_CONFIG, help="scenario TOML")
    ap.add_argument("--seed", type=int, default=0, help="mission seed of the recorded beliefs")
    ap.add_argument("--beliefs", type=int, default=50, help="number of belief snapshots")
    ap.add_argument("--budget", type=float, default=2.0, help="time budget per benchmark row, s")
    ap.add_argument("--json", metavar="PATH", help="also write the numbers to this JSON file")
    args = ap.parse_args(argv)

    started = time.perf_counter()
    try:  # everything is checked before the mission is recorded, not when the numbers are written
        sc = load_scenario(args.config)
        problem = None if args.json is None else check_output_file(args.json, "--json")
        if problem:
            raise ValueError(problem)
    except (ConfigError, ValueError) as exc:
        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 2
    model = SystemModel.from_scenario(sc)
    snaps, mission = record_mission(sc, args.seed, args.beliefs, model)
    record_s = time.perf_counter() - started

    rows = bench_planner(sc, snaps, args.budget)
    rows += bench_ekf(sc, snaps, args.budget, model)
    rows += bench_stopping(sc, snaps, args.budget)
    rows += bench_truth(sc, snaps, args.seed, args.budget, model)
    total_s = time.perf_counter() - started

    env = {
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "machine": platform.machine(),
        "platform": platform.platform(),
    }
    print(f"# Step benchmark: {sc.name} ({args.config})\n")
    print(
        f"State dimension n = {sc.state_dim} (m = {sc.n_sops} unknown SOPs), T = {sc.T} s. "
        f"Beliefs: {len(snaps)} snapshots of an adaptive-MOMP mission, seed {args.seed} "
        f"({mission['status']} after {mission['mission_steps']} steps = {mission['mission_time_s']:.1f} s; "
        f"{mission['snapshots_with_w2_positive']} snapshots in the J2 phase). "
        f"Python {env['python']}, numpy {env['numpy']}, scipy {env['scipy']}, {env['machine']}.\n"
    )
    print(markdown(rows))
    print(
        "\n'median / feasible' = median plan time / mean number of candidates satisfying (8) "
        "(only those are evaluated).\n"
        f"Recording the mission took {record_s:.1f} s; total runtime {total_s:.1f} s."
    )
    if args.json:
        out = {
            "config": str(args.config),
            "scenario": sc.name,
            "state_dim": sc.state_dim,
            "n_sops": sc.n_sops,
            "mission": mission,
            "budget_s": args.budget,
            "environment": env,
            "total_runtime_s": total_s,
            "results": rows,
        }
        problem = write_output(args.json, json.dumps(out, indent=2) + "\n", "--json")
        if problem:
            print(f"{ap.prog}: error: {problem}", file=sys.stderr)
            return 1
        print(f"Wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
