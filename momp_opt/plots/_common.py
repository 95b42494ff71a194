"""Shared helpers of the figure modules: strategy styles, covariance ellipses, saving, results loading."""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle, Ellipse  # noqa: E402
from scipy import stats  # noqa: E402

from momp_opt.study import read_summary  # noqa: E402

STRATEGY_LABELS = {"naive": "Naive", "momp": "MOMP", "adaptive": "Adaptive MOMP"}
STRATEGY_COLORS = {"naive": "tab:orange", "momp": "tab:purple", "adaptive": "tab:green"}
TRUE_COLOR = "tab:blue"
EST_COLOR = "tab:red"


def strategy_label(name: str) -> str:
    """Display name of a strategy (``adaptive`` -> ``Adaptive MOMP``)."""
    return STRATEGY_LABELS.get(name, name)


def strategy_color(name: str, index: int = 0) -> str:
    """Colour of a strategy, consistent over all figures."""
    return STRATEGY_COLORS.get(name, f"C{index % 10}")


def ellipse_axes(cov: np.ndarray, probability: float) -> tuple[float, float, float]:
    """Full axis lengths and orientation of the ``probability`` confidence ellipse of N(., cov).

    The ellipse {x : x^T cov^-1 x <= c} with c = F^-1(probability; 2) (central chi-square, 2 dof,
    the eta_alpha of Lemma IV.2 for probability = 1 - alpha) has semi-axes sqrt(c lambda_i).

    Parameters
    ----------
    cov : (2, 2) symmetric positive semi-definite matrix
    probability : float in (0, 1)

    Returns
    -------
    width, height : float
        Full lengths (2 sqrt(c lambda)) along the major and the minor eigenvector.
    angle : float
        Angle of the major axis from the x axis, degrees.
    """
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (2, 2) or not np.all(np.isfinite(cov)):
        raise ValueError(f"cov: expected a finite 2 x 2 matrix, got shape {cov.shape}")
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability: must be in (0, 1), got {probability!r}")
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    if w[0] < -1e-9 * max(abs(w[1]), 1.0):
        raise ValueError(f"cov: not positive semi-definite (eigenvalues {w.tolist()})")
    c = float(stats.chi2.ppf(probability, 2))
    major = V[:, 1]
    angle = math.degrees(math.atan2(major[1], major[0]))
    return 2.0 * math.sqrt(c * max(w[1], 0.0)), 2.0 * math.sqrt(c * max(w[0], 0.0)), angle


def confidence_ellipse(mean: np.ndarray, cov: np.ndarray, probability: float, **kwargs: Any) -> Ellipse:
    """A matplotlib :class:`Ellipse` patch: the ``probability`` region of N(mean, cov), see :func:`ellipse_axes`."""
    width, height, angle = ellipse_axes(cov, probability)
    kwargs.setdefault("fill", False)
    return Ellipse(tuple(np.asarray(mean, dtype=float)[:2]), width, height, angle=angle, **kwargs)


def d_circle(center: np.ndarray, d: float, **kwargs: Any) -> Circle:
    """The circle of radius d around the waypoint (target perimeter of (15))."""
    kwargs.setdefault("fill", False)
    return Circle(tuple(np.asarray(center, dtype=float)[:2]), d, **kwargs)


def new_figure(width: float, height: float) -> Figure:
    """A figure with constrained layout (Agg backend)."""
    return plt.figure(figsize=(width, height), layout="constrained")


