"""Study plots from stored Monte Carlo results: one results directory or the cells of a sweep.

Per cell (a Monte Carlo directory: one solver / horizon / estimator / scenario) and strategy:
success with its 95 % Wilson interval, the distribution of mission times, FRMSD, declared precision
(share of declared missions truly within d, the promise of Theorem IV.2) with its Wilson interval;
the run-averaged position NEES over time with its two-sided chi-square band; and, from
``studies/solver_comparison.py``, each solver's cost gap against its solve time.
"""

from __future__ import annotations

import csv
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from momp_opt.estimation.consistency import average_nees_band
from momp_opt.plots._common import (
    CONSISTENCY_NPZ,
    ResultsCell,
    ResultsError,
    fit_legend,
    new_figure,
    row_width_problem,
    strategy_color,
    strategy_label,
    warn_missing,
)
from momp_opt.study import certified_radius_coverage, clopper_pearson_lower, wilson_interval

_DESCRIPTORS = ("solver", "horizon", "estimator", "scenario")
_ORDER = ("scenario", "solver", "horizon", "estimator")  # order in a tick label


LABEL_SEPARATOR = "|"  # sweep cell labels are "scenario|solver|N<h>|estimator[|field=value ...]"


def common_label_parts(cells: Sequence[ResultsCell]) -> list[str]:
    """The ``|``-separated parts shared by every cell's label (empty for a single cell or plain labels)."""
    if len(cells) < 2:
        return []
    parts = [c.label.split(LABEL_SEPARATOR) for c in cells]
    if len({len(p) for p in parts}) != 1 or len(parts[0]) < 2:
        return []
    return [p for i, p in enumerate(parts[0]) if all(q[i] == p for q in parts)]


def short_label(cell: ResultsCell, common: Sequence[str]) -> str:
    """A cell's label without the parts every cell shares, one part per line."""
    rest = [p for p in cell.label.split(LABEL_SEPARATOR) if p not in common] if common else [cell.label]
    return "\n".join(rest) or cell.label


def _label_mentions(cell: ResultsCell, key: str, value: str) -> bool:
    parts = cell.label.split(LABEL_SEPARATOR)
    return value in parts or (key == "horizon" and f"N{value}" in parts)


def cell_tick_labels(cells: Sequence[ResultsCell]) -> list[str]:
    """Tick label per cell: its label without the parts all cells share, plus the descriptors (scenario,
    solver, horizon, estimator) that tell the cells apart and are not already in the label.

    A single cell is described in full (its label is often just a directory name such as ``mc``), e.g.
    ``table2`` over ``paper_sim, grid, N = 1, ekf``.
    """
    def known(c: ResultsCell, k: str) -> str | None:
        v = c.summary.get(k)
        return None if v is None else str(v)

    if len(cells) == 1:
        varying = list(_DESCRIPTORS)
    else:
        varying = [k for k in _DESCRIPTORS if len({known(c, k) for c in cells} - {None}) > 1]
    common = common_label_parts(cells)
    out = []
    for c in cells:
        extra = []
        for k in _ORDER:
            v = known(c, k)
            if k in varying and v is not None and not _label_mentions(c, k, v):
                extra.append(f"N = {v}" if k == "horizon" else v if len(cells) == 1 else f"{k} {v}")
        sep = ", " if len(cells) == 1 else "\n"
        out.append("\n".join([short_label(c, common)] + ([sep.join(extra)] if extra else [])))
    return out


def _common_note(ax: Axes, cells: Sequence[ResultsCell]) -> None:
    """What every cell shares, above the title: a figure suptitle, so constrained layout makes room for
    it (an annotation at a fixed offset overlapped two-line titles)."""
    common = common_label_parts(cells)
    if common:
        ax.figure.suptitle("all cells: " + " | ".join(common), x=0.01, ha="left", fontsize=7, color="0.35")


