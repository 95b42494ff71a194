"""``momp report`` / :func:`momp_opt.report.write_report`: one self-contained, valid HTML page holding
every table and figure of a Monte Carlo directory or of a sweep's cells."""

from __future__ import annotations

import base64
import html
import io
import re
from html.parser import HTMLParser

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402
from conftest import PAPER_SIM  # noqa: E402

from momp_opt.cli import main  # noqa: E402
from momp_opt.report import REPORT_NAME, write_report  # noqa: E402
from momp_opt.study import run_monte_carlo  # noqa: E402

VOID = {"meta", "img", "br", "hr", "link", "input", "col", "area", "base", "wbr", "source"}


class _Page(HTMLParser):
    """Collects tables (id -> rows of cell texts), images, figure ids, external references, and checks
    that every non-void element is closed in order."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.errors: list[str] = []
        self.tables: dict[str, list[list[str]]] = {}
        self.images: list[str] = []
        self.figures: list[str] = []
        self.external: list[str] = []
        self.doctype = None
        self._table = None
        self._cell = None
        self.title = ""
        self._in_title = False

    def handle_decl(self, decl):
        self.doctype = decl

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        for key in ("src", "href"):
            if key in a and not str(a[key]).startswith(("data:", "#")):
                self.external.append(a[key])
        if tag == "img":
            self.images.append(a.get("src", ""))
        if tag == "figure":
            self.figures.append(a.get("id", ""))
        if tag == "table":
            self._table = a.get("id", f"table{len(self.tables)}")
            self.tables[self._table] = []
        if tag == "tr" and self._table is not None:
            self.tables[self._table].append([])
        if tag in ("td", "th"):
            self._cell = []
        if tag == "title":
            self._in_title = True
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if tag in VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"unexpected </{tag}> with open {self.stack[-3:]}")
            return
        self.stack.pop()
        if tag in ("td", "th") and self._table is not None:
            self.tables[self._table][-1].append("".join(self._cell).strip())
            self._cell = None
        if tag == "table":
            self._table = None
        if tag == "title":
            self._in_title = False

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)
        if self._in_title:
            self.title += data


def _parse(path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    page.close()
    assert page.doctype and page.doctype.lower() == "doctype html"
    assert not page.errors, page.errors
    assert not page.stack, f"unclosed elements {page.stack}"
    assert not page.external, f"network references {page.external}"
    return page


def _check_images(page: _Page) -> None:
    assert page.images
    for src in page.images:
        head, data = src.split(",", 1)
        assert head == "data:image/png;base64"
        png = base64.b64decode(data, validate=True)
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        img = plt.imread(io.BytesIO(png), format="png")
        assert img.shape[0] > 200 and img.shape[1] > 300
        assert img[..., :3].std() > 0.05  # not a blank canvas


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory, paper_sc):
    """A parent of two Monte Carlo cells, like ``momp results DB --export DIR``."""
    parent = tmp_path_factory.mktemp("export")
    sc = paper_sc.replace(timeout=35.0).with_planner(n_accel=5, n_heading=12)
    for label, s in (("ekf-kappa1", sc), ("ekf-kappa1.5", sc.with_planner(stop_inflation=1.5))):
        res = run_monte_carlo(s, ["naive", "adaptive"], runs=3, seed=0, jobs=1, progress=False)
        res.summary["label"] = label
        res.summary["config"] = str(PAPER_SIM)
        res.write(parent / label)
    return parent


def test_report_of_a_sweep_holds_every_table_and_figure(sweep_dir, tmp_path):
    from momp_opt.plots._common import load_results

    path = write_report(sweep_dir, tmp_path / "out")
    assert path == tmp_path / "out" / REPORT_NAME
    page = _parse(path)
    assert "paper_sim" in page.title
    assert set(page.tables) == {"cells", "metrics", "certificate", "paired"}
    cells = load_results(sweep_dir)
    cell_rows = page.tables["cells"][1:]
    assert [r[0] for r in cell_rows] == ["ekf-kappa1", "ekf-kappa1.5"]
    metrics = page.tables["metrics"]
    header, rows = metrics[0], metrics[1:]
    assert len(rows) == sum(len(c.strategies) for c in cells) == 4  # 2 cells x 2 strategies
    col = header.index("success [95 % CI]")
    for c in cells:
        for name, label in (("naive", "Naive"), ("adaptive", "Adaptive MOMP")):
            (row,) = [r for r in rows if r[0] == c.label and r[1] == label]
            m = c.summary["strategies"][name]
            lo, hi = m["success_ci95"]
            assert row[col] == f"{100 * m['success_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"
            assert row[header.index("mean time [s]")] == f"{m['mean_time_s']:.2f}"
    assert len(page.tables["paired"]) == 1 + len(cells)  # one pair per cell
    assert page.figures == ["fig-success", "fig-declared-precision", "fig-frmsd", "fig-mission-time", "fig-integrity",
                            "fig-nees"]
    assert len(page.images) == len(page.figures)
    _check_images(page)


def test_report_of_one_directory_and_the_command(sweep_dir, tmp_path, capsys):
    assert main(["report", str(sweep_dir / "ekf-kappa1"), "--out", str(tmp_path / "one"), "--title", "A & B"]) == 0
    page = _parse(tmp_path / "one" / REPORT_NAME)
    assert page.title == "A & B"  # escaped in the source, unescaped by the parser
    assert [r[0] for r in page.tables["cells"][1:]] == ["ekf-kappa1"]
    _check_images(page)
    assert main(["report", str(tmp_path / "missing"), "--out", str(tmp_path / "x")]) == 2
    assert "or a results directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty"), "--out", str(tmp_path / "x")]) == 2
    assert "no summary.json" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="no summary.json"):
        write_report(tmp_path / "empty", tmp_path / "x")


def test_report_tables_fit_the_page(sweep_dir):
    """Numeric cells stay narrow (their 95 % interval on a line of its own) and sweep labels may wrap after
    each '|', so the metrics table fits a 1,400 px page instead of overflowing it."""
    from momp_opt.plots._common import load_results
    from momp_opt.report import _CSS, metrics_table

    cells = load_results(sweep_dir)
    cells[0].label = "paper_sim|grid|N1|ekf|planner.stop_inflation=1.0"
    text = metrics_table(cells)
    numbers = re.findall(r"<td>(.*?)</td>", text)
    assert len(numbers) == 13 * sum(len(c.strategies) for c in cells)  # 15 columns, 2 of them text
    intervals = 0
    for cell in numbers:
        own, n = re.subn(r' <span class="ci">\[[0-9.]+, [0-9.]+\]</span>', "", cell)
        intervals += n
        assert len(html.unescape(own)) <= 10, cell
    assert intervals >= sum(len(c.strategies) for c in cells)  # every success, most declared precisions
    assert '<td class="text">paper_sim|<wbr>grid|<wbr>N1|<wbr>ekf|<wbr>planner.stop_inflation=1.0</td>' in text
    assert re.search(r"span\.ci \{ display: block;", _CSS)
    assert re.search(r"td\.text \{ white-space: normal;", _CSS)