def save_figure(fig: Figure, path: str | Path, dpi: int = 130) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix), creating the directory, and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def figure_png_bytes(fig: Figure, dpi: int = 110) -> bytes:
    """PNG bytes of ``fig`` (for embedding); the figure is closed."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


# --------------------------------------------------------------------------------------
# Stored results: one Monte Carlo directory, or a parent of several (a sweep export).
# --------------------------------------------------------------------------------------

_BOOL = {"True": True, "False": False, "true": True, "false": False, "1": True, "0": False}
_BOOL_COLUMNS = ("success", "declared")
_TEXT_COLUMNS = ("strategy", "solver", "status", "error")


@dataclass
class ResultsCell:
    """One Monte Carlo results directory (``summary.json``, ``runs.csv``, optional ``consistency.npz``).

    Attributes
    ----------
    label : str
        ``summary["label"]`` if present (a sweep cell), else the directory name.
    path : Path
    summary : dict
        The ``summary.json`` document (schema in the README).
    runs : list of dict
        Rows of ``runs.csv`` with numbers as float, ``success``/``declared`` as bool; empty if absent.
    consistency : dict of arrays
        ``"<strategy>/<stat>"`` -> (runs, time) arrays of ``consistency.npz`` (empty if absent).
    """

    label: str
    path: Path
    summary: dict[str, Any]
    runs: list[dict[str, Any]] = field(default_factory=list)
    consistency: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def strategies(self) -> list[str]:
        """Strategies of this cell, in summary order."""
        return list(self.summary.get("strategies", {}))

    def rows(self, strategy: str) -> list[dict[str, Any]]:
        """The ``runs.csv`` rows of one strategy."""
        return [r for r in self.runs if r.get("strategy") == strategy]

    def column(self, strategy: str, name: str) -> np.ndarray:
        """One numeric column of one strategy's missions (error rows skipped)."""
        return np.array([float(r[name]) for r in self.rows(strategy)
                         if r.get("status") != "error" and r.get(name) not in (None, "")], dtype=float)

    @property
    def stride_steps(self) -> int:
        """Steps between two samples of the consistency series (``SERIES_STRIDE`` of montecarlo)."""
        s = self.consistency.get("stride_steps")
        return int(s) if s is not None else 1

    def scenario(self) -> Any:
        """The Scenario the missions were flown with, or None for a summary that does not record it.

        Read from the summary's embedded ``scenario_config`` (written since summaries describe
        themselves), so the answer does not depend on the folder a later command runs from. Older
        summaries that only name a ``config`` file are read from that file when its path is
        absolute; a relative path is not guessed at.
        """
        from momp_opt.config import ConfigError, load_scenario, scenario_from_dict

        doc = self.summary.get("scenario_config")
        if isinstance(doc, dict):
            try:
                return scenario_from_dict(doc, source=str(self.summary.get("config") or ""))
            except ConfigError:
                return None
        cfg = self.summary.get("config")
        if cfg and Path(cfg).is_absolute() and Path(cfg).is_file():
            try:
                return load_scenario(cfg)
            except (ConfigError, OSError):
                return None
        return None

    def time_step(self) -> float | None:
        """The scenario's T (s), or None if the config is not readable."""
        sc = self.scenario()
        return None if sc is None else float(sc.T)


def _parse_value(key: str, text: str) -> Any:
    if key in _TEXT_COLUMNS:
        return text
    if key in _BOOL_COLUMNS:
        return _BOOL.get(text, text)
    try:
        return float(text)
    except ValueError:
        return _BOOL.get(text, text)


def read_runs_csv(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a ``runs.csv`` with typed values (see :class:`ResultsCell`)."""
    with open(path, newline="") as fh:
        return [{k: _parse_value(k, v) for k, v in row.items()} for row in csv.DictReader(fh)]


def load_cell(path: str | Path, label: str | None = None) -> ResultsCell:
    """Load one Monte Carlo results directory.

    Raises
    ------
    FileNotFoundError
        If ``path/summary.json`` does not exist.
    momp_opt.study.results.ResultsError
        If summary.json is truncated, corrupt or not a Monte Carlo summary (a ValueError).
    """
    path = Path(path)
    summary_path = path / "summary.json"
    if not summary_path.is_file():
        raise FileNotFoundError(f"results directory {str(path)!r}: no summary.json")
    summary = read_summary(summary_path)
    runs = read_runs_csv(path / "runs.csv") if (path / "runs.csv").is_file() else []
    consistency: dict[str, np.ndarray] = {}
    if (path / "consistency.npz").is_file():
        with np.load(path / "consistency.npz") as z:
            consistency = {k: z[k] for k in z.files}
    return ResultsCell(label or str(summary.get("label") or path.name), path, summary, runs, consistency)


def load_results(source: str | Path) -> list[ResultsCell]:
    """One Monte Carlo directory, or every Monte Carlo subdirectory of a parent (a sweep export).

    Parameters
    ----------
    source : path
        A directory holding ``summary.json``, or a directory whose immediate subdirectories do
        (e.g. ``momp results DB --export DIR`` or ``results/estimator_consistency``); the cells
        are sorted by directory name.

    Returns
    -------
    list of ResultsCell, at least one.

    Raises
    ------
    FileNotFoundError
        If ``source`` is not a directory or holds no Monte Carlo results.
    """
    source = Path(source)
    if not source.is_dir():
        raise FileNotFoundError(f"results source {str(source)!r}: not a directory")
    if (source / "summary.json").is_file():
        return [load_cell(source)]
    cells = [load_cell(p) for p in sorted(source.iterdir()) if p.is_dir() and (p / "summary.json").is_file()]
    if not cells:
        raise FileNotFoundError(f"results source {str(source)!r}: no summary.json in it or in its subdirectories")
    return cells
