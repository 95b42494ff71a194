"""The planned-arrival planner (momp_opt/solvers/planned_arrival.py): search, tracking, (8)/(41), settings."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
from conftest import load_benchmark

from momp_opt import criteria
from momp_opt.config import ConfigError, PlannedArrivalSettings, load_scenario_with
from momp_opt.mission import next_anchor_state, run_mission
from momp_opt.mission.tours import belief_scenario, greedy_tours
from momp_opt.models import POS, SOP_DIM, UAV_DIM, VEL, SystemModel, sop_slice
from momp_opt.solvers.base import PlanningProblem, make_planner
from momp_opt.solvers.planned_arrival import PlannedArrivalPlanner, exact_rollout, search_arrival
from momp_opt.strategies import Strategy

# Table III's scenario, cut to 30 s: six 5 s blocks to the timeout, a search every 10 s
SETS = ["scenario.timeout=30", "planner.planned_arrival.starts=1", "planner.planned_arrival.iterations=10",
        "planner.planned_arrival.replan=10"]
SC = load_scenario_with("configs/paper_experiment.toml", SETS)
MODEL = SystemModel.from_scenario(SC)


def _first_problem(seed: int = 0) -> PlanningProblem:
    got = []
    sc = SC.replace(timeout=0.1)
    run_mission(sc, "adaptive", seed, record=False, on_step=lambda ev: got.append(ev.problem), model=MODEL)
    return got[0]


@pytest.fixture(scope="module")
def flown() -> tuple:
    """One adaptive mission flown by the planner, every step's problem and answer kept."""
    steps = []
    planner = PlannedArrivalPlanner(SC, model=MODEL)
    res = run_mission(SC, "adaptive", 3, planner=planner, on_step=steps.append, model=MODEL)
    return res, steps, planner


def test_the_search_keeps_the_smallest_certified_radius_within_the_constraints():
    """The chosen plan satisfies (8)/(41); its d* is the smallest, recomputed from (42) independently."""
    problem = _first_problem()
    planner = PlannedArrivalPlanner(SC, model=MODEL)
    lh = planner.long_horizon(planner.blocks_left(0))
    found = search_arrival(lh, problem, starts=1, iterations=10)
    assert found.feasible and found.nlp_solves == 1
    b = found.best
    assert found.violation[b] <= 0.0
    r, Sig = exact_rollout(lh, problem, found.inputs[b][None])
    again = float(criteria.certified_radius(np.ones((1, 1)), r[:, -1][:, None], Sig[:, -1][:, None],
                                            SC.waypoint, SC.alpha)[0])
    assert found.d_star[b] == pytest.approx(again, rel=1e-12)
    ok = found.violation <= 0.0
    assert found.d_star[b] == np.min(found.d_star[ok])
    assert np.all(np.isinf(found.d_star[~ok]))


def test_on_the_plan_the_tracker_applies_the_planned_input():
    """With the estimate on the stored plan, the tracking law's error terms vanish: u = u_ff."""
    problem = _first_problem()
    planner = PlannedArrivalPlanner(SC, model=MODEL)
    planner.plan(problem)  # k = 0: the first search
    assert planner.stats.replans == 1
    for i in (5, 40, 120):
        mean = problem.mean.copy()
        mean[POS], mean[VEL] = planner._r_ref[i], planner._v_ref[i]
        vlim = Strategy.from_name("adaptive", SC).velocity_limit(mean[POS])
        on_plan = PlanningProblem(mean, problem.cov, problem.anchor_state, 1.0, 0.0, vlim, k=i)
        got = planner.track(on_plan, i)
        u = got.a * np.array([math.cos(got.theta), math.sin(got.theta)])
        np.testing.assert_allclose(u, planner._u_ref[i], rtol=1e-9, atol=1e-12)


