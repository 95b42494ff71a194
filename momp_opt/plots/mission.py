"""One mission (Figs. 5-7): true and estimated UAV trajectories, true and estimated SOP positions with
their uncertainty ellipses, the final 1 - alpha position ellipse, the waypoint with its d-circle and a
zoomed inset at the waypoint; several strategies of the same seed side by side (common random numbers).
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from momp_opt.config import Scenario
from momp_opt.plots._common import (
    EST_COLOR,
    TRUE_COLOR,
    confidence_ellipse,
    d_circle,
    ellipse_axes,
    new_figure,
    strategy_label,
)
from momp_opt.simulation import MissionResult, StepRecord, run_mission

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


def record_from_steps_csv(path: str | Path) -> StepRecord:
    """Rebuild a :class:`StepRecord` from a ``steps.csv`` written by ``momp run --out``.

    ``steps.csv`` holds no SOP covariances, so ``sop_position_cov`` is NaN (no SOP ellipses are drawn)
    and the velocity/clock columns are read back as written.

    Raises
    ------
    ValueError
        If a required column is missing (the error names it).
    """
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{path}: no rows")
    cols = {k: np.array([float(r[k]) if r[k] != "" else np.nan for r in rows]) for k in rows[0]}
    names = ("x", "y", "vx", "vy", "clk_bias", "clk_drift")
    for key in ["t", "cov_xx", "cov_xy", "cov_yy", "indicator"] + [f"{p}_{n}" for p in ("true", "est") for n in names]:
        if key not in cols:
            raise ValueError(f"{path}: column {key!r} missing")
    m = sum(1 for k in cols if k.startswith("sop") and k.endswith("_est_x"))
    K = len(rows)
    cov = np.stack([np.stack([cols["cov_xx"], cols["cov_xy"]], -1), np.stack([cols["cov_xy"], cols["cov_yy"]], -1)], -2)
    sop = np.stack([np.stack([cols[f"sop{j + 1}_est_x"], cols[f"sop{j + 1}_est_y"]], -1) for j in range(m)], 1) \
        if m else np.zeros((K, 0, 2))
    nan = np.full(K, np.nan)
    return StepRecord(
        t=cols["t"],
        truth=np.stack([cols[f"true_{n}"] for n in names], -1),
        estimate=np.stack([cols[f"est_{n}"] for n in names], -1),
        position_cov=cov,
        sop_estimate=sop,
        sop_position_cov=np.full((K, m, 2, 2), np.nan),
        input=np.stack([cols.get("a", nan), cols.get("theta", nan)], -1),
        indicator=cols["indicator"],
        stopping_bound=cols.get("stopping_bound", nan),
        nis=cols.get("nis", nan),
        feasible=cols.get("feasible", np.ones(K)).astype(bool),
    )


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
    ins = ax.inset_axes(_emptiest_corner(ax, record, scenario))
    _draw_scene(ins, scenario, record, probability, zoom=True)
    h = _inset_half_width(scenario, record, probability)
    wp = scenario.waypoint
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
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 9), fontsize=8, frameon=False)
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
