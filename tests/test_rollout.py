"""The rollout planner (issue 25): safeguarded rollout of the greedy grid on sampled truths.

Short timeouts, coarse grids and few scenarios keep every test fast.
"""

from __future__ import annotations

import csv
import dataclasses
import math

import numpy as np
import pytest
from conftest import PAPER_SIM, load_benchmark

from momp_opt import criteria
from momp_opt.cli import main
from momp_opt.config import ConfigError, load_scenario_with
from momp_opt.mission import run_mission
from momp_opt.mission.rollout import RolloutPlanner
from momp_opt.models import POS, accel_vector
from momp_opt.solvers.base import PlanningProblem, make_planner
from momp_opt.strategies import Strategy

FAST = ["planner.n_accel=5", "planner.n_heading=16", "planner.rollout.scenarios=3", "planner.rollout.horizon=6",
        "planner.rollout.coarse_grid=[3, 8]", "planner.rollout.epoch_steps=10"]


DIRECT = 'planner.rollout.arrival_mode="direct"'  # the arrival of issue 25: the estimated waypoint at once


def scenario(*sets: str, timeout: float = 6.0):
    return load_scenario_with(PAPER_SIM, [*FAST, f"scenario.timeout={timeout}", *sets])


def _same_mission(a, b) -> None:
    """Every field of two MissionResults but the wall time, the solver name and the planner's report."""
    for f in dataclasses.fields(a):
        if f.name in ("wall_time", "solver", "planner_report", "record"):
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert np.array_equal(x, y, equal_nan=True), f.name
        else:
            assert x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y)), f.name
    for name in ("truth", "estimate", "input", "position_cov"):
        assert np.array_equal(getattr(a.record, name), getattr(b.record, name), equal_nan=True), name


@pytest.mark.parametrize("strategy", ["adaptive", "momp"])
def test_with_only_the_greedy_candidate_it_flies_the_grid_mission_bit_for_bit(strategy):
    """(arrival off: in 6 s no rollout certifies, so arrival would take over, as it should.)"""
    sc = scenario("planner.rollout.candidates=[]", "planner.rollout.arrival=false")
    planner = make_planner("rollout", sc)
    got = run_mission(sc, strategy, 3, planner=planner, record=True)
    ref = run_mission(sc, strategy, 3, record=True)
    _same_mission(got, ref)
    assert planner.stats.chosen and set(planner.stats.chosen) == {"greedy"}
    assert got.planner_report["rollout_deviation_share"] == 0.0


def test_with_the_safeguard_at_infinity_it_never_deviates():
    sc = scenario('planner.rollout.candidates=["direct", "inform"]', "planner.rollout.safeguard_z=inf",
                  "planner.rollout.arrival=false")
    planner = make_planner("rollout", sc)
    got = run_mission(sc, "adaptive", 4, planner=planner, record=True)
    _same_mission(got, run_mission(sc, "adaptive", 4, record=True))
    assert len(planner.stats.chosen) == 6 and set(planner.stats.chosen) == {"greedy"}
    # the rollouts did run: three candidates' costs on the same three scenarios
    assert planner.last_decision.costs.shape == (3, 3)


def test_constraint_8_and_the_speed_cap_41_hold_at_every_step():
    sc = scenario('planner.rollout.candidates=["direct", "inform", "mix"]', "planner.rollout.mix_weights=[30.0]",
                  "planner.rollout.safeguard_z=0.0", timeout=8.0)
    planner = make_planner("rollout", sc)
    seen = []

    def check(e):
        p = e.problem
        assert p.v_limit == criteria.speed_cap(p.mean[POS], sc.waypoint, sc.a_max, sc.v_max)  # adaptive: (41)
        ok = criteria.satisfies_constraints(np.array(e.plan.a), accel_vector(e.plan.a, e.plan.theta),
                                            p.mean[2:4], sc.T, sc.a_max, p.v_limit)
        # (8) holds, or no input can satisfy it (the cap shrank faster than a_max T brakes) and the
        # planner brakes, as the grid does
        assert bool(ok) or not (e.plan.feasible or planner.grid.feasible(p).any()), e.k
        seen.append(e.k)

    run_mission(sc, "adaptive", 5, planner=planner, on_step=check)
    assert len(seen) == 80
    assert set(planner.stats.chosen) - {"greedy"}, "z = 0 should have left the greedy at least once"


def test_the_scenarios_are_the_same_for_every_candidate():
    """Common random numbers: for naive, "direct" is the greedy's own policy (w = (1, 0)), so its rollout
    costs equal the greedy's scenario by scenario, although they differ between scenarios."""
    sc = scenario('planner.rollout.candidates=["direct", "inform"]', "planner.rollout.scenarios=6",
                  "planner.naive_declare_radius=60.0", timeout=60.0)
    planner = RolloutPlanner(sc)
    events = []
    run_mission(sc, "naive", 6, on_step=lambda e: events.append(e) if e.k == 30 else None)
    decision = planner.decide(events[0].problem, 30)
    costs = decision.costs
    assert np.array_equal(costs[0], costs[1])
    assert np.unique(costs[0]).size > 1 and not np.array_equal(costs[0], costs[2])
    assert (decision.truths == decision.truths[0]).all()
    # and a decision is a function of the mission: the same again
    again = RolloutPlanner(sc).decide(events[0].problem, 30)
    assert np.array_equal(again.costs, costs)


