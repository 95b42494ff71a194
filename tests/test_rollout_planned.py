"""The planned arrival path as a terminal policy of the rollout planner (``planner.rollout.arrival_planned``).

Item 1 of issue 35: the arrival NLP's path (:mod:`momp_opt.solvers.planned_arrival`) scored beside the
tours on the same sampled truths by the true final distance, and tracked by the mission while chosen.
Short timeouts, one-second blocks and coarse grids keep every test fast.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import PAPER_SIM

from momp_opt import criteria
from momp_opt.config import ConfigError, load_scenario_with
from momp_opt.mission import run_mission
from momp_opt.mission.rollout import RolloutPlanner
from momp_opt.models import POS, VEL, accel_vector
from momp_opt.solvers.base import make_planner
from momp_opt.solvers.planned_arrival import PlannedArrivalPlanner, track_stacked

FAST = ["planner.n_accel=5", "planner.n_heading=16", "planner.rollout.scenarios=3", "planner.rollout.horizon=6",
        "planner.rollout.coarse_grid=[3, 8]", "planner.rollout.epoch_steps=10", "mission.d=1.0",
        'planner.rollout.candidates=["direct"]', "planner.planned_arrival.block=1.0",
        "planner.planned_arrival.replan=2.0", "planner.planned_arrival.starts=1",
        "planner.planned_arrival.iterations=20"]
PLANNED = "planner.rollout.arrival_planned=true"


def scenario(*sets: str, timeout: float = 6.0):
    return load_scenario_with(PAPER_SIM, [*FAST, f"scenario.timeout={timeout}", *sets])


def _events(sc, seed: int = 3, planner=None):
    events = []
    run_mission(sc, "adaptive", seed, planner=planner, on_step=events.append)
    return events


# -- the tracking law, stacked ----------------------------------------------------------------------

def test_the_stacked_tracking_law_is_the_closed_form_within_8_and_41():
    """Row by row: the law u_ff + omega^2 (r_ref - r') + 2 omega (v_ref - v') where no bound is active; else
    |u| <= a_max and ||v + T u|| <= v_limit, or the braking input of criteria.braking_input where that fails."""
    rng = np.random.default_rng(11)
    B, T, a_max, omega = 4000, 0.1, 3.0, 0.15
    r = rng.normal(0.0, 300.0, (B, 2))
    v = rng.normal(0.0, 8.0, (B, 2))
    v_limit = rng.uniform(0.5, 20.0, B)
    r_ref = rng.normal(0.0, 300.0, (B, 2))
    v_ref = rng.normal(0.0, 8.0, (B, 2))
    u_ff = rng.normal(0.0, 1.0, (B, 2))
    u, feasible = track_stacked(r, v, v_limit, r_ref, v_ref, u_ff, T, a_max, omega)
    kinds = set()
    for i in range(B):
        r1 = r[i] + T * v[i] + 0.5 * T ** 2 * u_ff[i]
        v1 = v[i] + T * u_ff[i]
        law = u_ff[i] + omega ** 2 * (r_ref[i] - r1) + 2.0 * omega * (v_ref[i] - v1)
        speed = np.linalg.norm(v[i] + T * u[i])
        assert np.linalg.norm(u[i]) <= a_max * (1 + 1e-12)
        if np.linalg.norm(law) <= a_max and np.linalg.norm(v[i] + T * law) <= v_limit[i] * (1 - 1e-12):
            assert np.allclose(u[i], law, rtol=0, atol=1e-12)
            kinds.add("law")
        elif speed <= v_limit[i]:
            assert feasible[i]
            kinds.add("bounded")
        else:  # no input within a_max reaches v_limit: the braking input
            a, th = criteria.braking_input(v[i], T, a_max)
            assert np.allclose(u[i], a * np.array([math.cos(th), math.sin(th)]), rtol=0, atol=1e-9)
            assert not feasible[i]
            kinds.add("brake")
    assert kinds == {"law", "bounded", "brake"}, kinds


def test_the_scalar_planner_tracks_with_the_stacked_law():
    """PlannedArrivalPlanner.track at step k is row 0 of the stacked law on that step's reference."""
    sc = scenario()
    pl = PlannedArrivalPlanner(sc)
    e = _events(sc)[4]
    assert pl.search(e.problem, e.k) is not None and pl.has_plan
    got = pl.track(e.problem, e.k + 3)
    r_ref, v_ref, u_ff = pl.reference(e.k + 3, 1)
    u, _ = track_stacked(e.problem.mean[None, POS], e.problem.mean[None, VEL], np.array([e.problem.v_limit]),
                         r_ref, v_ref, u_ff, sc.T, sc.a_max, sc.planner.planned_arrival.omega)
    assert np.allclose(accel_vector(got.a, got.theta), u[0], rtol=0, atol=1e-12)


