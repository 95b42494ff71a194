"""``momp report``: one self-contained HTML page summarising a Monte Carlo or a sweep.

:func:`write_report` reads one Monte Carlo results directory (``summary.json``, ``runs.csv``,
``consistency.npz``) or a parent directory whose subdirectories are such directories (the cells of a
sweep, e.g. ``momp results DB --export DIR``), and writes one HTML page (``report.html`` by default):
the cells' settings, the Table II metrics per cell and strategy (success and declared precision with
95 % Wilson intervals), both success definitions (Table II's and Section V's) with the declared
precision's Clopper-Pearson lower bound and the median certified radius d*, the paired exact McNemar
tests, and the study figures of :mod:`momp_opt.plots.study` embedded as base64 PNG; data the page
lacks (an absent ``runs.csv`` or ``consistency.npz``, an unrecorded scenario) is listed at its top.
The page loads nothing from the network (inline CSS, no scripts, data: URIs only).
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import math
import re
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from momp_opt.io import write_file
from momp_opt.plots._common import (
    MissingDataWarning,
    ResultsCell,
    cells_from_store,
    figure_png_bytes,
    load_results,
    missing_file_notes,
    strategy_label,
    warn_missing,
)
from momp_opt.plots.study import (
    alpha_targets,
    declared_precision_figure,
    declared_precision_interval,
    declared_precision_lower,
    declared_success_interval,
    frmsd_figure,
    integrity_figure,
    mission_time_figure,
    nees_figure,
    radius_coverage,
    read_solver_comparison,
    solver_gap_figure,
    success_figure,
)
from momp_opt.study.compare import COMPARE_AXES, axis_level, compare_missions

REPORT_NAME = "report.html"

_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto; max-width: 1300px;
       color: #222; line-height: 1.45; padding: 0 1em; overflow-wrap: break-word; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; } h2 { font-size: 1.25em; margin-top: 1.8em;
     border-bottom: 1px solid #ddd; padding-bottom: 0.2em; }
p.meta { color: #666; margin-top: 0; }
div.scroll { overflow-x: auto; max-width: 100%; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.45em; text-align: right; vertical-align: top; }
td { white-space: nowrap; } td.text { white-space: normal; overflow-wrap: anywhere; min-width: 5em; }
span.ci { display: block; font-size: 0.85em; color: #555; }
th { background: #f2f2f2; font-weight: 600; } td.text, th.text { text-align: left; }
tbody tr:nth-child(even) { background: #fafafa; }
div.notes { border: 1px solid #d9a400; background: #fff8e1; padding: 0.4em 1em; margin: 1em 0; }
div.notes p { margin: 0.3em 0; } div.notes ul { margin: 0.3em 0; padding-left: 1.4em; }
figure { margin: 1.2em 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { color: #555; font-size: 0.9em; }
"""
_INTERVAL = re.compile(r"(.+?) (\[[^\]]*\])")


def _fmt(x: Any, digits: int = 2) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int | float):
        if not math.isfinite(float(x)):
            return "–"
        if isinstance(x, int):
            return str(x)
        return f"{x:.{digits}f}" if abs(x) < 1e5 else f"{x:.3g}"
    return str(x)


def _pct(x: float, lo: float | None = None, hi: float | None = None) -> str:
    if x is None or not math.isfinite(float(x)):
        return "–"
    text = f"{100 * x:.1f} %"
    if lo is not None and hi is not None and math.isfinite(lo) and math.isfinite(hi):
        text += f" [{100 * lo:.1f}, {100 * hi:.1f}]"
    return text


def _cell_html(value: Any, text: bool) -> str:
    """One escaped table cell: text may wrap after each ``|`` of a sweep label; a number's trailing
    ``[lo, hi]`` interval goes on its own line, so the numeric columns stay narrow."""
    escaped = html.escape(str(value))
    if text:
        return escaped.replace("|", "|<wbr>")
    m = _INTERVAL.fullmatch(escaped)
    return f'{m[1]} <span class="ci">{m[2]}</span>' if m else escaped