def bar_positions(cells: Sequence[ResultsCell]) -> tuple[dict[str, list[tuple[int, float]]], dict[int, float]]:
    """Where each strategy's bar of each cell goes: cell j at x = j, its strategies side by side in 0.8.

    Returns
    -------
    positions : strategy -> [(cell index, x)]
    widths : cell index -> bar width in that cell
    """
    positions: dict[str, list[tuple[int, float]]] = {s: [] for s in all_strategies(cells)}
    widths = {}
    for j, c in enumerate(cells):
        present = [s for s in positions if s in c.strategies]
        widths[j] = 0.8 / max(len(present), 1)
        for i, s in enumerate(present):
            positions[s].append((j, j - 0.4 + widths[j] * (i + 0.5)))
    return positions, widths


def all_strategies(cells: Sequence[ResultsCell]) -> list[str]:
    """Union of the cells' strategies, in first-seen order."""
    return list(dict.fromkeys(s for c in cells for s in c.strategies))


def declared_counts(cell: ResultsCell, strategy: str) -> tuple[int, int] | None:
    """(successes, declared missions) of one strategy: from ``runs.csv``, else rebuilt from the summary's
    ``declared_rate``, ``declared_precision``, ``runs`` and ``errors``; None if neither records them."""
    if cell.runs:
        rows = [r for r in cell.rows(strategy) if r.get("status") == "declared"]
        return sum(bool(r.get("success")) for r in rows), len(rows)
    m = cell.summary["strategies"][strategy]
    try:
        n_ok = int(m["runs"]) - int(m.get("errors", 0))
        n = round(float(m["declared_rate"]) * n_ok)
        k = round(float(m["declared_precision"]) * n) if n else 0
    except (KeyError, TypeError, ValueError):
        return None
    return k, n


def declared_precision_interval(cell: ResultsCell, strategy: str) -> tuple[float, float, float, int]:
    """Declared precision and its 95 % Wilson interval.

    Counts from :func:`declared_counts` (``runs.csv``, or the summary's rates and run counts).

    Returns
    -------
    (rate, lo, hi, n_declared); NaN rate and interval when nothing was declared or nothing is recorded.
    """
    counts = declared_counts(cell, strategy)
    if counts is None or counts[1] == 0:
        return float("nan"), float("nan"), float("nan"), 0 if counts is None else counts[1]
    k, n = counts
    lo, hi = wilson_interval(k, n)
    return k / n, lo, hi, n


def completed_missions(cell: ResultsCell, strategy: str) -> int | None:
    """Missions of one strategy that ran (error rows left out): from ``runs.csv``, else ``runs - errors`` of
    the summary; None if neither records them."""
    if cell.runs:
        return sum(r.get("status") != "error" for r in cell.rows(strategy))
    m = cell.summary["strategies"][strategy]
    try:
        return int(m["runs"]) - int(m.get("errors", 0))
    except (KeyError, TypeError, ValueError):
        return None


def declared_success_interval(cell: ResultsCell, strategy: str) -> tuple[float, float, float]:
    """Section V's success rate (declared and truly within d) with its 95 % Wilson interval.

    Counted as :func:`declared_counts` counts (declared missions within d) over the missions that ran
    (:func:`completed_missions`), so a results directory written before the column existed gives it too.

    Returns
    -------
    (rate, lo, hi); NaN when nothing is recorded.
    """
    counts, n = declared_counts(cell, strategy), completed_missions(cell, strategy)
    if counts is None or not n:
        return float("nan"), float("nan"), float("nan")
    lo, hi = wilson_interval(counts[0], n)
    return counts[0] / n, lo, hi


def declared_precision_lower(cell: ResultsCell, strategy: str) -> float:
    """The declared precision's one-sided 95 % Clopper-Pearson lower bound (NaN when nothing was declared)."""
    counts = declared_counts(cell, strategy)
    return float("nan") if counts is None else clopper_pearson_lower(*counts)


