"""Solver comparison on identical recorded beliefs: input grids of five resolutions vs greedy IPOPT / SQP.

Usage (from the repository root)::

    .venv/bin/python studies/solver_comparison.py [--config configs/paper_sim.toml] [--states 240]
        [--seeds 0-5] [--block 5] [--timeout SECONDS] [--out results/solver_comparison]
        [--beliefs PATH] [--record] [--force-record]

Two steps:

(a) **record** — fly closed-loop missions of ``--strategy`` (default adaptive MOMP) with the
    scenario's grid planner through :func:`momp_opt.mission.run_mission`, with the planner
    wrapped in a :class:`RecordingPlanner` that keeps every :class:`PlanningProblem` the loop
    posed (belief mean and covariance, next anchor state, weights, speed limit of (8)/(41)).
    From those, ``--states`` problems are sampled, half from the J2 phase (w2 > 0, indicator (48)
    failing) and half from the J1 phase (w2 = 0), spread evenly over every mission in blocks of
    ``--block`` consecutive steps (so the warm-started NLP below sees closed-loop sequences). If a
    phase does not occur (e.g. a short ``--timeout``), all states come from the other. The sample
    is saved to ``--beliefs`` (default ``OUT/beliefs.npz``) and reused when that file exists, so
    every solver and every rerun sees exactly the same states; ``--force-record`` re-records,
    ``--record`` stops after this step.

(b) **evaluate** — on every saved state: :class:`GridPlanner` at 5x24, 10x36, 20x72 (the paper
    default), 40x144 and 80x288 (n_accel x n_heading); :class:`NLPPlanner` greedy IPOPT and SQP and
    the trust-region SCP of :class:`momp_opt.solvers.scp.SCPPlanner` (cvxpy + Clarabel),
    "cold" (``reset()`` before each state: no warm start leaks between unrelated states) and "warm"
    (states replayed in their recorded order per mission, ``reset()`` only where the previous saved
    state is not the previous closed-loop step). Each ``plan`` call is timed with
    ``time.perf_counter`` (garbage collector off, after a three-state warm-up). The returned input
    is scored independently of ``PlanResult.cost``: one dense predict + update
    (:func:`momp_opt.belief.predict_update_covariance`) gives r_hat(k+1|k) and Sigma_r(k+1|k+1), hence
    w1 J1 + w2 J2 of (39); the constraint violation of (8) is max(0, a - a_max, -a) and
    max(0, ||v + T g_r(u)|| - v_limit). The relative gap of a solver on a state is
    (cost - best) / best, best being the lowest cost of any solver's input that satisfies (8)
    to 1e-6 on that state.

Outputs in ``--out``: ``results.csv`` (one row per state x solver), ``table.md`` (printed too) and
``gap_vs_time.png``. Measured runtime at the defaults on a busy 2-core machine: about 25 s (10 s of
recording, 15 s of evaluation; the evaluation alone when the beliefs file is reused).

Notes: the warm-started NLP's previous solution is its own answer at the previous recorded state,
while the recorded trajectory followed the 20x72 grid's inputs, so the warm start is slightly
"off-trajectory" compared with a closed loop driven by the NLP itself. In
:class:`NLPPlanner` the warm start is an *extra* start next to the coarse-grid starts, so the warm
variant can only match or beat the cold one on cost, at the price of one more solve.
"""

from __future__ import annotations

import argparse
import csv
import gc
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import casadi
import numpy as np

from momp_opt import belief, criteria
from momp_opt.config import ConfigError, Scenario, load_scenario
from momp_opt.mission import run_mission
from momp_opt.models import POS, VEL, SystemModel, accel_vector
from momp_opt.objectives import J1
from momp_opt.solvers.base import PlanningProblem, PlanResult
from momp_opt.solvers.grid import GridPlanner
from momp_opt.solvers.nlp import FEAS_TOL, NLPPlanner
from momp_opt.solvers.scp import SCPPlanner
from momp_opt.studies import HelpFormatter, check_destination, check_output_file