class Tourist(Strategy):
    """A base policy that never heads for the waypoint: J2 only, always (certificate (42) to stop)."""

    def weights(self, indicator_value):
        return 0.0, 1.0


def test_a_candidate_that_certifies_sooner_in_every_scenario_is_chosen():
    """Near the waypoint with (48) met but (42) not yet: the tourist base policy flies off at speed and
    never certifies; "direct" (held for the whole rollout) stays and certifies, in every scenario."""
    # stride 5: at the default 10 one of the four "direct" rollouts declares with its truth farther than d
    # (a wrong declaration, which the penalty rightly counts), which this test of the choice does not want
    sc = scenario('planner.rollout.candidates=["direct"]', "planner.rollout.scenarios=4",
                  "planner.rollout.epoch_steps=100", "planner.rollout.horizon=10", "planner.rollout.stride=5",
                  timeout=200.0)
    events = []
    run_mission(sc, "adaptive", 10007, on_step=events.append)
    # heading in: (48) holds, (42) not yet, some 80 m out
    e = next(e for e in events if e.indicator <= 0.0
             and np.linalg.norm(e.problem.mean[POS] - sc.waypoint) < 90.0)
    assert e.stop.bound > 0.5
    tourist = Tourist("adaptive", sc, True)
    problem = dataclasses.replace(e.problem, strategy=tourist, w1=0.0, w2=1.0)
    planner = RolloutPlanner(sc)
    decision = planner.decide(problem, e.k)
    assert (decision.costs[1] < decision.costs[0]).all(), decision.costs
    assert decision.declared[1].all() and decision.index == 1
    assert planner.plan(problem).a is not None and planner.stats.chosen == ["direct"]


def test_the_safeguard_needs_z_standard_errors():
    planner = RolloutPlanner(scenario('planner.rollout.candidates=["direct"]'))
    better = np.array([[10.0, 12.0, 11.0, 13.0], [9.0, 11.5, 10.0, 12.5]])  # paired: always better
    assert planner._safeguard(better) == 1
    noisy = np.array([[10.0, 12.0, 11.0, 13.0], [0.0, 30.0, 0.0, 14.0]])  # better on average, by < 1 SE
    assert planner._safeguard(noisy) == 0


def test_arrival_when_no_candidate_certifies_before_the_timeout():
    """d = 1 m is out of reach in 3 s: every decision switches to (direct) arrival (J1 under (41))."""
    sc = scenario("mission.d=1.0", 'planner.rollout.candidates=["direct"]', DIRECT, timeout=3.0)
    planner = make_planner("rollout", sc)
    res = run_mission(sc, "adaptive", 2, planner=planner)
    assert res.status == "timeout" and set(planner.stats.chosen) == {"arrival"}
    assert res.planner_report["rollout_arrival_share"] == 1.0
    assert math.isfinite(res.certified_radius)


def test_a_problem_without_mission_context_still_plans():
    sc = scenario('planner.rollout.candidates=["direct"]')
    from momp_opt.mission.truth import MissionNoise, initial_belief

    bel = initial_belief(sc, MissionNoise.from_seed(0, sc))
    problem = PlanningProblem(bel.mean, bel.cov, np.asarray(sc.anchor.state, dtype=float), 0.0, 1.0, sc.v_max,
                              speed_capped=True)
    planner = make_planner("rollout", sc)
    out = planner.plan(problem)
    assert out.feasible and len(planner.stats.chosen) == 1


def test_jobs_1_and_2_give_identical_runs(tmp_path):
    sets = [*FAST, "scenario.timeout=3", 'planner.rollout.candidates=["direct"]', "planner.rollout.safeguard_z=0"]
    rows = {}
    for jobs in (1, 2):
        out = tmp_path / f"j{jobs}"
        argv = ["mc", str(PAPER_SIM), "--runs", "3", "--seed", "1", "--solver", "rollout", "--strategies",
                "adaptive", "--jobs", str(jobs), "--no-progress", "--out", str(out)]
        for s in sets:
            argv += ["--set", s]
        assert main(argv) == 0
        with open(out / "runs.csv", newline="") as f:
            rows[jobs] = list(csv.DictReader(f))
    assert len(rows[1]) == 3
    for a, b in zip(rows[1], rows[2], strict=True):
        differ = [c for c in a if c not in ("wall_time", "finished_at", "replan_median_ms") and a[c] != b[c]]
        assert not differ, differ
        assert a["solver"] == "rollout" and float(a["replans"]) == 3 and a["rollout_deviation_share"] != ""


@pytest.mark.parametrize(("assignment", "field"), [
    ("planner.rollout.scenarios=1", "planner.rollout.scenarios"),
    ("planner.rollout.candidates=[\"toward\"]", "planner.rollout.candidates"),
    ("planner.rollout.mix_weights=[0.0]", "planner.rollout.mix_weights[0]"),
    ("planner.rollout.mix_weights=[]", "planner.rollout.mix_weights"),
    ("planner.rollout.safeguard_z=-1", "planner.rollout.safeguard_z"),
    ("planner.rollout.horizon=0", "planner.rollout.horizon"),
    ("planner.rollout.stride=0", "planner.rollout.stride"),
    ("planner.rollout.epoch_steps=1.5", "planner.rollout.epoch_steps"),
    ("planner.rollout.coarse_grid=[6]", "planner.rollout.coarse_grid"),
    ("planner.rollout.wrong_penalty=-5", "planner.rollout.wrong_penalty"),
    ("planner.rollout.arrival=1", "planner.rollout.arrival"),
    ("planner.rollout.nope=1", "planner.rollout.nope"),
    ("planner.rollout.terminal_cost=[0, 1, 20]", "planner.rollout.terminal_cost"),
    ("planner.rollout.terminal_cost=[0, 1, 20, 1e7]", "planner.rollout.terminal_cost[3]"),
    ("planner.rollout.terminal_cost=[0, \"a\", 20, 0]", "planner.rollout.terminal_cost[1]"),
    ("planner.rollout.terminal_info=20", "planner.rollout.terminal_info"),
    ('planner.rollout.draws="process"', "planner.rollout.draws"),
])
def test_bad_rollout_settings_are_refused_naming_the_field(assignment, field):
    with pytest.raises(ConfigError) as info:
        load_scenario_with(PAPER_SIM, [assignment])
    message = str(info.value)
    assert field in message and "\n" not in message


