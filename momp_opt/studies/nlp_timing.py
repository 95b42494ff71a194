"""Plan time per step of the NLP planners (momp_opt.solvers.nlp) on realistic beliefs, cold and warm.

Usage (from the repository root)::

    .venv/bin/python studies/nlp_timing.py [--config CONFIG] [--seed N] [--snapshots N] [--start K]
                                           [--strategy adaptive] [--horizons 1,5,10] [--quick]
                                           [--out docs/results/nlp_timing.md]

The script first flies one mission of ``--strategy`` in closed loop with the scenario's grid planner
(:func:`momp_opt.mission.run_mission` with an ``on_step`` observer: paper EKF, truth simulator,
common-random-number noise of ``--seed``) and keeps ``--snapshots`` consecutive planning problems
(belief mean and covariance, next anchor state, weights and speed limit of (8)/(41)) starting at step ``--start``
(default: adaptive MOMP from step 10, i.e. its J2 phase, w = (0, 1), where a mission spends most of
its steps and the covariance rollout makes the NLP expensive). Each planner variant is built once
(build time reported; compiled variants load their cached library, see below), warmed up on the first
three snapshots, reset, and replays all snapshots in order, so the warm start of step k is the
solution of step k-1 as in closed loop. ``warm`` rows use that warm start; ``cold`` rows plan every
snapshot from scratch (``warm_start=False``: the NLP starts from the best coarse-grid candidates
only). Every ``plan`` call is timed with ``time.perf_counter`` (wall) and ``time.process_time``
(CPU of this process; on a shared, loaded machine the CPU time is the reproducible number) with
the garbage collector disabled. The table gives median and 95th percentile per step, solves per
step, failures, solves stopped by the iteration budget, steps where the coarse grid won, and the
cost gap to the best cost any variant of that horizon found on the same snapshot (median, max).

Variants (``NLPPlanner`` keyword arguments in :data:`VARIANTS`): IPOPT and SQP (CasADi
``sqpmethod``, QP solver daqp or qrqp), exact or limited-memory Hessian, converged (``max_iter``
200) or real-time (``max_iter`` 10 warm-started from the shifted previous plan, the default for
N > 1), and ``jit``: the objective and its derivatives compiled to C with gcc -O1 once per scenario
shape and horizon and cached under ``$MOMP_JIT_CACHE`` (default ``~/.cache/momp_opt/jit``); the
first build of a compiled N = 10 variant compiles for minutes. Options tried and dropped:
``expand=True`` is a no-op (the NLP is built in SX already); ``calc_lam_p=False``,
``mu_strategy=adaptive``, warm-start ``mu_init``/``bound_push`` and ``nlp_scaling_method=none``
changed IPOPT's time by < 5 %; nlpsol's own ``jit=True`` recompiles in every process (about 130 s
at N = 10); hpipm failed to initialise on the dense QPs of this single-shooting formulation (HpipmInterface::init
error; it wants a stage-wise structure, as fatrop does, which would need a multiple-shooting rewrite
with the 171-entry covariance as a state, not attempted);
qrqp with a limited-memory Hessian fails on some N = 10 QPs (fallbacks) where daqp does not; the
exact Hessian costs about 4 N objective evaluations per iteration.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import os
import platform
import sys
import time
from dataclasses import dataclass, field

import casadi
import numpy as np

from momp_opt.config import ConfigError, Scenario, load_scenario
from momp_opt.mission import StepEvent, run_mission
from momp_opt.models import SystemModel
from momp_opt.solvers.base import PlanningProblem
from momp_opt.solvers.grid import GridPlanner
from momp_opt.solvers.nlp import NLPPlanner, NLPStats
from momp_opt.studies import HelpFormatter, check_output_file, write_output

DEFAULT_CONFIG = "configs/paper_sim.toml"


@dataclass(frozen=True)
class Variant:
    """One planner configuration of the table.

    Attributes
    ----------
    label : str
    solver : str
        ``ipopt`` or ``sqp``.
    horizon : int
    kwargs : dict
        Keyword arguments of :class:`NLPPlanner` (``hessian``, ``max_iter``, ``jit``, ``solver_options``...).
    cold : bool
        Plan every snapshot without the warm start.
    headline : bool
        Kept by ``--quick``.
    """

    label: str
    solver: str
    horizon: int
    kwargs: dict = field(default_factory=dict)
    cold: bool = False
    headline: bool = False


_QRQP = {"qpsol": "qrqp", "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                                            "error_on_fail": False}}
_CONVERGED = {"max_iter": 200, "accept_capped": False}
_OLD_N = {**_CONVERGED, "warm_grid_starts": 2}  # the planner's N > 1 defaults before the real-time budget

VARIANTS = (
    Variant("IPOPT exact Hessian (default)", "ipopt", 1, {}, headline=True),
    Variant("IPOPT exact Hessian, cold", "ipopt", 1, {}, cold=True),
    Variant("SQP daqp limited-memory (default)", "sqp", 1, {}, headline=True),
    Variant("SQP daqp limited-memory, cold", "sqp", 1, {}, cold=True),
    Variant("SQP qrqp limited-memory (previous default)", "sqp", 1, {"solver_options": _QRQP}),
    Variant("SQP daqp, compiled", "sqp", 1, {"jit": True}, headline=True),
    Variant("IPOPT L-BFGS converged, 2 grid starts (previous default)", "ipopt", 5, _OLD_N),
    Variant("IPOPT L-BFGS converged, cold", "ipopt", 5, _CONVERGED, cold=True),
    Variant("IPOPT L-BFGS max_iter 10 (default)", "ipopt", 5, {}),
    Variant("SQP daqp max_iter 10 (default)", "sqp", 5, {}, headline=True),
    Variant("SQP daqp max_iter 10, compiled", "sqp", 5, {"jit": True}, headline=True),
    Variant("SQP daqp max_iter 10, compiled, cold", "sqp", 5, {"jit": True}, cold=True),
    Variant("IPOPT exact Hessian converged, cold", "ipopt", 10, {**_CONVERGED, "hessian": "exact"}, cold=True),
    Variant("IPOPT L-BFGS converged, 2 grid starts (previous default)", "ipopt", 10, _OLD_N),
    Variant("IPOPT L-BFGS converged, cold", "ipopt", 10, _CONVERGED, cold=True),
    Variant("IPOPT L-BFGS max_iter 10 (default)", "ipopt", 10, {}),
    Variant("SQP qrqp max_iter 10", "sqp", 10, {"solver_options": _QRQP}),
    Variant("SQP daqp max_iter 10 (default)", "sqp", 10, {}, headline=True),
    Variant("SQP daqp max_iter 20", "sqp", 10, {"max_iter": 20}),
    Variant("SQP daqp max_iter 10, compiled", "sqp", 10, {"jit": True}, headline=True),
    Variant("SQP daqp max_iter 10, compiled, cold", "sqp", 10, {"jit": True}, cold=True, headline=True),
    Variant("SQP daqp max_iter 10, compiled, move blocking K = 5", "sqp", 10, {"jit": True, "move_block": 5}),
)


class _Enough(Exception):
    """Raised by the observer of :func:`record_problems` once it has its snapshots: ends the mission."""


def record_problems(
    sc: Scenario, strategy: str, seed: int, start: int, count: int, model: SystemModel | None = None
) -> list[PlanningProblem]:
    """Fly a grid-planned mission with run_mission; keep ``count`` consecutive planning problems.

    The loop is :func:`momp_opt.mission.run_mission` (the scenario's grid planner, the paper's EKF);
    its ``on_step`` observer keeps the problems of steps ``start`` .. ``start + count - 1`` (copies)
    and ends the mission once it has them. Fewer are returned if the mission ends (declares or
    times out) before.

    Parameters
    ----------
    sc : Scenario
    strategy : str
    seed, start, count : int
    model : SystemModel, optional
        ``SystemModel.from_scenario(sc)`` if the caller has it.

    Returns
    -------
    list of PlanningProblem
    """
    out: list[PlanningProblem] = []

    def keep(ev: StepEvent) -> None:
        if ev.k >= start:
            p = ev.problem
            out.append(dataclasses.replace(p, mean=p.mean.copy(), cov=p.cov.copy(), anchor_state=p.anchor_state.copy()))
        if len(out) >= count:
            raise _Enough

    if count > 0:
        try:
            run_mission(sc.with_estimator(kind="ekf"), strategy, seed, planner=GridPlanner(sc), record=False,
                        on_step=keep, model=model)
        except _Enough:
            pass
    return out


def time_variant(sc: Scenario, v: Variant, problems: list[PlanningProblem]) -> dict:
    """Build, warm up and time one variant over the snapshots (in order; warm-started unless ``v.cold``).

    Parameters
    ----------
    sc : Scenario
    v : Variant
    problems : list of PlanningProblem

    Returns
    -------
    dict with ``build_s``, median / p95 wall and CPU ms per step, ``solves_per_step``, ``failures``,
    ``capped``, ``grid_wins``, ``fallbacks`` and the per-snapshot ``costs``.
    """
    t0 = time.perf_counter()
    planner = NLPPlanner(sc, v.solver, v.horizon, warm_start=not v.cold, **v.kwargs)
    build = time.perf_counter() - t0
    for p in problems[:3]:
        planner.plan(p)
    planner.reset()
    planner.stats = NLPStats()
    wall, cpu, costs, fallback = [], [], [], 0
    gc.disable()
    try:
        for p in problems:
            t, c = time.perf_counter(), time.process_time()
            res = planner.plan(p)
            cpu.append(time.process_time() - c)
            wall.append(time.perf_counter() - t)
            costs.append(res.cost)
            fallback += res.fallback
    finally:
        gc.enable()
    w, c = np.array(wall) * 1e3, np.array(cpu) * 1e3
    s = planner.stats
    return {
        "build_s": build,
        "median_ms": float(np.median(w)), "p95_ms": float(np.percentile(w, 95)),
        "cpu_median_ms": float(np.median(c)), "cpu_p95_ms": float(np.percentile(c, 95)),
        "solves_per_step": s.solves / max(s.steps, 1),
        "failures": s.failures, "capped": s.capped, "grid_wins": s.grid_wins, "fallbacks": fallback,
        "costs": np.array(costs),
    }


def time_grid(planner: GridPlanner, problems: list[PlanningProblem], repeat: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Wall and CPU plan times (ms) of a grid planner over the snapshots, ``repeat`` passes after a warm-up."""
    for p in problems:
        planner.plan(p)
    wall, cpu = [], []
    gc.disable()
    try:
        for _ in range(repeat):
            for p in problems:
                t, c = time.perf_counter(), time.process_time()
                planner.plan(p)
                cpu.append(time.process_time() - c)
                wall.append(time.perf_counter() - t)
    finally:
        gc.enable()
    return np.array(wall) * 1e3, np.array(cpu) * 1e3


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print (and with ``--out`` write) the markdown table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=HelpFormatter)
    ap.add_argument("--config", default=DEFAULT_CONFIG)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--strategy", default="adaptive")
    ap.add_argument("--start", type=int, default=10)
    ap.add_argument("--snapshots", type=int, default=50)
    ap.add_argument("--horizons", default="1,5,10", help="horizons whose variants are run")
    ap.add_argument("--quick", action="store_true", help="only the headline variants")
    ap.add_argument("--out", default=None, help="also write the table (markdown) to this file")
    args = ap.parse_args(argv)

    try:  # everything is checked before any snapshot is recorded, not when the table is written
        sc = load_scenario(args.config)
        problem = None if args.out is None else check_output_file(args.out, "--out")
        if problem:
            raise ValueError(problem)
    except (ConfigError, ValueError) as exc:
        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 2
    horizons = {int(x) for x in args.horizons.split(",") if x.strip()}
    problems = record_problems(sc, args.strategy, args.seed, args.start, args.snapshots)
    variants = [v for v in VARIANTS if (v.headline or not args.quick) and v.horizon in horizons]
    rows = []
    for v in variants:
        print(f"timing {v.label} (N = {v.horizon})", file=sys.stderr, flush=True)
        rows.append((v, time_variant(sc, v, problems)))
    best: dict[int, np.ndarray] = {}
    for v, r in rows:
        c = np.where(np.isfinite(r["costs"]), r["costs"], np.inf)
        best[v.horizon] = np.minimum(best.get(v.horizon, np.full(c.shape, np.inf)), c)
    grid_rows = [(f"GridPlanner {na}x{nh}" + (" (scenario)" if (na, nh) == (sc.planner.n_accel, sc.planner.n_heading)
                  else ""), *time_grid(GridPlanner(sc, na, nh), problems))
                 for na, nh in ((5, 24), (sc.planner.n_accel, sc.planner.n_heading))]
    w1 = {(p.w1, p.w2) for p in problems}
    lines = [
        f"casadi {casadi.__version__}, python {platform.python_version()}, {platform.machine()}, "
        f"{os.cpu_count()} cores shared with other jobs (load average at the end: "
        f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}); {len(problems)} consecutive snapshots of an "
        f"'{args.strategy}' mission (seed {args.seed}, steps {args.start}..{args.start + len(problems) - 1}, "
        f"weights {sorted(w1)}). Command: `python studies/nlp_timing.py "
        f"{' '.join(argv if argv is not None else sys.argv[1:])}`.",
        "",
        "| N | planner | start | build [s] | wall median [ms/step] | wall p95 | CPU median [ms/step] | CPU p95 "
        "| solves/step | failures | capped | grid wins | fallbacks | gap to best: median | max |",
        "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for label, w, c in grid_rows:
        lines.append(f"| 1 | {label} | - | - | {np.median(w):.2f} | {np.percentile(w, 95):.2f} | {np.median(c):.2f} | "
                     f"{np.percentile(c, 95):.2f} | - | - | - | - | - | - | - |")
    for v, r in rows:
        c, b = r["costs"], best[v.horizon]
        ok = np.isfinite(c) & np.isfinite(b)
        gap = (c[ok] - b[ok]) / np.abs(b[ok]) if ok.any() else np.array([np.nan])
        lines.append(
            f"| {v.horizon} | {v.solver}: {v.label} | {'cold' if v.cold else 'warm'} | {r['build_s']:.2f} | "
            f"{r['median_ms']:.2f} | {r['p95_ms']:.2f} | {r['cpu_median_ms']:.2f} | {r['cpu_p95_ms']:.2f} | "
            f"{r['solves_per_step']:.2f} | {r['failures']} | {r['capped']} | {r['grid_wins']} | {r['fallbacks']} | "
            f"{np.median(gap):.1e} | {np.max(gap):.1e} |")
    md = "\n".join(lines) + "\n"
    print(md)
    if args.out is not None:
        problem = write_output(args.out, md, "--out")
        if problem:
            print(f"{ap.prog}: error: {problem}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