def _table(table_id: str, header: Sequence[str], rows: Sequence[Sequence[str]], text_cols: int = 1,
           text_last: bool = False) -> str:
    """An HTML table sized to the page width (a horizontally scrolling box if it still does not fit); the
    first ``text_cols`` columns (and the last, if ``text_last``) are left-aligned, wrapping text. Every
    cell is escaped (:func:`_cell_html`)."""
    def is_text(i: int) -> bool:
        return i < text_cols or (text_last and i == len(header) - 1)

    def cls(i: int) -> str:
        return ' class="text"' if is_text(i) else ""

    head = "".join(f"<th{cls(i)}>{html.escape(h)}</th>" for i, h in enumerate(header))
    body = "\n".join("<tr>" + "".join(f"<td{cls(i)}>{_cell_html(c, is_text(i))}</td>" for i, c in enumerate(r))
                     + "</tr>" for r in rows)
    return (f'<div class="scroll"><table id="{table_id}">\n<thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n'
            "</tbody>\n</table></div>")


def cells_table(cells: Sequence[ResultsCell]) -> str:
    """Settings of every cell: label, scenario, solver, horizon, estimator, runs, base seed, directory."""
    rows = [[c.label, c.summary.get("scenario", "–"), c.summary.get("solver", "–"), _fmt(c.summary.get("horizon")),
             c.summary.get("estimator", "–"), _fmt(c.summary.get("runs")), _fmt(c.summary.get("seed")),
             ", ".join(strategy_label(s) for s in c.strategies)] for c in cells]
    return _table("cells", ["cell", "scenario", "solver", "horizon", "estimator", "runs", "seed", "strategies"],
                  rows, text_cols=5, text_last=True)


def metrics_table(cells: Sequence[ResultsCell]) -> str:
    """Table II metrics and the extra columns, one row per cell and strategy."""
    header = ["cell", "strategy", "success [95 % CI]", "mean time [s]", "FRMSE [m]", "FRMSD [m]",
              "FRMSD excl. lost [m]", "lost", "declared", "declared precision [95 % CI]", "timeout", "diverged",
              "raised", "median final NEES", "NEES in band"]
    rows = []
    for c in cells:
        for s in c.strategies:
            m = c.summary["strategies"][s]
            lo, hi = (m.get("success_ci95") or [math.nan, math.nan])[:2]
            prec, plo, phi, _ = declared_precision_interval(c, s)
            rows.append([c.label, strategy_label(s), _pct(m.get("success_rate", math.nan), lo, hi),
                         _fmt(m.get("mean_time_s")), _fmt(m.get("frmse_m"), 1), _fmt(m.get("frmsd_m"), 1),
                         _fmt(m.get("frmsd_m_excl_lost"), 1), _fmt(m.get("lost")),
                         _pct(m.get("declared_rate", math.nan)), _pct(prec, plo, phi),
                         _pct(m.get("timeout_rate", math.nan)), _fmt(m.get("diverged")),
                         _raised(m), _fmt(m.get("median_final_nees")),
                         _pct(m.get("nees_in_band_fraction", math.nan))])
    return _table("metrics", header, rows, text_cols=2)


def _raised(m: dict[str, Any]) -> str:
    """Missions that raised (left out of the other columns): ``n of runs``, or 0."""
    n = m.get("errors") or 0
    return f"{n} of {m.get('runs')}" if n else _fmt(n)


def raised_notes(cells: Sequence[ResultsCell]) -> list[str]:
    """One line per cell and strategy whose missions raised: how many, and the first error's last line."""
    notes = []
    for c in cells:
        for s in c.strategies:
            m = c.summary["strategies"][s]
            if m.get("errors"):
                first = m.get("first_error") or "no error text stored"
                notes.append(f"{c.label}, {strategy_label(s)}: {m['errors']} of {m.get('runs')} missions raised "
                             f"and are left out of the metrics (first: {first}); their rows keep the traceback "
                             "(momp results DB --csv F, column error).")
    return notes