def test_the_cli_refuses_a_bad_rollout_value_in_one_line(tmp_path, capsys):
    argv = ["mc", str(PAPER_SIM), "--runs", "1", "--solver", "rollout", "--set", "planner.rollout.scenarios=0",
            "--no-progress", "--out", str(tmp_path / "x")]
    assert main(argv) != 0
    err = capsys.readouterr().err.strip()
    assert "planner.rollout.scenarios" in err and len(err.splitlines()) == 1


def test_terminal_features_against_an_independent_computation():
    """distance / v_max, and info = max(0, eta kappa lambda_max - d^2) / d^2 with eta the chi-square(2) quantile."""
    from scipy import stats

    from momp_opt.mission.rollout import terminal_cost, terminal_features

    sc = scenario("planner.rollout.terminal_cost=[3, 2, 5, 7]")
    rng = np.random.default_rng(4)
    n = sc.state_dim
    M = rng.normal(size=(5, n)) * 100.0
    A = rng.normal(size=(5, n, n))
    P = A @ A.transpose(0, 2, 1) * np.array([1.0, 10.0, 100.0, 1000.0, 1e-3])[:, None, None]
    F = terminal_features(M, P, sc)
    eta = stats.chi2.ppf(1.0 - sc.alpha, 2)
    for b in range(5):
        lam = np.linalg.eigvalsh(P[b][POS, POS]).max()
        info = max(0.0, eta * sc.planner.stop_inflation * lam - sc.d**2) / sc.d**2
        dist = math.hypot(*(M[b, POS] - sc.waypoint)) / sc.v_max
        assert F[b] == pytest.approx([1.0, dist, info, info / (1.0 + info)], rel=1e-9)
        assert terminal_cost(M, P, sc)[b] == pytest.approx(3 + 2 * dist + 5 * info + 7 * info / (1 + info), rel=1e-9)
    assert F[-1, 2] == 0.0  # (48) met: no information missing
    assert (terminal_features(M, P, sc, "naive")[:, 2:] == 0.0).all()


def test_a_constant_terminal_cost_shifts_only_the_truncated_rollouts():
    """c_1 + 50 adds 50 s to exactly the rollouts cut at the horizon; the paired differences, and so the
    decision, are unchanged."""
    sc = scenario('planner.rollout.candidates=["direct", "inform"]', "planner.rollout.horizon=8", timeout=200.0)
    events = []
    run_mission(sc.replace(timeout=30.0), "adaptive", 10003, on_step=events.append)
    e = events[150]
    base = RolloutPlanner(sc).decide(e.problem, e.k)
    c = list(sc.planner.rollout.terminal_cost)
    c[0] += 50.0
    shifted = RolloutPlanner(sc.with_planner(rollout={"terminal_cost": c})).decide(e.problem, e.k)
    truncated = ~base.declared & (base.costs == base.times)  # not declared, no timeout penalty
    assert truncated.any() and base.index == 1 and np.unique(base.costs).size > 3
    assert np.allclose(shifted.times - base.times, np.where(truncated, 50.0, 0.0))
    assert shifted.index == base.index


def test_the_terminal_cost_fit_recovers_known_coefficients_and_logs_the_cost_to_go():
    from momp_opt.studies.rollout_terminal import fidelity, fit, log_mission

    rng = np.random.default_rng(0)
    F = np.column_stack([np.ones(50), rng.uniform(0, 10, 50), rng.uniform(0, 3, 50), rng.uniform(0, 1, 50)])
    c = np.array([12.0, 0.8, 3.0, 40.0])
    assert fit(F, F @ c) == pytest.approx(c)
    q = fidelity(F, F @ c, c)
    assert q["rmse_s"] == pytest.approx(0.0, abs=1e-9) and q["r2"] == pytest.approx(1.0) and q["bias_s"] == 0.0
    sc = load_scenario_with(PAPER_SIM, ["planner.n_accel=5", "planner.n_heading=16", 'estimator.kind="oracle-ekf"'])
    feats, cost, outcome = log_mission(sc, "adaptive", 10001, every=25)
    res = run_mission(sc, "adaptive", 10001, record=False)
    assert outcome["end_time"] == res.end_time and outcome["status"] == res.status
    extra = (sc.planner.rollout.wrong_penalty * (res.final_distance > sc.d) if res.declared
             else sc.planner.rollout.timeout_penalty + res.final_distance / sc.v_max)
    assert cost == pytest.approx(res.end_time - 25 * sc.T * np.arange(cost.size) + extra)
    assert feats.shape == (cost.size, 4) and (feats[:, 0] == 1.0).all()


