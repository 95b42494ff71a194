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


def indicator_figure(
    missions: Mapping[str, MissionResult | StepRecord],
    d: float | None = None,
    symlog: bool = True,
) -> Figure:
    """Indicator condition (48) over time, one line per strategy, with the threshold of (53).

    Parameters
    ----------
    missions : mapping strategy -> MissionResult (with record) or StepRecord
        ``record.indicator`` is eta_alpha lambda_max - d^2 at every step, ``record.t`` the time.
    d : float, optional
        Distance tolerance; if given (and ``symlog``), the y axis is linear within +-d^2, logarithmic
        outside, so both the initial 1e4-scale values and the sign change are visible.
    symlog : bool

    Returns
    -------
    Figure with one Axes: a line per strategy (gid ``indicator_<strategy>``) and the threshold
    (gid ``threshold``).
    """
    if not missions:
        raise ValueError("missions: empty; give at least one strategy's mission")
    fig = new_figure(7.5, 4.2)
    ax = fig.subplots()
    for i, (name, m) in enumerate(missions.items()):
        rec = m.record if isinstance(m, MissionResult) else m
        if rec is None:
            raise ValueError(f"missions[{name!r}]: no per-step record (run_mission(..., record=True))")
        ax.plot(rec.t, rec.indicator, color=strategy_color(name, i), lw=1.4, label=strategy_label(name),
                gid=f"indicator_{name}")
        below = np.flatnonzero(rec.indicator <= THRESHOLD)
        if below.size:
            ax.plot([rec.t[below[0]]], [rec.indicator[below[0]]], "o", color=strategy_color(name, i), ms=5)
    ax.axhline(THRESHOLD, color="black", ls=":", lw=1.2, label="threshold (53)", gid="threshold")
    if symlog and d is not None:
        ax.set_yscale("symlog", linthresh=d**2)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(r"$\eta_\alpha \lambda_{max}(\Sigma_r) - d^2$ [m$^2$]")
    ax.set_title("Indicator condition (48); a dot marks where it first holds", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return fig