def certificate_table(cells: Sequence[ResultsCell]) -> str:
    """Both success definitions, the declared precision and its lower bound, and the certified radius d*."""
    header = ["cell", "strategy", "success: within d at the end (Table II) [95 % CI]",
              "success: declared and within d (Section V) [95 % CI]", "declared precision [95 % CI]",
              "declared precision >= (95 % Clopper-Pearson)", "median d* [m]", "median d* of the timeouts [m]",
              "d* covers the truth [95 % CI]"]
    rows = []
    for c in cells:
        for s in c.strategies:
            m = c.summary["strategies"][s]
            lo, hi = (m.get("success_ci95") or [math.nan, math.nan])[:2]
            prec, plo, phi, _ = declared_precision_interval(c, s)
            rows.append([c.label, strategy_label(s), _pct(m.get("success_rate", math.nan), lo, hi),
                         _pct(*declared_success_interval(c, s)), _pct(prec, plo, phi),
                         _pct(declared_precision_lower(c, s)), _fmt(m.get("median_certified_radius_m")),
                         _fmt(m.get("median_certified_radius_timeout_m")), _pct(*radius_coverage(c, s)[:3])])
    return _table("certificate", header, rows, text_cols=2)


def paired_table(cells: Sequence[ResultsCell]) -> str:
    """Exact McNemar tests on success between strategies of the same cell (same seeds)."""
    rows = []
    for c in cells:
        for key, t in (c.summary.get("paired") or {}).items():
            a, _, b = key.partition("_vs_")
            rows.append([c.label, f"{strategy_label(a)} vs {strategy_label(b)}", _fmt(t.get("only_first")),
                         _fmt(t.get("only_second")), _fmt(t.get("both")), _fmt(t.get("neither")),
                         f"{t.get('p_value', math.nan):.3g}"])
    return _table("paired", ["cell", "pair", "only first succeeds", "only second succeeds", "both", "neither",
                             "p (exact McNemar)"], rows, text_cols=2)


