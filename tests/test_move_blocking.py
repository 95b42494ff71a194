"""Move blocking (momp_opt.solvers.blocking), the sigmoid weight option and their planner settings."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import PAPER_SIM, assert_plan_satisfies_eq8
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.special import expit

from momp_opt import criteria
from momp_opt.config import ConfigError, load_scenario
from momp_opt.mission import initial_truth, prior_covariance, run_mission
from momp_opt.models import POS, VEL, accel_vector
from momp_opt.solvers.base import PlanningProblem, PlanResult, make_planner
from momp_opt.solvers.blocking import REPLAN_WEIGHT_CHANGE, MoveBlocking
from momp_opt.solvers.grid import GridPlanner
from momp_opt.solvers.nlp import NLPPlanner
from momp_opt.strategies import Strategy

_SC = load_scenario(PAPER_SIM)


def _problem(pos, vel, weights=(1.0, 1.0), v_limit=None):
    mean = initial_truth(_SC).astype(float)
    mean[0:2], mean[2:4] = pos, vel
    return PlanningProblem(mean, prior_covariance(_SC), _SC.anchor.state.copy(), weights[0], weights[1],
                           _SC.v_max if v_limit is None else v_limit)


class _Counting:
    """A planner stub: a fixed feasible input (or the brake), counting its calls."""

    name = "stub"

    def __init__(self, a=1.0, theta=0.3, feasible=True):
        self.calls, self.a, self.theta, self.feasible = 0, a, theta, feasible
        self.resets = 0

    def plan(self, problem):
        self.calls += 1
        return PlanResult(self.a, self.theta, float(self.calls), feasible=self.feasible)

    def reset(self):
        self.resets += 1


# ---------------------------------------------------------------------------- settings


def test_planner_settings_defaults_are_the_paper():
    p = _SC.planner
    assert p.move_block == 1 and p.weight_mode == "indicator" and p.weight_width > 0


@pytest.mark.parametrize(
    "change, field",
    [({"move_block": 0}, "move_block"), ({"move_block": 2.5}, "move_block"), ({"move_block": True}, "move_block"),
     ({"weight_mode": "smooth"}, "weight_mode"), ({"weight_width": 0.0}, "weight_width"),
     ({"weight_width": float("inf")}, "weight_width"), ({"weight_width": "wide"}, "weight_width")],
)
def test_bad_planner_settings_name_the_field(change, field):
    with pytest.raises(ConfigError) as e:
        _SC.with_planner(**change)
    assert e.value.args and f"planner.{field}" in str(e.value)
    assert repr(next(iter(change.values())))[:4] in str(e.value) or str(next(iter(change.values()))) in str(e.value)


def test_make_planner_wraps_only_when_blocking():
    assert isinstance(make_planner("grid", _SC), GridPlanner)
    sc = _SC.with_planner(move_block=4)
    grid = make_planner("grid", sc)
    assert isinstance(grid, MoveBlocking) and grid.block == 4 and grid.name == "grid-K4"
    nlp = make_planner("sqp", sc, 6)
    assert isinstance(nlp, MoveBlocking) and isinstance(nlp.planner, NLPPlanner)
    assert nlp.planner.move_block == 4 and nlp.planner.n_blocks == 2 and nlp.name == "sqp-N6-K4"


# ---------------------------------------------------------------------------- sigmoid weights


@given(s=st.floats(-1e7, 1e7), width=st.floats(1e-2, 1e4))
def test_sigmoid_weights_closed_form(s, width):
    strat = Strategy.from_name("adaptive", _SC.with_planner(weight_mode="sigmoid", weight_width=width))
    w1, w2 = strat.weights(s)
    z = s / width
    expected = float(expit(-z))  # 1 / (1 + e^z), scipy's logistic as the independent reference
    assert w1 == pytest.approx(expected, rel=1e-12, abs=1e-300)
    assert 0.0 <= w1 <= 1.0 and w2 == pytest.approx(1.0 - w1, abs=0)
    # symmetry of the logistic: w1(s) + w1(-s) = 1
    assert w1 + strat.weights(-s)[0] == pytest.approx(1.0, abs=1e-12)


def test_sigmoid_weights_limits_and_other_strategies():
    sc = _SC.with_planner(weight_mode="sigmoid", weight_width=50.0)
    strat = Strategy.from_name("adaptive", sc)
    assert strat.weights(0.0) == (0.5, 0.5)
    assert strat.weights(-1e5) == (1.0, 0.0)  # far below the switch: exactly the J1 phase of (53)
    assert strat.weights(1e5)[0] == pytest.approx(0.0, abs=1e-300)
    w = [strat.weights(s)[0] for s in np.linspace(-500, 500, 41)]
    assert np.all(np.diff(w) < 0)  # decreasing in the indicator value
    assert Strategy.from_name("naive", sc).weights(1e3) == (1.0, 0.0)
    assert Strategy.from_name("momp", sc).weights(-1e3) == (1.0, 1.0)
    ind = Strategy.from_name("adaptive", _SC)  # default: the hard switch (53)
    assert ind.weights(-1e-9) == (1.0, 0.0) and ind.weights(1e-9) == (0.0, 1.0)


# ---------------------------------------------------------------------------- the hold


def test_holds_k_steps_then_replans():
    stub = _Counting()
    mb = MoveBlocking(stub, 3, _SC.T, _SC.a_max)
    problem = _problem(np.array([10.0, 0.0]), np.array([1.0, 0.0]))
    out = [mb.plan(problem) for _ in range(7)]
    assert stub.calls == 3 and mb.plans == 3 and mb.holds == 4 and mb.early_replans == 0
    assert [r.cost for r in out] == [1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 3.0]  # steps 0-2, 3-5, 6
    assert all((r.a, r.theta) == (1.0, 0.3) and r.feasible and not r.fallback for r in out)
    mb.reset()
    assert stub.resets == 1
    mb.plan(problem)
    assert stub.calls == 4  # a reset drops the held input


def test_replans_early_when_held_input_violates_eq8():
    stub = _Counting(a=_SC.a_max, theta=0.0)
    mb = MoveBlocking(stub, 5, _SC.T, _SC.a_max)
    mb.plan(_problem(np.zeros(2), np.array([10.0, 0.0])))
    # next step: the held u = (a_max, 0) would take the speed to 10.5 m/s, above a limit of 10.2
    res = mb.plan(_problem(np.zeros(2), np.array([10.0, 0.0]), v_limit=10.2))
    assert stub.calls == 2 and mb.early_replans == 1 and res.cost == 2.0
    # a limit that still admits it: held
    mb.plan(_problem(np.zeros(2), np.array([10.0, 0.0]), v_limit=10.6))
    assert stub.calls == 2 and mb.holds == 1


def test_replans_early_when_weights_move():
    stub = _Counting()
    mb = MoveBlocking(stub, 10, _SC.T, _SC.a_max)
    p = np.array([10.0, 0.0]), np.array([1.0, 0.0])
    mb.plan(_problem(*p, weights=(0.0, 1.0)))
    mb.plan(_problem(*p, weights=(0.5 * REPLAN_WEIGHT_CHANGE, 1.0 - 0.5 * REPLAN_WEIGHT_CHANGE)))
    assert stub.calls == 1
    mb.plan(_problem(*p, weights=(1.0, 0.0)))  # the indicator (53) switched
    assert stub.calls == 2 and mb.early_replans == 1


def test_braking_results_are_not_held():
    stub = _Counting(feasible=False)
    mb = MoveBlocking(stub, 4, _SC.T, _SC.a_max)
    problem = _problem(np.zeros(2), np.array([1.0, 0.0]))
    for _ in range(3):
        mb.plan(problem)
    assert stub.calls == 3 and mb.holds == 0


def test_invalid_block():
    with pytest.raises(ValueError, match="move_block"):
        MoveBlocking(_Counting(), 0, _SC.T, _SC.a_max)
    with pytest.raises(ValueError, match="move_block"):
        NLPPlanner(_SC, "sqp", 3, move_block=0)


def test_closed_loop_grid_blocking_inputs_piecewise_constant_and_feasible():
    sc = _SC.replace(timeout=6.0).with_planner(move_block=4)
    planner = make_planner("grid", sc)
    r = run_mission(sc, "adaptive", 5, planner=planner)
    inputs = r.record.input[: r.steps]
    strat = Strategy.from_name("adaptive", sc)
    changes = 0
    for k in range(r.steps):
        a, th = inputs[k]
        v = r.record.estimate[k, VEL]
        v_lim = strat.velocity_limit(r.record.estimate[k, POS])
        if r.record.feasible[k]:  # (8) on the belief the input was applied at, held steps included
            assert a <= sc.a_max + 1e-12
            assert np.linalg.norm(v + sc.T * accel_vector(a, th)) <= v_lim + 1e-9
        if k > 0 and not np.array_equal(inputs[k], inputs[k - 1]):
            changes += 1
    assert planner.plans + planner.holds == r.steps
    # every feasible plan starts a block of <= 4 steps, cut short only by an early re-plan (or the end);
    # braking steps (no feasible input) are single-step plans
    brakes = int(np.sum(~r.record.feasible[: r.steps]))
    assert changes <= planner.plans
    assert math.ceil(r.steps / 4) <= planner.plans <= (r.steps - brakes) / 4 + planner.early_replans + 1 + brakes
    assert planner.holds > r.steps / 2  # mostly held


# ---------------------------------------------------------------------------- blocked N-step NLP


def test_nlp_blocks_shape_the_plan():
    planner = NLPPlanner(_SC, "sqp", 5, move_block=2)
    assert planner.n_blocks == 3
    problem = _problem(np.array([20.0, -10.0]), np.array([8.0, 6.0]))
    res = planner.plan(problem)
    assert res.feasible
    U = planner._expand(planner._prev)
    assert U.shape == (2, 5)
    assert np.array_equal(U[:, 0], U[:, 1]) and np.array_equal(U[:, 2], U[:, 3])
    assert np.allclose(U[:, 0], accel_vector(res.a, res.theta), atol=1e-12)
    hold = planner._hold_sequence(np.array([3.0, 0.0]), np.array([18.0, 0.0]), 20.0)
    # u held while (8) allows a whole block (speeds 18.3, 18.6 | 18.9, 19.2 | 19.5 ...), coasting after
    assert np.array_equal(hold[0], [3.0] * 5)
    hold = planner._hold_sequence(np.array([3.0, 0.0]), np.array([19.0, 0.0]), 20.0)
    assert np.array_equal(hold[0], [3.0, 3.0, 0.0, 0.0, 0.0])  # 19.3, 19.6 | the second block would reach 20.2


_BLOCKED = {"sqp-N4-K2": NLPPlanner(_SC, "sqp", 4, move_block=2),
            "ipopt-N5-K3": NLPPlanner(_SC, "ipopt", 5, move_block=3)}
_EQ8_CASES = dict(
    x=st.floats(-100.0, 500.0), y=st.floats(-100.0, 400.0), speed_frac=st.floats(0.0, 1.0),
    heading=st.floats(-np.pi, np.pi), weights=st.sampled_from([(1.0, 0.0), (0.0, 1.0), (0.3, 0.7)]),
    capped=st.booleans(), planner=st.sampled_from(sorted(_BLOCKED)),
)


def _blocked_plan_satisfies_eq8(x, y, speed_frac, heading, weights, capped, planner):
    planner = _BLOCKED[planner]
    planner.reset()
    vel = speed_frac * _SC.v_max * np.array([np.cos(heading), np.sin(heading)])
    pos = np.array([x, y])
    v_limit = criteria.speed_cap(pos, _SC.waypoint, _SC.a_max, _SC.v_max) if capped else _SC.v_max
    problem = _problem(pos, vel, weights, v_limit)
    res = planner.plan(problem)
    # the whole open-loop plan satisfies (8) at every horizon step, as held block by block and applied
    assert_plan_satisfies_eq8(_SC, planner, problem, res)


# the two reported cases of issue 13: an NLP solution projected step by step and then stored by its
# blocks' first steps (20.0002 m/s), and a grid candidate held over a block unchecked (20.247 m/s)
@example(x=195.0, y=0.0, speed_frac=1.0, heading=0.0, weights=(0.0, 1.0), capped=False, planner="sqp-N4-K2")
@example(x=0.0, y=0.0, speed_frac=0.96875, heading=0.0, weights=(1.0, 0.0), capped=False, planner="sqp-N4-K2")
@settings(max_examples=16, deadline=None)
@given(**_EQ8_CASES)
def test_blocked_horizon_output_satisfies_eq8_over_the_horizon(x, y, speed_frac, heading, weights, capped, planner):
    _blocked_plan_satisfies_eq8(x, y, speed_frac, heading, weights, capped, planner)


@pytest.mark.slow
@settings(max_examples=1000, deadline=None)
@given(**_EQ8_CASES)
def test_blocked_horizon_output_satisfies_eq8_broad(x, y, speed_frac, heading, weights, capped, planner):
    _blocked_plan_satisfies_eq8(x, y, speed_frac, heading, weights, capped, planner)


# ---------------------------------------------------------------------------- study settings


def _horizon_study():
    from momp_opt.studies import horizon_length

    return horizon_length


def test_horizon_study_setting_specs():
    hl = _horizon_study()
    s = hl.parse_setting("sqp-N10-K5")
    assert (s.solver, s.horizon, s.move_block, s.weight_width) == ("sqp", 10, 5, None)
    g = hl.parse_setting("grid-sig300")
    assert (g.solver, g.horizon, g.move_block, g.weight_width) == ("grid", 1, 1, 300.0)
    sc = g.scenario(_SC)
    assert sc.planner.weight_mode == "sigmoid" and sc.planner.weight_width == 300.0 and sc.planner.move_block == 1
    assert s.scenario(_SC).planner.move_block == 5 and s.scenario(_SC).planner.weight_mode == "indicator"
    for bad in ("grid-N3", "snopt-N2", "sqp-N0", "sqp-K0", "ipopt-N2-sig"):
        with pytest.raises(ValueError, match="--settings"):
            hl.parse_setting(bad)
