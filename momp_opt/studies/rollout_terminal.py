"""Fit the rollout planner's terminal cost-to-go from the greedy's logged missions (issue 25).

A rollout of :mod:`momp_opt.mission.rollout` that reaches its truncation depth undeclared ends
with a terminal cost: the cost the greedy base policy would still incur from the rollout's last
belief. This study logs that cost on real greedy missions: it flies the paper's grid planner of (40)
(``--strategy``, calibration seeds ``--seed`` .. ``--seed + --runs - 1``, never the evaluation's),
and every ``--every`` steps it records the features of the belief
(:func:`momp_opt.mission.rollout.terminal_features`: 1, ||r_hat - r_t|| / v_max, info =
max(0, s) / d^2 with s the condition (48), info / (1 + info)) beside the cost-to-go the rollout
charges from there: the time to the declaration, plus ``wrong_penalty`` if the declaration was
wrong (the truth farther than d), or at a timeout (or divergence) the time to it plus
``timeout_penalty`` plus the true final distance / v_max.

It fits the four coefficients by least squares on the first half of the seeds and reports, on the
second half (held out), the RMSE, the R^2 and the correlation of the fitted cost and of the
scenario's current ``planner.rollout.terminal_cost`` (the hand-set ``[0, 1, 20, 0]`` by default);
then it refits on all seeds and prints the ``[planner.rollout]`` line to use. The missions run the
oracle EKF by default (``--estimator``): a rollout draws its truth from its own belief, so its
world is one where the belief is honest, which the oracle EKF's missions are and the EKF's (whose
over-confidence makes a fifth of its declarations wrong) are not.

Usage::

    momp study rollout-terminal [--config configs/paper_sim.toml] [--strategy adaptive]
        [--estimator oracle-ekf] [--seed 10000] [--runs 100] [--every 10] [--jobs 1]
        [--set TABLE.FIELD=VALUE ...] [--json PATH]
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import platform
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from momp_opt.config import ConfigError, Scenario, load_scenario_with
from momp_opt.io import dumps_json
from momp_opt.mission import run_mission
from momp_opt.mission.rollout import TERMINAL_FEATURES, terminal_features
from momp_opt.models import SystemModel
from momp_opt.process import init_worker
from momp_opt.registry import STRATEGIES
from momp_opt.studies import HelpFormatter, check_output_file, runs_problem, write_output


def log_mission(scenario: Scenario, strategy: str, seed: int, every: int,
                model: SystemModel | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """One greedy mission's samples: features (S, 4) and cost-to-go (S,) every ``every`` steps.

    Returns
    -------
    features : (S, 4) ndarray
        :func:`~momp_opt.mission.rollout.terminal_features` of the posterior x_hat(k|k), Sigma(k|k)
        at k = 0, every, 2 every, ... before the mission ends.
    cost : (S,) ndarray
        The rollout cost still to come from t = k T, s (module docstring).
    outcome : dict
        ``status``, ``end_time``, ``final_distance`` of the mission.
    """
    sc = scenario
    times, means, covs = [], [], []

    def collect(event) -> None:
        if event.k % every == 0:
            times.append(event.t)
            means.append(np.array(event.belief.mean, dtype=float))
            covs.append(np.array(event.belief.cov, dtype=float))

    res = run_mission(sc, strategy, seed, record=False, on_step=collect, model=model)
    r = sc.planner.rollout
    extra = 0.0
    if res.status == "declared":
        extra = r.wrong_penalty if res.final_distance > sc.d else 0.0
    else:  # a timeout or a divergence: what the rollout charges at its timeout
        extra = r.timeout_penalty + res.final_distance / sc.v_max
    outcome = {"status": res.status, "end_time": res.end_time, "final_distance": res.final_distance}
    if not times:
        return np.empty((0, len(TERMINAL_FEATURES))), np.empty(0), outcome
    feats = terminal_features(np.stack(means), np.stack(covs), sc, strategy)
    cost = res.end_time - np.asarray(times) + extra
    return feats, cost, outcome


def fit(features: np.ndarray, cost: np.ndarray) -> np.ndarray:
    """Least-squares coefficients c minimising ||features c - cost||^2, shape (4,)."""
    c, *_ = np.linalg.lstsq(features, cost, rcond=None)
    return c


def fidelity(features: np.ndarray, cost: np.ndarray, coef: np.ndarray) -> dict:
    """RMSE (s), R^2 and Pearson correlation of the prediction ``features @ coef`` against ``cost``."""
    pred = features @ np.asarray(coef, dtype=float)
    resid = cost - pred
    ss = float(np.sum((cost - cost.mean()) ** 2))
    corr = float(np.corrcoef(pred, cost)[0, 1]) if np.std(pred) > 0 and np.std(cost) > 0 else math.nan
    r2 = 1.0 - float(np.sum(resid**2)) / ss if ss > 0 else math.nan
    return {"rmse_s": float(np.sqrt(np.mean(resid**2))), "r2": r2, "corr": corr, "bias_s": float(np.mean(pred - cost))}


def main(argv: list[str] | None = None) -> int:
    """``momp study rollout-terminal`` (options: ``--help``)."""
    p = argparse.ArgumentParser(prog="momp study rollout-terminal", description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--config", default="configs/paper_sim.toml", help="scenario TOML (default: %(default)s)")
    p.add_argument("--strategy", default="adaptive", help="the base policy's strategy (default: %(default)s)")
    p.add_argument("--estimator", default="oracle-ekf", help="the missions' estimator (default: %(default)s)")
    p.add_argument("--seed", type=int, default=10000, help="first calibration seed (default: %(default)s)")
    p.add_argument("--runs", type=int, default=100, help="missions; the first half fits, the second is held out "
                   "(default: %(default)s)")
    p.add_argument("--every", type=int, default=10, help="steps between logged beliefs (default: %(default)s)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default: %(default)s)")
    p.add_argument("--set", action="append", default=[], metavar="TABLE.FIELD=VALUE",
                   help="other scenario fields (repeatable)")
    p.add_argument("--json", default=None, help="also write the numbers to this file (must not exist)")
    args = p.parse_args(argv)
    try:
        sc = load_scenario_with(args.config, [*args.set, f"estimator.kind={args.estimator!r}".replace("'", '"')])
        if args.strategy not in STRATEGIES:
            raise ValueError(f"--strategy: must be one of {', '.join(STRATEGIES.names())}, got {args.strategy!r}")
        if args.runs < 4:
            raise ValueError(f"--runs: must be >= 4 (half fits, half is held out), got {args.runs}")
        problem = runs_problem(args.runs, seed=args.seed)
        if problem:
            raise ValueError(problem)
        if args.every < 1:
            raise ValueError(f"--every: must be >= 1, got {args.every}")
        if args.jobs < 1:
            raise ValueError(f"--jobs: must be >= 1, got {args.jobs}")
        if args.seed < 0:
            raise ValueError(f"--seed: must be >= 0, got {args.seed}")
        if args.json is not None and Path(args.json).exists():
            raise ValueError(f"--json: {args.json} exists; choose a new file (nothing is overwritten)")
        problem = None if args.json is None else check_output_file(args.json, "--json")
        if problem:  # before any mission flies, not when the numbers are written
            raise ValueError(problem)
    except (ConfigError, ValueError) as exc:
        print(f"momp study rollout-terminal: error: {exc}", file=sys.stderr)
        return 2
    seeds = list(range(args.seed, args.seed + args.runs))
    task = functools.partial(log_mission, sc, args.strategy, every=args.every)
    if args.jobs == 1:
        model = SystemModel.from_scenario(sc)
        logs = [task(s, model=model) for s in seeds]
    else:  # the samples of a seed do not depend on the worker that flies it
        with ProcessPoolExecutor(args.jobs, initializer=init_worker, initargs=(os.getpid(),)) as pool:
            logs = list(pool.map(task, seeds))
    half = args.runs // 2
    F_fit = np.concatenate([f for f, _, _ in logs[:half]])
    y_fit = np.concatenate([y for _, y, _ in logs[:half]])
    F_out = np.concatenate([f for f, _, _ in logs[half:]])
    y_out = np.concatenate([y for _, y, _ in logs[half:]])
    coef_half = fit(F_fit, y_fit)
    current = np.asarray(sc.planner.rollout.terminal_cost, dtype=float)
    held_fit, held_cur = fidelity(F_out, y_out, coef_half), fidelity(F_out, y_out, current)
    coef = fit(np.concatenate([F_fit, F_out]), np.concatenate([y_fit, y_out]))
    statuses = [o["status"] for _, _, o in logs]
    print(f"{sc.name}, {args.strategy}, estimator {sc.estimator.kind}: seeds {seeds[0]}-{seeds[-1]}, "
          f"{sum(s == 'declared' for s in statuses)} declared, {sum(s != 'declared' for s in statuses)} not; "
          f"{y_fit.size + y_out.size} beliefs logged every {args.every} steps")
    print(f"held out (seeds {seeds[half]}-{seeds[-1]}, {y_out.size} beliefs), cost-to-go mean {y_out.mean():.1f} s:")
    for label, coefs, q in (("fitted on the first half", coef_half, held_fit), ("current terminal_cost", current,
                                                                                held_cur)):
        print(f"  {label:<26} [{', '.join(f'{c:.3f}' for c in coefs)}]: RMSE {q['rmse_s']:.1f} s, "
              f"R^2 {q['r2']:.3f}, correlation {q['corr']:.3f}, bias {q['bias_s']:+.1f} s")
    print(f"features: {', '.join(TERMINAL_FEATURES)}")
    print(f"fitted on all seeds:\n[planner.rollout]\nterminal_cost = [{', '.join(f'{c:.3f}' for c in coef)}]")
    if args.json is not None:
        problem = write_output(args.json, dumps_json({
            "source": str(Path(args.config).resolve()), "settings": args.set, "strategy": args.strategy,
            "estimator": sc.estimator.kind, "seeds": [seeds[0], seeds[-1]], "every": args.every,
            "features": list(TERMINAL_FEATURES), "terminal_cost": coef.tolist(),
            "held_out": {"fitted_first_half": {"coefficients": coef_half.tolist(), **held_fit},
                         "current": {"coefficients": current.tolist(), **held_cur}},
            "missions": [{"seed": s, **o} for s, (_, _, o) in zip(seeds, logs, strict=True)],
            "platform": platform.platform(), "python": sys.version.split()[0]}), "--json")
        if problem:
            print(f"momp study rollout-terminal: error: {problem}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
