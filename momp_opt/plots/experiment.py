"""The field experiment of Section VI (Table III), simulated: a Table IV equivalent (time, 2-D RMSE and
final distance of naive and adaptive MOMP) and its trajectory figure (a Fig. 10 equivalent).

The paper flew each strategy's prescribed trajectory once; here the scenario ``configs/paper_experiment
.toml`` is simulated, so a single seed gives the figure and a multi-seed Monte Carlo the spread.
"2-D RMSE" is the root-mean-square over the whole mission of the position error ||r_hat(k) - r(k)||,
"final distance" the true ||r(end) - r_t||.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from momp_opt.config import Scenario
from momp_opt.mission import MissionResult, StepRecord, run_mission
from momp_opt.plots._common import (
    confidence_ellipse,
    d_circle,
    fit_legend,
    new_figure,
    strategy_color,
    strategy_label,
)
from momp_opt.study import wilson_interval

EXPERIMENT_STRATEGIES = ("naive", "adaptive")


def trajectory_rmse(record: StepRecord) -> float:
    """2-D RMSE of Table IV: sqrt(mean_k ||r_hat(k|k) - r(k)||^2) over the recorded steps (m)."""
    e = record.estimate[:, :2] - record.truth[:, :2]
    sq = np.sum(e**2, axis=1)
    sq = sq[np.isfinite(sq)]
    return float(np.sqrt(np.mean(sq))) if sq.size else float("nan")


def mission_row(result: MissionResult) -> dict[str, Any]:
    """Table IV quantities of one mission: time, 2-D RMSE, final distance (plus status, success)."""
    if result.record is None:
        raise ValueError(f"result (seed {result.seed}, {result.strategy}): no per-step record")
    return {
        "seed": result.seed,
        "strategy": result.strategy,
        "status": result.status,
        "success": bool(result.success),
        "time_s": float(result.end_time),
        "rmse_m": trajectory_rmse(result.record),
        "final_distance_m": float(result.final_distance),
        "final_error_m": float(result.final_error),
    }


def experiment_rows(
    scenario: Scenario,
    seeds: Sequence[int],
    strategies: Sequence[str] = EXPERIMENT_STRATEGIES,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Fly every strategy on every seed (common random numbers) and return :func:`mission_row` rows."""
    rows = []
    total = len(seeds) * len(strategies)
    for seed in seeds:
        for s in strategies:
            rows.append(mission_row(run_mission(scenario, s, int(seed), record=True)))
            if progress is not None:
                progress(len(rows), total)
    return rows


def aggregate(rows: Sequence[dict[str, Any]], strategy: str) -> dict[str, float]:
    """Monte Carlo summary of one strategy's rows: mean time, mean and median 2-D RMSE, RMS and median final
    distance, success rate with its 95 % Wilson interval, declared share."""
    mine = [r for r in rows if r["strategy"] == strategy]
    if not mine:
        raise ValueError(f"rows: no missions of strategy {strategy!r}")
    t = np.array([r["time_s"] for r in mine])
    rmse = np.array([r["rmse_m"] for r in mine])
    fd = np.array([r["final_distance_m"] for r in mine])
    k = sum(bool(r["success"]) for r in mine)
    lo, hi = wilson_interval(k, len(mine))
    return {
        "runs": len(mine),
        "mean_time_s": float(t.mean()),
        "mean_rmse_m": float(np.nanmean(rmse)),
        "median_rmse_m": float(np.nanmedian(rmse)),
        "rms_final_distance_m": float(np.sqrt(np.nanmean(fd**2))),
        "median_final_distance_m": float(np.nanmedian(fd)),
        "success_rate": k / len(mine),
        "success_lo": lo,
        "success_hi": hi,
        "declared_rate": float(np.mean([r["status"] == "declared" for r in mine])),
    }


def experiment_table(
    single: Sequence[dict[str, Any]],
    rows: Sequence[dict[str, Any]] | None = None,
    paper: Mapping[str, Mapping[str, float]] | None = None,
) -> str:
    """Markdown Table IV equivalent.

    Parameters
    ----------
    single : rows of the one seed drawn in the figure (one per strategy)
    rows : optional Monte Carlo rows (several seeds), summarised with :func:`aggregate`
    paper : optional reference values per strategy (``time_s``, ``rmse_m``, ``final_distance_m``), printed
        as "paper" rows; pass them from a data file, they are not stored in code.
    """
    lines = ["| strategy | source | time [s] | 2-D RMSE [m] | 2-D final distance [m] | outcome |",
             "|---|---|---:|---:|---:|---|"]
    for r in single:
        name = strategy_label(r["strategy"])
        if paper and r["strategy"] in paper:
            p = paper[r["strategy"]]
            lines.append(f"| {name} | paper (Table IV) | {p['time_s']:.2f} | {p['rmse_m']:.2f} | "
                         f"{p['final_distance_m']:.2f} | |")
        lines.append(f"| {name} | simulated, seed {r['seed']} | {r['time_s']:.1f} | {r['rmse_m']:.2f} | "
                     f"{r['final_distance_m']:.2f} | {r['status']}, {'success' if r['success'] else 'failure'} |")
    if rows:
        seeds = sorted({r["seed"] for r in rows})
        lines += ["", f"Monte Carlo over {len(seeds)} seeds ({seeds[0]}-{seeds[-1]}), common random numbers:", "",
                  "| strategy | runs | mean time [s] | 2-D RMSE mean / median [m] | final distance RMS / median [m] "
                  "| success [95 % CI] | declared |",
                  "|---|---:|---:|---:|---:|---|---:|"]
        for s in dict.fromkeys(r["strategy"] for r in rows):
            a = aggregate(rows, s)
            lines.append(f"| {strategy_label(s)} | {a['runs']} | {a['mean_time_s']:.1f} | {a['mean_rmse_m']:.1f} / "
                         f"{a['median_rmse_m']:.1f} | {a['rms_final_distance_m']:.1f} / "
                         f"{a['median_final_distance_m']:.1f} | {100 * a['success_rate']:.1f} % "
                         f"[{100 * a['success_lo']:.1f}, {100 * a['success_hi']:.1f}] | "
                         f"{100 * a['declared_rate']:.0f} % |")
    return "\n".join(lines) + "\n"


