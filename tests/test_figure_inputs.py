"""``momp plot`` / ``momp report`` on real Monte Carlo directories: the same figure from any folder, the
recorded degrees of freedom, what happens when a results file is missing or damaged (one line naming
the file; exit status 2 for damage), ``--out`` of the report, ``--dpi`` placement and the help texts.

The figures are read back from the matplotlib Figure objects the commands save (``save_figure`` and
``figure_png_bytes`` are wrapped to keep them).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import PAPER_SIM  # noqa: E402
from scipy import stats  # noqa: E402

import momp_opt.plots._common as common  # noqa: E402
import momp_opt.report as report  # noqa: E402
from momp_opt.cli import main  # noqa: E402
from momp_opt.cli.app import build_parser  # noqa: E402
from momp_opt.plots._common import load_results  # noqa: E402
from momp_opt.plots.study import cell_tick_labels, declared_precision_figure  # noqa: E402
from momp_opt.report import REPORT_NAME, report_path  # noqa: E402

RUNS = 4
STRATEGIES = ("naive", "adaptive")


def _short_config(path: Path) -> Path:
    text = PAPER_SIM.read_text().replace("timeout = 200.0", "timeout = 30.0")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text.replace("n_accel = 20", "n_accel = 5").replace("n_heading = 72", "n_heading = 12"))
    return path


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """A project folder with configs/short.toml and results/mc written by ``momp mc`` run from it with the
    relative config path (as a user types it)."""
    root = tmp_path_factory.mktemp("project")
    _short_config(root / "configs" / "short.toml")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        assert main(["mc", "configs/short.toml", "--runs", str(RUNS), "--strategies", ",".join(STRATEGIES),
                     "--jobs", "1", "--no-progress", "--out", "results/mc"]) == 0
    return root


@pytest.fixture
def mc(project, tmp_path):
    """A fresh copy of the Monte Carlo directory (tests may damage it); named ``mc`` like momp mc's default."""
    dest = tmp_path / "copy" / "mc"
    shutil.copytree(project / "results" / "mc", dest)
    return dest


@pytest.fixture
def saved(monkeypatch):
    """Figures the commands save, by file name (``momp plot``) or figure id (``momp report``)."""
    figs: dict[str, object] = {}
    real_save, real_png = common.save_figure, report.figure_png_bytes

    def save(fig, path, dpi=130):
        figs[Path(path).name] = fig
        return real_save(fig, path, dpi=dpi)

    def png(fig, dpi=110):
        figs[f"report{len(figs)}"] = fig
        return real_png(fig, dpi=dpi)

    monkeypatch.setattr(common, "save_figure", save)
    monkeypatch.setattr(report, "figure_png_bytes", png)
    return figs


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _err_lines(capsys) -> list[str]:
    return capsys.readouterr().err.strip().splitlines()


def _one_error_line(capsys) -> str:
    lines = _err_lines(capsys)
    assert len(lines) == 1, lines
    assert "Traceback" not in lines[0]
    return lines[0]


def _target_lines(ax) -> list:
    """The 1 - alpha line(s), as the legend names them."""
    return [ln for ln in ax.get_lines() if ln.get_label().startswith("1 - alpha")]


def _figure_facts(figs: dict) -> dict:
    """What item 10 of issue 13 saw change with the folder: the NEES time axis and the 1 - alpha line."""
    nees = figs["nees.png"].axes[0]
    (line,) = [ln for ln in nees.get_lines() if ln.get_gid() == "nees_naive"]
    prec = figs["declared_precision.png"].axes[0]
    return {"xlabel": nees.get_xlabel(), "t": line.get_xdata().tolist(),
            "target": [tuple(a.get_ydata()) for a in _target_lines(prec)]}


# ----------------------------------------------------------------------------- A: independent of the folder