def test_the_terminal_cost_study_refuses_bad_input_in_one_line(tmp_path, capsys):
    from momp_opt.studies import rollout_terminal

    (tmp_path / "taken.json").write_text("{}")
    for argv in (["--runs", "2"], ["--every", "0"], ["--strategy", "nope"], ["--estimator", "nope"],
                 ["--json", str(tmp_path / "taken.json")]):
        assert rollout_terminal.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "error" in err, err


def test_within_the_arrival_horizon_the_rollouts_run_to_the_timeout():
    """No truncation (and so no terminal cost) once the timeout is within arrival_horizon."""
    events = []
    sc = scenario("planner.rollout.horizon=3", DIRECT, timeout=12.0)
    run_mission(sc, "adaptive", 10003, on_step=events.append)
    e = events[20]  # t = 2 s: 10 s remain
    for arrival_horizon, truncated_expected in ((0.0, True), (10.0, False)):
        d = RolloutPlanner(sc.with_planner(rollout={"arrival_horizon": arrival_horizon})).decide(e.problem, e.k)
        truncated = ~d.declared & (d.costs == d.times)  # neither declared nor charged the timeout penalty
        assert truncated.any() == truncated_expected


def test_rollout_summary_pairs_a_stored_study_against_independent_counts(tmp_path, capsys):
    """benchmarks/rollout_summary.py on a real ``momp mc --db`` store: its counts are the store's."""
    import sqlite3

    db = tmp_path / "r.sqlite"
    common = ["mc", str(PAPER_SIM), "--runs", "3", "--seed", "10000", "--strategies", "adaptive", "--no-progress",
              "--jobs", "1", "--db", str(db), *[a for s in [*FAST, "scenario.timeout=8.0"] for a in ("--set", s)]]
    for solver in ("grid", "rollout"):
        assert main([*common, "--solver", solver, "--out", str(tmp_path / solver)]) == 0
    capsys.readouterr()
    module = load_benchmark("rollout_summary")
    assert module.main([str(db)]) == 0
    out = capsys.readouterr().out
    con = sqlite3.connect(db)
    for solver in ("grid", "rollout"):
        n, declared, success, timeouts = con.execute(
            "SELECT COUNT(*), SUM(declared), SUM(success), SUM(status = 'timeout') FROM missions WHERE solver = ?",
            (solver,)).fetchone()
        line = next(l for l in out.splitlines() if l.startswith(f"{solver}:"))
        assert f"{n} missions (seeds 10000-10002), declared {declared}," in line
        assert f"success (II) {success}, timeouts {timeouts}," in line
    assert "deviating decisions" in out and "first decision's predicted declaration time" in out
    assert module.main([str(tmp_path / "missing.sqlite")]) == 2


@pytest.mark.parametrize("w2", [0.0, 1.0])
def test_arrival_flies_the_grid_plan_of_its_weights_under_the_cap(w2):
    """In arrival every input is the full grid's minimiser of J1 + w2 J2 (40) under v'_max of (41)."""
    sc = scenario("mission.d=1.0", 'planner.rollout.candidates=["direct"]', f"planner.rollout.arrival_w2={w2}",
                  DIRECT, timeout=3.0)
    planner = make_planner("rollout", sc)
    events = []
    run_mission(sc, "adaptive", 2, planner=planner, on_step=events.append)
    assert set(planner.stats.chosen) == {"arrival"}
    grid = make_planner("grid", sc)
    for e in events:
        cap = criteria.speed_cap(e.problem.mean[POS], sc.waypoint, sc.a_max, sc.v_max)
        want = grid.plan(dataclasses.replace(e.problem, w1=1.0, w2=w2, v_limit=min(e.problem.v_limit, cap)))
        assert (e.plan.a, e.plan.theta) == (want.a, want.theta)


def _problem_at(sc, seed: int | None, nudge: float = 0.0) -> PlanningProblem:
    from momp_opt.mission.truth import MissionNoise, initial_belief

    bel = initial_belief(sc, MissionNoise.from_seed(3, sc))
    mean = bel.mean.copy()
    mean[0] = np.nextafter(mean[0], np.inf) if nudge else mean[0]  # one ulp: "exact in real numbers"
    return PlanningProblem(mean, bel.cov, np.asarray(sc.anchor.state, dtype=float), 0.0, 1.0, sc.v_max,
                           speed_capped=True, seed=seed)


@pytest.mark.parametrize("draws", ["belief", "mission"])
def test_mission_seeded_draws_do_not_depend_on_the_last_bit_of_the_belief(draws):
    """Issue 35, item 4: with draws = "mission" a one-ulp change of the belief draws the same scenarios (and
    another mission seed or step other ones); with "belief" it redraws them, as before."""
    planner = RolloutPlanner(scenario(f'planner.rollout.draws="{draws}"'))
    sc = planner.scenario

    def draw(seed, nudge=0.0, k=20):
        return planner.generator(_problem_at(sc, seed, nudge), k).standard_normal(8)

    same_bits = draw(7)
    assert np.array_equal(same_bits, draw(7)), "a generator is a function of its inputs"
    assert not np.array_equal(same_bits, draw(7, k=40))
    if draws == "mission":
        assert np.array_equal(same_bits, draw(7, nudge=1.0))
        assert not np.array_equal(same_bits, draw(8))
    else:
        assert not np.array_equal(same_bits, draw(7, nudge=1.0))
        assert np.array_equal(same_bits, draw(8)), "the belief's draws ignore the mission's seed"
    # without a mission seed (a problem posed outside run_mission) both fall back to the belief's bytes
    default = RolloutPlanner(scenario()).generator(_problem_at(sc, None), 20)
    assert np.array_equal(draw(None), default.standard_normal(8))