def alpha_targets(cells: Sequence[ResultsCell]) -> list[float | None]:
    """1 - alpha of each cell's scenario (the promise of Theorem IV.2), read from its summary.

    A cell whose summary does not record its scenario gets None and a :class:`MissingDataWarning`
    naming the summary (the declared-precision figure then draws no 1 - alpha line for it).
    """
    out: list[float | None] = []
    for c in cells:
        sc = c.scenario()
        if sc is None:
            warn_missing(f"{c.scenario_problem}; no 1 - alpha line for cell {c.label!r} in the declared-precision "
                         "figure")
        out.append(None if sc is None else 1.0 - float(sc.alpha))
    return out


def _grouped_bars(
    ax: Axes,
    cells: Sequence[ResultsCell],
    value: Any,
    ylabel: str,
    percent: bool,
) -> None:
    """Bars grouped by cell, one colour per strategy; ``value(cell, strategy) -> (y, lo, hi)``."""
    positions, widths = bar_positions(cells)
    x = np.arange(len(cells))
    scale = 100.0 if percent else 1.0
    for i, (s, where) in enumerate(positions.items()):
        ys, err_lo, err_hi, pos, wid = [], [], [], [], []
        for j, xpos in where:
            y, lo, hi = value(cells[j], s)
            ys.append(scale * y)
            err_lo.append(scale * (y - lo) if np.isfinite(lo) else 0.0)
            err_hi.append(scale * (hi - y) if np.isfinite(hi) else 0.0)
            pos.append(xpos)
            wid.append(widths[j] * 0.92)
        ax.bar(pos, ys, wid, color=strategy_color(s, i), label=strategy_label(s), gid=f"bars_{s}")
        if any(e > 0 for e in err_lo + err_hi):
            ax.errorbar(pos, ys, yerr=[err_lo, err_hi], fmt="none", ecolor="black", capsize=3, lw=1,
                        label=f"_wilson_{s}")
    ax.set_xticks(x, cell_tick_labels(cells), fontsize=8, rotation=20 if len(cells) > 4 else 0,
                  ha="right" if len(cells) > 4 else "center")
    ax.set_ylabel(ylabel)
    ax.grid(True, axis="y", alpha=0.3)


def _legend_below(fig: Figure, ax: Axes) -> None:
    """The strategies' legend under the axes, where it cannot cover a bar."""
    handles, labels = ax.get_legend_handles_labels()
    fit_legend(fig, handles, labels, fontsize=8)


def _width(cells: Sequence[ResultsCell]) -> float:
    bars = sum(len(c.strategies) for c in cells)
    return min(5.0 + 0.5 * bars + 0.5 * len(cells), 20.0)


def success_figure(cells: Sequence[ResultsCell]) -> Figure:
    """Success rate per cell and strategy with 95 % Wilson intervals (``success_ci95`` of summary.json).

    Returns
    -------
    Figure; one bar container per strategy (label = strategy name), heights in percent.
    """
    fig = new_figure(_width(cells), 4.3)
    ax = fig.subplots()

    def value(c: ResultsCell, s: str) -> tuple[float, float, float]:
        m = c.summary["strategies"][s]
        lo, hi = m.get("success_ci95", [math.nan, math.nan])
        return float(m["success_rate"]), float(lo), float(hi)

    _grouped_bars(ax, cells, value, "success [%] (95 % Wilson interval)", percent=True)
    ax.set_ylim(0, 100)
    ax.set_title("Success: true final position within d", fontsize=10)
    _common_note(ax, cells)
    _legend_below(fig, ax)
    return fig


