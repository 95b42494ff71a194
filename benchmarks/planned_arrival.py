"""A probe for issue 35: plan the whole mission for its final information, then fly it in closed loop.

Arrival documents (docs/results/arrival.md § (f)) that the best path the reachability search finds
for Table III would end a median 49.0-50.6 m from the waypoint, *if* it were flown with a
consistent estimate that ends at its planned point. This plugin measures what that path gives in
the mission's own closed loop, with the mission's estimator, so the gap between the open-loop
bound and a flown mission is a measured figure, not a guess.

The planner ``planned-arrival`` (registered by importing this file, ``--plugin``):

1. at the first step of a mission (k = 0), on the mission's own belief x_hat(0|0), Sigma(0|0)
   (never the truth), searches the arrival at the timeout with the reachability study's method:
   the route family of :func:`momp_opt.studies.reachability.route_family`, ranked by the block
   rollout, the best ``STARTS`` of them as starts of the arrival NLP
   (:meth:`~momp_opt.solvers.long_horizon.LongHorizonPlanner.solve_arrival`), every candidate
   scored by d* of (42) under the per-step recursion (13)-(14); keeps the smallest;
2. re-plans the same way from the current belief every ``REPLAN_S`` seconds (0: never), arrival
   still at the timeout, the NLP warm-started from the remaining part of the stored plan;
3. between re-plans tracks the stored plan's step-level positions and velocities with the
   estimate: u = u_ff + w^2 (r_ref - r_hat) + 2 w (v_ref - v_hat), projected onto (8)/(41)
   (|u| <= a_max, ||v_hat + T u|| <= v_limit); the braking input where no input satisfies (8).

Usage::

    momp mc configs/paper_experiment.toml --plugin benchmarks/planned_arrival.py --solver planned-arrival \
        --strategies adaptive --runs 100 --estimator ieks --out results/t3_planned
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from momp_opt import criteria
from momp_opt.config import Scenario
from momp_opt.models import POS, VEL, SystemModel
from momp_opt.solvers.base import PlanningProblem, PlanResult, register_planner
from momp_opt.solvers.long_horizon import LongHorizonPlanner
from momp_opt.studies.reachability import exact_rollout, median_true_distance, route_family

#: Block length of the plan, s (the reachability study's ``--block 5``).
BLOCK_S = float(os.environ.get("PLANNED_BLOCK", "5"))
#: Arrival NLP solves per (re-)plan.
STARTS = int(os.environ.get("PLANNED_STARTS", "4"))
#: Re-plan period, s (0: plan once at k = 0).
REPLAN_S = float(os.environ.get("PLANNED_REPLAN", "0"))
#: Natural frequency of the tracking law, rad/s.
OMEGA = float(os.environ.get("PLANNED_OMEGA", "0.15"))
#: Where each search appends one JSON line (seed, t, what was chosen, its predicted d* and median
#: true distance at the timeout); unset: nowhere.
LOG = os.environ.get("PLANNED_LOG")


class PlannedArrival:
    """The arrival at the timeout planned on the belief, tracked with the estimate (module docstring)."""

    def __init__(self, scenario: Scenario, model: SystemModel | None = None):
        self.scenario = scenario
        self.model = model if model is not None else SystemModel.from_scenario(scenario)
        self.name = "planned-arrival"
        self._planners: dict[int, LongHorizonPlanner] = {}
        self.reset()

    def reset(self) -> None:
        self._r_ref: np.ndarray | None = None
        self._v_ref: np.ndarray | None = None
        self._u_ref: np.ndarray | None = None
        self._k0 = 0
        self._next_replan = math.inf
        self.plans = 0

    def _planner(self, blocks: int) -> LongHorizonPlanner:
        lh = self._planners.get(blocks)
        if lh is None:
            sc = self.scenario.with_planner(long_horizon={"horizon": blocks * BLOCK_S, "block": BLOCK_S,
                                                          "replan": BLOCK_S})
            lh = self._planners[blocks] = LongHorizonPlanner(sc, model=self.model)
        return lh

    def _search(self, problem: PlanningProblem, k: int) -> None:
        """Store the most certifiable arrival at the timeout from this belief (module docstring, 1-2)."""
        sc = self.scenario
        blocks = int(math.floor((sc.timeout - k * sc.T) / BLOCK_S + 1e-9))
        if blocks < 2:
            self._next_replan = math.inf
            return
        lh = self._planner(blocks)
        routes = route_family(lh, problem)
        r, Sig = lh.rollout(problem, routes)
        eta = criteria.eta_alpha(sc.alpha)
        proxy = np.sum((r[:, -1] - sc.waypoint) ** 2, axis=-1) + eta * criteria.lambda_max(Sig[:, -1])
        starts = [routes[i] for i in np.argsort(proxy)[:STARTS]]
        cands, origin = [routes], ["direct", "loiter"] + ["route"] * (routes.shape[0] - 2)
        if self._u_ref is not None:  # the remaining part of the stored plan, block-averaged
            i = k - self._k0
            rest = self._u_ref[i:i + blocks * lh.K]
            if rest.shape[0] == blocks * lh.K:
                warm = lh.repair(problem, rest.reshape(blocks, lh.K, 2).mean(axis=1), capped=True)
                starts.insert(0, warm)
                cands.append(warm[None])
                origin.append("stored")
        for start in starts:
            U = lh.solve_arrival(problem, start, blocks - 1, capped=True)
            if U is not None:
                cands.append(U[None])
                origin.append("nlp")
        cands = np.concatenate(cands)
        viol = lh.violation(problem, cands, capped=True)
        r, Sig = exact_rollout(lh, problem, cands)
        dstar = np.asarray(criteria.certified_radius(np.ones((len(cands), 1)), r[:, -1][:, None],
                                                     Sig[:, -1][:, None], sc.waypoint, sc.alpha))
        dstar = np.where(viol <= 0.0, dstar, np.inf)
        b = int(np.argmin(dstar))
        U = cands[b]
        if LOG:
            offset = r[b, -1] - np.asarray(sc.waypoint, dtype=float)
            line = {"seed": problem.seed, "t": k * sc.T, "chosen": origin[b], "d_star": float(dstar[b]),
                    "median_distance": median_true_distance(offset, Sig[b, -1], draws=2000)}
            with open(LOG, "a") as fh:
                fh.write(json.dumps(line) + "\n")
        steps = np.repeat(U, lh.K, axis=0)  # (blocks K, 2) per-step accelerations
        rr = lh.step_positions(problem.mean, U)
        vv = problem.mean[VEL] + sc.T * np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)[:-1]])
        self._r_ref, self._v_ref, self._u_ref, self._k0 = rr, vv, steps, k
        self._next_replan = k * sc.T + REPLAN_S if REPLAN_S > 0 else math.inf
        self.plans += 1

    def plan(self, problem: PlanningProblem) -> PlanResult:
        sc = self.scenario
        k = int(problem.k or 0)
        r, v = problem.mean[POS], problem.mean[VEL]
        if k == 0:
            self.reset()
        # no plan satisfies (8) from a speed above the limit: brake (the loop's own rule) until one can
        speed_ok = float(np.hypot(*v)) <= problem.v_limit
        if (self._r_ref is None and speed_ok and self.plans == 0) or k * sc.T >= self._next_replan - 1e-9:
            self._search(problem, k)
        if self._r_ref is None:
            a, th = criteria.braking_input(v, sc.T, sc.a_max)
            return PlanResult(float(a), float(th), math.nan, feasible=speed_ok)
        i = k + 1 - self._k0
        if self._r_ref is not None and i < self._r_ref.shape[0]:
            r_ref, v_ref, u_ff = self._r_ref[i], self._v_ref[i], self._u_ref[i - 1]
        else:  # past the plan: hold at the estimated waypoint
            r_ref, v_ref, u_ff = np.asarray(sc.waypoint, float), np.zeros(2), np.zeros(2)
        # the error one step ahead under the feed-forward input
        r1 = r + sc.T * v + 0.5 * sc.T ** 2 * u_ff
        v1 = v + sc.T * u_ff
        u = u_ff + OMEGA ** 2 * (r_ref - r1) + 2.0 * OMEGA * (v_ref - v1)
        n = float(np.hypot(*u))
        if n > sc.a_max:
            u = u * (sc.a_max * (1 - 1e-12) / n)
        vn = v + sc.T * u
        s = float(np.hypot(*vn))
        lim = problem.v_limit * (1 - 1e-12)
        feasible = True
        if s > lim:  # the largest speed within (8) along the wanted velocity
            u2 = (vn * (lim / s) - v) / sc.T
            if float(np.hypot(*u2)) <= sc.a_max:
                u = u2
            else:
                a, th = criteria.braking_input(v, sc.T, sc.a_max)
                u = a * np.array([math.cos(th), math.sin(th)])
                feasible = bool(np.hypot(*(v + sc.T * u)) <= problem.v_limit)
        a = float(np.hypot(*u))
        return PlanResult(a, float(math.atan2(u[1], u[0])) if a > 0 else 0.0, math.nan, feasible=feasible)


@register_planner("planned-arrival", replace=True)
def make(name: str, scenario: Scenario, horizon: int = 1, model: SystemModel | None = None) -> PlannedArrival:
    return PlannedArrival(scenario, model=model)
