"""Does terminal arrival's choice hold on fresh scenarios? (issue 35: the selection's own noise)

Flies the rollout planner's missions (``--seed`` .. ``--seed + --runs - 1``, strategy adaptive) and,
at every decision where terminal arrival
(:meth:`momp_opt.mission.rollout.RolloutPlanner.terminal_arrival`) chose to deviate from approaching
at once (a tour, with ``planner.rollout.arrival_detours`` a detour, with
``planner.rollout.arrival_planned`` the planned path), scores the same policies again from the same
belief on ``--fresh`` new truths and noise drawn independently of the decision's. For the chosen
policy it prints the mean improvement over approaching at once (m of true final distance plus the
time cost) on the decision's own K scenarios, which selected it, and on the fresh ones, which did
not: a choice that is real keeps its improvement on fresh scenarios; a choice that is the best of
many noisy scores (the winner's curse) loses it. Also the share of those choices whose fresh
improvement is negative (the choice was worse than approaching at once); for a detour or the planned
path, its fresh improvement over the choice the tours alone would have made (the safeguard over the
tours' rows: a tour or approaching at once), and how often the next decision's detour heads the
other way (a heading more than 90 deg from this one's: the receding-horizon flight then zig-zags
instead of flying any scored policy). BLAS is held to one thread
(:func:`momp_opt.process.configure_process`).

Usage::

    .venv/bin/python benchmarks/terminal_selection.py [--config configs/paper_experiment.toml] [--runs 10]
        [--seed 0] [--estimator ieks] [--fresh 64] [--set TABLE.FIELD=VALUE ...]
"""

from __future__ import annotations

import argparse
import math
import os
import time

from momp_opt.process import configure_process


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/paper_experiment.toml")
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--estimator", default="ieks")
    parser.add_argument("--fresh", type=int, default=64, help="fresh scenarios per re-scored decision (default: 64)")
    parser.add_argument("--set", action="append", default=[], metavar="TABLE.FIELD=VALUE")
    args = parser.parse_args(argv)
    configure_process()
    import numpy as np

    from momp_opt.config import load_scenario_with
    from momp_opt.mission import run_mission
    from momp_opt.mission.rollout import RolloutPlanner

    sc = load_scenario_with(args.config, [f"estimator.kind={args.estimator}", *args.set])
    s = sc.planner.rollout
    n_tours = s.arrival_tours + 1
    started, cpu0 = time.perf_counter(), time.process_time()
    rows = []  # (kind, in-sample improvement, fresh improvement, fresh improvement over the tours' choice)
    reversals, consecutive = 0, 0
    for seed in range(args.seed, args.seed + args.runs):
        planner = RolloutPlanner(sc)
        decide = planner.decide
        kept = []

        def spy(problem, k, decide=decide, kept=kept, planner=planner):
            d = decide(problem, k)
            if d.arrival_costs is not None and (d.tour or d.detour is not None or d.planned):
                n_end = max(1, int(math.ceil((sc.timeout - k * sc.T) / planner.sc_r.T - 1e-9)))
                # the plan the decision scored (a later search replaces it)
                ref = (planner.planned.reference(k, n_end, s.stride)
                       if planner.planned is not None and planner.planned.has_plan else None)
                kept.append((problem, k, d, ref))
            return d

        planner.decide = spy
        run_mission(sc, "adaptive", seed, planner=planner)
        for (_, k0, d0, _), (_, k1, d1, _) in zip(kept, kept[1:], strict=False):
            if d0.detour is not None and d1.detour is not None and k1 - k0 == s.epoch_steps:
                consecutive += 1
                h0 = d0.detour - _position(kept, k0)
                h1 = d1.detour - _position(kept, k1)
                reversals += float(np.dot(h0, h1)) < 0.0
        for problem, k, d, ref in kept:
            best = int(np.argmin(d.arrival_costs[1:].mean(axis=1) - d.arrival_costs[0].mean())) + 1
            own = float(np.mean(d.arrival_costs[best] - d.arrival_costs[0]))
            remaining = sc.timeout - k * sc.T
            n_end = max(1, int(math.ceil(remaining / planner.sc_r.T - 1e-9)))
            rng = np.random.default_rng(np.random.SeedSequence([2**31 - 1, seed, k]))  # apart from every decision's
            truths = planner.draw_truths(problem, rng, args.fresh)
            m = sc.n_sops
            xi = rng.standard_normal((args.fresh, n_end, 6 + 2 * (m + 1)))
            eps = rng.standard_normal((args.fresh, n_end, m + 1))
            anchor0 = np.asarray(problem.anchor_state, dtype=float).copy()
            anchor0[2] -= sc.T * anchor0[3]
            targets = planner.detour_targets(problem.mean, anchor0, remaining)
            incumbent = None
            if d.arrival_costs.shape[0] > n_tours + targets.shape[0] + (ref is not None):  # arrival_incumbent
                at = n_tours + targets.shape[0]
                point = d.arrival_targets[at]
                incumbent = (None if np.isnan(point[0]) else point, int(d.arrival_steps[at]))
            costs, _, _ = planner.terminal_arrival(planner._strategy(problem), problem.mean, problem.cov, anchor0,
                                                   truths, xi, eps, remaining, targets, incumbent, ref)
            fresh = float(np.mean(costs[best] - costs[0]))
            tours_choice = planner._safeguard(d.arrival_costs[:n_tours])
            kind = "planned" if d.planned else "tour" if np.isnan(d.arrival_targets[best, 0]) else "detour"
            rows.append((kind, own, fresh, float(np.mean(costs[best] - costs[tours_choice]))))
    wall, cpu = time.perf_counter() - started, time.process_time() - cpu0
    print(f"{sc.name}, {args.estimator}, seeds {args.seed}..{args.seed + args.runs - 1}, K = {s.scenarios}, "
          f"z = {s.safeguard_z}, {n_tours} tours, detours {list(s.arrival_detours)}; fresh K = {args.fresh}")
    print("chosen  decisions  mean improvement on its own K [m]  on fresh scenarios [m]  fresh worse than now"
          "  fresh improvement over the tours' choice [m]")
    for kind in ("tour", "detour", "planned"):
        r = [(o, f, v) for k_, o, f, v in rows if k_ == kind]
        if not r:
            continue
        own, fresh, vs = np.array(r).T
        print(f"{kind:7s} {len(r):9d}  {-own.mean():33.1f}  {-fresh.mean():22.1f}  {np.mean(fresh > 0) * 100:19.0f} %"
              + (f"  {-vs.mean():44.1f}" if kind in ("detour", "planned") else ""))
    if consecutive:
        print(f"detour followed by a detour at the next decision: {consecutive}; heading the other way: "
              f"{reversals} ({reversals / consecutive * 100:.0f} %)")
    print(f"{wall:.0f} s wall, {cpu:.0f} s CPU, load {os.getloadavg()[0]:.2f}")
    return 0


def _position(kept, k):
    """The estimated position of the kept decision at step k."""
    return next(p.mean[:2] for p, k_, _ in kept if k_ == k)


if __name__ == "__main__":
    raise SystemExit(main())