def test_8_and_41_hold_at_every_step_of_a_mission(flown):
    res, steps, planner = flown
    assert len(steps) == res.steps and res.status == "timeout"
    sc = SC
    for ev in steps:
        p, u = ev.problem, ev.plan
        assert p.v_limit == pytest.approx(min(sc.v_max, math.sqrt(sc.a_max * np.hypot(*(p.mean[POS] - sc.waypoint)))))
        assert 0.0 <= u.a <= sc.a_max
        v_next = p.mean[VEL] + sc.T * u.a * np.array([math.cos(u.theta), math.sin(u.theta)])
        if u.feasible:
            assert np.hypot(*v_next) <= p.v_limit * (1 + 1e-12)
        else:  # the braking input of the loop's own rule
            a, th = criteria.braking_input(p.mean[VEL], sc.T, sc.a_max)
            assert (u.a, u.theta) == pytest.approx((a, th))
    # a search at the first step whose speed allows one, then every 10 s while two blocks remain
    first = next(ev.t for ev in steps if np.hypot(*ev.problem.mean[VEL]) <= ev.problem.v_limit)
    due = [t for t in first + 10.0 * np.arange(4) if math.floor((sc.timeout - t) / 5.0 + 1e-9) >= 2]
    assert planner.stats.replans == len(due) >= 2 and len(planner.stats.plan_seconds) == len(due)
    assert res.planner_report["replans"] == len(due)
    reach = planner.reachability
    assert reach.predicted_radius == pytest.approx(math.sqrt(criteria.eta_alpha(sc.alpha) * reach.predicted_lambda_min))
    assert res.planner_report["reach_radius"] == reach.predicted_radius


def test_a_seed_fixes_the_mission(flown):
    res, _, _ = flown
    again = run_mission(SC, "adaptive", 3, planner=make_planner("planned-arrival", SC, model=MODEL), model=MODEL)
    np.testing.assert_array_equal(again.final_true_position, res.final_true_position)
    np.testing.assert_array_equal(again.record.input, res.record.input)


def test_above_the_speed_limit_it_brakes_and_searches_later():
    problem = _first_problem()
    mean = problem.mean.copy()
    mean[VEL] = [20.0, 0.0]  # above v_max = 12 m/s: no input satisfies (8)
    fast = PlanningProblem(mean, problem.cov, problem.anchor_state, 1.0, 0.0, problem.v_limit, k=0)
    planner = PlannedArrivalPlanner(SC, model=MODEL)
    got = planner.plan(fast)
    assert not got.feasible and planner.stats.replans == 0
    assert (got.a, got.theta) == pytest.approx(criteria.braking_input(mean[VEL], SC.T, SC.a_max))


def test_bad_settings_are_refused_naming_the_field():
    with pytest.raises(ConfigError, match=r"planner\.planned_arrival\.block"):
        load_scenario_with("configs/paper_experiment.toml", ["planner.planned_arrival.block=-5"])
    with pytest.raises(ConfigError, match=r"planner\.planned_arrival\.starts"):
        load_scenario_with("configs/paper_experiment.toml", ["planner.planned_arrival.starts=100000"])
    with pytest.raises(ConfigError, match=r"planner\.planned_arrival\.nope"):
        load_scenario_with("configs/paper_experiment.toml", ["planner.planned_arrival.nope=1"])
    with pytest.raises(ValueError, match=r"planner\.planned_arrival\.replan"):
        PlannedArrivalPlanner(SC.with_planner(planned_arrival=PlannedArrivalSettings(replan=0.05)))
    with pytest.raises(ValueError, match="--horizon"):
        make_planner("planned-arrival", SC, horizon=3)


def test_the_command_line_refuses_a_bad_setting_in_one_line(tmp_path):
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "momp_opt.cli", "mc", "configs/paper_experiment.toml", "--solver",
                        "planned-arrival", "--set", "planner.planned_arrival.omega=0", "--runs", "1", "--out",
                        str(out)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and not out.exists()
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "planner.planned_arrival.omega" in lines[0], p.stderr