def _figure_html(fig_id: str, png: bytes, caption: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (f'<figure id="{fig_id}"><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def report_figures(
    cells: Sequence[ResultsCell], solver_rows: Sequence[dict] | None = None
) -> list[tuple[str, bytes, str]]:
    """(id, PNG bytes, caption) of every figure the report embeds.

    The mission-time and NEES figures need ``runs.csv`` / ``consistency.npz``: without them in any cell
    they are left out, which :func:`momp_opt.plots._common.missing_file_notes` reports (and
    :func:`render_report` shows on the page).
    """
    specs: list[tuple[str, Callable[[], Any], str]] = [
        ("fig-success", lambda: success_figure(cells),
         "Success (true final position within d) per cell and strategy, with 95 % Wilson intervals."),
        ("fig-declared-precision", lambda: declared_precision_figure(cells, alpha_targets(cells)),
         "Declared precision: share of declared missions truly within d (Theorem IV.2 promises at least "
         "1 - alpha), with 95 % Wilson intervals."),
        ("fig-frmsd", lambda: frmsd_figure(cells),
         "FRMSD (root-mean-square final distance to the waypoint), all missions and without those ending "
         "more than 1 km off."),
    ]
    if any(c.runs for c in cells):
        specs.append(("fig-mission-time", lambda: mission_time_figure(cells),
                      "Mission time per cell and strategy (timeouts counted at the timeout)."))
    if any(c.runs and any(r.get("certified_radius") not in (None, "") for r in c.runs) for c in cells):
        specs.append(("fig-integrity", lambda: integrity_figure(cells),
                      "Integrity diagram: each mission's true final distance against its certified radius d*; "
                      "missions in the shaded triangle ended outside the radius their belief certified (an honest "
                      "belief: at most alpha of them)."))
    if any(c.consistency for c in cells):
        specs.append(("fig-nees", lambda: nees_figure(cells),
                      "Run-averaged position NEES over time with its two-sided 95 % chi-square band "
                      "(expectation 2 for a consistent filter)."))
    if solver_rows:
        specs.append(("fig-solver-gap", lambda: solver_gap_figure(solver_rows),
                      "Solver comparison: relative cost gap against solve time per planning problem."))
    return [(fid, figure_png_bytes(make()), caption) for fid, make, caption in specs]


def _notes_html(notes: Sequence[str]) -> list[str]:
    items = "".join(f"<li>{html.escape(n)}</li>" for n in notes)
    return ['<div class="notes" id="missing-data"><p><strong>Incomplete data:</strong> this report lacks what '
            f"the following files would have given.</p><ul>{items}</ul></div>"]


def comparison_tables(cells: Sequence[ResultsCell]) -> list[str]:
    """Per axis (solver, estimator, horizon) with two or more levels among the cells: the missions pooled per
    level and paired with the reference's (:func:`momp_opt.study.compare.compare_missions`), as HTML tables."""
    rows = [{**r, "cell_name": c.label} for c in cells for r in c.runs
            if r.get("strategy") is not None and r.get("seed") is not None]
    out = []
    for axis in COMPARE_AXES:
        if len({axis_level(r, axis) for r in rows if r.get(axis) is not None}) < 2:
            continue
        doc = compare_missions([r for r in rows if r.get(axis) is not None], axis)
        body = []
        for strategy, part in doc["strategies"].items():
            for e in part["levels"]:
                lo, hi = e["success_ci95"]
                a, b = e.get("vs_reference"), e.get("vs_reference_declared")
                body.append([
                    strategy_label(strategy), e["level"], _fmt(e["missions"]), _pct(e["success_rate"], lo, hi),
                    _pct(e["declared_success_rate"]), _fmt(e["declared"]), _pct(e["declared_precision"]),
                    _pct(e["declared_precision_lower95"]), _fmt(e["timeouts"]),
                    _fmt(e["median_radius_timeouts_m"], 1), _fmt(e["median_final_distance_m"], 1),
                    _fmt(e["median_final_nees"]), _fmt(e["pairs"]),
                    "–" if a is None else f"+{a['only_first']}/-{a['only_second']}",
                    "–" if a is None else f"{a['p_value']:.3g} ({e['p_holm']:.3g})",
                    "–" if b is None else f"+{b['only_first']}/-{b['only_second']}, {b['p_value']:.3g}",
                ])
        out.append(f"<p>Along the <strong>{axis}</strong>, against <code>{html.escape(doc['reference'])}</code>:</p>")
        out.append(_table(f"compare-{axis}", [
            "strategy", axis, "missions", "success (II)", "success (V)", "declared", "declared precision",
            "precision ≥", "timeouts", "median d* of timeouts [m]", "median final distance [m]",
            "median final NEES", "pairs", "vs reference: success (II)", "p (Holm)",
            "vs reference: success (V), p"], body, text_cols=2))
    return out


def render_report(cells: Sequence[ResultsCell], title: str, source: str,
                  solver_rows: Sequence[dict] | None = None) -> str:
    """The report as an HTML string (see :func:`write_report`)."""
    if not cells:
        raise ValueError("cells: no results to report")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MissingDataWarning)
        figures = report_figures(cells, solver_rows)
    notes = list(dict.fromkeys(missing_file_notes(cells) + [str(w.message) for w in caught
                                                             if issubclass(w.category, MissingDataWarning)]))
    for w in caught:
        if not issubclass(w.category, MissingDataWarning):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    for note in notes:  # the caller (momp report) prints them
        warn_missing(note)
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    runs = sum(int(c.summary.get("runs", 0)) * len(c.strategies) for c in cells)
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en">',
        "<head>",
        '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{html.escape(title)}</title>",
        f"<style>{_CSS}</style>",
        "</head>",
        "<body>",
        f"<h1>{html.escape(title)}</h1>",
        f'<p class="meta">Source: {html.escape(source)} &middot; {len(cells)} '
        f"{'cell' if len(cells) == 1 else 'cells'} &middot; {runs} missions &middot; generated {stamp} "
        "by <code>momp report</code>.</p>",
        *(_notes_html(notes) if notes else []),
        "<h2>Cells</h2>",
        cells_table(cells),
        "<h2>Results</h2>",
        "<p>Success: true final position within d at the end (Table II). Declared precision: share of missions "
        "declared complete "
        "that are truly within d. Mean time counts a timeout at the timeout. Lost: missions ending more than "
        "1 km off. NEES in band: share of time points where the run-averaged position NEES lies in its "
        "95 % chi-square band.</p>",
        metrics_table(cells),
        *[f'<p class="note">{html.escape(n)}</p>' for n in raised_notes(cells)],
        "<h2>Success and the certificate</h2>",
        "<p>Two definitions of success: <em>within d at the end</em> is Table II's (the true final position "
        "within d of the waypoint, whatever the mission's status; the success column above), <em>declared and "
        "within d</em> is Section V's text (declared complete and truly within d; a timeout or a divergence "
        "fails). Declared precision &ge;: the one-sided 95 % Clopper-Pearson lower bound of the share of "
        "declared missions truly within d (Theorem IV.2 promises at least 1 - alpha). d*: the certified radius "
        "at the end, the smallest distance for which the final belief passes the certificate (42) at 1 - alpha "
        "(its mixture form for a Gaussian-mixture belief), median over the missions (diverged ones have none) "
        "and over the missions that timed out: how close they could certify they came.</p>",
        certificate_table(cells),
        "<h2>Paired tests</h2>",
        "<p>Exact McNemar tests on success between strategies flown on the same seeds "
        "(common random numbers).</p>",
        paired_table(cells),
    ]
    comparisons = comparison_tables(cells)
    if comparisons:
        parts += [
            "<h2>Paired comparisons across cells</h2>",
            "<p>The missions of each solver, estimator or look-ahead horizon, pooled over the cells and "
            "environments, each paired with the reference's mission that differs only in it (the same "
            "environment, other settings, strategy and seed; <code>momp results DB --compare AXIS</code>). "
            "Exact McNemar tests on the pairs (+won/-lost: pairs only this level / only the reference "
            "succeeded), Holm-adjusted over the levels compared with the reference.</p>",
            *comparisons,
        ]
    parts += [
        "<h2>Figures</h2>",
    ]
    parts += [_figure_html(fid, png, caption) for fid, png, caption in figures]
    parts += ["</body>", "</html>", ""]
    return "\n".join(parts)