def declared_precision_figure(
    cells: Sequence[ResultsCell], target: float | Sequence[float | None] | None = None
) -> Figure:
    """Declared precision (share of declared missions truly within d) with 95 % Wilson intervals and the
    number n of declared missions on every bar.

    Parameters
    ----------
    cells : results cells
    target : float or sequence of (float or None), optional
        1 - alpha, drawn as the promise of Theorem IV.2: one value for every cell, or one per cell
        (e.g. :func:`alpha_targets`); a line across the axes when all cells share it, else a segment
        over each cell's bars.

    Returns
    -------
    Figure; bar containers labelled by strategy, texts ``n = ...`` with gid ``n_<strategy>``, the
    target line(s) with gid ``target``.
    """
    fig = new_figure(_width(cells), 4.3)
    ax = fig.subplots()
    _grouped_bars(ax, cells, lambda c, s: declared_precision_interval(c, s)[:3],
                  "declared precision [%] (95 % Wilson interval)", percent=True)
    positions, _ = bar_positions(cells)
    for s, where in positions.items():
        for j, xpos in where:
            rate, _, hi, n = declared_precision_interval(cells[j], s)
            top = hi if np.isfinite(hi) else rate if np.isfinite(rate) else 0.0
            ax.annotate(f"n = {n}", (xpos, 100 * top), xytext=(0, 3), textcoords="offset points", ha="center",
                        va="bottom", fontsize=7, gid=f"n_{s}")
    targets = [target] * len(cells) if target is None or isinstance(target, int | float) else list(target)
    if len(targets) != len(cells):
        raise ValueError(f"target: {len(targets)} values for {len(cells)} cells")
    known = {t for t in targets if t is not None}
    if len(known) == 1 and None not in targets:
        t = known.pop()
        ax.axhline(100 * t, color="black", ls=":", lw=1.2, label=f"1 - alpha = {100 * t:.0f} %", gid="target")
    else:
        for j, t in enumerate(targets):
            if t is not None:
                ax.hlines(100 * t, j - 0.45, j + 0.45, color="black", ls=":", lw=1.2, gid="target",
                          label="1 - alpha of the cell" if j == targets.index(t) else None)
    ax.set_ylim(0, 105)
    ax.set_yticks(np.arange(0, 101, 20))
    ax.set_title("Declared precision: of the missions declared complete, the share truly within d\n"
                 "(n = missions declared)", fontsize=10)
    _common_note(ax, cells)
    _legend_below(fig, ax)
    return fig


def frmsd_figure(cells: Sequence[ResultsCell]) -> Figure:
    """FRMSD (root-mean-square final distance to the waypoint) per cell and strategy, all missions and
    without the missions ending more than 1 km off (``frmsd_m_excl_lost``), log scale."""
    fig = new_figure(_width(cells), 4.3)
    axes = fig.subplots(1, 2, sharey=True)
    for ax, key, title in ((axes[0], "frmsd_m", "FRMSD, all missions"),
                           (axes[1], "frmsd_m_excl_lost", "FRMSD without the missions\nending > 1 km off")):
        _grouped_bars(ax, cells, lambda c, s, key=key: (float(c.summary["strategies"][s].get(key, math.nan)),
                                                        math.nan, math.nan), "FRMSD [m]", percent=False)
        ax.set_yscale("log")
        ax.set_title(title, fontsize=10)
    _legend_below(fig, axes[0])
    _common_note(axes[0], cells)
    return fig


