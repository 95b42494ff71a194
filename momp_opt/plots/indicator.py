"""Fig. 8: the indicator condition eta_alpha lambda_max(Sigma_r) - d^2 of (48) over time per strategy.

At or below the threshold 0 the condition of Lemma IV.2 holds: the indicator (53) is 1 and adaptive
MOMP switches from the uncertainty objective J2 to the distance objective J1 (40); the stopping test
(42) cannot pass above it.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from matplotlib.figure import Figure

from momp_opt.plots._common import new_figure, strategy_color, strategy_label
from momp_opt.simulation import MissionResult, StepRecord

THRESHOLD = 0.0  # (53): the indicator is 1 when eta_alpha lambda_max - d^2 <= 0


def near_misses(indicator: np.ndarray, window: float) -> np.ndarray:
    """Indices of the local minima of the indicator above the threshold by at most ``window``: steps where
    the condition (48) came close to holding and did not.

    Parameters
    ----------
    indicator : (K,) eta_alpha lambda_max - d^2 per step
    window : float > 0, m^2

    Returns
    -------
    (n,) int array, ascending.
    """
    y = np.asarray(indicator, dtype=float)
    if y.size < 3:
        return np.zeros(0, dtype=int)
    mid = y[1:-1]
    local = (mid <= y[:-2]) & (mid < y[2:]) & (mid > THRESHOLD) & (mid <= THRESHOLD + window)
    return np.flatnonzero(local) + 1


def indicator_figure(
    missions: Mapping[str, MissionResult | StepRecord],
    d: float | None = None,
    symlog: bool = True,
    linthresh: float = 1.0,
) -> Figure:
    """Indicator condition (48) over time, one line per strategy, with the threshold of (53).

    Where the condition first holds a filled dot is drawn. Near misses (local minima above the threshold
    by at most d^2, see :func:`near_misses`) get a hollow marker, and each strategy's closest one is
    labelled with its value: on a symmetric-log axis a few m^2 above zero is otherwise hard to tell from
    zero.

    Parameters
    ----------
    missions : mapping strategy -> MissionResult (with record) or StepRecord
        ``record.indicator`` is eta_alpha lambda_max - d^2 at every step, ``record.t`` the time. A
        MissionResult is named and coloured by its ``strategy``, a StepRecord by its key.
    d : float, optional
        Distance tolerance; the near-miss window is d^2 (no near misses are marked without it).
    symlog : bool
        Symmetric-log y axis: logarithmic beyond +-``linthresh``, linear within, so both the initial
        1e4-scale values and values of a few m^2 either side of the threshold are resolved.
    linthresh : float
        m^2; keep it at or below the smallest gap worth seeing.

    Returns
    -------
    Figure with one Axes: a line per strategy (gid ``indicator_<strategy>``), the threshold (gid
    ``threshold``), first-holds dots (``holds_<strategy>``), near-miss markers (``near_miss_<strategy>``)
    and their labels (``near_miss_label_<strategy>``).
    """
    if not missions:
        raise ValueError("missions: empty; give at least one strategy's mission")
    if not linthresh > 0:
        raise ValueError(f"linthresh: must be positive, got {linthresh!r}")
    fig = new_figure(7.5, 4.2)
    ax = fig.subplots()
    for i, (key, m) in enumerate(missions.items()):
        rec = m.record if isinstance(m, MissionResult) else m
        if rec is None:
            raise ValueError(f"missions[{key!r}]: no per-step record (run_mission(..., record=True))")
        name = m.strategy if isinstance(m, MissionResult) else key
        color = strategy_color(name, i)
        label = strategy_label(name) if name == key else f"{strategy_label(name)}{key[len(name):]}"
        ax.plot(rec.t, rec.indicator, color=color, lw=1.4, label=label, gid=f"indicator_{key}")
        below = np.flatnonzero(rec.indicator <= THRESHOLD)
        if below.size:
            ax.plot([rec.t[below[0]]], [rec.indicator[below[0]]], "o", color=color, ms=5, gid=f"holds_{key}")
        near = near_misses(rec.indicator, d**2) if d is not None else np.zeros(0, dtype=int)
        if near.size:
            ax.plot(rec.t[near], rec.indicator[near], "o", mfc="white", mec=color, ms=6, mew=1.3, ls="none",
                    gid=f"near_miss_{key}")
            j = near[np.argmin(rec.indicator[near])]
            ax.annotate(f"+{rec.indicator[j]:.1f} m$^2$ at {rec.t[j]:.1f} s: not met", (rec.t[j], rec.indicator[j]),
                        xytext=(8, -14), textcoords="offset points", fontsize=7, color=color,
                        arrowprops={"arrowstyle": "-", "color": color, "lw": 0.6}, gid=f"near_miss_label_{key}")
    ax.axhline(THRESHOLD, color="black", ls=":", lw=1.2, label="threshold (53)", gid="threshold")
    if symlog:
        ax.set_yscale("symlog", linthresh=linthresh)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(r"$\eta_\alpha \lambda_{max}(\Sigma_r) - d^2$ [m$^2$]")
    near_note = f"; o: closest approaches within d$^2$ = {d**2:g} m$^2$" if d is not None else ""
    ax.set_title(f"Indicator condition (48); \u25cf where it first holds{near_note}", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return fig