def test_the_reference_at_a_stride_samples_the_stored_plan():
    """Position and velocity at each stride's end, the plan's mean acceleration over it; the waypoint at rest
    past the plan's end (recomputed here step by step)."""
    sc = scenario()
    pl = PlannedArrivalPlanner(sc)
    e = _events(sc)[2]
    pl.search(e.problem, e.k)
    r_all, v_all, u_all = pl._r_ref, pl._v_ref, pl._u_ref
    k, n, stride = e.k + 4, 12, 5  # runs 60 steps past a plan of (timeout - t) / T steps
    r_ref, v_ref, u_ff = pl.reference(k, n, stride)
    assert r_ref.shape == v_ref.shape == u_ff.shape == (n, 2)
    past = 0
    for j in range(n):
        end = k - e.k + stride * (j + 1)
        if end < r_all.shape[0]:
            assert np.array_equal(r_ref[j], r_all[end]) and np.array_equal(v_ref[j], v_all[end])
        else:
            assert np.array_equal(r_ref[j], sc.waypoint) and not v_ref[j].any()
            past += 1
        us = [u_all[i] if i < u_all.shape[0] else np.zeros(2) for i in range(end - stride, end)]
        assert np.allclose(u_ff[j], np.mean(us, axis=0), rtol=0, atol=1e-15)
    assert 0 < past < n
    with pytest.raises(ValueError, match="no stored plan"):
        PlannedArrivalPlanner(sc).reference(0, 1)


# -- the terminal policy --------------------------------------------------------------------------

def _decision(sc, step: int = 10, seed: int = 4):
    e = _events(sc, seed)[step]
    planner = RolloutPlanner(sc)
    return planner, planner.decide(e.problem, e.k), e


def test_the_planned_row_is_added_and_leaves_the_other_policies_alone():
    """Common random numbers: the tours' costs are those of the same decision without the planned path, bit
    for bit; the planned row is last and never approaches."""
    _, with_plan, _ = _decision(scenario(PLANNED))
    _, without, _ = _decision(scenario())
    assert with_plan.arrival_costs is not None and without.arrival_costs is not None  # d = 1 m: entered
    A = without.arrival_costs.shape[0]
    assert with_plan.arrival_costs.shape[0] == A + 1
    assert np.array_equal(with_plan.arrival_costs[:A], without.arrival_costs)
    assert np.array_equal(with_plan.arrival_steps[:A], without.arrival_steps)
    n_end = with_plan.arrival_steps[A - 1]  # the last tour never approaches
    assert with_plan.arrival_steps[A] == n_end and np.isnan(with_plan.arrival_targets[A]).all()


def test_the_planned_rows_cost_is_its_tracked_rollouts_true_final_distance():
    """Recomputed one scenario at a time: the tracked row flown alone on that scenario's truth and noise."""
    sc = scenario(PLANNED, "planner.rollout.arrival_time_weight=0", timeout=4.0)
    planner, d, e = _decision(sc)
    K = sc.planner.rollout.scenarios
    rng = planner.generator(e.problem, e.k)
    truths = planner.draw_truths(e.problem, rng, K)
    n_roll = int(math.ceil((sc.timeout - e.k * sc.T) / planner.sc_r.T - 1e-9))
    m = sc.n_sops
    xi = rng.standard_normal((K, n_roll, 6 + 2 * (m + 1)))
    eps = rng.standard_normal((K, n_roll, m + 1))
    anchor0 = np.asarray(e.problem.anchor_state, dtype=float).copy()
    anchor0[2] -= sc.T * anchor0[3]
    reference = planner.planned.reference(e.k, n_roll, sc.planner.rollout.stride)
    strat = planner._strategy(e.problem)
    for s_ in range(K):
        one = planner._fly(strat, e.problem.mean, e.problem.cov, anchor0, truths[s_:s_ + 1], xi[s_:s_ + 1],
                           eps[s_:s_ + 1], 1.0, np.full(1, np.nan), np.full(1, np.nan), 0,
                           approach_at=np.array([n_roll]), track=(np.ones(1, dtype=bool), *reference))
        want = math.sqrt(float(np.sum((one.final[0] - sc.waypoint) ** 2)))
        assert d.arrival_costs[-1, s_] == pytest.approx(want, rel=1e-12)
    # and the tracked rows flew something else than every tour
    assert not any(np.array_equal(d.arrival_costs[-1], row) for row in d.arrival_costs[:-1])


