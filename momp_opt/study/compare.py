"""Paired comparison of a results store's missions along one axis, pooled over environments and cells.

A sweep flies every cell on the same seeds with common random numbers, so two solvers (or
estimators, or look-ahead horizons) meet the same truth, noise and environment on each seed. This
module pairs the missions that differ only in the compared axis (same environment, every other cell
setting, strategy and seed), pools them over the environments of a family, and reports per level:
both success definitions (Table II's and Section V's) with Wilson intervals, the declared precision
with its one-sided Clopper-Pearson 95 % lower bound, timeouts, the median certified radius d* of the
timeouts (how close they came), the medians of the final distance, estimate error and NEES, the
steps a failed solver's fallback planned, and exact McNemar tests against the reference level on the
paired missions, Holm-adjusted over the levels compared with it. It reads rows only (no store, no
files), so it works on any list of :data:`momp_opt.study.store.MISSION_COLUMNS` rows.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from momp_opt.study.metrics import (
    certified_radius_coverage,
    clopper_pearson_lower,
    holm_adjust,
    mcnemar_exact,
    wilson_interval,
)
from momp_opt.study.results import strategy_order
from momp_opt.study.tables import LABELS

#: Axes a comparison can run along, and the position of each in a cell label
#: (``scenario|solver|N<h>|estimator|field=value...``, :func:`momp_opt.study.spec.cell_label`).
COMPARE_AXES: dict[str, int] = {"solver": 1, "horizon": 2, "estimator": 3}


class CompareError(ValueError):
    """The comparison cannot be made (an unknown axis or reference level); the message says which."""


def check_axis(axis: str) -> None:
    """Raise :class:`CompareError` unless ``axis`` is one of :data:`COMPARE_AXES`."""
    if axis not in COMPARE_AXES:
        raise CompareError(f"--compare {axis!r}: must be one of {', '.join(COMPARE_AXES)}")


def axis_level(row: dict[str, Any], axis: str) -> str:
    """The value of ``axis`` for one mission row, as it appears in the cell label (``N<h>`` for a horizon)."""
    if axis == "horizon":
        return f"N{int(float(row['horizon']))}"  # runs.csv reads numbers back as float
    return str(row[axis])


def pairing_key(row: dict[str, Any], axis: str) -> tuple[str, str, int]:
    """What two missions share when they differ only in ``axis``: the rest of the cell label, strategy, seed.

    A row without a sweep's cell label (a plain ``momp mc`` directory) is keyed by its scenario,
    environment and the other two axes instead.
    """
    parts = str(row.get("cell") or "").split("|")
    if len(parts) > max(COMPARE_AXES.values()):
        del parts[COMPARE_AXES[axis]]
    else:
        parts = [str(row.get("scenario")), str(row.get("environment"))] + [
            axis_level(row, other) for other in COMPARE_AXES if other != axis]
    return "|".join(parts), str(row["strategy"]), int(float(row["seed"]))


def _as_float(value: Any) -> float:
    """A stored number as float; NaN for a missing one (NULL in a store, an empty field of ``runs.csv``)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def _environment(row: dict[str, Any]) -> int | None:
    """A row's family environment index, or None (a plain scenario: NULL in a store, empty in ``runs.csv``)."""
    x = _as_float(row.get("environment"))
    return int(x) if np.isfinite(x) else None