def test_run_mission_gives_the_planner_its_seed_and_mission_draws_repeat():
    sc = scenario('planner.rollout.draws="mission"', 'planner.rollout.candidates=["direct"]',
                  "planner.rollout.safeguard_z=0", timeout=3.0)
    seen = []
    planner = make_planner("rollout", sc)
    generator = planner.generator

    def spy(problem, k):
        seen.append(problem.seed)
        return generator(problem, k)

    planner.generator = spy
    first = run_mission(sc, "adaptive", 5, planner=planner)
    assert seen and set(seen) == {5}
    _same_mission(first, run_mission(sc, "adaptive", 5, planner=make_planner("rollout", sc)))


# -- terminal arrival (issue 35) --------------------------------------------------------------------

TERMINAL = ["mission.d=1.0", 'planner.rollout.candidates=["direct"]', 'planner.rollout.arrival_mode="terminal"']


def test_terminal_arrival_that_never_tours_is_direct_arrival_bit_for_bit():
    """With safeguard_z = inf (and no window beyond arrival_horizon) it approaches at once wherever direct
    arrival does: the same mission."""
    direct = scenario("mission.d=1.0", 'planner.rollout.candidates=["direct"]', "planner.rollout.safeguard_z=inf",
                      DIRECT, timeout=3.0)
    one = scenario(*TERMINAL, "planner.rollout.safeguard_z=inf", "planner.rollout.terminal_horizon=0", timeout=3.0)
    got = run_mission(one, "adaptive", 2, planner=make_planner("rollout", one), record=True)
    ref = run_mission(direct, "adaptive", 2, planner=make_planner("rollout", direct), record=True)
    _same_mission(got, ref)


