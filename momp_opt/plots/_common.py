"""Shared helpers of the figure modules: strategy styles, covariance ellipses, saving, results loading."""

from __future__ import annotations

import csv
import io
import math
import warnings
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.legend import Legend  # noqa: E402
from matplotlib.patches import Circle, Ellipse  # noqa: E402
from scipy import stats  # noqa: E402

from momp_opt.study.results import ResultsError, read_summary  # noqa: E402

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


def fit_legend(
    fig: Figure,
    handles: Sequence[Any],
    labels: Sequence[str],
    fontsize: float = 8,
    max_cols: int = 9,
    loc: str = "outside lower center",
) -> Legend | None:
    """A figure legend (below the axes by default) with as many columns as fit within the figure's width.

    Returns
    -------
    The Legend, or None when there is nothing to show.
    """
    if not labels:
        return None
    renderer = fig.canvas.get_renderer()
    for ncol in range(min(len(labels), max_cols), 0, -1):
        leg = fig.legend(handles, labels, loc=loc, ncol=ncol, fontsize=fontsize, frameon=False)
        if ncol == 1 or leg.get_window_extent(renderer).width <= 0.98 * fig.bbox.width:
            return leg
        leg.remove()
    return None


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
RUNS_CSV = "runs.csv"
CONSISTENCY_NPZ = "consistency.npz"
RUNS_CSV_REQUIRED = ("seed", "strategy", "status", "success")
"""Columns of ``runs.csv`` every reader of it needs."""
SUMMARY_STRATEGY_REQUIRED = ("success_rate",)
"""Fields of ``summary["strategies"][name]`` every study figure needs."""


class MissingDataWarning(UserWarning):
    """A datum a figure needs is absent from the results directory, so the figure is drawn without it.

    The message names the file and what the figure lacks. ``momp plot`` and ``momp report`` print each
    as one ``momp: warning: ...`` line on stderr; the report also lists them on the page.
    """


def warn_missing(message: str) -> None:
    """Issue a :class:`MissingDataWarning` (see there)."""
    warnings.warn(message, MissingDataWarning, stacklevel=2)


@dataclass
class ResultsCell:
    """One Monte Carlo results directory (``summary.json``, ``runs.csv``, optional ``consistency.npz``).

    Attributes
    ----------
    label : str
        ``summary["label"]`` if present (a sweep cell), else the directory name.
    path : Path
    summary : dict
        The ``summary.json`` document (schema in docs/usage.md).
    runs : list of dict
        Rows of ``runs.csv`` with numbers as float, ``success``/``declared`` as bool; empty if absent.
    consistency : dict of arrays
        ``"<strategy>/<stat>"`` -> (runs, time) arrays of ``consistency.npz`` (empty if absent).
    missing : list of str
        Names of the optional files (``runs.csv``, ``consistency.npz``) absent from the directory.
    """

    label: str
    path: Path
    summary: dict[str, Any]
    runs: list[dict[str, Any]] = field(default_factory=list)
    consistency: dict[str, np.ndarray] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    _scenario: Any = field(default=None, init=False, repr=False, compare=False)
    _scenario_problem: str | None = field(default=None, init=False, repr=False, compare=False)
    _scenario_read: bool = field(default=False, init=False, repr=False, compare=False)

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
    def stride_steps(self) -> int | None:
        """Steps between two samples of the consistency series (``SERIES_STRIDE`` of montecarlo), or None
        if ``consistency.npz`` does not record it."""
        s = self.consistency.get("stride_steps")
        return int(s) if s is not None else None

    def scenario(self) -> Any:
        """The Scenario the missions were flown with, or None for a summary that does not record it.

        Read from the summary's embedded ``scenario_config`` (written since summaries describe
        themselves), so the answer does not depend on the folder a later command runs from. Older
        summaries that only name a ``config`` file are read from that file when its path is
        absolute; a relative path is not guessed at. When None, :attr:`scenario_problem` says why.
        """
        if not self._scenario_read:
            self._scenario, self._scenario_problem = self._read_scenario()
            self._scenario_read = True
        return self._scenario

    @property
    def scenario_problem(self) -> str | None:
        """Why :meth:`scenario` is None (one line naming ``summary.json`` and the field), else None."""
        self.scenario()
        return self._scenario_problem

    def _read_scenario(self) -> tuple[Any, str | None]:
        from momp_opt.config import ConfigError, load_scenario, scenario_from_dict

        where = self.path / "summary.json"
        doc = self.summary.get("scenario_config")
        cfg = self.summary.get("config")
        if isinstance(doc, dict):
            try:
                return scenario_from_dict(doc, source=str(cfg or "")), None
            except ConfigError as exc:
                return None, f"{where}: field 'scenario_config' is not a valid scenario ({exc})"
        if doc is not None:
            return None, f"{where}: field 'scenario_config' is not a table (got {type(doc).__name__})"
        if not cfg:
            return None, f"{where}: records no scenario (no field 'scenario_config' or 'config')"
        if not Path(cfg).is_absolute():
            return None, (f"{where}: records no 'scenario_config', and its 'config' {cfg!r} is a relative path "
                          "(not resolved against the current folder)")
        try:
            return load_scenario(cfg), None
        except (ConfigError, OSError) as exc:
            return None, f"{where}: records no 'scenario_config', and its 'config' {cfg!r} is unreadable ({exc})"

    def time_step(self) -> float | None:
        """The scenario's T (s), or None if the summary does not record the scenario."""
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


