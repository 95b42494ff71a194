"""Monte Carlo over seeds x strategies on common random numbers (Section V-B): a one-cell sweep.

Run ``i`` of a Monte Carlo with base seed ``S`` is the mission with seed ``S + i`` for every
strategy, so strategies are compared on identical truth, noise and initial estimates, and
``momp run --seed S+i`` replays it. Results do not depend on the number of worker processes:
each mission is a pure function of (scenario, strategy, solver, seed) and rows are sorted by
(seed, strategy) before summarising.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

from momp_opt.config import (
    STRATEGY_NAMES,
    Scenario,
)
from momp_opt.registry import STRATEGIES, load_plugins
from momp_opt.study.engine import run_sweep
from momp_opt.study.metrics import summarize
from momp_opt.study.results import MonteCarloResult
from momp_opt.study.spec import single_cell_sweep
from momp_opt.study.store import ResultStore


def run_monte_carlo(
    scenario: Scenario,
    strategies: Sequence[str] = STRATEGY_NAMES,
    runs: int = 500,
    seed: int = 0,
    jobs: int | None = None,
    solver: str = "grid",
    progress: bool | Callable[[int, int], None] = True,
    horizon: int = 1,
    db: str | Path | None = None,
    executor: str = "local",
    scheduler: str | None = None,
    plugins: Sequence[str] = (),
) -> MonteCarloResult:
    """Run ``runs`` missions per strategy on common random numbers: a one-cell sweep.

    Parameters
    ----------
    scenario : Scenario
    strategies : sequence of str
        Any of ``naive``, ``momp``, ``adaptive``.
    runs : int
        Missions per strategy; run ``i`` uses seed ``seed + i``.
    seed : int
        Base seed.
    jobs : int, optional
        Worker processes (default: all cores). Results are identical for any value.
    solver : str
        Planner name (registered in :data:`momp_opt.registry.PLANNERS`).
    progress : bool or callable
        Show a progress bar on stderr, or call ``progress(done, total)``.
    horizon : int
        Planning look-ahead N (1 = greedy).
    db : str or Path, optional
        Results database (:mod:`momp_opt.store`): every mission is stored as it finishes, and
        missions already in it are not rerun, so an interrupted Monte Carlo resumes.
    executor, scheduler : str
        As for :func:`momp_opt.study.run_sweep` (``"local"`` or ``"dask"``).
    plugins : sequence of str
        Modules to import here and in every worker first (they register strategies or planners).

    Returns
    -------
    MonteCarloResult
        Rows sorted by (seed, strategy) — the stored ones included when ``db`` is given.
    """
    load_plugins(plugins)
    _validate_run_args(strategies, runs, seed, jobs)
    spec = single_cell_sweep(scenario, strategies, range(seed, seed + runs), solver=solver, horizon=horizon,
                             plugins=plugins)
    started = time.perf_counter()
    outcome = run_sweep(spec, store=db, jobs=jobs, executor=executor, scheduler=scheduler, progress=progress)
    if db is None:
        rows = outcome.rows
    else:
        seeds = set(spec.seeds)
        with ResultStore(db) as store:
            rows = [r for r in store.missions(cell=spec.cells[0].config_hash, series=True)
                    if r["seed"] in seeds and r["strategy"] in strategies]
    rows.sort(key=lambda r: (r["seed"], list(strategies).index(r["strategy"])))
    summary = summarize(rows, scenario, strategies, runs, seed, solver=solver, horizon=horizon)
    return MonteCarloResult(rows, summary, time.perf_counter() - started)


def _validate_run_args(strategies: Sequence[str], runs: int, seed: int, jobs: int | None) -> None:
    bad = [s for s in strategies if s not in STRATEGIES]
    if bad or not strategies:
        raise ValueError(f"strategies: unknown or empty {list(strategies)!r} (registered: {list(STRATEGIES.names())})")
    if len(set(strategies)) != len(strategies):
        raise ValueError(f"strategies: duplicates in {list(strategies)!r}")
    if not isinstance(runs, int) or runs < 1:
        raise ValueError(f"runs: must be a positive integer, got {runs!r}")
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed: must be a non-negative integer, got {seed!r}")
    if jobs is not None and (not isinstance(jobs, int) or jobs < 1):
        raise ValueError(f"jobs: must be a positive integer, got {jobs!r}")
