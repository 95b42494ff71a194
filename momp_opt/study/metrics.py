"""Section V-B metrics of a set of missions, Wilson intervals and exact McNemar tests.

Summaries are computed from rows sorted by (seed, strategy), so they do not depend on how or in
which order the missions were run.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from momp_opt.config import (
    Scenario,
    scenario_to_dict,
)
from momp_opt.estimation.consistency import in_band_fraction
from momp_opt.mission import STATUS_DECLARED, STATUS_DIVERGED, STATUS_TIMEOUT
from momp_opt.study.spec import SERIES_KEYS, SERIES_STRIDE

LOST_DISTANCE_M = 1000.0  # a mission ending this far from the waypoint is reported as "lost"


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


def clopper_pearson_lower(successes: int, n: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson (exact binomial) lower confidence bound for a proportion.

    The p_lo with P(Binomial(n, p_lo) >= successes) = 1 - confidence, i.e. the (1 - confidence)
    quantile of Beta(successes, n - successes + 1); 0 when successes = 0, NaN when n = 0.
    """
    if n == 0:
        return float("nan")
    if successes == 0:
        return 0.0
    return float(stats.beta.ppf(1.0 - confidence, successes, n - successes + 1))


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


def holm_adjust(p_values: Sequence[float]) -> list[float]:
    """Holm's step-down adjustment of m p-values (family-wise error rate), in the input order.

    With p_(1) <= ... <= p_(m), the adjusted p_(i) is max_{j <= i} min(1, (m - j + 1) p_(j)); NaN
    entries are left NaN and do not count in m.
    """
    p = np.asarray(p_values, dtype=float)
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    m = ok.size
    running = 0.0
    for rank, i in enumerate(ok[np.argsort(p[ok], kind="stable")]):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out.tolist()


def certified_radius_coverage(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Coverage of the certified radius: the share of missions whose true final distance is within their final d*.

    d* is the smallest d the final belief certifies at 1 - alpha by (42) (Theorem IV.2): an honest
    belief keeps the truth within d* in at least 1 - alpha of all missions, declared or not. Rows
    without a d* or a finite final distance (diverged, raised, stored before the column existed) are
    left out of ``n`` and counted in ``without_radius``; an infinite d* (a particle belief too
    degenerate to certify any distance, :func:`momp_opt.criteria.particle_certified_radius`) covers.

    Returns
    -------
    dict
        ``covered``, ``n``, ``rate`` (NaN when n = 0), ``ci95`` (Wilson) and ``without_radius``.
    """
    radius = np.array([_number(r.get("certified_radius")) for r in rows], dtype=float)
    distance = np.array([_number(r.get("final_distance")) for r in rows], dtype=float)
    ok = ~np.isnan(radius) & np.isfinite(distance)
    n = int(ok.sum())
    covered = int((distance[ok] <= radius[ok]).sum())
    return {"covered": covered, "n": n, "rate": covered / n if n else float("nan"),
            "ci95": list(wilson_interval(covered, n)), "without_radius": len(rows) - n}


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

    Two success definitions, each with its 95 % Wilson interval:

    - ``success_rate`` / ``success_ci95``: the true final position within d, whatever the status —
      Table II's (what the paper's table counts; the key name is kept for compatibility);
    - ``declared_success_rate`` / ``declared_success_ci95``: declared complete *and* truly within d,
      Section V's text (a timeout or a divergence is a failure).

    ``declared_precision`` is the share of declared missions truly within d (Theorem IV.2 promises
    at least 1 - alpha for a consistent filter), ``declared_precision_lower95`` its one-sided 95 %
    Clopper-Pearson lower bound. ``median_certified_radius_m`` is the median over the missions of d*
    at the end, the smallest d the final belief certifies at 1 - alpha (diverged missions, NaN, left
    out), ``median_certified_radius_timeout_m`` the same over the timeouts: how close the missions
    that never declared came. Both are NaN for rows without the column (results stored before it).
    ``d_star_coverage`` (with ``_ci95``, Wilson, and ``_missions``, its denominator) is the share of the
    missions whose true final distance is within that d* (:func:`certified_radius_coverage`): an
    honest belief keeps it at >= 1 - alpha; ``d_star_coverage_timeout`` the same over the timeouts.
    """
    n = len(rows)
    ok = [r for r in rows if r["status"] != "error"]
    coverage = certified_radius_coverage(ok)
    coverage_timeouts = certified_radius_coverage([r for r in ok if r["status"] == STATUS_TIMEOUT])
    # explicit dtypes: with every mission an error (``ok`` empty) the arrays must still be of these kinds
    status = np.array([r["status"] for r in ok], dtype=object)
    success = np.array([bool(r["success"]) for r in ok], dtype=bool)
    end_time = np.array([r["end_time"] for r in ok], dtype=float)
    mission_time = np.where(status == STATUS_DIVERGED, scenario.timeout, end_time)
    err = np.array([r["final_error"] for r in ok], dtype=float)
    dist = np.array([r["final_distance"] for r in ok], dtype=float)
    nees = np.array([r["final_nees"] for r in ok], dtype=float)
    declared = status == STATUS_DECLARED
    declared_success = declared & success  # from status and success, so rows stored before the column count too
    certified = np.array([_number(r.get("certified_radius")) for r in ok], dtype=float)
    n_ok = len(ok)
    lo, hi = wilson_interval(int(success.sum()), n_ok)
    dlo, dhi = wilson_interval(int(declared_success.sum()), n_ok)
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
        "declared_precision_lower95": clopper_pearson_lower(int(declared_success.sum()), int(declared.sum())),
        "declared_success_rate": float(declared_success.mean()) if n_ok else float("nan"),
        "declared_success_ci95": [dlo, dhi],
        "median_certified_radius_m": _nanmedian(certified),
        "median_certified_radius_timeout_m": _nanmedian(certified[status == STATUS_TIMEOUT]),
        "d_star_coverage": coverage["rate"],
        "d_star_coverage_ci95": coverage["ci95"],
        "d_star_coverage_missions": coverage["n"],
        "d_star_coverage_timeout": coverage_timeouts["rate"],
        "d_star_coverage_timeout_ci95": coverage_timeouts["ci95"],
        "timeout_rate": float((status == STATUS_TIMEOUT).mean()) if n_ok else float("nan"),
        "diverged": int((status == STATUS_DIVERGED).sum()),
        "errors": n - n_ok,
        "first_error": _last_line(next((r.get("error") for r in rows if r["status"] == "error"), None)),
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
            # a mission that raised has no outcome: its seed is left out of the pairs
            sa = {r["seed"]: bool(r.get("success", False)) for r in by_strategy[a] if r["status"] != "error"}
            sb = {r["seed"]: bool(r.get("success", False)) for r in by_strategy[b] if r["status"] != "error"}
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

    text = json.dumps(scenario_to_dict(scenario), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _number(value: Any) -> float:
    """A row's number as float: NaN for None (NULL in a store, a column absent from an old row) or ""."""
    return float("nan") if value is None or value == "" else float(value)


def _last_line(text: str | None) -> str:
    """The last non-empty line of a traceback (the exception and its message), or "" for none."""
    lines = [line.strip() for line in (text or "").splitlines() if line.strip()]
    return lines[-1] if lines else ""


def _nanmedian(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(np.median(a)) if a.size else float("nan")


def _nanmean(a: np.ndarray) -> float:
    return float(np.nanmean(a)) if np.isfinite(a).any() else float("nan")