def report_path(out: str | Path) -> Path:
    """Where ``momp report --out OUT`` writes the page.

    An existing directory, or a path ending in a separator, receives ``report.html``; a path whose name
    ends in ``.html`` or ``.htm`` is the page itself; any other path is a directory (created) that
    receives ``report.html``.

    Raises
    ------
    ValueError
        If ``out`` is empty or names an existing file that is not ``.html``/``.htm`` (nothing is overwritten).
    """
    text = str(out)
    if not text.strip():  # Path("") is the current directory: an empty --out would write ./report.html
        raise ValueError("--out '': an empty path; name the page (*.html) or a directory")
    path = Path(out)
    if path.is_dir() or text.endswith(("/", "\\")):
        return path / REPORT_NAME
    if path.suffix.lower() in (".html", ".htm"):
        return path
    if path.exists():
        raise ValueError(f"--out {text!r}: an existing file that is not .html; give a directory or a .html name")
    return path / REPORT_NAME


def write_report(
    source_dir: str | Path,
    out: str | Path,
    title: str | None = None,
    solver_csv: str | Path | None = None,
) -> Path:
    """Write the report of a Monte Carlo directory, a parent of several, or a results database.

    Parameters
    ----------
    source_dir : path
        A directory with ``summary.json`` (and ``runs.csv``, ``consistency.npz``), or one whose
        subdirectories are such directories; each becomes a cell, labelled by ``summary["label"]`` or
        its directory name. Or a results database file (``momp sweep``, ``momp mc --db``), whose
        cells are read from the store directly (:func:`~momp_opt.plots._common.cells_from_store`).
    out : path
        The page (``*.html``) or a directory for ``report.html``, see :func:`report_path`; parent
        directories are created.
    title : str, optional
    solver_csv : path, optional
        ``results.csv`` of ``studies/solver_comparison.py``, adds the gap-vs-time figure.

    Returns
    -------
    Path of the written page.

    Raises
    ------
    FileNotFoundError
        If ``source_dir`` holds no Monte Carlo results.
    ValueError
        If a results file is damaged (:class:`~momp_opt.plots._common.ResultsError`) or ``out`` is unusable.

    Warns
    -----
    MissingDataWarning
        Per datum the page lacks (an absent ``runs.csv`` or ``consistency.npz``, an unrecorded scenario);
        the page lists them too.
    """
    source = Path(source_dir)
    cells = cells_from_store(source) if source.is_file() else load_results(source)
    path = report_path(out)
    solver_rows = read_solver_comparison(solver_csv) if solver_csv is not None else None
    if title is None:
        names = sorted({str(c.summary.get("scenario", "")) for c in cells} - {""})
        title = f"momp study report: {', '.join(names) or Path(source_dir).name}"
    text = render_report(cells, title, str(source_dir), solver_rows)
    return write_file(path, lambda p: p.write_text(text, encoding="utf-8"))  # whole or not at all
