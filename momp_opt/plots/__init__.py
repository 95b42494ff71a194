"""Figures of the paper and of the studies, drawn from stored or freshly flown results.

One module per figure family, each figure a function returning a :class:`matplotlib.figure.Figure`
and taking data (mission results, summaries, arrays), not paths:

- :mod:`~momp_opt.plots.mission` — one mission: trajectories, SOPs, uncertainty ellipses, the
  waypoint's d-circle and a zoomed inset (Figs. 5-7);
- :mod:`~momp_opt.plots.indicator` — the indicator condition (48) over time (Fig. 8);
- :mod:`~momp_opt.plots.bounds` — J_KL - J_Markov and J_W - J_Markov with the bounds (36)-(37)
  of Theorem IV.1 for covariances bounded as in (26), (29) (Fig. 3);
- :mod:`~momp_opt.plots.study` — Monte Carlo and sweep results: success with Wilson intervals,
  mission times, FRMSD, declared precision, NEES with its chi-square band, solver gap vs time;
- :mod:`~momp_opt.plots.experiment` — the Table III experiment simulated (Table IV, Fig. 10).

Everything renders with the non-interactive Agg backend (no display needed).
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