def test_terminal_arrival_keeps_8_and_41_and_flies_the_grid_plan_of_its_choice():
    """Touring flies the greedy's grid plan, approaching the direct arrival's, under (8) and (41) at every step."""
    sc = scenario(*TERMINAL, "planner.rollout.safeguard_z=0", "planner.rollout.arrival_tours=4", timeout=6.0)
    planner = make_planner("rollout", sc)
    grid = make_planner("grid", sc)
    events = []
    run_mission(sc, "adaptive", 3, planner=planner, on_step=events.append)
    chosen = planner.stats.chosen
    assert set(chosen) == {"tour", "arrival"}, chosen  # z = 0: both choices occur in this mission
    epoch = sc.planner.rollout.epoch_steps
    for e in events:
        p = e.problem
        cap = criteria.speed_cap(p.mean[POS], sc.waypoint, sc.a_max, sc.v_max)
        assert p.v_limit == cap  # adaptive: (41)
        assert criteria.satisfies_constraints(np.array(e.plan.a), accel_vector(e.plan.a, e.plan.theta),
                                              p.mean[2:4], sc.T, sc.a_max, p.v_limit) or not e.plan.feasible
        if chosen[e.k // epoch] == "tour":
            want = grid.plan(p)
        else:  # the approach: J1 + arrival_w2 J2 (J_Markov (17) at the default 1)
            w2 = sc.planner.rollout.arrival_w2
            want = grid.plan(dataclasses.replace(p, w1=1.0, w2=w2, v_limit=min(p.v_limit, cap)))
        assert (e.plan.a, e.plan.theta) == (want.a, want.theta)
    report = planner.rollout_report(6.0)
    assert report["rollout_tour_share"] == chosen.count("tour") / len(chosen)
    assert report["rollout_arrival_share"] == chosen.count("arrival") / len(chosen)


def _terminal_decision(sc, seed: int = 4, step: int = 10):
    events = []
    run_mission(sc, "adaptive", seed, on_step=events.append)
    e = events[step]
    planner = RolloutPlanner(sc)
    return planner, planner.decide(e.problem, e.k), e


def test_terminal_arrival_scores_the_true_final_distance_on_the_candidates_scenarios():
    """Its rows are the same K truths as the candidates'; with no time cost and no declaration a row's cost is
    the true distance of a rollout of its policy, recomputed here one row at a time."""
    sc = scenario(*TERMINAL, "planner.rollout.arrival_tours=3", "planner.rollout.arrival_time_weight=0",
                  timeout=4.0)
    planner, d, e = _terminal_decision(sc)
    assert d.arrival_costs.shape == (4, sc.planner.rollout.scenarios) and list(d.arrival_steps) == [0, 1, 2, 3]
    assert d.arrival_costs is not None  # d = 1 m: nobody certifies, terminal arrival was entered
    # the same draws again, each policy and scenario flown alone
    rng = planner.generator(e.problem, e.k)
    K = sc.planner.rollout.scenarios
    truths = planner.draw_truths(e.problem, rng, K)
    assert np.array_equal(truths, d.truths[0])
    n_roll = d.arrival_steps.size and int(math.ceil((sc.timeout - e.k * sc.T) / planner.sc_r.T - 1e-9))
    m = sc.n_sops
    xi = rng.standard_normal((K, n_roll, 6 + 2 * (m + 1)))
    eps = rng.standard_normal((K, n_roll, m + 1))
    anchor0 = np.asarray(e.problem.anchor_state, dtype=float).copy()
    anchor0[2] -= sc.T * anchor0[3]
    strat = planner._strategy(e.problem)
    for a, start in enumerate(d.arrival_steps):
        for s_ in range(K):
            one = planner._fly(strat, e.problem.mean, e.problem.cov, anchor0, truths[s_:s_ + 1], xi[s_:s_ + 1],
                               eps[s_:s_ + 1], 1.0, np.full(1, np.nan), np.full(1, np.nan), 0,
                               approach_at=np.array([start]))
            want = math.sqrt(float(np.sum((one.final[0] - sc.waypoint) ** 2)))
            assert d.arrival_costs[a, s_] == pytest.approx(want, rel=1e-12)


def test_terminal_arrival_approaches_at_once_when_a_later_start_cannot_reach_the_waypoint():
    """1.2 km from the waypoint with 60 s left at 20 m/s: only the approach at once gets there."""
    sc = scenario(*TERMINAL, "planner.rollout.arrival_tours=4", "uav.state=[1200.0, 0.0, 0.0, 0.0, 0.0, 0.0]",
                  "mission.waypoint=[0.0, 0.0]", "planner.rollout.arrival_horizon=60", timeout=60.0)
    planner, d, _ = _terminal_decision(sc, step=0)
    assert d.index == -1 and not d.tour
    mean = d.arrival_costs.mean(axis=1)
    assert (mean[0] < mean[1:]).all() and np.all(np.diff(mean) > 0)  # the later the start, the farther the end


def test_terminal_arrival_tours_when_touring_is_better_in_every_scenario(monkeypatch):
    """The choice: tour on (the greedy's plan) iff a later approach beats the approach at once by z SE."""
    sc = scenario(*TERMINAL, timeout=4.0)
    K = sc.planner.rollout.scenarios

    def costs(better):
        def fake(self, *args):
            c = np.tile(np.array([[50.0], [40.0], [60.0]]), (1, K)) + np.arange(K)
            if not better:
                c[1] += 20.0
            return c, np.array([0, 5, 10]), np.zeros(c.shape, dtype=bool)
        return fake

    for better, tour in ((True, True), (False, False)):
        monkeypatch.setattr(RolloutPlanner, "terminal_arrival", costs(better))
        planner, d, e = _terminal_decision(sc)
        assert d.tour == tour and d.index == (0 if tour else -1)
        planner._next = 0
        planner.plan(e.problem)
        assert planner.stats.chosen[-1] == ("tour" if tour else "arrival")


@pytest.mark.parametrize(("assignment", "field"), [
    ('planner.rollout.arrival_mode="later"', "planner.rollout.arrival_mode"),
    ("planner.rollout.arrival_tours=0", "planner.rollout.arrival_tours"),
    ("planner.rollout.arrival_tours=65", "planner.rollout.arrival_tours"),
    ("planner.rollout.arrival_time_weight=-1", "planner.rollout.arrival_time_weight"),
])
def test_bad_terminal_arrival_settings_are_refused_naming_the_field(assignment, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        scenario(assignment)


def test_paired_runs_counts_against_an_independent_reading_of_the_runs(tmp_path, capsys):
    """benchmarks/paired_runs.py on two real ``momp mc`` runs: its counts, McNemar and medians are the files'."""

    from momp_opt.plots._common import read_runs_csv
    from momp_opt.study.metrics import mcnemar_exact

    common = ["mc", str(PAPER_SIM), "--runs", "4", "--seed", "10000", "--strategies", "adaptive", "--no-progress",
              "--jobs", "1", *[a for s in [*FAST, "scenario.timeout=8.0", "mission.d=40"] for a in ("--set", s)]]
    for solver in ("grid", "rollout"):
        assert main([*common, "--solver", solver, "--out", str(tmp_path / solver)]) == 0
    capsys.readouterr()
    module = load_benchmark("paired_runs")
    a, b = (read_runs_csv(tmp_path / s / "runs.csv") for s in ("grid", "rollout"))
    assert module.main([f"grid={tmp_path / 'grid' / 'runs.csv'}", f"roll={tmp_path / 'rollout' / 'runs.csv'}"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("4 paired missions\n")
    for label, rows in (("grid", a), ("roll", b)):
        block = out.split(f"{label}: 4 missions\n")[1]
        k = sum(bool(r["success"]) for r in rows)
        assert f"success (II) {100 * k / 4:.1f} %" in block
        fd = [r["final_distance"] for r in rows]
        assert f"final distance: median {np.median(fd):.1f} m, mean {np.mean(fd):.1f} m" in block
        cover = sum(r["final_distance"] <= r["certified_radius"] for r in rows)
        assert f"d* covers the truth: {100 * cover / 4:.1f} %" in block
    t = mcnemar_exact([bool(r["success"]) for r in b], [bool(r["success"]) for r in a])
    assert f"vs grid: +{t['only_first']}/-{t['only_second']}, McNemar p = {t['p_value']:.2g}" in out
    assert module.main(["grid=" + str(tmp_path / "missing.csv")]) == 2
    assert module.main([str(tmp_path)]) == 2
    both = tmp_path / "both.csv"  # two solvers' missions in one file: refused unless filtered
    lines = [(tmp_path / s / "runs.csv").read_text().splitlines() for s in ("grid", "rollout")]
    both.write_text("\n".join(lines[0] + lines[1][1:]) + "\n")
    assert module.main([f"a={both}"]) == 2
    assert module.main([f"a={both}::colour=red"]) == 2
    capsys.readouterr()
    assert module.main([f"grid={both}::grid", f"roll={both}::solver=rollout,strategy=adaptive"]) == 0
    assert capsys.readouterr().out == out


# -- detours of terminal arrival (issue 35: approach directions from the emitters' geometry) -----------

DETOURS = [*TERMINAL, "planner.rollout.arrival_detours=[0.5]"]


def test_detour_targets_lie_across_every_line_of_sight_beyond_reach():
    sc = scenario(*TERMINAL, "planner.rollout.arrival_detours=[0.25, 0.5]")
    planner, _, e = _terminal_decision(sc, step=0)
    mean = e.problem.mean
    anchor = np.array([350.0, -420.0, 0.0, 0.0])
    remaining = 37.0
    targets = planner.detour_targets(mean, anchor, remaining)
    m = sc.n_sops
    assert targets.shape == (2 * 2 * (m + 1), 2)
    emitters = [anchor[:2], *[mean[6 + 4 * j:8 + 4 * j] for j in range(m)]]
    r = mean[:2]
    for i, t in enumerate(targets):
        e = emitters[(i // 2) % (m + 1)]
        heading = t - r
        assert np.hypot(*heading) == pytest.approx(sc.v_max * remaining + 1000.0, rel=1e-12)
        assert np.dot(heading, e - r) == pytest.approx(0.0, abs=1e-6 * np.hypot(*heading) * np.hypot(*(e - r)))
    H = 2 * (m + 1)
    assert np.allclose(targets[:H], targets[H:])  # the same headings for each fraction
    assert np.allclose(targets[0] - r, -(targets[1] - r))  # both senses of each perpendicular


def test_a_detour_rollout_flies_its_heading_then_approaches():
    """Paired on the same truths and noise, the rows of the two senses of a heading end apart along it: the
    difference of their true displacements points along the heading (within the coarse grid's 22.5 deg)."""
    sc = scenario(*TERMINAL, "planner.rollout.arrival_detours=[0.5]", timeout=20.0)
    planner, d, e = _terminal_decision(sc, step=0)
    A = sc.planner.rollout.arrival_tours
    assert d.arrival_targets is not None and d.arrival_costs.shape[0] == A + 1 + 2 * (sc.n_sops + 1)
    strat = planner._strategy(e.problem)
    anchor0 = np.asarray(e.problem.anchor_state, dtype=float).copy()
    anchor0[2] -= sc.T * anchor0[3]
    K = sc.planner.rollout.scenarios
    rng = np.random.default_rng(3)
    truths = planner.draw_truths(e.problem, rng, K)
    n = 10
    xi = rng.standard_normal((K, n, 6 + 2 * (sc.n_sops + 1)))
    eps = rng.standard_normal((K, n, sc.n_sops + 1))

    def final(target):
        out = planner._fly(strat, e.problem.mean, e.problem.cov, anchor0, truths, xi, eps, 20.0,
                           np.full(K, np.nan), np.full(K, np.nan), 0, approach_at=np.full(K, n),
                           via=np.tile(target, (K, 1)))
        return out.final

    r = e.problem.mean[:2]
    for plus, minus in zip(d.arrival_targets[A + 1::2], d.arrival_targets[A + 2::2], strict=True):
        heading = (plus - r) / np.hypot(*(plus - r))
        apart = final(plus) - final(minus)
        along = apart @ heading
        across = apart @ np.array([-heading[1], heading[0]])
        assert (along > 50.0).all() and (np.abs(across) < math.tan(math.radians(25.0)) * along).all(), (along, across)


def test_the_mission_flies_the_chosen_detour_under_8_and_41():
    """Where a decision chose a detour, every step until the next one is the grid's J1 plan toward its point."""
    sc = scenario(*DETOURS, "planner.rollout.safeguard_z=0", timeout=6.0)
    planner = make_planner("rollout", sc)
    grid = make_planner("grid", sc)
    decisions = []
    decide = planner.decide

    def spy(problem, k):
        decisions.append(decide(problem, k))
        return decisions[-1]

    planner.decide = spy
    events = []
    run_mission(sc, "adaptive", 3, planner=planner, on_step=events.append)
    chosen = planner.stats.chosen
    assert "detour" in chosen, chosen  # z = 0: this mission detours
    epoch = sc.planner.rollout.epoch_steps
    checked = 0
    for e in events:
        p = e.problem
        assert criteria.satisfies_constraints(np.array(e.plan.a), accel_vector(e.plan.a, e.plan.theta),
                                              p.mean[2:4], sc.T, sc.a_max, p.v_limit) or not e.plan.feasible
        d = decisions[e.k // epoch]
        if chosen[e.k // epoch] != "detour":
            continue
        moved = p.mean.copy()
        moved[:2] += sc.waypoint - d.detour
        want = grid.plan(dataclasses.replace(p, mean=moved, w1=1.0, w2=0.0))
        assert (e.plan.a, e.plan.theta) == (want.a, want.theta)
        checked += 1
    assert checked >= epoch
    report = planner.rollout_report(6.0)
    assert report["rollout_detour_share"] == chosen.count("detour") / len(chosen)


def test_terminal_arrival_detours_when_a_detour_is_better_in_every_scenario(monkeypatch):
    """The choice among tours and detours: the best row by z SE over the approach at once; its point is flown."""
    sc = scenario(*DETOURS, timeout=4.0)
    K = sc.planner.rollout.scenarios
    A = sc.planner.rollout.arrival_tours

    def fake(self, strat, mean, cov, anchor0, truths, xi, eps, remaining, targets, incumbent=None, reference=None):
        c = np.full((A + 1 + targets.shape[0], K), 50.0) + np.arange(K)
        c[A + 1 + 3] -= 20.0  # the fourth detour: across the first SOP's line of sight, minus sense
        return c, np.arange(c.shape[0]), np.zeros(c.shape, dtype=bool)

    monkeypatch.setattr(RolloutPlanner, "terminal_arrival", fake)
    planner, d, e = _terminal_decision(sc)
    assert d.index == 0 and not d.tour and d.detour is not None
    assert d.arrival_targets.shape == (A + 1 + 2 * (sc.n_sops + 1), 2) and np.isnan(d.arrival_targets[:A + 1]).all()
    assert np.array_equal(d.detour, d.arrival_targets[A + 1 + 3])
    planner._next = 0
    planner.plan(e.problem)
    assert planner.stats.chosen[-1] == "detour"


@pytest.mark.parametrize(("assignment", "field"), [
    ("planner.rollout.arrival_detours=[1.0]", r"planner\.rollout\.arrival_detours\[0\]"),
    ("planner.rollout.arrival_detours=[0.5, 0.0]", r"planner\.rollout\.arrival_detours\[1\]"),
    ('planner.rollout.arrival_detours="half"', r"planner\.rollout\.arrival_detours"),
    ("planner.rollout.arrival_detours=[0.1,0.2,0.3,0.4,0.5,0.6,0.7,0.8,0.9]", r"planner\.rollout\.arrival_detours"),
])
def test_bad_detour_settings_are_refused_naming_the_field(assignment, field):
    with pytest.raises(ConfigError, match=field):
        scenario(assignment)


INCUMBENT = [*DETOURS, "planner.rollout.arrival_incumbent=true", "planner.rollout.safeguard_z=0",
             "planner.rollout.stride=5", "planner.rollout.arrival_tours=4"]


def _decisions_of(sc, seed: int = 3):
    planner = make_planner("rollout", sc)
    decisions = []
    decide = planner.decide

    def spy(problem, k):
        decisions.append((k, decide(problem, k)))
        return decisions[-1][1]

    planner.decide = spy
    events = []
    run_mission(sc, "adaptive", seed, planner=planner, on_step=events.append)
    return planner, decisions, events


def test_the_incumbent_is_scored_with_its_approach_step_kept():
    """A decision after a tour or a detour scores one row more: that choice, approaching at the same mission step."""
    sc = scenario(*INCUMBENT, timeout=6.0)
    _, decisions, _ = _decisions_of(sc)
    H = 2 * (sc.n_sops + 1)
    base = sc.planner.rollout.arrival_tours + 1 + H
    seen = 0
    for (_, d0), (k1, d1) in zip(decisions, decisions[1:], strict=False):
        if d0.approach_step is None or d0.approach_step <= k1:
            assert d1.arrival_costs is None or d1.arrival_costs.shape[0] == base
            continue
        seen += 1
        assert d1.arrival_costs.shape[0] == base + 1
        if d0.detour is None:
            assert np.isnan(d1.arrival_targets[-1]).all()
        else:
            assert np.array_equal(d1.arrival_targets[-1], d0.detour)
        n_end = int(math.ceil((sc.timeout - k1 * sc.T) / (sc.T * 5) - 1e-9))
        want = n_end if math.isinf(d0.approach_step) else math.ceil((d0.approach_step - k1) / 5 - 1e-9)
        assert d1.arrival_steps[-1] == min(want, n_end)
        if d1.approach_step is not None and np.argmin(d1.arrival_costs[1:].mean(axis=1)) + 1 == base:
            assert d1.approach_step == d0.approach_step  # chosen again: the same approach step
    assert seen >= 2


def test_with_an_incumbent_the_mission_approaches_at_its_step_between_decisions():
    sc = scenario(*INCUMBENT, "planner.rollout.epoch_steps=20", timeout=6.0)
    planner, decisions, events = _decisions_of(sc, 6)
    grid = make_planner("grid", sc)
    epoch = sc.planner.rollout.epoch_steps
    w2 = sc.planner.rollout.arrival_w2
    mid = 0
    for k, d in decisions:
        at = d.approach_step
        if at is None or math.isinf(at) or not k < at < k + epoch:
            continue
        for e in events[int(at):k + epoch]:  # from the approach step to the next decision
            p = e.problem
            cap = criteria.speed_cap(p.mean[POS], sc.waypoint, sc.a_max, sc.v_max)
            want = grid.plan(dataclasses.replace(p, w1=1.0, w2=w2, v_limit=min(p.v_limit, cap)))
            assert (e.plan.a, e.plan.theta) == (want.a, want.theta)
            mid += 1
        before = events[int(at) - 1]
        if d.detour is not None:  # still the detour one step before
            moved = before.problem.mean.copy()
            moved[:2] += sc.waypoint - d.detour
            want = grid.plan(dataclasses.replace(before.problem, mean=moved, w1=1.0, w2=0.0))
            assert (before.plan.a, before.plan.theta) == (want.a, want.theta)
    assert mid >= 5
    assert "detour" in planner.stats.chosen


def test_a_non_boolean_arrival_incumbent_is_refused_naming_the_field():
    with pytest.raises(ConfigError, match=r"planner\.rollout\.arrival_incumbent"):
        scenario("planner.rollout.arrival_incumbent=1")