def test_plots_are_the_same_from_any_folder(project, tmp_path, saved, monkeypatch, capsys):
    mc = project / "results" / "mc"
    monkeypatch.chdir(project)
    assert main(["plot", "--dpi", "30", "study", "results/mc", "--out", str(tmp_path / "a")]) == 0
    here = _figure_facts(saved)
    elsewhere_dir = tmp_path / "elsewhere"
    elsewhere_dir.mkdir()
    monkeypatch.chdir(elsewhere_dir)
    saved.clear()
    assert main(["plot", "--dpi", "30", "study", str(mc), "--out", str(tmp_path / "b")]) == 0
    elsewhere = _figure_facts(saved)
    assert "warning" not in capsys.readouterr().err
    assert here == elsewhere
    T = load_results(mc)[0].scenario().T
    assert here["xlabel"] == "time [s]"
    assert here["t"][:3] == pytest.approx([0.0, 10 * T, 20 * T])
    assert here["target"] == [(95.0, 95.0)]
    # The report draws the same from elsewhere.
    saved.clear()
    assert main(["report", str(mc), "--out", str(tmp_path / "r.html")]) == 0
    figs = list(saved.values())
    prec = next(f for f in figs if "Declared precision" in f.axes[0].get_title())
    assert [tuple(a.get_ydata()) for a in _target_lines(prec.axes[0])] == [(95.0, 95.0)]
    nees = next(f for f in figs if "band" in f.axes[0].get_title())
    assert nees.axes[0].get_xlabel() == "time [s]"


def test_an_old_summary_without_its_scenario_is_drawn_with_a_warning(mc, tmp_path, saved, monkeypatch, capsys):
    summary = json.loads((mc / "summary.json").read_text())
    del summary["scenario_config"]
    summary["config"] = "configs/short.toml"  # as summaries written before scenario_config recorded it
    (mc / "summary.json").write_text(json.dumps(summary))
    _short_config(tmp_path / "configs" / "short.toml")  # a same-named config in the cwd is not guessed at
    monkeypatch.chdir(tmp_path)
    assert main(["plot", "--dpi", "30", "study", str(mc), "--out", str(tmp_path / "a")]) == 0
    err = _err_lines(capsys)
    where = f"{mc / 'summary.json'}: records no 'scenario_config', and its 'config' 'configs/short.toml' is a " \
            "relative path"
    assert any(where in e and "NEES time axis" in e and "in samples" in e for e in err), err
    assert any(where in e and "no 1 - alpha line" in e for e in err), err
    assert all(e.startswith(("momp: warning: ", "wrote ")) for e in err)
    assert saved["nees.png"].axes[0].get_xlabel() == "sample (time not recorded)"
    assert not _target_lines(saved["declared_precision.png"].axes[0])
    # --strict turns the same into exit status 2.
    assert main(["plot", "--dpi", "30", "study", str(mc), "--out", str(tmp_path / "a"), "--strict"]) == 2
    assert "--strict" in capsys.readouterr().err
    # The report says it on the page too.
    assert main(["report", str(mc), "--out", str(tmp_path / "r.html")]) == 0
    page = (tmp_path / "r.html").read_text()
    assert 'id="missing-data"' in page and "no 1 - alpha line" in page


# ----------------------------------------------------------------------------- B: the recorded dof


@pytest.mark.parametrize(("stat", "field"), [("nis", "nis_dof"), ("nees_state", "state_dof")])
def test_nees_expectation_and_band_use_the_recorded_dof(mc, tmp_path, saved, capsys, stat, field):
    summary = json.loads((mc / "summary.json").read_text())
    dof = summary["strategies"]["naive"][field]
    assert dof != 2  # the old default would be wrong here
    assert main(["plot", "--dpi", "30", "nees", str(mc), "--stat", stat, "--out", str(tmp_path / "n.png")]) == 0
    ax = saved["n.png"].axes[0]
    assert [tuple(ln.get_ydata()) for ln in ax.get_lines() if ln.get_gid() == "expectation"] == [(dof, dof)]
    assert f"expectation {dof} " in ax.get_title()
    series = load_results(mc)[0].consistency[f"naive/{stat}"]
    n0 = int(np.isfinite(series[:, 0]).sum())
    (band,) = [c for c in ax.collections if c.get_gid() == "band_naive"]
    at0 = band.get_paths()[0].vertices
    at0 = at0[np.isclose(at0[:, 0], 0.0), 1]
    lo, hi = stats.chi2.ppf([0.025, 0.975], dof * n0) / n0
    assert min(at0) == pytest.approx(lo) and max(at0) == pytest.approx(hi)
    # An explicit --dof that disagrees is drawn, with a warning.
    assert main(["plot", "nees", str(mc), "--stat", stat, "--dof", "2", "--out", str(tmp_path / "m.png")]) == 0
    assert f"has {dof} degrees of freedom; drawn with the 2 asked for" in capsys.readouterr().err
    assert [tuple(ln.get_ydata()) for ln in saved["m.png"].axes[0].get_lines()
            if ln.get_gid() == "expectation"] == [(2, 2)]


