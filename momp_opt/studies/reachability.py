"""Reachability of the certificate under exact linearisation: how early can (42) hold at the waypoint? (issue 12)

For each arrival time t_a this study searches for the block inputs that bring the UAV to the
waypoint at t_a with the smallest certified radius d* of (42), when the EKF is linearised about
the true state (the ``oracle-ekf`` of :mod:`momp_opt.estimation.oracle`). Then the covariance is a
deterministic function of the path alone (it does not depend on the measurement values or on the
mission seed), the maximum-likelihood-observation assumption of belief-space planning is exact
for the covariance, and the estimate is taken to follow the plan (its mean at the planned
position). So the question "how early can an honest certificate hold?" has one answer per
scenario, and this study brackets it:

- **reachable (constructive):** a path found that satisfies (8)/(41) at every T-step and has
  d*(t_a) <= d proves the certificate reachable at t_a (for that covariance recursion, exactly:
  the per-step EKF recursion of (13)-(14), H at each step's planned position);
- **not found:** the smallest d* over the searched paths. Not a proof: the search is local
  (route primitives, then the arrival NLP of
  :meth:`~momp_opt.solvers.long_horizon.LongHorizonPlanner.solve_arrival` from the best of them);
- **proven lower bound:** :func:`~momp_opt.solvers.long_horizon.lambda_max_lower_bound` (every SOP
  and clock known, no process noise, isotropic information) bounds lambda_max from below for every
  path; where sqrt(eta_alpha lambda_lb) > d no path certifies at t_a.

The route primitives are those of the long-horizon planner (direct, loiter, via each unknown SOP)
and via points on circles of ``ROUTE_RADII`` around the waypoint at ``ROUTE_ANGLES`` bearings;
the block rollout ranks them, the best ``--starts`` seed the arrival NLP. With
``--greedy-seeds N`` the paths greedy adaptive MOMP flew (with ``oracle-ekf``) on seeds 0 .. N-1,
block-averaged, seed it too: the paper's information tour is then among the starts. Every
candidate and answer is scored with the exact per-step recursion. The UAV flies as adaptive MOMP
does: (8) with the speed cap (41).

Also reported: the probability that a UAV whose consistent estimate sits at the planned arrival
point is truly within d (``within_d``, from 20,000 fixed draws of N(0, Sigma_r)): what a
best-effort planner that ends there could reach at most in the simulated Table III.

With ``--family SWEEP.toml`` the search runs on every environment of the sweep's random family
(e.g. ``configs/sweeps/environments.toml``) instead of one scenario, one row per environment and
arrival time, and the summary counts the environments certifiable by the timeout (found) and those
proven not certifiable (the bound's radius above d at the last arrival time).

Usage::

    momp study reachability [--config configs/paper_sim.toml | --family SWEEP.toml]
        [--arrivals 40,60,80,100,120] [--starts 8] [--iterations 60] [--block 1]
        [--set TABLE.FIELD=VALUE ...] [--json PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from momp_opt import criteria
from momp_opt.config import (
    ConfigError,
    Scenario,
    apply_assignments,
    load_scenario_with,
    scenario_from_dict,
    scenario_to_dict,
)
from momp_opt.estimation.ekf import joseph_update, linearize_pseudoranges_stacked
from momp_opt.io import dumps_json
from momp_opt.mission import run_mission
from momp_opt.mission.step import next_anchor_state
from momp_opt.mission.tours import applied_accelerations
from momp_opt.mission.truth import initial_truth, prior_covariance
from momp_opt.models import POS, SystemModel
from momp_opt.solvers.base import PlanningProblem
from momp_opt.solvers.long_horizon import LongHorizonPlanner, lambda_max_lower_bound
from momp_opt.solvers.planned_arrival import (  # noqa: F401  (route_family, exact_rollout: re-exported)
    ROUTE_ANGLES,
    ROUTE_RADII,
    block_average,
    exact_rollout,
    route_family,
    search_arrival,
)
from momp_opt.strategies import Strategy
from momp_opt.studies import HelpFormatter, check_output_file, runs_problem, write_output
from momp_opt.study.spec import load_sweep

#: Fixed draws behind ``within_d``.
WITHIN_DRAWS = 20_000


def truth_linearised_start(scenario: Scenario, model: SystemModel | None = None) -> PlanningProblem:
    """The first planning problem of an adaptive-MOMP mission when the EKF is linearised about the truth.

    The mean is the true joint state x(0); the covariance is the prior Sigma(0|-1) after the first
    pseudorange update (14) with H = H(x(0)) (as ``oracle-ekf`` does); the speed limit is adaptive
    MOMP's (41) at the true position.
    """
    sc = scenario
    model = model if model is not None else SystemModel.from_scenario(sc)
    x0 = initial_truth(sc).astype(float)
    anchor = np.asarray(sc.anchor.state, dtype=float)
    _, H = linearize_pseudoranges_stacked(model, x0[None], anchor[None])
    # the innovation is zero: only the covariance matters here, and the mean stays at the truth
    _, P, _ = joseph_update(x0, prior_covariance(sc), np.zeros(sc.n_sops + 1), H[0],
                            np.diag(sc.measurement_variances))
    v_limit = Strategy.from_name("adaptive", sc).velocity_limit(x0[POS])
    return PlanningProblem(x0, P, next_anchor_state(anchor, sc.T), 0.0, 1.0, v_limit, speed_capped=True)


def _true_distances(offset: np.ndarray, Sigma_r: np.ndarray, draws: int) -> np.ndarray:
    """||offset + e|| for ``draws`` fixed draws e ~ N(0, Sigma_r) (the same draws for every call)."""
    z = np.random.default_rng(0).standard_normal((draws, 2))
    w, V = np.linalg.eigh(0.5 * (Sigma_r + Sigma_r.T))
    e = (z * np.sqrt(np.clip(w, 0.0, None))) @ V.T
    return np.hypot(*(offset + e).T)


def within_probability(offset: np.ndarray, Sigma_r: np.ndarray, d: float, draws: int = WITHIN_DRAWS) -> float:
    """P(||offset + e|| <= d), e ~ N(0, Sigma_r), from ``draws`` fixed standard-normal draws."""
    return float(np.mean(_true_distances(offset, Sigma_r, draws) <= d))


def median_true_distance(offset: np.ndarray, Sigma_r: np.ndarray, draws: int = WITHIN_DRAWS) -> float:
    """The median of ||offset + e||, e ~ N(0, Sigma_r), m: the median true final distance of missions
    whose consistent estimate ends at ``offset`` from the waypoint with position covariance Sigma_r
    (the figure issue 35's Table III target is stated in), from the draws of :func:`within_probability`."""
    return float(np.median(_true_distances(offset, Sigma_r, draws)))


def greedy_paths(scenario: Scenario, seeds: list[int], model: SystemModel | None = None) -> list[np.ndarray]:
    """The inputs (steps, 2) that greedy adaptive MOMP (the grid) flew with ``oracle-ekf``, one per seed.

    The paper's information tour, as starts for the arrival NLP: each mission is flown to its own
    end (declared or timeout) and its applied accelerations a (cos theta, sin theta) returned.
    """
    sc = scenario.replace(estimator=dataclasses.replace(scenario.estimator, kind="oracle-ekf"))
    return [applied_accelerations(run_mission(sc, "adaptive", seed, model=model).record) for seed in seeds]


def best_arrival(scenario: Scenario, arrival: float, starts: int = 8, iterations: int = 60, block: float = 1.0,
                 model: SystemModel | None = None,
                 paths: Sequence[np.ndarray] = ()) -> dict:
    """The most certifiable arrival at the waypoint at ``arrival`` seconds found (module docstring).

    Returns
    -------
    dict with ``arrival_s``; ``d_star`` (m) of (42) at the arrival, the mean at the planned point;
    ``lambda_max`` (m^2) and ``distance`` (m, planned point to waypoint) there; ``certifiable``
    (d_star <= d); ``lambda_lower_bound`` (m^2, proven, any path) and its radius
    ``lower_bound_radius`` = sqrt(eta_alpha lambda_lb); ``within_d``; ``median_distance`` (m,
    :func:`median_true_distance`); ``found_by`` (``nlp``,
    ``route`` or ``greedy``); ``nlp_solves``, ``nlp_failures``; ``violation`` (largest of (8)/(41) over the
    T-steps, <= 0); ``inputs`` (M, 2) block accelerations, m/s^2; ``seconds`` (wall).
    """
    started = time.perf_counter()
    sc = scenario.with_planner(long_horizon={"horizon": arrival, "block": block, "replan": block})
    model = model if model is not None else SystemModel.from_scenario(sc)
    planner = LongHorizonPlanner(sc, model=model)
    problem = truth_linearised_start(sc, model)
    eta = criteria.eta_alpha(sc.alpha)
    extra = [("greedy", planner.repair(problem, block_average(path, planner.K, planner.M), capped=True))
             for path in paths]
    found = search_arrival(planner, problem, starts, iterations, extra)
    ends, covs, dstar, viol = found.ends, found.covs, found.d_star, found.violation
    b = found.best
    steps = int(round(arrival / sc.T))
    lb = float(lambda_max_lower_bound(problem.cov, planner.R, sc.T, steps)[-1])
    offset = ends[b] - np.asarray(sc.waypoint)
    return {"arrival_s": arrival, "d_star": float(dstar[b]), "lambda_max": float(criteria.lambda_max(covs[b])),
            "distance": float(np.hypot(*offset)), "certifiable": bool(dstar[b] <= sc.d),
            "lambda_lower_bound": lb, "lower_bound_radius": math.sqrt(eta * lb),
            "within_d": within_probability(offset, covs[b], sc.d),
            "median_distance": median_true_distance(offset, covs[b]), "found_by": found.origin[b],
            "nlp_solves": found.nlp_solves, "nlp_failures": found.nlp_failures, "violation": float(viol[b]),
            "inputs": found.inputs[b].tolist(), "seconds": time.perf_counter() - started}


def _arrivals(text: str, sc: Scenario, block: float) -> list[float]:
    out = []
    for item in text.split(","):
        if not item.strip():
            continue
        try:
            t = float(item)
        except ValueError:
            raise ValueError(f"--arrivals: {item.strip()!r} is not a number of seconds") from None
        k = round(t / block) if block > 0 else 0
        if not (math.isfinite(t) and t > 0 and k >= 1 and abs(k * block - t) <= 1e-9 * max(1.0, t)):
            raise ValueError(f"--arrivals: {item.strip()} s must be a positive multiple of --block {block:g} s")
        if t > sc.timeout:
            raise ValueError(f"--arrivals: {t:g} s is beyond scenario.timeout = {sc.timeout:g} s")
        out.append(t)
    if not out:
        raise ValueError("--arrivals: give at least one arrival time, e.g. --arrivals 60,80")
    return out


def _scenarios(args: argparse.Namespace) -> list[tuple[int | None, Scenario]]:
    """(environment index or None, scenario) pairs to search, ``--set`` applied, all validated."""
    if args.family is None:
        return [(None, load_scenario_with(args.config, args.set))]
    spec = load_sweep(args.family)
    envs = {c.environment: c.scenario for c in spec.cells if c.environment is not None}
    if not envs:
        raise ValueError(f"--family: {args.family} has no [family] table of environments")
    return [(i, scenario_from_dict(apply_assignments(scenario_to_dict(envs[i]), args.set), source=envs[i].source))
            for i in sorted(envs)]


def _print_rows(rows: list[dict], family: bool) -> None:
    env = "| environment " if family else ""
    print(f"{env}| arrival [s] | best d* found [m] | lambda_max [m^2] | distance [m] | certifiable | found by | "
          "proven lambda_max >= [m^2] | radius bound [m] | P(within d) | median distance [m] |")
    print(("|---:" if family else "") + "|---:|---:|---:|---:|---|---|---:|---:|---:|---:|")
    for r in rows:
        e = f"| {r['environment']} " if family else ""
        print(f"{e}| {r['arrival_s']:g} | {r['d_star']:.1f} | {r['lambda_max']:.1f} | {r['distance']:.1f} | "
              f"{'yes' if r['certifiable'] else 'no'} | {r['found_by']} | {r['lambda_lower_bound']:.3g} | "
              f"{r['lower_bound_radius']:.2f} | {r['within_d']:.3f} | {r['median_distance']:.1f} |")


def main(argv: list[str] | None = None) -> int:
    """``momp study reachability`` (options: ``--help``)."""
    p = argparse.ArgumentParser(prog="momp study reachability", description=__doc__,
                                formatter_class=HelpFormatter)
    p.add_argument("--config", default="configs/paper_sim.toml", help="scenario TOML (default: %(default)s)")
    p.add_argument("--family", default=None, help="a sweep TOML with a [family] table: search every environment")
    p.add_argument("--arrivals", default="40,60,80,100,120", help="arrival times, s (default: %(default)s)")
    p.add_argument("--starts", type=int, default=8, help="arrival NLP solves per arrival time (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=60, help="SQP iterations per solve (default: %(default)s)")
    p.add_argument("--block", type=float, default=1.0, help="block length, s (default: %(default)s)")
    p.add_argument("--greedy-seeds", type=int, default=0,
                   help="also start the NLP from the paths greedy adaptive MOMP flew with oracle-ekf on seeds "
                        "0 .. N-1 (default: %(default)s)")
    p.add_argument("--set", action="append", default=[], metavar="TABLE.FIELD=VALUE",
                   help="other scenario fields (repeatable)")
    p.add_argument("--json", default=None, help="also write the numbers to this file (must not exist)")
    args = p.parse_args(argv)
    try:
        scenarios = _scenarios(args)
        if args.starts < 0:
            raise ValueError(f"--starts: must be >= 0, got {args.starts}")
        if args.iterations < 1:
            raise ValueError(f"--iterations: must be >= 1, got {args.iterations}")
        if args.greedy_seeds < 0:
            raise ValueError(f"--greedy-seeds: must be >= 0, got {args.greedy_seeds}")
        problem = runs_problem(args.greedy_seeds, "--greedy-seeds", minimum=0)  # seeds 0 .. N-1, each a mission
        if problem:
            raise ValueError(problem)
        arrivals = {}
        for env, sc in scenarios:
            arrivals[env] = _arrivals(args.arrivals, sc, args.block)
            for t in arrivals[env]:  # every planner setting is checked before any search runs
                LongHorizonPlanner(sc.with_planner(long_horizon={"horizon": t, "block": args.block,
                                                                 "replan": args.block}))
        if args.json is not None and Path(args.json).exists():
            raise ValueError(f"--json: {args.json} exists; choose a new file (nothing is overwritten)")
        problem = None if args.json is None else check_output_file(args.json, "--json")
        if problem:  # before any search runs, not when the numbers are written
            raise ValueError(problem)
    except (ConfigError, ValueError) as exc:
        print(f"momp study reachability: error: {exc}", file=sys.stderr)
        return 2
    rows, summary = [], []
    family = args.family is not None
    for env, sc in scenarios:
        model = SystemModel.from_scenario(sc)
        paths = greedy_paths(sc, list(range(args.greedy_seeds)), model)
        got = [{"environment": env, **best_arrival(sc, t, args.starts, args.iterations, args.block, model, paths)}
               for t in arrivals[env]]
        rows += got
        eta = criteria.eta_alpha(sc.alpha)
        first = next((r["arrival_s"] for r in got if r["certifiable"]), None)
        summary.append({"environment": env, "scenario": sc.name, "d": sc.d, "lambda_needed": sc.d ** 2 / eta,
                        "earliest_certifiable_s": first,
                        "proven_not_certifiable": bool(got[-1]["lower_bound_radius"] > sc.d)})
        if not family:
            print(f"{sc.name}: d = {sc.d:g} m, alpha = {sc.alpha:g}; (42) at the waypoint needs lambda_max <= "
                  f"d^2 / eta_alpha = {sc.d ** 2 / eta:.1f} m^2")
    _print_rows(rows, family)
    if family:
        found = sum(s["earliest_certifiable_s"] is not None for s in summary)
        proven = sum(s["proven_not_certifiable"] for s in summary)
        print(f"environments certifiable by {max(max(a) for a in arrivals.values()):g} s (found): {found} of "
              f"{len(summary)}; proven not certifiable: {proven}")
    else:
        first = summary[0]["earliest_certifiable_s"]
        print(f"earliest certifiable arrival found: {'none' if first is None else f'{first:g} s'}")
    if args.json is not None:
        problem = write_output(args.json, dumps_json({
            "source": str(Path(args.family if family else args.config).resolve()), "settings": args.set,
            "starts": args.starts, "greedy_seeds": args.greedy_seeds, "iterations": args.iterations,
            "block_s": args.block, "rows": rows,
            "summary": summary, "platform": platform.platform(), "python": sys.version.split()[0]}), "--json")
        if problem:
            print(f"momp study reachability: error: {problem}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