def mission_time_figure(cells: Sequence[ResultsCell]) -> Figure:
    """Distribution of mission end times (declaration, or the timeout) per cell and strategy, from runs.csv.

    Raises
    ------
    ValueError
        If no cell has a runs.csv.
    """
    if not any(c.runs for c in cells):
        raise ValueError("cells: no runs.csv in any results directory; mission times need per-mission rows")
    positions, widths = bar_positions(cells)
    fig = new_figure(_width(cells), 4.3)
    ax = fig.subplots()
    for i, (s, where) in enumerate(positions.items()):
        data, pos, wid = [], [], []
        for j, xpos in where:
            t = cells[j].column(s, "end_time")
            if t.size:
                data.append(t)
                pos.append(xpos)
                wid.append(widths[j] * 0.85)
        if not data:
            continue
        bp = ax.boxplot(data, positions=pos, widths=wid, patch_artist=True, whis=(5, 95),
                        showfliers=False, manage_ticks=False)
        for box in bp["boxes"]:
            box.set_facecolor(strategy_color(s, i))
            box.set_alpha(0.75)
            box.set_gid(f"box_{s}")
        for med in bp["medians"]:
            med.set_color("black")
        ax.plot(pos, [float(np.mean(d)) for d in data], "D", color=strategy_color(s, i), mec="black", ms=5, ls="none",
                gid=f"mean_{s}")
        ax.plot([], [], "s", color=strategy_color(s, i), label=strategy_label(s), ms=8)
    ax.set_xticks(np.arange(len(cells)), cell_tick_labels(cells), fontsize=8)
    ax.set_ylabel("mission time [s]")
    ax.set_title("Mission time: box = quartiles, whiskers = 5-95 %, diamond = mean\n"
                 "(a timed-out mission counts at the timeout)", fontsize=10)
    ax.grid(True, axis="y", alpha=0.3)
    _legend_below(fig, ax)
    _common_note(ax, cells)
    return fig


def radius_coverage(cell: ResultsCell, strategy: str) -> tuple[float, float, float, int]:
    """Coverage of the certified radius d* and its 95 % Wilson interval, (rate, lo, hi, n).

    From ``runs.csv`` (:func:`momp_opt.study.certified_radius_coverage` on the rows), else the summary's
    ``d_star_coverage``; NaN where neither records it (results from before the column).
    """
    if cell.runs:
        cov = certified_radius_coverage([r for r in cell.rows(strategy) if r.get("status") != "error"])
        lo, hi = cov["ci95"]
        return cov["rate"], lo, hi, cov["n"]
    m = cell.summary["strategies"][strategy]
    lo, hi = (m.get("d_star_coverage_ci95") or [math.nan, math.nan])[:2]
    rate = m.get("d_star_coverage")
    return (math.nan if rate is None else float(rate), _nan(lo), _nan(hi), int(m.get("d_star_coverage_missions") or 0))


def _nan(x: Any) -> float:
    return math.nan if x is None else float(x)