def row_width_problem(row: Mapping[str | None, Any], header: Sequence[str]) -> str | None:
    """``"21 fields where the header has 37 (truncated?)"`` for a ``csv.DictReader`` row of the wrong width, else None.

    DictReader pads a short row with ``None`` values under the header's keys and gathers a long row's
    extra fields in a list under the key ``None``, so ``len(row)`` is the header's width either way:
    the fields are counted from the values.
    """
    if None not in row and None not in row.values():
        return None
    n = sum(v is not None for k, v in row.items() if k is not None) + len(row.get(None) or ())
    return f"{n} fields where the header has {len(header)} ({'truncated' if n < len(header) else 'damaged'}?)"


def read_runs_csv(path: str | Path, required: Sequence[str] = RUNS_CSV_REQUIRED) -> list[dict[str, Any]]:
    """Rows of a ``runs.csv`` with typed values (see :class:`ResultsCell`).

    Raises
    ------
    ResultsError
        If the file has no header, lacks a ``required`` column, or a row has more or fewer fields than
        the header (a truncated or damaged file); the message names the file and the line.
    """
    path = Path(path)
    try:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            if not reader.fieldnames:
                raise ResultsError(f"{path}: empty (no header line)")
            absent = [c for c in required if c not in reader.fieldnames]
            if absent:
                raise ResultsError(f"{path}: column {absent[0]!r} missing")
            rows = []
            for row in reader:
                problem = row_width_problem(row, reader.fieldnames)
                if problem:
                    raise ResultsError(f"{path}: line {reader.line_num}: {problem}")
                rows.append({k: _parse_value(k, v) for k, v in row.items()})
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ResultsError(f"{path}: unreadable ({exc})") from exc
    return rows


def read_summary_json(path: str | Path) -> dict[str, Any]:
    """A Monte Carlo ``summary.json`` document, checked for the fields the figures use.

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    ResultsError
        If it is not valid JSON (e.g. truncated), not a table, or lacks ``strategies`` or a strategy's
        ``success_rate``; the message names the file and the field.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"results directory {str(path.parent)!r}: no summary.json")
    summary = read_summary(path)
    for name, m in summary["strategies"].items():
        if not isinstance(m, dict):
            raise ResultsError(f"{path}: field 'strategies.{name}' is not a table")
        for key in SUMMARY_STRATEGY_REQUIRED:
            if key not in m:
                raise ResultsError(f"{path}: field 'strategies.{name}.{key}' missing")
    return summary


def read_consistency_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Arrays of a ``consistency.npz``.

    Raises
    ------
    ResultsError
        If the archive is truncated or damaged (the message names the file).
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as exc:
        raise ResultsError(f"{path}: unreadable, truncated? ({exc})") from exc


def load_cell(path: str | Path, label: str | None = None) -> ResultsCell:
    """Load one Monte Carlo results directory.

    ``runs.csv`` and ``consistency.npz`` are optional: an absent one is listed in
    :attr:`ResultsCell.missing` (see :func:`missing_file_notes`); a present but damaged one is an error.

    Raises
    ------
    FileNotFoundError
        If ``path/summary.json`` does not exist.
    ResultsError
        If a file is truncated or malformed (see :func:`read_summary_json`, :func:`read_runs_csv`,
        :func:`read_consistency_npz`).
    """
    path = Path(path)
    summary = read_summary_json(path / "summary.json")
    missing = []
    runs: list[dict[str, Any]] = []
    if (path / RUNS_CSV).is_file():
        runs = read_runs_csv(path / RUNS_CSV)
    else:
        missing.append(RUNS_CSV)
    consistency: dict[str, np.ndarray] = {}
    if (path / CONSISTENCY_NPZ).is_file():
        consistency = read_consistency_npz(path / CONSISTENCY_NPZ)
    else:
        missing.append(CONSISTENCY_NPZ)
    return ResultsCell(label or str(summary.get("label") or path.name), path, summary, runs, consistency, missing)



def missing_file_notes(cells: Sequence[ResultsCell]) -> list[str]:
    """One line per optional results file absent from a cell, naming it and what the study figures lack.

    ``runs.csv`` carries the per-mission rows (mission times; the declared-precision Wilson interval is
    then rebuilt from the summary's counts), ``consistency.npz`` the NEES/NIS series.
    """
    notes = []
    for kind, what in ((RUNS_CSV, "mission-time figure"), (CONSISTENCY_NPZ, "NEES figure")):
        lacking = [c for c in cells if kind in c.missing]
        none_left = len(lacking) == len(cells)
        for c in lacking:
            notes.append(f"{c.path / kind}: missing; " + (f"no {what}" if none_left else f"{what} without cell "
                                                                                         f"{c.label!r}"))
    return notes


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
    ResultsError
        If a results file is truncated or malformed (the message names it).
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


def cells_from_store(db: str | Path) -> list[ResultsCell]:
    """The cells of a results database as :class:`ResultsCell` objects, read from the store directly.

    Each cell's summary is :func:`momp_opt.study.cell_summaries`'s (the scenario embedded), its runs
    the stored mission rows and its consistency series the stored NEES/NIS series, so a report of a
    database equals the report of the same missions written as directories.

    Raises
    ------
    ResultsError
        If the file is not a readable results database or holds no missions.
    """
    from momp_opt.study import ResultStore, StoreError, cell_summaries, consistency_series

    try:
        store = ResultStore(db, create=False)
    except StoreError as exc:
        raise ResultsError(str(exc)) from exc
    with store:
        cells = [ResultsCell(str(res.summary["label"]), Path(db), res.summary,
                             [{k: v for k, v in r.items() if not k.startswith("_")} for r in res.rows],
                             consistency_series(res.rows)) for res in cell_summaries(store)]
    if not cells:
        raise ResultsError(f"{str(db)!r} holds no missions yet")
    return cells