def test_nis_without_a_recorded_dof_is_an_error(mc, tmp_path, capsys):
    summary = json.loads((mc / "summary.json").read_text())
    del summary["scenario_config"]
    summary["config"] = ""
    for m in summary["strategies"].values():
        del m["nis_dof"]
    (mc / "summary.json").write_text(json.dumps(summary))
    assert main(["plot", "nees", str(mc), "--stat", "nis", "--out", str(tmp_path / "n.png")]) == 2
    line = _one_error_line(capsys)
    assert str(mc / "summary.json") in line and "'strategies.naive.nis_dof' missing" in line and "--dof" in line
    assert not (tmp_path / "n.png").exists()


# ----------------------------------------------------------------------------- C: missing and damaged files


def test_study_without_runs_csv_warns_and_draws_the_rest(project, mc, tmp_path, saved, capsys):
    full = load_results(project / "results" / "mc")
    (mc / "runs.csv").unlink()
    out = tmp_path / "study"
    assert main(["plot", "--dpi", "30", "study", str(mc), "--out", str(out)]) == 0
    warnings = [e for e in _err_lines(capsys) if e.startswith("momp: warning")]
    assert warnings == [f"momp: warning: {mc / 'runs.csv'}: missing; no mission-time figure"]
    assert sorted(p.name for p in out.iterdir()) == ["declared_precision.png", "frmsd.png", "nees.png", "success.png"]
    # The declared-precision intervals come from the summary's counts: the same as from runs.csv.
    with_runs = declared_precision_figure(full).axes[0]
    without = saved["declared_precision.png"].axes[0]
    for ax in (with_runs, without):
        ax.figure.canvas.draw()

    def bars(ax):
        return [(t.get_gid(), t.get_text(), t.xy) for t in ax.texts if str(t.get_gid()).startswith("n_")]

    assert bars(without) == bars(with_runs)
    assert main(["plot", "study", str(mc), "--out", str(out), "--strict"]) == 2


def test_study_and_nees_without_consistency_npz(mc, tmp_path, capsys):
    (mc / "consistency.npz").unlink()
    out = tmp_path / "study"
    assert main(["plot", "--dpi", "30", "study", str(mc), "--out", str(out)]) == 0
    warnings = [e for e in _err_lines(capsys) if e.startswith("momp: warning")]
    assert warnings == [f"momp: warning: {mc / 'consistency.npz'}: missing; no NEES figure"]
    assert not (out / "nees.png").exists() and (out / "mission_time.png").exists()
    assert main(["plot", "nees", str(mc), "--out", str(tmp_path / "n.png")]) == 2
    line = _one_error_line(capsys)
    assert f"{mc / 'consistency.npz'} (missing)" in line


def test_report_lists_what_is_missing(mc, tmp_path, capsys):
    (mc / "runs.csv").unlink()
    (mc / "consistency.npz").unlink()
    assert main(["report", str(mc), "--out", str(tmp_path / "r.html")]) == 0
    err = capsys.readouterr().err
    page = (tmp_path / "r.html").read_text()
    for name, what in (("runs.csv", "no mission-time figure"), ("consistency.npz", "no NEES figure")):
        note = f"{mc / name}: missing; {what}"
        assert f"momp: warning: {note}" in err
        assert f"<li>{note}</li>" in page
    assert 'id="fig-mission-time"' not in page and 'id="fig-nees"' not in page
    assert main(["report", str(mc), "--out", str(tmp_path / "s.html"), "--strict"]) == 2