def integrity_figure(cells: Sequence[ResultsCell]) -> Figure:
    """Integrity diagram (Stanford style): each mission's true final distance to the waypoint against its d*.

    One panel per strategy, the missions of every cell pooled. Above the diagonal the truth lies
    within the certified radius d* of (42) (Theorem IV.2); the shaded triangle below it is where the
    truth is outside d* — integrity failures, counted in the panel's title. An honest belief keeps at
    most alpha of the missions there. Dotted lines: the mission's d.

    Raises
    ------
    ValueError
        If no cell has a runs.csv with the ``certified_radius`` column.
    """
    strategies = list(dict.fromkeys(s for c in cells for s in c.strategies))
    data = {}
    for s in strategies:
        pts = [(c.column(s, "final_distance"), c.column(s, "certified_radius")) for c in cells
               if c.runs and s in c.strategies]
        pairs = [(x, y) for x, y in pts if x.size and x.size == y.size]
        if pairs:
            data[s] = (np.concatenate([x for x, _ in pairs]), np.concatenate([y for _, y in pairs]))
    if not data:
        raise ValueError("cells: no runs.csv with final_distance and certified_radius in any results directory")
    d_values = sorted({float(c.summary.get("scenario_config", {}).get("mission", {}).get("d", math.nan))
                       for c in cells} - {math.nan})
    fig = new_figure(3.6 * len(data) + 0.6, 4.0)
    axes = np.atleast_1d(fig.subplots(1, len(data), sharex=True, sharey=True))
    finite = np.concatenate([np.concatenate(v) for v in data.values()])
    finite = finite[np.isfinite(finite) & (finite > 0)]
    lo, hi = (max(float(finite.min()) / 1.5, 1e-2), float(finite.max()) * 1.5) if finite.size else (1.0, 1e3)
    for i, (ax, (s, (dist, radius))) in enumerate(zip(axes, data.items(), strict=True)):
        ok = np.isfinite(dist) & np.isfinite(radius)
        dist, radius = dist[ok], radius[ok]
        outside = dist > radius
        ax.fill_between([lo, hi], [lo, lo], [lo, hi], color="tab:red", alpha=0.12, lw=0, gid="outside_region")
        ax.plot([lo, hi], [lo, hi], color="0.3", lw=0.8)
        ax.scatter(dist[~outside], np.maximum(radius[~outside], lo), s=9, color=strategy_color(s, i), alpha=0.6,
                   lw=0, gid=f"covered_{s}")
        ax.scatter(dist[outside], np.maximum(radius[outside], lo), s=14, color="tab:red", marker="x", lw=0.9,
                   gid=f"outside_{s}")
        for d in d_values:
            ax.axvline(d, color="0.5", ls=":", lw=0.8)
            ax.axhline(d, color="0.5", ls=":", lw=0.8)
        n = int(ok.sum())
        share = f"{100 * outside.sum() / n:.1f} %" if n else "-"
        ax.set_title(f"{strategy_label(s)}: truth outside d* in {int(outside.sum())} of {n} ({share})", fontsize=9)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlim(lo, hi)
        ax.set_ylim(lo, hi)
        ax.set_xlabel("true final distance to the waypoint [m]")
        ax.grid(True, which="major", alpha=0.3)
    axes[0].set_ylabel("certified radius d* at the end [m]")
    _common_note(axes[0], cells)
    return fig


