"""``momp study honesty`` and the calibrated stopping level ``stopping.level`` (issue 33)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import PAPER_SIM
from scipy import stats

from momp_opt.config import ConfigError
from momp_opt.mission.loop import run_mission
from momp_opt.mission.step import StoppingRule, certificate_level
from momp_opt.strategies import StopDecision
from momp_opt.studies import honesty


def test_bounds_and_verdict_against_scipy():
    for k, n in ((0, 10), (7, 10), (480, 491), (491, 491)):
        upper = honesty.clopper_pearson_upper(k, n)
        expected = 1.0 if k == n else stats.beta.ppf(0.95, k + 1, n - k)
        assert upper == pytest.approx(expected, rel=1e-12)
        if k < n:  # the exact binomial tail at the bound is 5 %
            assert stats.binom.cdf(k, n, upper) == pytest.approx(0.05, rel=1e-6)
    assert honesty.verdict(490, 491, 0.05) == "keeps"
    assert honesty.verdict(440, 491, 0.05) == "breaks"
    assert honesty.verdict(473, 491, 0.05) == "undecided"  # 96.3 %: its lower bound 94.6 % < 95 % < its upper
    assert honesty.verdict(0, 0, 0.05) == "undecided"


def test_stopping_level_tests_the_certificate_below_alpha(paper_sc):
    at_alpha = StoppingRule(paper_sc.stopping, 0.05, 100)
    lower = StoppingRule(paper_sc.with_stopping(level=0.02).stopping, 0.05, 100)
    passing, marginal, naive = StopDecision(True, 0.01), StopDecision(True, 0.04), StopDecision(True, math.nan)
    assert at_alpha.declare(0, passing) and at_alpha.declare(0, marginal) and at_alpha.declare(0, naive)
    assert lower.declare(0, passing) and not lower.declare(0, marginal) and lower.declare(0, naive)
    assert lower.level == 0.02 and at_alpha.level == 0.05
    assert certificate_level(paper_sc) == paper_sc.alpha
    assert certificate_level(paper_sc.with_stopping(level=0.02)) == 0.02
    with pytest.raises(ConfigError, match="stopping.level"):
        paper_sc.with_stopping(level=0.06)


def test_a_lower_level_declares_later_on_the_same_seed(paper_sc):
    sc = paper_sc.with_planner(n_accel=5, n_heading=16)
    same = run_mission(sc.with_stopping(level=sc.alpha), "adaptive", 1, record=False)
    paper = run_mission(sc, "adaptive", 1, record=False)
    strict = run_mission(sc.with_stopping(level=0.01), "adaptive", 1, record=False)
    assert paper.declared and same.end_time == paper.end_time
    assert np.array_equal(same.nees_state, paper.nees_state, equal_nan=True)
    assert strict.end_time > paper.end_time


def test_study_prints_the_verdict_and_calibrates(tmp_path, capsys):
    argv = [str(PAPER_SIM), "--estimator", "ieks", "--runs", "3", "--seed", "5", "--jobs", "1",
            "--set", "scenario.timeout=4", "--set", "mission.waypoint=[30.0, 20.0]", "--set", "mission.d=100.0",
            "--set", "planner.n_accel=5", "--set", "planner.n_heading=16", "--calibrate", "0.05,0.02",
            "--out", str(tmp_path / "h")]
    assert honesty.main(argv) == 0
    text = capsys.readouterr().out
    assert "| ieks | Adaptive MOMP |" in text and "| oracle-ekf | Adaptive MOMP |" in text
    assert "the certificate" in text and "calibrated level" in text
    table = json.loads((tmp_path / "h" / "honesty.json").read_text())
    assert [r["label"] for r in table["rows"]] == ["ieks", "oracle-ekf"]
    assert {r["verdict"] for r in table["rows"]} <= {"keeps", "breaks", "undecided"}
    assert (tmp_path / "h" / "ieks@0.02" / "runs.csv").is_file()
    # three declarations at most: no level can be accepted at alpha = 5 % on three seeds
    assert table["calibrated_level"] is None


@pytest.mark.parametrize("bad", [["--estimator", "nope"], ["--runs", "0"], ["--calibrate", "0.2"],
                                 ["--calibrate", "x"], ["--strategies", "foo"], ["--set", "mission.alpha=2"]])
def test_bad_input_is_one_line_and_status_2(bad, tmp_path, capsys):
    assert honesty.main([str(PAPER_SIM), *bad, "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("momp study honesty: error:")
    assert not (tmp_path / "never").exists()
