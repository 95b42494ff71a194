"""One mission (Figs. 5-7): true and estimated UAV trajectories, true and estimated SOP positions with
their uncertainty ellipses, the final 1 - alpha position ellipse, the waypoint with its d-circle and a
zoomed inset at the waypoint; several strategies of the same seed side by side (common random numbers).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from momp_opt.config import Scenario
from momp_opt.mission import MissionResult, StepRecord, run_mission
from momp_opt.plots._common import (
    EST_COLOR,
    TRUE_COLOR,
    ResultsError,
    confidence_ellipse,
    d_circle,
    ellipse_axes,
    fit_legend,
    new_figure,
    row_width_problem,
    strategy_label,
    warn_missing,
)

SOP_COLOR = "black"
SOP_EST_COLOR = "tab:brown"


def fly_missions(scenario: Scenario, strategies: Sequence[str], seed: int) -> dict[str, MissionResult]:
    """Fly one mission per strategy on the same seed (same truth, initial estimate and noise).

    Parameters
    ----------
    scenario : Scenario
    strategies : sequence of str
        Any of ``naive``, ``momp``, ``adaptive``.
    seed : int

    Returns
    -------
    dict strategy -> MissionResult, each with its per-step record.
    """
    return {s: run_mission(scenario, s, seed, record=True) for s in strategies}


STEPS_CSV = "steps.csv"
MISSION_JSON = "mission.json"
_UAV_COLUMNS = ("x", "y", "vx", "vy", "clk_bias", "clk_drift")


def record_from_steps_csv(path: str | Path) -> StepRecord:
    """Rebuild a :class:`StepRecord` from a ``steps.csv`` written by ``momp run --out``.

    The SOP position covariances are read from the ``sop<j>_cov_xx/xy/yy`` columns; a ``steps.csv``
    written before they were recorded gives NaN covariances (no SOP ellipses) and a
    :class:`~momp_opt.plots._common.MissingDataWarning`.

    Raises
    ------
    ResultsError
        If the file is unreadable, empty, truncated (a row shorter than the header) or lacks a
        required column; the message names the file (and the column or line).
    """
    path = Path(path)
    try:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
            fields = reader.fieldnames or []
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ResultsError(f"{path}: unreadable ({exc})") from exc
    if not rows:
        raise ResultsError(f"{path}: no rows")
    for i, r in enumerate(rows):
        problem = row_width_problem(r, fields)
        if problem:
            raise ResultsError(f"{path}: line {i + 2}: row has {problem}")
    try:
        cols = {k: np.array([float(r[k]) if r[k] != "" else np.nan for r in rows]) for k in rows[0]}
    except ValueError as exc:
        raise ResultsError(f"{path}: not a number ({exc})") from exc
    for key in ["t", "cov_xx", "cov_xy", "cov_yy", "indicator"] + [f"{p}_{n}" for p in ("true", "est")
                                                                   for n in _UAV_COLUMNS]:
        if key not in cols:
            raise ResultsError(f"{path}: column {key!r} missing")
    m = sum(1 for k in cols if k.startswith("sop") and k.endswith("_est_x"))
    K = len(rows)

    def sym(xx: np.ndarray, xy: np.ndarray, yy: np.ndarray) -> np.ndarray:
        return np.stack([np.stack([xx, xy], -1), np.stack([xy, yy], -1)], -2)

    cov = sym(cols["cov_xx"], cols["cov_xy"], cols["cov_yy"])
    sop = np.stack([np.stack([cols[f"sop{j + 1}_est_x"], cols[f"sop{j + 1}_est_y"]], -1) for j in range(m)], 1) \
        if m else np.zeros((K, 0, 2))
    nan = np.full(K, np.nan)
    sop_cov = np.full((K, m, 2, 2), np.nan)
    for j in range(m):
        names = [f"sop{j + 1}_cov_{e}" for e in ("xx", "xy", "yy")]
        if all(n in cols for n in names):
            sop_cov[:, j] = sym(*(cols[n] for n in names))
    if m and not np.isfinite(sop_cov).any():
        warn_missing(f"{path}: no SOP covariance columns (sop1_cov_xx, ...); SOP ellipses not drawn")
    return StepRecord(
        t=cols["t"],
        truth=np.stack([cols[f"true_{n}"] for n in _UAV_COLUMNS], -1),
        estimate=np.stack([cols[f"est_{n}"] for n in _UAV_COLUMNS], -1),
        position_cov=cov,
        sop_estimate=sop,
        sop_position_cov=sop_cov,
        input=np.stack([cols.get("a", nan), cols.get("theta", nan)], -1),
        indicator=cols["indicator"],
        stopping_bound=cols.get("stopping_bound", nan),
        nis=cols.get("nis", nan),
        feasible=cols.get("feasible", np.ones(K)).astype(bool),
        certified_radius=cols.get("certified_radius", nan),  # absent from steps.csv written before it existed
    )


_MISSION_FIELDS = ("seed", "strategy", "solver", "status", "success", "end_time", "final_true_x", "final_true_y",
                   "final_est_x", "final_est_y", "final_error", "final_distance", "final_nees",
                   "infeasible_steps", "fallback_steps", "steps", "wall_time")


def load_run(path: str | Path) -> MissionResult | StepRecord:
    """A stored ``momp run --out`` mission: its ``mission.json`` and ``steps.csv``.

    Parameters
    ----------
    path : path
        The run directory, or its ``steps.csv``.

    Returns
    -------
    MissionResult
        With ``record`` from ``steps.csv`` and the outcome (strategy, seed, status, ...) from
        ``mission.json``, so figures name and colour it as a freshly flown mission. A run without
        ``mission.json`` gives the bare StepRecord and a MissingDataWarning.

    Raises
    ------
    ResultsError
        If ``steps.csv`` is missing or damaged, or ``mission.json`` is truncated or lacks a field.
    """
    path = Path(path)
    steps = path / STEPS_CSV if path.is_dir() else path
    if not steps.is_file():
        raise ResultsError(f"{steps}: missing (expected a 'momp run --out' directory or its steps.csv)")
    record = record_from_steps_csv(steps)
    meta = steps.parent / MISSION_JSON
    if not meta.is_file():
        warn_missing(f"{meta}: missing; the mission is labelled by its directory name, without strategy or outcome")
        return record
    try:
        row = json.loads(meta.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ResultsError(f"{meta}: unreadable ({exc})") from exc
    except json.JSONDecodeError as exc:
        raise ResultsError(f"{meta}: not valid JSON, truncated? ({exc})") from exc
    except RecursionError:  # the decoder recurses per nesting level; a mission.json is one flat table
        raise ResultsError(f"{meta}: not a table of mission fields (arrays or objects nested too deeply to read)") \
            from None
    if not isinstance(row, dict):
        raise ResultsError(f"{meta}: not a table")
    absent = [k for k in _MISSION_FIELDS if k not in row]
    if absent:
        raise ResultsError(f"{meta}: field {absent[0]!r} missing")
    return MissionResult(
        seed=int(row["seed"]), strategy=str(row["strategy"]), solver=str(row["solver"]), status=str(row["status"]),
        success=bool(row["success"]), end_time=float(row["end_time"]),
        final_true_position=np.array([row["final_true_x"], row["final_true_y"]], dtype=float),
        final_estimated_position=np.array([row["final_est_x"], row["final_est_y"]], dtype=float),
        final_error=float(row["final_error"]), final_distance=float(row["final_distance"]),
        final_nees=float(row["final_nees"]), infeasible_steps=int(row["infeasible_steps"]),
        fallback_steps=int(row["fallback_steps"]), steps=int(row["steps"]), wall_time=float(row["wall_time"]),
        certified_radius=_float_or_nan(row.get("certified_radius")), record=record,
    )


def _float_or_nan(value: object) -> float:
    """A number of ``mission.json``; NaN for ``null`` (an undefined value) or a field it lacks."""
    return float("nan") if value is None else float(value)


def load_runs(paths: Sequence[str | Path]) -> dict[str, MissionResult | StepRecord]:
    """Several stored runs (:func:`load_run`) keyed for :func:`mission_figure`: by strategy, with the seed
    added when two runs share a strategy, by directory name for runs without ``mission.json``."""
    runs = [(Path(p), load_run(p)) for p in paths]
    names = [m.strategy if isinstance(m, MissionResult) else (p if p.is_dir() else p.parent).name for p, m in runs]
    out: dict[str, MissionResult | StepRecord] = {}
    for (_, m), name in zip(runs, names, strict=True):
        key = name
        if names.count(name) > 1 and isinstance(m, MissionResult):
            key = f"{name} (seed {m.seed})"
        while key in out:
            key += "'"
        out[key] = m
    return out


def _draw_scene(ax: Axes, scenario: Scenario, record: StepRecord, probability: float, zoom: bool) -> None:
    truth, est = record.truth, record.estimate
    ax.plot(truth[:, 0], truth[:, 1], "-", color=TRUE_COLOR, lw=1.3, label="true UAV", gid="true_uav")
    ax.plot(est[:, 0], est[:, 1], "--", color=EST_COLOR, lw=1.1, label="estimated UAV", gid="est_uav")
    wp = scenario.waypoint
    ax.add_patch(d_circle(wp, scenario.d, color="tab:gray", ls=":", lw=1.4, label=f"d = {scenario.d:g} m",
                          gid="d_circle"))
    ax.plot([wp[0]], [wp[1]], "*", color="gold", mec="black", ms=12 if not zoom else 9, label="waypoint",
            gid="waypoint", ls="none")
    last = record.t.size - 1
    if last >= 0 and np.all(np.isfinite(record.position_cov[last])):
        ax.add_patch(confidence_ellipse(est[last, :2], record.position_cov[last], probability, color=EST_COLOR,
                                        lw=1.6, label=f"final {100 * probability:.0f} % ellipse",
                                        gid="final_ellipse"))
        ax.plot([truth[last, 0]], [truth[last, 1]], "o", color=TRUE_COLOR, ms=4, ls="none")
        ax.plot([est[last, 0]], [est[last, 1]], "x", color=EST_COLOR, ms=5, ls="none")
    if zoom:
        return
    ax.plot([truth[0, 0]], [truth[0, 1]], "s", color=TRUE_COLOR, ms=5, ls="none", label="start")
    sops = np.array([s.state[:2] for s in scenario.sops])
    a = scenario.anchor.state[:2]
    ax.plot([a[0]], [a[1]], "^", color=SOP_COLOR, ms=9, mfc="white", ls="none", label="anchor SOP", gid="anchor")
    ax.plot(sops[:, 0], sops[:, 1], "^", color=SOP_COLOR, ms=8, ls="none", label="true SOPs", gid="true_sops")
    if last >= 0 and record.sop_estimate.shape[1]:
        se = record.sop_estimate[last]
        ax.plot(se[:, 0], se[:, 1], "v", color=SOP_EST_COLOR, ms=7, ls="none", label="estimated SOPs",
                gid="est_sops")
        for j in range(se.shape[0]):
            C = record.sop_position_cov[last, j]
            if np.all(np.isfinite(C)):
                ax.add_patch(confidence_ellipse(se[j], C, probability, color=SOP_EST_COLOR, lw=1.0,
                                                gid=f"sop_ellipse_{j + 1}"))


def _inset_half_width(scenario: Scenario, record: StepRecord, probability: float) -> float:
    """Half-width of the zoom: the d-circle, the final positions and the final ellipse, whichever is widest,
    capped at 6 d so the inset stays a zoom."""
    wp, d = scenario.waypoint, scenario.d
    reach = 1.3 * d
    last = record.t.size - 1
    if last >= 0:
        for p in (record.truth[last, :2], record.estimate[last, :2]):
            if np.all(np.isfinite(p)):
                reach = max(reach, 1.15 * float(np.max(np.abs(p - wp))) + 0.1 * d)
        if np.all(np.isfinite(record.position_cov[last])):
            w, _, _ = ellipse_axes(record.position_cov[last], probability)
            reach = max(reach, float(np.max(np.abs(record.estimate[last, :2] - wp))) + 0.55 * w)
    return min(reach, 6.0 * d)


# Inset boxes in axes fractions, lower right first (as in Figs. 6-7); room is left for the inset's tick labels.
_CORNERS = ([0.6, 0.08, 0.38, 0.38], [0.1, 0.08, 0.38, 0.38], [0.6, 0.6, 0.38, 0.38], [0.1, 0.6, 0.38, 0.38])


def _emptiest_corner(ax: Axes, record: StepRecord, scenario: Scenario) -> list[float]:
    """The corner (lower right first, as in Figs. 6-7) whose inset box would hide the fewest data points."""
    ax.autoscale_view()
    ax.apply_aspect()
    # Transmitters and the waypoint weigh as much as a whole trajectory: hiding them is worse.
    landmarks = np.concatenate([np.array([s.state[:2] for s in scenario.sops]), scenario.anchor.state[None, :2],
                                scenario.waypoint[None, :]])
    if record.sop_estimate.shape[1]:
        landmarks = np.concatenate([landmarks, record.sop_estimate[-1]])
    pts = np.concatenate([record.truth[:, :2], record.estimate[:, :2], landmarks])
    weight = np.concatenate([np.ones(2 * record.t.size), np.full(len(landmarks), float(record.t.size))])
    ok = np.all(np.isfinite(pts), axis=1)
    frac, weight = ax.transLimits.transform(pts[ok]), weight[ok]
    counts = []
    for x0, y0, w, h in _CORNERS:
        inside = (frac[:, 0] > x0 - 0.04) & (frac[:, 0] < x0 + w + 0.04) & (frac[:, 1] > y0 - 0.04) & (
            frac[:, 1] < y0 + h + 0.04)
        counts.append(float(weight[inside].sum()))
    return _CORNERS[int(np.argmin(counts))]


def draw_mission(
    ax: Axes,
    scenario: Scenario,
    record: StepRecord,
    title: str | None = None,
    inset: bool = True,
    legend: bool = True,
) -> Axes | None:
    """Draw one mission (Figs. 5-7) on ``ax``.

    The final position ellipse is the 1 - alpha region of N(r_hat, Sigma_r) at the last step, i.e.
    semi-axes sqrt(eta_alpha lambda_i) (Lemma IV.2, eq. (48)); the SOP ellipses use the same
    probability on the SOP position blocks of Sigma. The d-circle is the target perimeter of (15).

    Parameters
    ----------
    ax : matplotlib Axes
    scenario : Scenario
        True SOP positions, waypoint, d and alpha.
    record : StepRecord
        The mission's per-step history (``run_mission(..., record=True).record``).
    title : str, optional
    inset : bool
        Add a zoomed inset at the waypoint (lower right).
    legend : bool

    Returns
    -------
    The inset Axes, or None.
    """
    if record.t.size == 0:
        raise ValueError("record: the mission has no recorded steps")
    probability = 1.0 - scenario.alpha
    _draw_scene(ax, scenario, record, probability, zoom=False)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)
    if legend:
        ax.legend(loc="upper left", fontsize=7, framealpha=0.85)
    if not inset:
        return None
    h = _inset_half_width(scenario, record, probability)
    wp = scenario.waypoint
    # The zoomed region lies within the main view, so its outline (indicate_inset_zoom) is not clipped.
    ax.update_datalim(np.array([[wp[0] - h, wp[1] - h], [wp[0] + h, wp[1] + h]]))
    ax.autoscale_view()
    ins = ax.inset_axes(_emptiest_corner(ax, record, scenario))
    _draw_scene(ins, scenario, record, probability, zoom=True)
    ins.set_xlim(wp[0] - h, wp[0] + h)
    ins.set_ylim(wp[1] - h, wp[1] + h)
    ins.set_aspect("equal", adjustable="box")
    ins.tick_params(labelsize=6)
    ins.set_gid("inset")
    ax.indicate_inset_zoom(ins, edgecolor="0.4")
    return ins


def mission_title(result: MissionResult) -> str:
    """Panel title, e.g. ``Adaptive MOMP, seed 3: declared at 91.3 s, final distance 12.0 m (success)``."""
    verdict = "success" if result.success else "failure"
    return (f"{strategy_label(result.strategy)}, seed {result.seed}: {result.status} at {result.end_time:.1f} s,\n"
            f"final distance {result.final_distance:.1f} m ({verdict})")


def mission_figure(
    scenario: Scenario,
    missions: Mapping[str, MissionResult | StepRecord],
    inset: bool = True,
    panel_size: float = 5.2,
) -> Figure:
    """Figs. 5-7 side by side: one panel per strategy, same seed.

    Parameters
    ----------
    scenario : Scenario
    missions : mapping strategy -> MissionResult (with a record) or StepRecord
        E.g. :func:`fly_missions` or records read by :func:`record_from_steps_csv`.
    inset : bool
        Zoomed inset at the waypoint in each panel.
    panel_size : float
        Inches per panel.

    Returns
    -------
    Figure with one main Axes per strategy (in ``fig.axes``, insets are children of them).
    """
    if not missions:
        raise ValueError("missions: empty; give at least one strategy's mission")
    fig = new_figure(panel_size * len(missions), panel_size + 0.4)
    axes = fig.subplots(1, len(missions), squeeze=False)[0]
    for ax, (name, m) in zip(axes, missions.items(), strict=True):
        if isinstance(m, MissionResult):
            if m.record is None:
                raise ValueError(f"missions[{name!r}]: no per-step record (run_mission(..., record=True))")
            rec, title = m.record, mission_title(m)
        else:
            rec, title = m, strategy_label(name)
        draw_mission(ax, scenario, rec, title=title, inset=inset, legend=False)
    # One legend for all panels: the union of their entries (a panel may lack SOP estimates).
    entries: dict[str, object] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            entries.setdefault(lab, h)
    fit_legend(fig, list(entries.values()), list(entries), fontsize=8)
    return fig


def modal_seed(runs: Sequence[dict], strategies: Sequence[str]) -> int:
    """The first seed on which every strategy had its most common outcome (status, success).

    A rule for choosing the example mission of Figs. 5-7 from a Monte Carlo's ``runs.csv`` rows rather
    than by eye.

    Raises
    ------
    ValueError
        If no seed matches (or a strategy has no rows).
    """
    from collections import Counter

    modal = {}
    for s in strategies:
        outcomes = Counter((r["status"], bool(r["success"])) for r in runs if r.get("strategy") == s)
        if not outcomes:
            raise ValueError(f"runs: no missions of strategy {s!r}")
        modal[s] = outcomes.most_common(1)[0][0]
    by_seed: dict[int, dict[str, tuple]] = {}
    for r in runs:
        by_seed.setdefault(int(r["seed"]), {})[r.get("strategy")] = (r["status"], bool(r["success"]))
    for seed in sorted(by_seed):
        if all(by_seed[seed].get(s) == modal[s] for s in strategies):
            return seed
    raise ValueError(f"runs: no seed has every strategy's most common outcome {modal}")
