"""The scripts in examples/ run on the public API (small sizes: a few seconds each)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(autouse=True)
def restore_registries():
    """An example registers a strategy and a planner; other tests see the registries as they were."""
    from momp_opt.registry import PLANNERS, STRATEGIES
    saved = [(r, dict(r._entries)) for r in (PLANNERS, STRATEGIES)]
    yield
    for registry, entries in saved:
        registry._entries.clear()
        registry._entries.update(entries)


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_compare_estimators_prints_the_paired_mcnemar_test(capsys):
    tests = load("compare_estimators").main(["--runs", "2", "--timeout", "5"])
    out = capsys.readouterr().out
    assert "McNemar on success (2 paired seeds)" in out
    assert set(tests) == {"success", "declared_success"}
    for t in tests.values():
        assert t["both"] + t["neither"] + t["only_first"] + t["only_second"] == 2
        assert 0.0 <= t["p_value"] <= 1.0


def test_own_strategy_and_planner_fly_in_a_sweep(capsys):
    tests = load("own_strategy_sweep").main(["--runs", "2", "--timeout", "5"])
    out = capsys.readouterr().out
    assert "8 missions" in out and "(0 raised)" in out
    assert set(tests) == {("grid", "uncertainty-first"), ("compass", "adaptive"), ("compass", "uncertainty-first")}
    from momp_opt.registry import PLANNERS, STRATEGIES
    assert "compass" in PLANNERS and "uncertainty-first" in STRATEGIES


def test_analyse_results_aggregates_a_database_and_saves_a_png(tmp_path, capsys):
    db, png = tmp_path / "example.sqlite", tmp_path / "example.png"
    table = load("analyse_results").main(["--db", str(db), "--png", str(png), "--runs", "2", "--timeout", "5"])
    out = capsys.readouterr().out
    assert "flew 12 missions" in out
    assert table.num_rows == 6  # 2 estimators x 3 strategies
    assert sorted(table["key_count"].to_pylist()) == [2] * 6
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a second run reads the stored database without flying again
    load("analyse_results").main(["--db", str(db), "--png", str(png)])
    assert "flew" not in capsys.readouterr().out


@pytest.mark.parametrize("name", ["compare_estimators", "own_strategy_sweep", "analyse_results"])
def test_every_example_has_a_usage_docstring(name):
    text = (EXAMPLES / f"{name}.py").read_text()
    assert text.startswith('"""') and f"examples/{name}.py" in text