def _level_metrics(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Success (both definitions), declarations, precision and timeouts of one level's missions."""
    n = len(rows)
    success = sum(bool(r["success"]) for r in rows)
    declared_success = sum(bool(r["declared_success"]) for r in rows)
    declared = [r for r in rows if bool(r["declared"])]
    right = sum(bool(r["success"]) for r in declared)
    timeouts = [r for r in rows if r["status"] == "timeout"]
    radii = [x for r in timeouts if np.isfinite(x := _as_float(r.get("certified_radius")))]
    times = [x for r in declared if np.isfinite(x := _as_float(r.get("end_time")))]

    def median(key: str) -> float:
        values = [x for r in rows if np.isfinite(x := _as_float(r.get(key)))]
        return float(np.median(values)) if values else float("nan")

    coverage = certified_radius_coverage(rows)
    return {
        "missions": n,
        "d_star_coverage": coverage["rate"],
        "d_star_coverage_ci95": coverage["ci95"],
        "d_star_coverage_timeouts": certified_radius_coverage(timeouts)["rate"],
        "success": success,
        "success_rate": success / n if n else float("nan"),
        "success_ci95": list(wilson_interval(success, n)),
        "declared_success": declared_success,
        "declared_success_rate": declared_success / n if n else float("nan"),
        "declared": len(declared),
        "declared_precision": right / len(declared) if declared else float("nan"),
        "declared_precision_lower95": clopper_pearson_lower(right, len(declared)),
        "timeouts": len(timeouts),
        "median_radius_timeouts_m": float(np.median(radii)) if radii else float("nan"),
        "mean_declared_time_s": float(np.mean(times)) if times else float("nan"),
        "median_final_distance_m": median("final_distance"),
        "median_final_error_m": median("final_error"),
        "median_final_nees": median("final_nees"),
        "fallback_steps": int(sum(x for r in rows if np.isfinite(x := _as_float(r.get("fallback_steps"))))),
        "environments": len({_environment(r) for r in rows}),
    }


def _cell_identity(row: dict[str, Any]) -> str:
    return str(row.get("config_hash") or row.get("cell") or row.get("cell_name") or "")


def _level_names(rows: Sequence[dict[str, Any]], axis: str) -> Callable[[dict[str, Any]], str]:
    """The level each row counts under: its ``axis`` value, or that value and its cell's name where two cells
    of one value would pair with the same reference mission (cells differing in a setting the cell label
    does not name, e.g. directories of one study). Pooling those would count one reference mission twice."""
    cells: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for r in rows:
        cells.setdefault(axis_level(r, axis), {}).setdefault(_cell_identity(r), []).append(r)
    names: dict[tuple[str, str], str] = {}
    for value, members in cells.items():
        seen: set = set()
        shared = False
        for group in members.values():
            keys = {pairing_key(r, axis) for r in group}
            shared |= bool(keys & seen)
            seen |= keys
        for ident, group in members.items():
            name = group[0].get("cell_name") or group[0].get("cell") or ident[:8]
            names[(value, ident)] = f"{value} ({name})" if shared else value
    return lambda r: names[(axis_level(r, axis), _cell_identity(r))]


def compare_missions(rows: Sequence[dict[str, Any]], axis: str, reference: str | None = None) -> dict[str, Any]:
    """Pool the missions per level of ``axis`` and test every level against the reference on paired missions.

    Parameters
    ----------
    rows : sequence of dict
        Mission rows (``cell``, ``environment``, ``strategy``, ``seed``, ``solver``, ``horizon``,
        ``estimator``, ``status``, ``success``, ``declared``, ``declared_success``, ``end_time``,
        ``certified_radius``), e.g. :meth:`momp_opt.study.store.ResultStore.missions`.
    axis : {"solver", "horizon", "estimator"}
    reference : str, optional
        The level the others are tested against (default: the first level stored); for the
        horizon, ``N3`` or ``3``.

    A level is a value of ``axis``. Where several cells of one value would pair with the same
    reference mission (they differ in a setting the rows' cell label does not name, as the
    directories of one study do), each such cell is a level of its own, named ``value (cell)``
    (the row's ``cell_name``, else its ``cell`` label, else its config hash), so that no reference
    mission is counted twice.

    Returns
    -------
    dict
        ``{"axis", "reference", "strategies": {strategy: {"levels": [...], "environments": {...}}}}``.
        Each level carries the metrics of all its missions, the number of missions paired with the
        reference (``pairs``), and on those pairs the McNemar tests of both success definitions
        (``vs_reference``, ``vs_reference_declared``; ``only_first`` counts pairs won by this level)
        and the Holm-adjusted p of the first (``p_holm``, over the levels of the strategy).
        ``environments`` maps each environment to ``{level: [successes, missions]}``.

    Raises
    ------
    CompareError
        If ``axis`` is not one of :data:`COMPARE_AXES`, if the rows hold fewer than two levels of it,
        or if ``reference`` is not a stored level.
    """
    check_axis(axis)
    level_of = _level_names(rows, axis)
    levels = list(dict.fromkeys(level_of(r) for r in rows))
    if len(levels) < 2:
        raise CompareError(f"--compare {axis}: the missions stored have one {axis} only "
                           f"({', '.join(levels) or 'none'}), so there is nothing to compare")
    if reference is not None and axis == "horizon" and reference.isdigit():
        reference = f"N{int(reference)}"  # --horizon's spelling of the same level
    if reference is None:
        reference = levels[0]
    elif reference not in levels:
        raise CompareError(f"--reference {reference!r}: no stored mission has {axis} = {reference!r} "
                           f"(stored: {', '.join(levels) or 'none'})")
    order = [reference] + [lv for lv in levels if lv != reference]
    strategies = sorted(dict.fromkeys(str(r["strategy"]) for r in rows), key=strategy_order)
    out: dict[str, Any] = {"axis": axis, "reference": reference, "strategies": {}}
    for strategy in strategies:
        mine = [r for r in rows if str(r["strategy"]) == strategy]
        by_level = {lv: [r for r in mine if level_of(r) == lv] for lv in order}
        ref_by_key = {pairing_key(r, axis): r for r in by_level[reference]}
        entries = []
        for lv in order:
            entry = {"level": lv, **_level_metrics(by_level[lv])}
            pairs = [(r, ref_by_key[k]) for r in by_level[lv] if (k := pairing_key(r, axis)) in ref_by_key]
            entry["pairs"] = len(pairs)
            if lv != reference and pairs:
                entry["vs_reference"] = mcnemar_exact([bool(a["success"]) for a, _ in pairs],
                                                      [bool(b["success"]) for _, b in pairs])
                entry["vs_reference_declared"] = mcnemar_exact([bool(a["declared_success"]) for a, _ in pairs],
                                                               [bool(b["declared_success"]) for _, b in pairs])
            entries.append(entry)
        tested = [e for e in entries if "vs_reference" in e]
        for e, p in zip(tested, holm_adjust([e["vs_reference"]["p_value"] for e in tested]), strict=True):
            e["p_holm"] = p
        envs: dict[str, dict[str, list[int]]] = {}
        for env in sorted({_environment(r) for r in mine}, key=lambda e: (e is None, e if e is not None else 0)):
            name = "-" if env is None else f"env{env:03d}"
            envs[name] = {lv: [sum(bool(r["success"]) for r in by_level[lv] if _environment(r) == env),
                               sum(1 for r in by_level[lv] if _environment(r) == env)] for lv in order}
        out["strategies"][strategy] = {"levels": entries, "environments": envs}
    return out


def _pct(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{100 * x:.1f}%"


def _fixed(x: float, digits: int, unit: str = "") -> str:
    return "-" if not np.isfinite(x) else f"{x:.{digits}f}{unit}"


def _metres(x: float) -> str:
    return _fixed(x, 1, " m")


def format_comparison(doc: dict[str, Any]) -> str:
    """The comparison of :func:`compare_missions` as text: one table per strategy, then success per environment."""
    lines: list[str] = []
    for strategy, part in doc["strategies"].items():
        entries = part["levels"]
        n_env = max((e["environments"] for e in entries), default=0)
        lines.append(f"== {LABELS.get(strategy, strategy)}: {doc['axis']} compared with {doc['reference']!r} "
                     f"on paired missions (same environment, other settings, seed), {n_env} environment(s)")
        w = max([12, *(len(e["level"]) + 2 for e in entries)])
        head = (f"{'level':<{w}}{'missions':>9}{'success (II)':>14}{'95% CI':>16}{'success (V)':>13}{'declared':>10}"
                f"{'precision':>11}{'prec. >=':>10}{'timeouts':>10}{'d* timeouts':>13}{'d* covers':>11}"
                f"{'at timeouts':>13}"
                f"{'decl. time':>12}"
                f"{'distance':>10}{'error':>9}{'NEES':>7}{'fallbacks':>10}{'pairs':>7}"
                "  vs reference: (II) +won/-lost, p (Holm); (V) +won/-lost, p")
        lines += [head, "-" * len(head)]
        for e in entries:
            lo, hi = e["success_ci95"]
            ci = f"[{100 * lo:.1f}, {100 * hi:.1f}]" if np.isfinite(lo) else "-"
            test = "-"
            if "vs_reference" in e:
                a, b = e["vs_reference"], e["vs_reference_declared"]
                test = (f"(II) +{a['only_first']}/-{a['only_second']}, p = {a['p_value']:.2g} ({e['p_holm']:.2g}); "
                        f"(V) +{b['only_first']}/-{b['only_second']}, p = {b['p_value']:.2g}")
            lines.append(
                f"{e['level']:<{w}}{e['missions']:>9d}{_pct(e['success_rate']):>14}{ci:>16}"
                f"{_pct(e['declared_success_rate']):>13}{e['declared']:>10d}{_pct(e['declared_precision']):>11}"
                f"{_pct(e['declared_precision_lower95']):>10}{e['timeouts']:>10d}"
                f"{_metres(e['median_radius_timeouts_m']):>13}{_pct(e['d_star_coverage']):>11}"
                f"{_pct(e['d_star_coverage_timeouts']):>13}"
                f"{_fixed(e['mean_declared_time_s'], 1, ' s'):>12}"
                f"{_metres(e['median_final_distance_m']):>10}{_metres(e['median_final_error_m']):>9}"
                f"{_fixed(e['median_final_nees'], 2):>7}{e['fallback_steps']:>10d}{e['pairs']:>7d}  {test}"
            )
        envs = part["environments"]
        if len(envs) > 1:
            levels = [e["level"] for e in entries]
            lines.append("")
            lines.append("success (II) per environment, successes/missions:")
            lines.append(f"  {'environment':<13}" + "".join(f"{lv:>{max(14, len(lv) + 2)}}" for lv in levels))
            for name, cell in envs.items():
                lines.append(f"  {name:<13}" + "".join(
                    f"{(f'{cell[lv][0]}/{cell[lv][1]}' if cell[lv][1] else '-'):>{max(14, len(lv) + 2)}}"
                    for lv in levels))
        lines.append("")
    lines += ["Success (II): true final position within d, whatever the status (Table II). Success (V): declared",
              "and within d. prec. >=: one-sided 95 % Clopper-Pearson lower bound of the declared precision.",
              "d* timeouts: median certified radius of the timeouts. d* covers: share of the missions truly",
              "within their final d* (an honest belief: >= 1 - alpha). distance, error, NEES: medians over the",
              "missions of the true final distance to the waypoint, of the final position estimate's error and",
              "of its NEES. fallbacks: steps a failed solver's fallback planned. Tests: exact McNemar on the",
              "missions paired with the reference (+won/-lost: pairs only this level / only the reference",
              "succeeded); Holm over the levels compared with it."]
    return "\n".join(lines)