def test_the_planned_path_is_chosen_when_better_in_every_scenario_and_then_tracked(monkeypatch):
    sc = scenario(PLANNED, timeout=4.0)
    K = sc.planner.rollout.scenarios

    def fake(self, strat, mean, cov, anchor0, truths, xi, eps, remaining, targets, incumbent=None, reference=None):
        assert reference is not None
        c = np.full((sc.planner.rollout.arrival_tours + 2, K), 50.0) + np.arange(K)
        c[-1] -= 20.0
        return c, np.arange(c.shape[0]), np.zeros(c.shape, dtype=bool)

    monkeypatch.setattr(RolloutPlanner, "terminal_arrival", fake)
    planner, d, e = _decision(sc)
    assert d.planned and d.index == 0 and not d.tour and d.detour is None and d.approach_step is None
    planner._next = 0
    got = planner.plan(e.problem)
    assert planner.stats.chosen[-1] == "planned"
    want = planner.planned.track(e.problem, e.k)
    assert (got.a, got.theta) == (want.a, want.theta)


def test_the_mission_tracks_the_chosen_plan_under_8_and_41():
    """Where a decision chose the planned path, every step to the next decision is the planner's tracking law
    on the plan stored then; (8) and (41) hold at every step (or the loop brakes where nothing can)."""
    sc = scenario(PLANNED, "planner.rollout.safeguard_z=0")
    planner = make_planner("rollout", sc)
    epoch = sc.planner.rollout.epoch_steps
    checked = []

    def check(e):
        p = e.problem
        assert p.v_limit == criteria.speed_cap(p.mean[POS], sc.waypoint, sc.a_max, sc.v_max)  # adaptive: (41)
        assert criteria.satisfies_constraints(np.array(e.plan.a), accel_vector(e.plan.a, e.plan.theta),
                                              p.mean[2:4], sc.T, sc.a_max, p.v_limit) or not e.plan.feasible
        if planner.stats.chosen[e.k // epoch] == "planned":
            want = planner.planned.track(p, e.k)
            assert (e.plan.a, e.plan.theta) == (want.a, want.theta)
            checked.append(e.k)

    result = run_mission(sc, "adaptive", 3, planner=planner, on_step=check)
    chosen = planner.stats.chosen
    assert len(checked) == epoch * chosen.count("planned") >= epoch, chosen  # z = 0: this mission tracks
    assert len(planner.stats.search_seconds) == planner.planned.stats.replans >= 2  # every replan = 2 s
    report = planner.rollout_report(sc.timeout)
    assert report["rollout_planned_share"] == chosen.count("planned") / len(chosen)
    assert report["rollout_deviation_share"] == 0.0
    # the record's reach_* columns: the last search's prediction at the timeout
    reach = planner.planned.reachability
    assert result.planner_report["reach_radius"] == reach.predicted_radius
    assert reach.predicted_radius == pytest.approx(math.sqrt(criteria.eta_alpha(sc.alpha) * reach.predicted_lambda_min))
    assert RolloutPlanner(scenario()).reachability is None


def test_a_seed_fixes_a_mission_with_the_planned_path():
    sc = scenario(PLANNED, "planner.rollout.safeguard_z=0", timeout=4.0)
    a = run_mission(sc, "adaptive", 5, planner=make_planner("rollout", sc), record=True)
    b = run_mission(sc, "adaptive", 5, planner=make_planner("rollout", sc), record=True)
    assert np.array_equal(a.record.truth, b.record.truth)
    assert np.array_equal(a.record.input, b.record.input, equal_nan=True)
    assert a.planner_report == {**b.planner_report, "replan_median_ms": a.planner_report["replan_median_ms"]}


def test_off_by_default_and_a_non_boolean_is_refused_naming_the_field():
    assert RolloutPlanner(scenario()).planned is None
    with pytest.raises(ConfigError, match=r"planner\.rollout\.arrival_planned"):
        scenario("planner.rollout.arrival_planned=1")