def outcome_text(result: MissionResult) -> str:
    """How a mission ended, for a legend: e.g. ``timeout at 400 s, 1965 m from the waypoint (failure)``."""
    verdict = "success" if result.success else "failure"
    return f"{result.status} at {result.end_time:.0f} s, {result.final_distance:.0f} m from the waypoint ({verdict})"


def experiment_figure(scenario: Scenario, missions: Mapping[str, MissionResult]) -> Figure:
    """Fig. 10 equivalent: true (prescribed) and estimated trajectories of each strategy, SOPs and waypoint.

    Panel (a) is the whole environment (the transmitters are kilometres away); panel (b) zooms on the
    trajectories with the d-circle and each strategy's final 1 - alpha position ellipse.

    Each strategy's legend entry states how its mission ended (:func:`outcome_text`): a mission that timed
    out far from the waypoint is not mistaken for one that arrived.

    Returns
    -------
    Figure with two Axes; per strategy the lines have gids ``true_<strategy>`` and ``est_<strategy>``.
    """
    if not missions:
        raise ValueError("missions: empty")
    fig = new_figure(12.5, 6.0)
    axes = fig.subplots(1, 2)
    sops = np.array([s.state[:2] for s in scenario.sops])
    a = scenario.anchor.state[:2]
    probability = 1.0 - scenario.alpha
    for k, ax in enumerate(axes):
        for i, (name, m) in enumerate(missions.items()):
            rec = m.record
            if rec is None:
                raise ValueError(f"missions[{name!r}]: no per-step record")
            c = strategy_color(name, i)
            ax.plot(rec.truth[:, 0], rec.truth[:, 1], "-", color=c, lw=1.6,
                    label=f"{strategy_label(name)}: {outcome_text(m)}", gid=f"true_{name}")
            ax.plot(rec.estimate[:, 0], rec.estimate[:, 1], "--", color=c, lw=1.0, alpha=0.8,
                    label="_estimated", gid=f"est_{name}")
            if k == 1:
                ax.add_patch(confidence_ellipse(rec.estimate[-1, :2], rec.position_cov[-1], probability, color=c,
                                                lw=1.2, gid=f"ellipse_{name}"))
                ax.plot([rec.truth[-1, 0]], [rec.truth[-1, 1]], "o", color=c, ms=5, mec="black")
        wp = scenario.waypoint
        ax.add_patch(d_circle(wp, scenario.d, color="black", ls=":", lw=1.3, label=f"d = {scenario.d:g} m",
                              gid="d_circle"))
        ax.plot([wp[0]], [wp[1]], "*", color="gold", mec="black", ms=13, ls="none", label="waypoint")
        ax.plot([scenario.uav_state[0]], [scenario.uav_state[1]], "s", color="black", ms=5, ls="none",
                label="start")
        if k == 0:
            ax.plot([], [], "--", color="0.3", lw=1.0, label="estimated (dashed; solid: true, prescribed)")
            ax.plot([a[0]], [a[1]], "^", color="black", mfc="white", ms=9, ls="none", label="anchor SOP")
            ax.plot(sops[:, 0], sops[:, 1], "^", color="black", ms=8, ls="none", label="unknown SOPs")
            for j, s in enumerate(scenario.sops):
                ax.annotate(s.name, sops[j], textcoords="offset points", xytext=(6, 4), fontsize=8)
            ax.set_title("(a) environment (Table III)", fontsize=10)
        else:
            ax.set_title("(b) the trajectories; dot: where each mission ended", fontsize=10)
        ax.set_aspect("equal", adjustable="datalim" if k == 0 else "box")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(True, alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fit_legend(fig, handles, labels, fontsize=8, max_cols=4)
    # Panel (b): the trajectories' extent only (the SOPs set panel (a)'s).
    pts = np.concatenate([np.concatenate([m.record.truth[:, :2], m.record.estimate[:, :2]]) for m in missions.values()]
                         + [scenario.waypoint[None, :] + scenario.d * np.array([[1, 1], [-1, -1]])])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.05 * float(np.max(hi - lo)) + 1.0
    axes[1].set_xlim(lo[0] - pad, hi[0] + pad)
    axes[1].set_ylim(lo[1] - pad, hi[1] + pad)
    return fig