REPO = Path(__file__).resolve().parents[2]  # the checkout holding configs/ and results/
DEFAULT_CONFIG = REPO / "configs" / "paper_sim.toml"
DEFAULT_GRIDS = "5x24,10x36,20x72,40x144,80x288"
WARMUP_STATES = 3
GAP_FLOOR = 1e-12  # relative gaps below this are plotted at this value (log axis)
CSV_COLUMNS = (
    "state", "seed", "strategy", "step", "phase", "w1", "w2", "v_limit", "solver", "kind", "a", "theta",
    "cost", "j1", "j2", "reported_cost", "best_cost", "worst_cost", "gap_rel", "gap_abs", "gap_norm",
    "viol_accel", "viol_speed", "violation", "any_feasible", "feasible", "fallback", "warm_started",
    "nlp_solves", "nlp_failures", "grid_win", "time_ms",
)


# ---------------------------------------------------------------------------------------------- (a) record


class RecordingPlanner:
    """Wraps a planner and keeps a copy of every :class:`PlanningProblem` it is asked to solve.

    Parameters
    ----------
    inner : Planner
        The planner that actually plans (its answers drive the closed loop unchanged).

    Attributes
    ----------
    name : str
        The inner planner's name.
    problems : list of PlanningProblem
        One per ``plan`` call, i.e. per closed-loop step k = 0, 1, ...
    """

    def __init__(self, inner):
        self.inner = inner
        self.name = getattr(inner, "name", type(inner).__name__)
        self.problems: list[PlanningProblem] = []

    def plan(self, problem: PlanningProblem) -> PlanResult:
        """Record ``problem`` (copied) and return the inner planner's answer."""
        self.problems.append(PlanningProblem(
            np.array(problem.mean, dtype=float), np.array(problem.cov, dtype=float),
            np.array(problem.anchor_state, dtype=float), float(problem.w1), float(problem.w2),
            float(problem.v_limit),
        ))
        return self.inner.plan(problem)


def parse_seeds(text: str) -> list[int]:
    """Seeds from ``"0-5"`` or ``"1,4,7"`` (or a mix, ``"0-2,9"``).

    Parameters
    ----------
    text : str

    Returns
    -------
    list of int, in the given order without duplicates.
    """
    seeds: list[int] = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        if "-" in part:
            lo, hi = (int(x) for x in part.split("-", 1))
            seeds += list(range(lo, hi + 1))
        else:
            seeds.append(int(part))
    return list(dict.fromkeys(seeds))


def parse_grids(text: str) -> list[tuple[int, int]]:
    """Grid resolutions from ``"5x24,20x72"``.

    Parameters
    ----------
    text : str

    Returns
    -------
    list of (n_accel, n_heading)
    """
    out = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        na, nh = part.lower().split("x")
        out.append((int(na), int(nh)))
    return out


def _chunks(steps: np.ndarray, block: int) -> list[np.ndarray]:
    """Split sorted step indices into runs of consecutive steps, then into blocks of <= ``block``."""
    if steps.size == 0:
        return []
    runs = np.split(steps, np.flatnonzero(np.diff(steps) != 1) + 1)
    return [run[i : i + block] for run in runs for i in range(0, run.size, block)]


