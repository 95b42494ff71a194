"""Monte Carlo over seeds x strategies on common random numbers (Section V-B).

Run ``i`` of a Monte Carlo with base seed ``S`` is the mission with seed ``S + i`` for every
strategy, so strategies are compared on identical truth, noise and initial estimates, and
``momp run --seed S+i`` replays it. Results do not depend on the number of worker processes:
each mission is a pure function of (scenario, strategy, solver, seed) and rows are sorted by
(seed, strategy) before summarising.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from momp_opt.config import STRATEGY_NAMES, Scenario, scenario_to_dict
from momp_opt.estimation.consistency import in_band_fraction
from momp_opt.io import dumps_json, write_csv
from momp_opt.simulation import STATUS_DECLARED, STATUS_DIVERGED, STATUS_TIMEOUT
from momp_opt.store import MISSION_COLUMNS
from momp_opt.sweep import SERIES_KEYS, SERIES_STRIDE, run_sweep, single_cell_sweep

LOST_DISTANCE_M = 1000.0  # a mission ending this far from the waypoint is reported as "lost"
# One schema for runs.csv, whether the rows come from memory or from a results database.
RUN_COLUMNS: tuple[str, ...] = ("key", *MISSION_COLUMNS)
__all__ = ["SERIES_KEYS", "SERIES_STRIDE"]  # re-exported from momp_opt.sweep


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion.

    Parameters
    ----------
    successes, n : int
    confidence : float

    Returns
    -------
    (lo, hi) in [0, 1]; (nan, nan) when n = 0.
    """
    if n == 0:
        return float("nan"), float("nan")
    z = float(stats.norm.ppf(0.5 + confidence / 2.0))
    p = successes / n
    denom = 1.0 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    # Clamp to [0, 1] and keep the point estimate inside despite round-off at p = 0 or 1.
    return max(0.0, min(centre - half, p)), min(1.0, max(centre + half, p))


def mcnemar_exact(a: Sequence[bool], b: Sequence[bool]) -> dict[str, Any]:
    """Exact McNemar test of paired binary outcomes (success of two strategies on the same seeds).

    Returns the discordant counts and the two-sided exact binomial p-value on them.
    """
    a = np.asarray(a, dtype=bool)
    b = np.asarray(b, dtype=bool)
    only_a = int(np.sum(a & ~b))
    only_b = int(np.sum(~a & b))
    n = only_a + only_b
    p = 1.0 if n == 0 else float(stats.binomtest(only_a, n, 0.5).pvalue)
    return {"both": int(np.sum(a & b)), "neither": int(np.sum(~a & ~b)), "only_first": only_a,
            "only_second": only_b, "p_value": p}