def _truncate(path: Path, keep: float = 0.6) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize(("name", "message"), [
    ("summary.json", "not valid JSON, truncated or corrupt"),
    ("runs.csv", "where the header has"),
    ("consistency.npz", "unreadable, truncated?"),
])
def test_a_truncated_results_file_is_one_line_and_exit_2(mc, tmp_path, capsys, name, message):
    _truncate(mc / name)
    for argv in (["plot", "study", str(mc), "--out", str(tmp_path / "s")],
                 ["report", str(mc), "--out", str(tmp_path / "r.html")]):
        assert main(argv) == 2
        line = _one_error_line(capsys)
        assert line.startswith(f"momp: {mc / name}: ") and message in line
    assert not (tmp_path / "r.html").exists()


def test_seed_from_with_missing_or_damaged_files(mc, tmp_path, capsys):
    cfg = _short_config(tmp_path / "short.toml")

    def seed_from(d):
        return main(["plot", "mission", str(cfg), "--seed-from", str(d), "--out", str(tmp_path / "m.png")])

    assert seed_from(tmp_path / "nowhere") == 2
    assert "no summary.json" in _one_error_line(capsys)
    other = tmp_path / "other"
    shutil.copytree(mc, other)
    _truncate(other / "summary.json")
    assert seed_from(other) == 2
    assert _one_error_line(capsys).startswith(f"momp: {other / 'summary.json'}: not valid JSON")
    (mc / "runs.csv").write_text("seed,strategy,status\n0,naive,declared\n")
    assert seed_from(mc) == 2
    assert _one_error_line(capsys) == f"momp: {mc / 'runs.csv'}: column 'success' missing"
    (mc / "runs.csv").unlink()
    assert seed_from(mc) == 2
    line = _one_error_line(capsys)
    assert line.startswith(f"momp: {mc / 'runs.csv'}: missing")
    assert not (tmp_path / "m.png").exists()


def test_seed_from_a_strategy_the_runs_lack(mc, tmp_path, capsys):
    cfg = _short_config(tmp_path / "short.toml")
    assert main(["plot", "mission", str(cfg), "--seed-from", str(mc), "--strategies", "momp",
                 "--out", str(tmp_path / "m.png")]) == 2
    assert _one_error_line(capsys) == f"momp: {mc / 'runs.csv'}: no missions of strategy 'momp'"


def test_stored_run_with_missing_or_damaged_files(tmp_path, capsys):
    cfg = _short_config(tmp_path / "short.toml")
    run = tmp_path / "run"
    assert main(["run", str(cfg), "--strategy", "naive", "--seed", "1", "--out", str(run)]) == 0
    capsys.readouterr()

    def plot():
        return main(["plot", "--dpi", "30", "mission", str(cfg), "--steps", str(run), "--out",
                     str(tmp_path / "m.png")])

    assert plot() == 0
    capsys.readouterr()
    _truncate(run / "mission.json")
    assert plot() == 2
    assert _one_error_line(capsys).startswith(f"momp: {run / 'mission.json'}: not valid JSON")
    (run / "mission.json").unlink()
    assert plot() == 0  # drawn, labelled by the directory, and said so
    assert f"momp: warning: {run / 'mission.json'}: missing" in capsys.readouterr().err
    _truncate(run / "steps.csv", 0.5)
    assert plot() == 2
    line = _one_error_line(capsys)
    assert line.startswith(f"momp: {run / 'steps.csv'}: line ") and "truncated?" in line
    (run / "steps.csv").unlink()
    assert plot() == 2
    assert _one_error_line(capsys) == (f"momp: {run / 'steps.csv'}: missing (expected a 'momp run --out' directory "
                                       "or its steps.csv)")