def select_blocks(steps: np.ndarray, quota: int, block: int) -> np.ndarray:
    """Pick ``quota`` of ``steps`` as evenly spread blocks of consecutive steps.

    Parameters
    ----------
    steps : (K,) sorted int
        Candidate step indices (one phase of one mission).
    quota : int
        How many to pick (all of them if there are fewer).
    block : int
        Length of the runs of consecutive steps.

    Returns
    -------
    (min(quota, K),) sorted step indices.
    """
    if quota <= 0 or steps.size == 0:
        return np.empty(0, dtype=int)
    if quota >= steps.size:
        return steps.copy()
    chunks = _chunks(steps, block)
    n_needed = min(len(chunks), -(-quota // block))
    while True:
        picks = np.unique(np.linspace(0, len(chunks) - 1, n_needed).round().astype(int))
        chosen = np.concatenate([chunks[i] for i in picks])
        if chosen.size >= quota or n_needed == len(chunks):
            break
        n_needed += 1
    return np.sort(chosen[:quota])


def _split(total: int, parts: int) -> list[int]:
    base, extra = divmod(total, parts)
    return [base + (i < extra) for i in range(parts)]


def sample_states(missions: dict[int, list[PlanningProblem]], n_states: int, block: int) -> list[tuple[int, int]]:
    """Stratified sample of (seed, step) pairs: half J2 phase (w2 > 0), half J1 phase (w2 = 0).

    Parameters
    ----------
    missions : dict seed -> list of PlanningProblem (index = step)
    n_states : int
    block : int
        Length of the runs of consecutive steps.

    Returns
    -------
    list of (seed, step), sorted by seed (in the given order) then step.
    """
    phase_steps = {
        phase: {s: np.array([k for k, p in enumerate(probs) if (p.w2 > 0.0) == phase], dtype=int)
                for s, probs in missions.items()}
        for phase in (True, False)
    }
    present = [ph for ph in (True, False) if any(v.size for v in phase_steps[ph].values())]
    chosen: dict[int, set[int]] = {s: set() for s in missions}
    for ph, quota in zip(present, _split(n_states, len(present)), strict=True):
        seeds = [s for s, v in phase_steps[ph].items() if v.size]
        # fill mission by mission; what a short mission cannot give goes to the next ones
        left = quota
        for i, s in enumerate(seeds):
            q = -(-left // (len(seeds) - i))
            got = select_blocks(phase_steps[ph][s], q, block)
            chosen[s].update(int(k) for k in got)
            left -= got.size
    return [(s, k) for s in missions for k in sorted(chosen[s])]


def record_beliefs(sc: Scenario, strategy: str, seeds: Sequence[int], n_states: int, block: int,
                   path: Path) -> dict[str, np.ndarray]:
    """Fly the missions, sample the states and save them to ``path`` (npz).

    Parameters
    ----------
    sc : Scenario
    strategy : str
    seeds : sequence of int
    n_states, block : int
        See :func:`sample_states`.
    path : Path

    Returns
    -------
    dict of arrays, as :func:`load_beliefs` returns.
    """
    missions: dict[int, list[PlanningProblem]] = {}
    for s in seeds:
        t0 = time.perf_counter()
        rec = RecordingPlanner(GridPlanner(sc))
        res = run_mission(sc, strategy, s, planner=rec, record=False)
        missions[s] = rec.problems
        n2 = sum(p.w2 > 0.0 for p in rec.problems)
        print(f"[record] seed {s}: {res.status} after {res.steps} steps ({n2} with w2 > 0), "
              f"{time.perf_counter() - t0:.1f} s", file=sys.stderr)
    picks = sample_states(missions, n_states, block)
    if len(picks) < n_states:
        print(f"[record] only {len(picks)} states available (asked for {n_states})", file=sys.stderr)
    probs = [missions[s][k] for s, k in picks]
    data = {
        "mean": np.stack([p.mean for p in probs]),
        "cov": np.stack([p.cov for p in probs]),
        "anchor_state": np.stack([p.anchor_state for p in probs]),
        "w1": np.array([p.w1 for p in probs]),
        "w2": np.array([p.w2 for p in probs]),
        "v_limit": np.array([p.v_limit for p in probs]),
        "seed": np.array([s for s, _ in picks], dtype=int),
        "step": np.array([k for _, k in picks], dtype=int),
        "strategy": np.array([strategy] * len(picks)),
        "meta_config": np.array(sc.source or sc.name),
        "meta_timeout": np.array(sc.timeout),
        "meta_seeds": np.array(list(seeds), dtype=int),
        "meta_block": np.array(block),
        "meta_requested_states": np.array(n_states),
        "meta_recording_grid": np.array([sc.planner.n_accel, sc.planner.n_heading]),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **data)
    print(f"[record] saved {len(picks)} states to {path}", file=sys.stderr)
    return data


def load_beliefs(path: Path) -> dict[str, np.ndarray]:
    """Load a beliefs file written by :func:`record_beliefs`.

    Parameters
    ----------
    path : Path

    Returns
    -------
    dict with ``mean`` (S, n), ``cov`` (S, n, n), ``anchor_state`` (S, 4), ``w1``, ``w2``,
    ``v_limit``, ``seed``, ``step`` (S,), ``strategy`` (S,) and ``meta_*`` entries.
    """
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def problems_from(data: dict[str, np.ndarray]) -> list[PlanningProblem]:
    """The saved states as :class:`PlanningProblem` objects.

    Parameters
    ----------
    data : dict
        As returned by :func:`load_beliefs`.

    Returns
    -------
    list of PlanningProblem
    """
    return [PlanningProblem(data["mean"][i], data["cov"][i], data["anchor_state"][i], float(data["w1"][i]),
                            float(data["w2"][i]), float(data["v_limit"][i])) for i in range(data["w1"].size)]


# ---------------------------------------------------------------------------------------------- (b) evaluate


@dataclass
class Scorer:
    """Independent scoring of an input on a planning problem (dense reference belief update).

    Parameters
    ----------
    scenario : Scenario
    """

    scenario: Scenario

    def __post_init__(self):
        self.model = SystemModel.from_scenario(self.scenario)
        self.R = np.diag(self.scenario.measurement_variances)

    def score(self, problem: PlanningProblem, a: float, theta: float) -> dict[str, float]:
        """Cost w1 J1 + w2 J2 of (39) and the violations of (8) for the input (a, theta).

        Parameters
        ----------
        problem : PlanningProblem
        a, theta : float

        Returns
        -------
        dict with ``cost``, ``j1``, ``j2``, ``viol_accel``, ``viol_speed``, ``violation``.
        """
        sc = self.scenario
        x_pred, P_post = belief.predict_update_covariance(
            self.model, problem.mean, problem.cov, a, theta, problem.anchor_state, self.R)
        j1 = float(J1(x_pred[POS], sc.waypoint))
        j2 = float(np.trace(P_post[POS, POS]))
        v_next = float(criteria.next_speed(problem.mean[VEL], accel_vector(a, theta), sc.T))
        va = max(0.0, a - sc.a_max, -a)
        vs = max(0.0, v_next - problem.v_limit)
        return {"cost": problem.w1 * j1 + problem.w2 * j2, "j1": j1, "j2": j2, "viol_accel": va,
                "viol_speed": vs, "violation": max(va, vs)}

    def any_feasible(self, problem: PlanningProblem) -> bool:
        """Whether some input satisfies (8): the braking input (least next speed) does."""
        sc = self.scenario
        a, th = criteria.braking_input(problem.mean[VEL], sc.T, sc.a_max)
        return bool(criteria.next_speed(problem.mean[VEL], accel_vector(a, th), sc.T) <= problem.v_limit)


def _timed_pass(planner, problems: list[PlanningProblem], before) -> list[tuple[PlanResult, float, dict]]:
    """Plan every problem once; ``before(i)`` runs untimed before state i. Returns (result, seconds, stats delta)."""
    out = []
    stats = getattr(planner, "stats", None)
    gc.disable()
    try:
        for i, p in enumerate(problems):
            before(i)
            s0 = (stats.solves, stats.failures, stats.grid_wins) if stats is not None else (0, 0, 0)
            t = time.perf_counter()
            res = planner.plan(p)
            dt = time.perf_counter() - t
            s1 = (stats.solves, stats.failures, stats.grid_wins) if stats is not None else (0, 0, 0)
            out.append((res, dt, {"nlp_solves": s1[0] - s0[0], "nlp_failures": s1[1] - s0[1],
                                  "grid_win": s1[2] - s0[2]}))
    finally:
        gc.enable()
    return out


def warm_flags(seed: np.ndarray, step: np.ndarray) -> np.ndarray:
    """True where state i is the closed-loop successor of state i - 1 (same mission, next step)."""
    flags = np.zeros(seed.size, dtype=bool)
    flags[1:] = (seed[1:] == seed[:-1]) & (step[1:] == step[:-1] + 1)
    return flags


def evaluate(sc: Scenario, data: dict[str, np.ndarray], grids: Sequence[tuple[int, int]],
             nlp_solvers: Sequence[str]) -> list[dict]:
    """Run every solver on every saved state; one row per (state, solver), gaps filled in.

    Parameters
    ----------
    sc : Scenario
    data : dict
        Saved states (:func:`load_beliefs`).
    grids : sequence of (n_accel, n_heading)
    nlp_solvers : sequence of ``"ipopt"`` / ``"sqp"``

    Returns
    -------
    list of dict with the :data:`CSV_COLUMNS` keys.
    """
    problems = problems_from(data)
    # in recorded order per mission (the file is saved that way; sort anyway)
    order = np.lexsort((data["step"], data["seed"]))
    problems = [problems[i] for i in order]
    seed, step, strategy = data["seed"][order], data["step"][order], data["strategy"][order]
    idx = order
    scorer = Scorer(sc)
    any_ok = [scorer.any_feasible(p) for p in problems]
    follows = warm_flags(seed, step)
    warm_up = problems[:WARMUP_STATES]

    runs: list[tuple[str, str, list, np.ndarray]] = []
    finest: GridPlanner | None = None
    for na, nh in grids:
        label = f"grid {na}x{nh}" + (" (paper)" if (na, nh) == (20, 72) else "")
        planner = GridPlanner(sc, n_accel=na, n_heading=nh)
        if finest is None or planner.n_candidates > finest.n_candidates:
            finest = planner
        for p in warm_up:
            planner.plan(p)
        print(f"[eval] {label}: {planner.n_candidates} candidates", file=sys.stderr)
        runs.append((label, "grid", _timed_pass(planner, problems, lambda i: None), np.zeros(len(problems), bool)))
    for name in nlp_solvers:
        t0 = time.perf_counter()
        planner = SCPPlanner(sc, horizon=1) if name == "scp" else NLPPlanner(sc, name, horizon=1)
        print(f"[eval] {name}: built in {time.perf_counter() - t0:.2f} s", file=sys.stderr)
        for p in warm_up:
            planner.plan(p)
        runs.append((f"{name} cold", "nlp", _timed_pass(planner, problems, lambda i, pl=planner: pl.reset()),
                     np.zeros(len(problems), bool)))

        def before_warm(i, pl=planner):
            if not follows[i]:
                pl.reset()

        runs.append((f"{name} warm", "nlp", _timed_pass(planner, problems, before_warm), follows.copy()))

    worst = np.full(len(problems), np.nan)
    if finest is not None:  # the cost range over the finest grid's inputs satisfying (8), for gap_norm
        for i, p in enumerate(problems):
            ok = np.flatnonzero(finest.feasible(p))
            if ok.size:
                worst[i] = float(np.max(finest.costs(p, ok)))
    rows = []
    for label, kind, results, warm in runs:
        for i, (res, dt, st) in enumerate(results):
            p = problems[i]
            sc_ = scorer.score(p, res.a, res.theta)
            rows.append({
                "state": int(idx[i]), "seed": int(seed[i]), "strategy": str(strategy[i]), "step": int(step[i]),
                "phase": "J2" if p.w2 > 0.0 else "J1", "w1": p.w1, "w2": p.w2, "v_limit": p.v_limit,
                "solver": label, "kind": kind, "a": res.a, "theta": res.theta, **sc_,
                "reported_cost": res.cost, "worst_cost": worst[i], "any_feasible": int(any_ok[i]),
                "feasible": int(res.feasible), "fallback": int(res.fallback), "warm_started": int(warm[i]), **st,
                "time_ms": 1e3 * dt,
            })
    fill_gaps(rows)
    rows.sort(key=lambda r: (r["state"], [x[0] for x in runs].index(r["solver"])))
    return [{k: r[k] for k in CSV_COLUMNS} for r in rows]


def fill_gaps(rows: list[dict]) -> None:
    """Add ``best_cost``, ``gap_abs``, ``gap_rel`` and ``gap_norm`` per row.

    ``best_cost`` is the lowest cost of any row's input satisfying (8) to 1e-6 on that state;
    ``gap_rel = gap_abs / best``; ``gap_norm = gap_abs / (worst - best)``, with ``worst_cost`` the
    highest cost over the finest grid's inputs satisfying (8): the share of the achievable cost
    reduction that the solver left on the table (a scale-free measure; since one step moves the UAV
    by at most a_max T^2 / 2 = 2.5 cm, the relative gap is tiny whatever the solver).

    Parameters
    ----------
    rows : list of dict
        Modified in place.
    """
    by_state: dict[int, list[dict]] = {}
    for r in rows:
        by_state.setdefault(r["state"], []).append(r)
    for group in by_state.values():
        ok = [r["cost"] for r in group if r["violation"] <= FEAS_TOL and np.isfinite(r["cost"])]
        best = min(ok) if ok else min(r["cost"] for r in group)
        for r in group:
            r["best_cost"] = best
            r["gap_abs"] = r["cost"] - best
            r["gap_rel"] = (r["cost"] - best) / max(abs(best), 1e-300)
            spread = r["worst_cost"] - best
            r["gap_norm"] = (r["cost"] - best) / spread if np.isfinite(spread) and spread > 0.0 else float("nan")


# ---------------------------------------------------------------------------------------------- reporting


def summarize(rows: list[dict]) -> list[dict]:
    """Per-solver statistics of the rows (in the order the solvers appear).

    Parameters
    ----------
    rows : list of dict
        From :func:`evaluate`.

    Returns
    -------
    list of dict: ``solver``, ``states``, relative-gap quantiles overall and per phase, normalised-gap
    quantiles (``gap_norm`` of :func:`fill_gaps`), ``at_best`` (share of
    states within 1e-9 relative of the best), ``max_violation``, time quantiles (ms), ``failures``
    (NLP solves that failed), ``fallbacks`` (states planned by the fallback), ``infeasible``
    (states answered with ``feasible=False``), ``cost_mismatch`` (largest relative difference
    between ``PlanResult.cost`` and the independent score).
    """
    out = []
    for name in dict.fromkeys(r["solver"] for r in rows):
        mine = [r for r in rows if r["solver"] == name]
        gap = np.array([r["gap_rel"] for r in mine])
        gnorm = np.array([r["gap_norm"] for r in mine])
        gnorm = gnorm[np.isfinite(gnorm)]
        t = np.array([r["time_ms"] for r in mine])
        rep = np.array([r["reported_cost"] for r in mine])
        cost = np.array([r["cost"] for r in mine])
        ok = np.isfinite(rep)
        mism = np.abs(rep[ok] - cost[ok]) / np.maximum(np.abs(cost[ok]), 1e-300)
        phase = np.array([r["phase"] for r in mine])
        row = {
            "solver": name, "states": len(mine),
            "median_gap": float(np.median(gap)), "p95_gap": float(np.percentile(gap, 95)),
            "max_gap": float(gap.max()), "at_best": float(np.mean(gap <= 1e-9)),
            "median_gap_norm": float(np.median(gnorm)) if gnorm.size else float("nan"),
            "p95_gap_norm": float(np.percentile(gnorm, 95)) if gnorm.size else float("nan"),
            "max_violation": float(max(r["violation"] for r in mine)),
            "median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
            "failures": int(sum(r["nlp_failures"] for r in mine)),
            "fallbacks": int(sum(r["fallback"] for r in mine)),
            "infeasible": int(sum(1 - r["feasible"] for r in mine)),
            "cost_mismatch": float(mism.max()) if mism.size else float("nan"),
        }
        for ph in ("J2", "J1"):
            g = gap[phase == ph]
            row[f"median_gap_{ph}"] = float(np.median(g)) if g.size else float("nan")
            row[f"p95_gap_{ph}"] = float(np.percentile(g, 95)) if g.size else float("nan")
            row[f"median_ms_{ph}"] = float(np.median(t[phase == ph])) if g.size else float("nan")
        out.append(row)
    return out


def _f(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{x:.2f}"


def _e(x: float) -> str:
    return "-" if not np.isfinite(x) else ("0" if x == 0.0 else f"{x:.1e}")


def to_markdown(summary: list[dict], rows: list[dict], data: dict[str, np.ndarray], sc: Scenario) -> str:
    """The markdown report: the main table plus the per-phase gap table.

    Parameters
    ----------
    summary : list of dict
        From :func:`summarize`.
    rows : list of dict
    data : dict
        Saved states (for the header).
    sc : Scenario

    Returns
    -------
    str
    """
    n = int(data["w1"].size)
    n_j2 = int(np.sum(data["w2"] > 0.0))
    seeds = sorted(set(int(s) for s in data["seed"]))
    strategy = data["strategy"][0] if n else "-"
    head = (f"Solver comparison on {n} recorded beliefs of `{Path(str(data['meta_config'])).name}` "
            f"(strategy {strategy}, seeds {seeds}, timeout {float(data['meta_timeout']):g} s): "
            f"{n_j2} in the J2 phase (w2 > 0), {n - n_j2} in the J1 phase (w2 = 0). casadi {casadi.__version__}, "
            f"python {platform.python_version()}, {platform.machine()}.")
    lines = [
        head, "",
        "Gap = (cost - best) / best, cost = w1 J1 + w2 J2 recomputed by a dense predict + update; best = lowest "
        "cost over all solvers' inputs satisfying (8); at best = share of states with gap <= 1e-9. Norm. gap = "
        "(cost - best) / (worst - best), worst = highest cost over the finest grid's inputs satisfying (8), i.e. "
        "the share of the achievable one-step cost reduction that was missed. Time = one `plan` call "
        f"(perf_counter; OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}).", "",
        "| solver | states | median gap | p95 gap | max gap | at best | median / p95 norm. gap | "
        "max violation (8) | median [ms] | p95 [ms] | failures | fallbacks | infeasible |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for s in summary:
        lines.append(
            f"| {s['solver']} | {s['states']} | {_e(s['median_gap'])} | {_e(s['p95_gap'])} | {_e(s['max_gap'])} | "
            f"{100 * s['at_best']:.0f} % | {_e(s['median_gap_norm'])} / {_e(s['p95_gap_norm'])} | "
            f"{_e(s['max_violation'])} | {s['median_ms']:.2f} | {s['p95_ms']:.2f} | "
            f"{s['failures']} | {s['fallbacks']} | {s['infeasible']} |")
    lines += ["", "Relative gap (median / p95) and time by phase:", "",
              "| solver | gap, J2 phase (w2 > 0) | gap, J1 phase (w2 = 0) | median time J2 / J1 [ms] | "
              "max rel. diff. PlanResult.cost vs rescored |",
              "|---|---:|---:|---:|---:|"]
    for s in summary:
        lines.append(f"| {s['solver']} | {_e(s['median_gap_J2'])} / {_e(s['p95_gap_J2'])} | "
                     f"{_e(s['median_gap_J1'])} / {_e(s['p95_gap_J1'])} | "
                     f"{_f(s['median_ms_J2'])} / {_f(s['median_ms_J1'])} | {_e(s['cost_mismatch'])} |")
    no_feas = n - len({r["state"] for r in rows if r["any_feasible"]})
    lines += ["", f"States where no input satisfies (8) (every solver brakes): {no_feas}. "
              "failures = NLP solves that raised or did not report success; fallbacks = states the grid "
              "fallback planned; infeasible = answers with `feasible=False`."]
    return "\n".join(lines) + "\n"


def plot_gap_vs_time(rows: list[dict], summary: list[dict], path: Path) -> None:
    """Per-solver scatter of cost gap vs plan time (relative and normalised gap), median and p95 marked.

    Parameters
    ----------
    rows, summary : list of dict
    path : Path
        PNG file to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5), sharex=True)
    cmap = plt.get_cmap("tab10")
    panels = (("gap_rel", "median_gap", "p95_gap", "relative cost gap (cost - best) / best"),
              ("gap_norm", "median_gap_norm", "p95_gap_norm", "normalised gap (cost - best) / (worst - best)"))
    for ax, (key, med_key, p95_key, ylabel) in zip(axes, panels, strict=True):
        for i, s in enumerate(summary):
            mine = [r for r in rows if r["solver"] == s["solver"]]
            t = np.array([r["time_ms"] for r in mine])
            g = np.array([r[key] for r in mine])
            ok = np.isfinite(g)
            c = cmap(i % 10)
            ax.scatter(t[ok], np.maximum(g[ok], GAP_FLOOR), s=6, color=c, alpha=0.25, linewidths=0)
            if not np.isfinite(s[med_key]):
                continue
            med, p95 = max(s[med_key], GAP_FLOOR), max(s[p95_key], GAP_FLOOR)
            ax.plot([s["median_ms"], s["p95_ms"]], [med, med], color=c, lw=1.5)
            ax.plot([s["median_ms"]] * 2, [med, p95], color=c, lw=1.5)
            ax.scatter([s["median_ms"]], [med], s=60, color=c, edgecolors="k", zorder=3, label=s["solver"])
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("plan time per step [ms] (log)")
        ax.set_ylabel(f"{ylabel}\n(log; 0 shown at {GAP_FLOOR:g})")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8, loc="best")
    fig.suptitle("Greedy planners on identical beliefs: dots = states, big marker = median, "
                 "lines to the p95 time (right) and the p95 gap (up)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_csv(path: Path, rows: list[dict]) -> None:
    """Write the rows with the :data:`CSV_COLUMNS` header."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(CSV_COLUMNS))
        w.writeheader()
        w.writerows(rows)


# ---------------------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--config", default=str(DEFAULT_CONFIG))
    p.add_argument("--strategy", default="adaptive")
    p.add_argument("--seeds", default="0-5", help="missions to record, e.g. 0-5 or 1,4,7")
    p.add_argument("--states", type=int, default=240, help="number of states to sample (recording only)")
    p.add_argument("--block", type=int, default=5, help="length of the runs of consecutive steps sampled")
    p.add_argument("--timeout", type=float, default=None, help="override the scenario timeout [s]")
    p.add_argument("--grids", default=DEFAULT_GRIDS, help="n_accel x n_heading list")
    p.add_argument("--nlp", default="ipopt,sqp",
                   help="NLP solvers to evaluate, ipopt, sqp and/or scp (comma-separated, may be empty)")
    p.add_argument("--out", default="results/solver_comparison")
    p.add_argument("--beliefs", default=None, help="beliefs file (default: OUT/beliefs.npz)")
    p.add_argument("--record", action="store_true", help="only the record step (reuses an existing file)")
    p.add_argument("--force-record", action="store_true", help="re-record even if the beliefs file exists")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the study.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.states < 1 or args.block < 1:
        raise SystemExit("--states and --block must be positive")
    try:  # checked before any mission is recorded
        sc = load_scenario(args.config)
        # an existing --out is reused (its beliefs file is reloaded), so only whether it can be written
        problem = check_destination(args.out, "", force=True)
        recording = args.force_record or not (Path(args.beliefs) if args.beliefs else Path(args.out) / "beliefs.npz"
                                              ).is_file()
        if not problem and args.beliefs and recording:
            problem = check_output_file(args.beliefs, "--beliefs")
        if problem:
            raise ValueError(problem)
    except (ConfigError, ValueError) as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    if args.timeout is not None:
        sc = sc.replace(timeout=float(args.timeout))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = Path(args.beliefs) if args.beliefs else out / "beliefs.npz"

    if path.is_file() and not args.force_record:
        data = load_beliefs(path)
        print(f"[record] reusing {data['w1'].size} states from {path} (--force-record to re-record)",
              file=sys.stderr)
        if int(data["meta_requested_states"]) != args.states or float(data["meta_timeout"]) != sc.timeout:
            print("[record] note: the file was recorded with other --states/--timeout settings; its states are used",
                  file=sys.stderr)
    else:
        data = record_beliefs(sc, args.strategy, parse_seeds(args.seeds), args.states, args.block, path)
    if args.record:
        return 0

    nlp = [s.strip() for s in args.nlp.split(",") if s.strip()]
    rows = evaluate(sc, data, parse_grids(args.grids), nlp)
    summary = summarize(rows)
    write_csv(out / "results.csv", rows)
    md = to_markdown(summary, rows, data, sc)
    (out / "table.md").write_text(md)
    plot_gap_vs_time(rows, summary, out / "gap_vs_time.png")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