def run_average(series: np.ndarray, min_runs: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Average over active runs of a (runs, time) series (NaN after a mission ended).

    Returns
    -------
    mean : (time,) NaN where fewer than ``min_runs`` runs are active
    n_active : (time,) int
    """
    series = np.asarray(series, dtype=float)
    active = np.isfinite(series)
    n = active.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n >= min_runs, np.nansum(series, axis=0) / n, np.nan)
    return mean, n


STAT_NAMES = {"nees_position": "position NEES", "nees_state": "state NEES", "nis": "NIS"}
DOF_FIELDS = {"nees_position": None, "nees_state": "state_dof", "nis": "nis_dof"}
"""Per statistic, the ``summary["strategies"][name]`` field recording one run's degrees of freedom (None:
the 2-D position NEES, 2 by definition)."""


def recorded_dof(cell: ResultsCell, strategy: str, stat: str) -> int:
    """Degrees of freedom of one run's ``stat`` as the results record them.

    2 for ``nees_position``; ``state_dof`` / ``nis_dof`` of the strategy's summary for ``nees_state`` /
    ``nis``, else from the recorded scenario (state dimension; unknown SOPs + 1 pseudoranges).

    Raises
    ------
    ResultsError
        If neither the summary nor its scenario records it (the message names summary.json).
    """
    if stat not in DOF_FIELDS:
        raise ValueError(f"stat: expected one of {sorted(DOF_FIELDS)}, got {stat!r}")
    key = DOF_FIELDS[stat]
    if key is None:
        return 2
    value = cell.summary["strategies"].get(strategy, {}).get(key)
    if value is not None:
        return int(value)
    sc = cell.scenario()
    if sc is not None:
        return int(sc.state_dim if stat == "nees_state" else sc.n_sops + 1)
    raise ResultsError(f"{cell.path / 'summary.json'}: field 'strategies.{strategy}.{key}' missing and no "
                       "'scenario_config' to derive it from; give the degrees of freedom (--dof)")


def nees_figure(
    cells: Sequence[ResultsCell],
    stat: str = "nees_position",
    dof: int | None = None,
    min_runs: int = 10,
    confidence: float = 0.95,
) -> Figure:
    """Run-averaged NEES (or NIS) over time with its two-sided chi-square band, one panel per cell.

    The median over active runs is drawn dashed: a few lost missions dominate the mean.

    For N active runs of a consistent filter, N times the average is chi-square with N dof degrees of
    freedom (:func:`momp_opt.estimation.consistency.average_nees_band`); the band narrows as N grows and
    widens as missions end.

    Parameters
    ----------
    cells : results cells with ``consistency.npz``
    stat : ``nees_position``, ``nees_state`` or ``nis``
    dof : int, optional
        Degrees of freedom of one run's statistic; by default the recorded one (:func:`recorded_dof`).
        A value differing from the recorded one is used, with a :class:`MissingDataWarning`.
    min_runs : time points with fewer active runs are not drawn (all runs, if the Monte Carlo is smaller)
    confidence : band probability

    Returns
    -------
    Figure; per cell an Axes with lines ``nees_<strategy>`` / ``nees_median_<strategy>``, bands
    ``band_<strategy>`` and the expectation line(s) ``expectation`` at the degrees of freedom. The time
    axis is in seconds from the recorded scenario's T and the series' stride; if either is not recorded
    it is in samples, with a :class:`MissingDataWarning`.

    Raises
    ------
    ResultsError
        If no cell has the series ``<strategy>/<stat>`` (the message names the cells' consistency.npz),
        or ``dof`` is None and a cell does not record it.
    """
    usable = [c for c in cells if any(f"{s}/{stat}" in c.consistency for s in c.strategies)]
    if not usable:
        where = ", ".join(str(c.path / CONSISTENCY_NPZ) + (" (missing)" if CONSISTENCY_NPZ in c.missing else "")
                          for c in cells)
        raise ResultsError(f"{where}: no series '<strategy>/{stat}'")
    ncol = min(len(usable), 3)
    nrow = math.ceil(len(usable) / ncol)
    fig = new_figure(5.2 * ncol, 3.6 * nrow + 0.3)
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    common = common_label_parts(usable)
    for ax, c in zip(axes, usable, strict=False):
        T, stride = c.time_step(), c.stride_steps
        if T is None:
            warn_missing(f"{c.scenario_problem}; NEES time axis of cell {c.label!r} in samples, not seconds")
        elif stride is None:
            warn_missing(f"{c.path / CONSISTENCY_NPZ}: records no 'stride_steps'; NEES time axis of cell "
                         f"{c.label!r} in samples, not seconds")
        seconds = T is not None and stride is not None
        step = stride * T if seconds else 1.0
        dofs = []
        for i, s in enumerate(c.strategies):
            key = f"{s}/{stat}"
            if key not in c.consistency:
                continue
            if dof is None:
                k = recorded_dof(c, s, stat)
            else:
                k = dof
                try:
                    rec = recorded_dof(c, s, stat)
                except ResultsError:
                    rec = None
                if rec is not None and rec != dof:
                    warn_missing(f"{c.path / 'summary.json'}: {stat} of {s} has {rec} degrees of freedom; "
                                 f"drawn with the {dof} asked for")
            dofs.append(k)
            need = min(min_runs, c.consistency[key].shape[0])  # a Monte Carlo smaller than min_runs: all runs
            mean, n = run_average(c.consistency[key], need)
            t = np.arange(mean.size) * step
            color = strategy_color(s, i)
            ax.plot(t, mean, color=color, lw=1.3, label=f"{strategy_label(s)}: mean", gid=f"nees_{s}")
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns after every mission ended
                median = np.where(n >= need, np.nanmedian(c.consistency[key], axis=0), np.nan)
            ax.plot(t, median, color=color, lw=1.0, ls="--", alpha=0.8, label=f"{strategy_label(s)}: median",
                    gid=f"nees_median_{s}")
            lo, hi = average_nees_band(np.maximum(n, 1), k, confidence)
            show = n >= need
            ax.fill_between(t, np.where(show, lo, np.nan), np.where(show, hi, np.nan), color=color, alpha=0.18,
                            lw=0, gid=f"band_{s}")
        for k in dict.fromkeys(dofs):
            ax.axhline(k, color="black", ls=":", lw=1.0, gid="expectation")
        ax.set_yscale("log")
        ax.set_xlabel("time [s]" if seconds else "sample (time not recorded)" if T is None
                      else "sample (stride not recorded)")
        ax.set_ylabel(f"average {STAT_NAMES[stat]}")
        name = short_label(c, common).replace("\n", " | ")
        expect = ", ".join(str(k) for k in dict.fromkeys(dofs))
        ax.set_title(f"{name}: {100 * confidence:.0f} % band, expectation {expect} (dof)", fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes[len(usable):]:
        ax.set_visible(False)
    if common:
        fig.suptitle("all cells: " + " | ".join(common), fontsize=8, color="0.35")
    return fig


def read_solver_comparison(path: str | Path) -> list[dict[str, Any]]:
    """Rows of ``studies/solver_comparison.py``'s ``results.csv`` (solver, gap_rel, time_ms, ...).

    Raises
    ------
    ResultsError
        Naming the file: unreadable or not text, no header, a column missing, no rows, or a row with
        more or fewer fields than the header.
    """
    path = Path(path)
    what = "not a solver comparison results.csv"
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            header = reader.fieldnames or []
            # the header first: a file of another kind (a TOML, a JSON) is named as such, not as empty
            absent = [key for key in ("solver", "gap_rel", "time_ms") if key not in header]
            if absent:
                raise ResultsError(f"{path}: {what} (column {absent[0]!r} missing)")
            rows = []
            for row in reader:
                problem = row_width_problem(row, header)
                if problem:
                    raise ResultsError(f"{path}: line {reader.line_num}: {problem}")
                rows.append(row)
    except OSError as exc:
        raise ResultsError(f"{path}: cannot be read ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise ResultsError(f"{path}: {what} (not UTF-8 text: byte {exc.start} is 0x{exc.object[exc.start]:02x})") \
            from exc
    except csv.Error as exc:
        raise ResultsError(f"{path}: {what} ({exc})") from exc
    if not rows:
        raise ResultsError(f"{path}: no rows (only the header)")
    return rows


def solver_gap_figure(rows: Sequence[dict[str, Any]], floor: float = 1e-16) -> Figure:
    """Relative cost gap against solve time, one colour per solver: every problem and the solver's median.

    Parameters
    ----------
    rows : rows of results.csv (``solver``, ``gap_rel``, ``time_ms``)
    floor : gaps below it (including exact zeros) are drawn at it on the log axis
    """
    if not rows:
        raise ValueError("rows: empty solver comparison")
    solvers = list(dict.fromkeys(str(r["solver"]) for r in rows))
    fig = new_figure(8.0, 5.0)
    ax = fig.subplots()
    for i, s in enumerate(solvers):
        mine = [r for r in rows if str(r["solver"]) == s and r["gap_rel"] not in ("", "nan")]
        gap = np.maximum(np.array([float(r["gap_rel"]) for r in mine]), floor)
        ms = np.array([float(r["time_ms"]) for r in mine])
        ok = np.isfinite(gap) & np.isfinite(ms)
        ax.scatter(ms[ok], gap[ok], s=6, alpha=0.25, color=f"C{i}", rasterized=True)
        ax.plot([np.median(ms[ok])], [np.median(gap[ok])], "o", ms=9, mec="black", color=f"C{i}", label=s,
                gid=f"median_{s}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("solve time per planning step [ms]")
    ax.set_ylabel(f"relative cost gap to the best (floored at {floor:g})")
    ax.set_title("Solvers on identical recorded beliefs: dots = problems, circles = medians", fontsize=10)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=7, ncol=2)
    return fig