# ----------------------------------------------------------------------------- the study's cell label


def test_a_plain_results_directory_is_labelled_by_what_it_holds(mc):
    (cell,) = load_results(mc)
    assert cell.label == "mc"
    s = cell.summary
    (tick,) = cell_tick_labels([cell])
    assert tick.splitlines() == ["mc", f"{s['scenario']}, {s['solver']}, N = {s['horizon']}, {s['estimator']}"]


# ----------------------------------------------------------------------------- D: --out, --dpi, --help


def test_report_out_is_a_file_or_a_directory(mc, tmp_path, capsys):
    assert main(["report", str(mc), "--out", str(tmp_path / "report.html")]) == 0
    assert (tmp_path / "report.html").is_file()
    assert capsys.readouterr().out.strip() == f"wrote {tmp_path / 'report.html'}"
    assert report_path(tmp_path / "sub" / "page.htm") == tmp_path / "sub" / "page.htm"
    assert report_path(f"{tmp_path / 'fresh'}/") == tmp_path / "fresh" / REPORT_NAME
    (tmp_path / "there.html").mkdir()
    assert report_path(tmp_path / "there.html") == tmp_path / "there.html" / REPORT_NAME
    assert report_path(tmp_path / "plain") == tmp_path / "plain" / REPORT_NAME
    assert main(["report", str(mc), "--out", f"{tmp_path / 'fresh'}/"]) == 0
    assert (tmp_path / "fresh" / REPORT_NAME).is_file()
    (tmp_path / "notes.txt").write_text("keep me")
    capsys.readouterr()
    assert main(["report", str(mc), "--out", str(tmp_path / "notes.txt")]) == 2
    assert str(tmp_path / "notes.txt") in _one_error_line(capsys)
    assert (tmp_path / "notes.txt").read_text() == "keep me"


def _png_width(path: Path) -> int:
    return plt.imread(path).shape[1]


def test_dpi_before_or_after_the_figure_type(mc, tmp_path):
    runs = [(["plot", "--dpi", "40", "nees", str(mc)], "a", 40),
            (["plot", "nees", str(mc), "--dpi", "40"], "b", 40),
            (["plot", "--dpi", "80", "nees", str(mc), "--dpi", "20"], "c", 20),
            (["plot", "nees", str(mc)], "d", 130)]
    for argv, out, _ in runs:
        assert main(argv + ["--out", str(tmp_path / f"{out}.png")]) == 0
    widths = {out: _png_width(tmp_path / f"{out}.png") for _, out, _ in runs}
    inches = widths["d"] / 130
    for _, out, dpi in runs:
        assert widths[out] == pytest.approx(inches * dpi, abs=1)


def _parsers():
    (top,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    plot, rep = top.choices["plot"], top.choices["report"]
    (sub,) = [a for a in plot._actions if isinstance(a, argparse._SubParsersAction)]
    return {"plot": plot, "report": rep, **{f"plot {k}": v for k, v in sub.choices.items()}}


def test_help_shows_every_default_and_no_markup():
    parsers = _parsers()
    assert {"plot mission", "plot study", "plot nees", "plot experiment", "report"} <= set(parsers)
    for name, p in parsers.items():
        text = p.format_help()
        assert "``" not in text and not re.search(r":(func|mod|class|data|meth):", text), name
        options = text[text.index("options:"):]
        blocks = re.split(r"\n(?=  -)", options)[1:]
        assert len(blocks) == sum(1 for a in p._actions if a.option_strings), name
        for block in blocks:
            flat = " ".join(block.split())
            if flat.startswith("-h,"):
                continue
            assert "default" in flat or "(required)" in flat, (name, flat)
    nees = " ".join(parsers["plot nees"].format_help().split())
    assert "--dof DOF degrees of freedom of one run's statistic (default: as summary.json records it" in nees
    out = " ".join(parsers["report"].format_help().split())
    assert "the page if it ends in .html or .htm; otherwise a directory" in out
