"""Filter consistency diagnostics: NEES, NIS and their chi-square acceptance bands.

For a consistent filter the normalised estimation error squared e^T P^-1 e of a d-dimensional
state is chi-square with d degrees of freedom, and the normalised innovation squared of p
measurements is chi-square with p. Averaged over N independent runs, N times the mean is
chi-square with N d degrees of freedom (Bar-Shalom, Li & Kirubarajan, *Estimation with
Applications to Tracking and Navigation*, 2001, Sec. 5.4), which gives the two-sided band used
below.
"""

from __future__ import annotations

import numpy as np
from scipy import stats


def nees(error: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """e^T P^-1 e for errors (..., d) and covariances (..., d, d)."""
    error = np.asarray(error, dtype=float)
    sol = np.linalg.solve(cov, error[..., None])[..., 0]
    return np.einsum("...i,...i->...", error, sol)


def average_nees_band(n_runs: np.ndarray | int, dof: int, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Two-sided acceptance band of the N-run average NEES (or NIS) with ``dof`` per run.

    Parameters
    ----------
    n_runs : int or (T,) array
        Number of runs averaged (may vary over time as missions end).
    dof : int
        Degrees of freedom of one run's statistic (2 for planar position NEES).
    confidence : float

    Returns
    -------
    lo, hi : arrays shaped like ``n_runs``; the average lies in [lo, hi] with probability
    ``confidence`` for a consistent filter.
    """
    n = np.asarray(n_runs, dtype=float)
    tail = (1.0 - confidence) / 2.0
    with np.errstate(invalid="ignore", divide="ignore"):
        lo = stats.chi2.ppf(tail, n * dof) / n
        hi = stats.chi2.ppf(1.0 - tail, n * dof) / n
    return lo, hi


def in_band_fraction(series: np.ndarray, dof: int, confidence: float = 0.95, min_runs: int = 1) -> float:
    """Share of time points where the run-average of ``series`` lies in its chi-square band.

    Parameters
    ----------
    series : (N, T) per-run statistic over time, NaN once a run has ended.
    dof : int
    confidence : float
    min_runs : int
        Time points with fewer active runs are ignored.
    """
    series = np.asarray(series, dtype=float)
    active = np.isfinite(series)
    n = active.sum(axis=0)
    keep = n >= min_runs
    if not keep.any():
        return float("nan")
    mean = np.where(keep, np.nansum(series, axis=0) / np.maximum(n, 1), np.nan)
    lo, hi = average_nees_band(np.maximum(n, 1), dof, confidence)
    inside = (mean >= lo) & (mean <= hi)
    return float(inside[keep].mean())