@dataclass
class MonteCarloResult:
    """Rows (one per mission) and the summary of a Monte Carlo.

    Attributes
    ----------
    rows : list of dict
        :meth:`momp_opt.simulation.MissionResult.summary_row` per mission, sorted by (seed, strategy);
        keys starting with ``_`` hold the consistency time series (every ``SERIES_STRIDE`` steps).
    summary : dict
        The ``summary.json`` document (see :func:`summarize`).
    wall_time : float
        Seconds for the whole run.
    """

    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    wall_time: float

    def write(self, out_dir: str | Path) -> Path:
        """Write ``summary.json``, ``runs.csv`` and ``consistency.npz`` into ``out_dir``.

        ``consistency.npz`` holds, per strategy and statistic, a (runs, time) array (NaN after a
        mission ended) and the time axis ``t``, for NEES-over-time plots.
        """
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(dumps_json(self.summary))
        write_csv(out / "runs.csv", self.rows, columns=RUN_COLUMNS)
        np.savez_compressed(out / "consistency.npz", **consistency_series(self.rows))
        return out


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
        Planner name (:data:`momp_opt.solvers.base.SOLVER_NAMES`).
    progress : bool or callable
        Show a progress bar on stderr, or call ``progress(done, total)``.
    horizon : int
        Planning look-ahead N (1 = greedy).
    db : str or Path, optional
        Results database (:mod:`momp_opt.store`): every mission is stored as it finishes, and
        missions already in it are not rerun, so an interrupted Monte Carlo resumes.
    executor, scheduler : str
        As for :func:`momp_opt.sweep.run_sweep` (``"local"`` or ``"dask"``).

    Returns
    -------
    MonteCarloResult
        Rows sorted by (seed, strategy) — the stored ones included when ``db`` is given.
    """
    _validate_run_args(strategies, runs, seed, jobs)
    spec = single_cell_sweep(scenario, strategies, range(seed, seed + runs), solver=solver, horizon=horizon)
    started = time.perf_counter()
    outcome = run_sweep(spec, store=db, jobs=jobs, executor=executor, scheduler=scheduler, progress=progress)
    if db is None:
        rows = outcome.rows
    else:
        from momp_opt.store import ResultStore

        seeds = set(spec.seeds)
        with ResultStore(db) as store:
            rows = [r for r in store.missions(cell=spec.cells[0].config_hash, series=True)
                    if r["seed"] in seeds and r["strategy"] in strategies]
    rows.sort(key=lambda r: (r["seed"], list(strategies).index(r["strategy"])))
    summary = summarize(rows, scenario, strategies, runs, seed, solver=solver, horizon=horizon)
    return MonteCarloResult(rows, summary, time.perf_counter() - started)


def _validate_run_args(strategies: Sequence[str], runs: int, seed: int, jobs: int | None) -> None:
    bad = [s for s in strategies if s not in STRATEGY_NAMES]
    if bad or not strategies:
        raise ValueError(f"strategies: unknown or empty {list(strategies)!r} (choose from {list(STRATEGY_NAMES)})")
    if len(set(strategies)) != len(strategies):
        raise ValueError(f"strategies: duplicates in {list(strategies)!r}")
    if not isinstance(runs, int) or runs < 1:
        raise ValueError(f"runs: must be a positive integer, got {runs!r}")
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed: must be a non-negative integer, got {seed!r}")
    if jobs is not None and (not isinstance(jobs, int) or jobs < 1):
        raise ValueError(f"jobs: must be a positive integer, got {jobs!r}")


def series_matrix(rows: Sequence[dict[str, Any]], key: str) -> np.ndarray:
    """Stack one consistency series over missions into (runs, time), NaN-padded."""
    series = [np.asarray(r.get("_" + key, []), dtype=float) for r in rows]
    width = max((s.size for s in series), default=0)
    out = np.full((len(series), width), np.nan)
    for i, s in enumerate(series):
        out[i, : s.size] = s
    return out


def consistency_series(rows: Sequence[dict[str, Any]]) -> dict[str, np.ndarray]:
    """``{"<strategy>/<stat>": (runs, time)}`` for every strategy and statistic, plus ``t`` (s)."""
    out: dict[str, np.ndarray] = {}
    width = 0
    for name in dict.fromkeys(r["strategy"] for r in rows):
        mine = [r for r in rows if r["strategy"] == name]
        for key in SERIES_KEYS:
            out[f"{name}/{key}"] = series_matrix(mine, key)
            width = max(width, out[f"{name}/{key}"].shape[1])
    return out | {"stride_steps": np.array(SERIES_STRIDE)}


def _rms(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(np.sqrt(np.mean(values**2))) if values.size else float("nan")


def strategy_metrics(rows: Sequence[dict[str, Any]], scenario: Scenario) -> dict[str, Any]:
    """Section V-B metrics of one strategy's missions, plus the extra columns.

    FRMSE is the RMS of the final estimation error ||r_hat - r||, FRMSD the RMS of the final true
    distance to the waypoint, over all missions with a finite estimate; ``*_excl_lost`` drop the
    missions ending more than 1 km off. ``mean_time_s`` counts a mission that did not declare —
    timed out or diverged — at the timeout, as the paper counts its failures (MOMP's 200.00 s):
    a filter that diverges after 0.25 s must not make a strategy look fast.
    """
    n = len(rows)
    ok = [r for r in rows if r["status"] != "error"]
    status = np.array([r["status"] for r in ok])
    success = np.array([bool(r["success"]) for r in ok])
    end_time = np.array([r["end_time"] for r in ok], dtype=float)
    mission_time = np.where(status == STATUS_DIVERGED, scenario.timeout, end_time)
    err = np.array([r["final_error"] for r in ok], dtype=float)
    dist = np.array([r["final_distance"] for r in ok], dtype=float)
    nees = np.array([r["final_nees"] for r in ok], dtype=float)
    declared = status == STATUS_DECLARED
    n_ok = len(ok)
    lo, hi = wilson_interval(int(success.sum()), n_ok)
    kept = dist <= LOST_DISTANCE_M
    finite_nees = nees[np.isfinite(nees)]
    pos_series = series_matrix(ok, "nees_position")
    n_meas = scenario.n_sops + 1
    return {
        "runs": n,
        "success_rate": float(success.mean()) if n_ok else float("nan"),
        "success_ci95": [lo, hi],
        "mean_time_s": float(mission_time.mean()) if n_ok else float("nan"),
        "mean_declared_time_s": float(end_time[declared].mean()) if declared.any() else float("nan"),
        "frmse_m": _rms(err),
        "frmsd_m": _rms(dist),
        "frmse_m_excl_lost": _rms(err[kept]),
        "frmsd_m_excl_lost": _rms(dist[kept]),
        "lost": int((~kept).sum()),
        "declared_rate": float(declared.mean()) if n_ok else float("nan"),
        "declared_precision": float(success[declared].mean()) if declared.any() else float("nan"),
        "timeout_rate": float((status == STATUS_TIMEOUT).mean()) if n_ok else float("nan"),
        "diverged": int((status == STATUS_DIVERGED).sum()),
        "errors": n - n_ok,
        "mean_final_nees": float(finite_nees.mean()) if finite_nees.size else float("nan"),
        "median_final_nees": float(np.median(finite_nees)) if finite_nees.size else float("nan"),
        # Share of 1-s time points where the run-averaged position NEES is inside its two-sided 95 %
        # chi-square band (time points with at least 10 active missions).
        "nees_in_band_fraction": in_band_fraction(pos_series, 2, min_runs=10) if pos_series.size else float("nan"),
        "mean_nees_position": float(np.nanmean(pos_series)) if np.isfinite(pos_series).any() else float("nan"),
        "mean_nees_state": _nanmean(series_matrix(ok, "nees_state")),
        "mean_nis": _nanmean(series_matrix(ok, "nis")),
        "nis_dof": n_meas,
        "state_dof": scenario.state_dim,
        "mean_infeasible_steps": float(np.mean([r["infeasible_steps"] for r in ok])) if n_ok else float("nan"),
        "fallback_steps": int(sum(r["fallback_steps"] for r in ok)),
    }


def summarize(
    rows: Sequence[dict[str, Any]],
    scenario: Scenario,
    strategies: Sequence[str],
    runs: int,
    seed: int,
    solver: str = "grid",
    horizon: int = 1,
) -> dict[str, Any]:
    """The ``summary.json`` document: per-strategy metrics and paired McNemar tests.

    Schema: ``{"runs", "seed", "config", "config_sha256", "scenario", "scenario_config", "solver",
    "horizon", "estimator", "strategies": {NAME: {...}}, "paired": {...}}``. ``scenario_config`` is the
    scenario itself (:func:`momp_opt.config.scenario_to_dict`), so a results directory describes itself
    wherever a later command runs; ``config`` is the absolute path it was loaded from (informative only)
    and ``config_sha256`` the hash of ``scenario_config``.
    """

    by_strategy = {s: [r for r in rows if r["strategy"] == s] for s in strategies}
    paired = {}
    names = list(strategies)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            sa = {r["seed"]: bool(r.get("success", False)) for r in by_strategy[a]}
            sb = {r["seed"]: bool(r.get("success", False)) for r in by_strategy[b]}
            common = sorted(set(sa) & set(sb))
            paired[f"{a}_vs_{b}"] = mcnemar_exact([sa[k] for k in common], [sb[k] for k in common])
    return {
        "runs": runs,
        "seed": seed,
        "config": str(Path(scenario.source).resolve()) if scenario.source else "",
        "config_sha256": scenario_sha256(scenario),
        "scenario": scenario.name,
        "scenario_config": scenario_to_dict(scenario),
        "solver": solver,
        "horizon": horizon,
        "estimator": scenario.estimator.kind,
        "strategies": {s: strategy_metrics(by_strategy[s], scenario) for s in strategies},
        "paired": paired,
    }


def scenario_sha256(scenario: Scenario) -> str:
    """SHA-256 of the scenario's canonical JSON document (:func:`momp_opt.config.scenario_to_dict`)."""
    import hashlib

    text = json.dumps(scenario_to_dict(scenario), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


class ResultsError(ValueError):
    """A results file is missing, truncated or not what it should be; the message names the file."""


def read_summary(path: str | Path) -> dict[str, Any]:
    """Load a ``summary.json`` (or the one inside a results directory).

    The file holds strict JSON, with ``null`` for an undefined metric; a strategy's metrics (and
    ``wall_time_s``) are read back with NaN there, so the document equals the :func:`summarize`
    dict it was written from. Other ``null`` values (settings a study records) stay ``None``.

    Raises
    ------
    ResultsError
        If the file is missing, unreadable, truncated or not a JSON object (the message names it).
    """
    p = Path(path)
    if p.is_dir():
        p = p / "summary.json"
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ResultsError(f"{p}: no such file (not a Monte Carlo results directory?)") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ResultsError(f"{p}: cannot be read ({exc})") from exc
    except json.JSONDecodeError as exc:
        raise ResultsError(f"{p}: not valid JSON, truncated or corrupt ({exc.msg} at line {exc.lineno})") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("strategies"), dict):
        raise ResultsError(f"{p}: not a momp-opt summary (no 'strategies' table)")
    doc["strategies"] = _nan_for_null(doc["strategies"])
    if doc.get("wall_time_s", 0.0) is None:
        doc["wall_time_s"] = float("nan")
    return doc


def _nan_for_null(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _nan_for_null(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_nan_for_null(v) for v in obj]
    return float("nan") if obj is None else obj


PAPER_TABLE_II = {
    "naive": {"mean_time_s": 27.50, "frmse_m": 77.04, "frmsd_m": 77.19, "success_rate": 0.36},
    "momp": {"mean_time_s": 200.00, "frmse_m": 210.38, "frmsd_m": 214.15, "success_rate": 0.324},
    "adaptive": {"mean_time_s": 91.31, "frmse_m": 18.95, "frmsd_m": 19.32, "success_rate": 0.952},
}
LABELS = {"naive": "Naive", "momp": "MOMP", "adaptive": "Adaptive MOMP"}


def format_table(summary: dict[str, Any]) -> str:
    """Table II's layout (Time, FRMSE, FRMSD, Success) plus the extra columns, as text."""
    head = (f"{'Strategy':<15}{'Time [s]':>9}{'FRMSE [m]':>11}{'FRMSD [m]':>11}{'Success [%]':>13}"
            f"{'95% CI':>15}{'Declared':>10}{'Decl.prec':>10}{'Timeout':>9}{'Diverged':>9}{'med.NEES':>9}"
            f"{'NEES in band':>13}")
    lines = [head, "-" * len(head)]
    for name, m in summary["strategies"].items():
        lo, hi = m["success_ci95"]
        lines.append(
            f"{LABELS.get(name, name):<15}{m['mean_time_s']:>9.2f}{m['frmse_m']:>11.2f}{m['frmsd_m']:>11.2f}"
            f"{100 * m['success_rate']:>13.1f}{f'[{100 * lo:.1f}, {100 * hi:.1f}]':>15}"
            f"{100 * m['declared_rate']:>9.1f}%{_pct(m['declared_precision']):>10}"
            f"{100 * m['timeout_rate']:>8.1f}%{m['diverged']:>9d}{m['median_final_nees']:>9.2f}"
            f"{_pct(m.get('nees_in_band_fraction', float('nan'))):>13}"
        )
    lines.append("")
    lines.append("FRMSE / FRMSD without the missions ending more than 1 km off (lost): "
                 + "; ".join(f"{LABELS.get(n, n)} {m['frmse_m_excl_lost']:.1f} / {m['frmsd_m_excl_lost']:.1f} m "
                             f"({m['lost']} lost)" for n, m in summary["strategies"].items()))
    if summary.get("paired"):
        lines.append("")
        lines.append("Paired exact McNemar tests on success (same seeds):")
        for key, t in summary["paired"].items():
            a, b = key.split("_vs_")
            lines.append(f"  {LABELS.get(a, a)} vs {LABELS.get(b, b)}: only first {t['only_first']}, "
                         f"only second {t['only_second']}, p = {t['p_value']:.3g}")
    return "\n".join(lines)


def _nanmean(a: np.ndarray) -> float:
    return float(np.nanmean(a)) if np.isfinite(a).any() else float("nan")


def _pct(x: float) -> str:
    return "  -" if not np.isfinite(x) else f"{100 * x:.1f}%"
