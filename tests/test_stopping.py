"""Stopping as an integrity decision (issue 11, item 7): the paper's rule, confirmation, alpha spending."""

from __future__ import annotations

import math

import numpy as np
import pytest

from momp_opt.config import ConfigError, StoppingSettings, load_scenario, load_scenario_with, scenario_to_dict
from momp_opt.mission.lockstep import run_lockstep
from momp_opt.mission.loop import run_mission
from momp_opt.mission.step import StoppingRule
from momp_opt.strategies import StopDecision

PAPER = "configs/paper_sim.toml"
PASS, FAIL, UNTESTED = StopDecision(True, 0.01), StopDecision(False, 0.2), StopDecision(False, math.nan)


def test_paper_rule_declares_at_the_first_pass():
    rule = StoppingRule(StoppingSettings(), 0.05, 2000)
    assert [rule.declare(k, d) for k, d in enumerate([UNTESTED, FAIL, PASS])] == [False, False, True]


def test_confirm_rule_needs_the_window_in_a_row_and_restarts_after_a_miss():
    rule = StoppingRule(StoppingSettings(rule="confirm", confirm_steps=3), 0.05, 2000)
    seq = [PASS, PASS, FAIL, PASS, PASS, UNTESTED, PASS, PASS, PASS]
    assert [rule.declare(k, d) for k, d in enumerate(seq)] == [False] * 8 + [True]


def test_spending_rule_tests_at_its_epochs_against_alpha_over_their_number():
    rule = StoppingRule(StoppingSettings(rule="spending", spending_interval=50), 0.05, 2000)
    assert rule.epochs == 41
    assert rule.level * rule.epochs == pytest.approx(0.05)  # the union bound spends exactly alpha
    strong = StopDecision(True, 0.5 * rule.level)
    weak = StopDecision(True, 2.0 * rule.level)  # passes at alpha, not at alpha / J
    assert not rule.declare(49, strong)  # not an epoch
    assert rule.declare(50, strong)
    assert not rule.declare(100, weak)
    naive = StopDecision(True, math.nan)  # a strategy without a certificate declares as its test says
    assert rule.declare(7, naive)


def test_confirm_window_of_one_is_the_paper_rule():
    sc = load_scenario(PAPER).replace(timeout=30.0)
    one = sc.with_stopping(rule="confirm", confirm_steps=1)
    for seed in (1,):
        a = run_mission(sc, "adaptive", seed, record=False)
        b = run_mission(one, "adaptive", seed, record=False)
        assert (a.status, a.steps) == (b.status, b.steps)
        np.testing.assert_array_equal(a.final_estimated_position, b.final_estimated_position)


@pytest.mark.parametrize("stopping", [{"rule": "confirm", "confirm_steps": 5},
                                      {"rule": "spending", "spending_interval": 10}])
def test_rules_fly_the_same_in_lockstep_and_alone_and_never_declare_earlier(stopping):
    sc = load_scenario(PAPER).replace(timeout=25.0)
    ruled = sc.with_stopping(**stopping)
    missions = [("adaptive", 3), ("momp", 4), ("naive", 5)]
    batch = run_lockstep(ruled, missions)
    for (strategy, seed), res in zip(missions, batch, strict=True):
        ref = run_mission(ruled, strategy, seed, record=False)
        assert (res.status, res.steps) == (ref.status, ref.steps)
        np.testing.assert_array_equal(res.nees_state, ref.nees_state)
        paper = run_mission(sc, strategy, seed, record=False)
        if strategy != "naive" and res.status == "declared":
            assert res.steps >= paper.steps


def test_stopping_table_is_validated_and_written_only_when_not_the_paper_rule():
    with pytest.raises(ConfigError, match=r"stopping\.rule"):
        load_scenario_with(PAPER, ["stopping.rule=dwell"])
    with pytest.raises(ConfigError, match=r"stopping\.confirm_steps"):
        load_scenario_with(PAPER, ["stopping.confirm_steps=0"])
    sc = load_scenario(PAPER)
    assert "stopping" not in scenario_to_dict(sc)
    ruled = load_scenario_with(PAPER, ["stopping.rule=confirm"])
    assert scenario_to_dict(ruled)["stopping"] == {"rule": "confirm"}
