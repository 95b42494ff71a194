"""Fig. 8: the indicator condition eta_alpha lambda_max(Sigma_r) - d^2 of (48) over time per strategy.

At or below the threshold 0 the condition of Lemma IV.2 holds: the indicator (53) is 1 and adaptive
MOMP switches from the uncertainty objective J2 to the distance objective J1 (40); the stopping test
(42) cannot pass above it.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from matplotlib.figure import Figure

from momp_opt.mission import MissionResult, StepRecord
from momp_opt.plots._common import new_figure, strategy_color, strategy_label

THRESHOLD = 0.0  # (53): the indicator is 1 when eta_alpha lambda_max - d^2 <= 0
_LINE_STYLES = ("-", "--", "-.", ":")


def closest_approach(indicator: np.ndarray, window: float) -> int | None:
    """The step where the indicator came closest to the threshold without reaching it, before it first
    holds (over the whole mission if it never does): the lowest local minimum above the threshold, if it
    is within ``window`` of it.

    Parameters
    ----------
    indicator : (K,) eta_alpha lambda_max - d^2 per step
    window : float > 0, m^2

    Returns
    -------
    The step index, or None (no such local minimum, or none within the window).
    """
    y = np.asarray(indicator, dtype=float)
    below = np.flatnonzero(y <= THRESHOLD)
    end = int(below[0]) if below.size else y.size
    if end < 3:
        return None
    seg = y[:end]
    mid = seg[1:-1]
    local = np.flatnonzero((mid <= seg[:-2]) & (mid < seg[2:]) & (mid > THRESHOLD)) + 1
    if not local.size:
        return None
    j = int(local[np.argmin(seg[local])])
    return j if seg[j] <= THRESHOLD + window else None


def indicator_figure(
    missions: Mapping[str, MissionResult | StepRecord],
    d: float | None = None,
    symlog: bool = True,
    linthresh: float = 1.0,
) -> Figure:
    """Indicator condition (48) over time, one line per strategy, with the threshold of (53).

    Where the condition first holds a filled dot is drawn. A strategy's closest approach before that
    (within d^2 of the threshold, see :func:`closest_approach`) gets a hollow marker labelled with its
    value: a near miss of a few m^2 is otherwise easily read as the condition holding.

    Parameters
    ----------
    missions : mapping strategy -> MissionResult (with record) or StepRecord
        ``record.indicator`` is eta_alpha lambda_max - d^2 at every step, ``record.t`` the time. A
        MissionResult is named and coloured by its ``strategy``, a StepRecord by its key.
    d : float, optional
        Distance tolerance; closest approaches within d^2 of the threshold are marked (none without it).
    symlog : bool
        Symmetric-log y axis: logarithmic beyond +-``linthresh``, linear within, so both the initial
        1e4-scale values and values of a few m^2 either side of the threshold are resolved.
    linthresh : float
        m^2; keep it at or below the smallest gap worth seeing.

    Returns
    -------
    Figure with one Axes: a line per strategy (gid ``indicator_<strategy>``), the threshold (gid
    ``threshold``), first-holds dots (``holds_<strategy>``), closest-approach markers (``near_miss_<strategy>``)
    and their labels (``near_miss_label_<strategy>``).
    """
    if not missions:
        raise ValueError("missions: empty; give at least one strategy's mission")
    if not linthresh > 0:
        raise ValueError(f"linthresh: must be positive, got {linthresh!r}")
    fig = new_figure(7.5, 4.2)
    ax = fig.subplots()
    seen: list[str] = []
    for i, (key, m) in enumerate(missions.items()):
        rec = m.record if isinstance(m, MissionResult) else m
        if rec is None:
            raise ValueError(f"missions[{key!r}]: no per-step record (run_mission(..., record=True))")
        name = m.strategy if isinstance(m, MissionResult) else key
        color = strategy_color(name, i)
        label = strategy_label(name) if name == key else f"{strategy_label(name)}{key[len(name):]}"
        # Shorter missions on top: a mission that ended early is not hidden under a longer one.
        z = 2.0 + 1.0 / (1.0 + rec.t.size)
        repeat = seen.count(name)  # a second run of the same strategy: same colour, another line style
        seen.append(name)
        ax.plot(rec.t, rec.indicator, color=color, lw=1.4, ls=_LINE_STYLES[repeat % len(_LINE_STYLES)], label=label,
                gid=f"indicator_{key}", zorder=z)
        below = np.flatnonzero(rec.indicator <= THRESHOLD)
        if below.size:
            ax.plot([rec.t[below[0]]], [rec.indicator[below[0]]], "o", color=color, ms=5, gid=f"holds_{key}")
        j = closest_approach(rec.indicator, d**2) if d is not None else None
        if j is not None:
            ax.plot([rec.t[j]], [rec.indicator[j]], "o", mfc="white", mec=color, ms=6, mew=1.3, ls="none",
                    gid=f"near_miss_{key}")
            ax.annotate(f"+{rec.indicator[j]:.1f} m$^2$ at {rec.t[j]:.1f} s: not met", (rec.t[j], rec.indicator[j]),
                        xytext=(10, -16), textcoords="offset points", fontsize=8, color=color,
                        arrowprops={"arrowstyle": "-", "color": color, "lw": 0.6}, gid=f"near_miss_label_{key}")
    ax.axhline(THRESHOLD, color="black", ls=":", lw=1.2, label="threshold (53)", gid="threshold")
    if symlog:
        ax.set_yscale("symlog", linthresh=linthresh)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(r"$\eta_\alpha \lambda_{max}(\Sigma_r) - d^2$ [m$^2$]")
    near_note = f"; \u25cb closest approach before it (within d$^2$ = {d**2:g} m$^2$)" if d is not None else ""
    ax.set_title(f"Indicator condition (48): \u25cf where it first holds{near_note}", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return fig