def test_the_tours_start_from_the_belief_not_the_truth():
    """belief_scenario: the truth is the belief's mean, the prior its blocks, the anchor that of step k."""
    problem = _first_problem()
    sim = belief_scenario(SC, problem, 25.0)
    x, P = problem.mean, problem.cov
    np.testing.assert_array_equal(sim.uav_state, x[:6])
    np.testing.assert_array_equal(sim.uav_prior_covariance, P[:6, :6])
    for j, sop in enumerate(sim.sops):
        np.testing.assert_array_equal(sop.state, x[6 + 4 * j:10 + 4 * j])
        np.testing.assert_array_equal(sop.prior_covariance, P[6 + 4 * j:10 + 4 * j, 6 + 4 * j:10 + 4 * j])
    np.testing.assert_allclose(next_anchor_state(sim.anchor.state, SC.T), problem.anchor_state, rtol=0, atol=1e-12)
    assert sim.timeout == 25.0 and sim.estimator.kind == "ekf"
    # each tour is the simulated mission's inputs, whatever the scenario's own truth
    moved = SC.replace(uav_state=SC.uav_state + np.array([300.0, -200.0, 1.0, 0.0, 5.0, 0.0]),
                       sops=tuple(dataclasses.replace(s, state=s.state + 100.0) for s in SC.sops))
    tours = greedy_tours(SC, problem, 25.0, 2, MODEL)
    assert all(np.array_equal(a, b) for a, b in zip(tours, greedy_tours(moved, problem, 25.0, 2, MODEL), strict=True))
    for seed, path in enumerate(tours):
        rec = run_mission(sim, "adaptive", seed, model=MODEL).record
        assert path.shape == (rec.input.shape[0] - 1, 2) and path.shape[0] == round(25.0 / SC.T)
        a, th = rec.input[:-1, 0], rec.input[:-1, 1]
        np.testing.assert_array_equal(path, np.stack([a * np.cos(th), a * np.sin(th)], axis=1))
        assert np.all(a <= SC.a_max)


def test_tours_add_starts_to_the_first_search_only():
    """With tours the first search's candidates are a superset of those without: its best d* is no larger."""
    problem = _first_problem()
    plain = PlannedArrivalPlanner(SC, model=MODEL)
    sc = SC.with_planner(planned_arrival={"tours": 2})
    toured = make_planner("planned-arrival", sc, model=MODEL)
    seen = []
    original = toured.tours
    toured.tours = lambda *args: seen.append(args) or original(*args)
    a, b = plain.search(problem, 0), toured.search(problem, 0)
    assert len(seen) == 1 and seen[0][1:] == (6 * 5.0, 2)
    assert b.origin.count("tour") == 2 and "tour" not in a.origin
    assert b.nlp_solves == a.nlp_solves + 2
    assert all(any(np.array_equal(u, v) for v in b.inputs) for u in a.inputs)
    assert b.d_star[b.best] <= a.d_star[a.best]
    toured.search(problem, 100)  # a later search: the stored plan, no tours
    assert len(seen) == 1


def test_tours_are_refused_without_a_source_or_out_of_range():
    for bad in ("-1", "65", "1.5", "true"):
        with pytest.raises(ConfigError, match=r"planner\.planned_arrival\.tours"):
            load_scenario_with("configs/paper_experiment.toml", [f"planner.planned_arrival.tours={bad}"])
    with pytest.raises(ValueError, match=r"planner\.planned_arrival\.tours"):
        PlannedArrivalPlanner(SC.with_planner(planned_arrival={"tours": 1}), model=MODEL)


def test_plan_vs_flown_keeps_the_true_relative_geometry():
    """benchmarks/plan_vs_flown.py (arrival.md § (m)): the SOPs move to the truth shifted by the UAV's
    error, so every UAV-to-SOP vector is the truth's; the rest of the mean is kept; at the truth, nothing moves."""
    m = load_benchmark("plan_vs_flown")
    rng = np.random.default_rng(5)
    n = UAV_DIM + SOP_DIM * SC.n_sops
    mean, truth = rng.normal(0.0, 300.0, n), rng.normal(0.0, 300.0, n)
    out = m.true_geometry(mean, truth, SC.n_sops)
    moved = np.zeros(n, dtype=bool)
    for j in range(SC.n_sops):
        s = sop_slice(j).start
        np.testing.assert_allclose(out[s:s + 2] - out[POS], truth[s:s + 2] - truth[POS], rtol=0, atol=1e-9)
        moved[s:s + 2] = True
    np.testing.assert_array_equal(out[~moved], mean[~moved])
    np.testing.assert_array_equal(m.true_geometry(truth, truth, SC.n_sops), truth)


def test_plan_vs_flown_rolls_the_last_plan_to_the_planners_own_prediction():
    """Its ``plan`` column is what the search predicted (the record's reach_radius), one row per search."""
    m = load_benchmark("plan_vs_flown")
    searches, res = m.trace(SC, 3)
    rows = m.radii(SC, searches, res)
    assert len(rows) == res.planner_report["replans"] >= 2
    assert rows[-1]["plan"] == pytest.approx(res.planner_report["reach_radius"], rel=1e-9)
    assert all(r["plan"] > 0 and r["flown_true"] > 0 for r in rows)
