"""The long-horizon planner (momp_opt/solvers/long_horizon.py) and its block belief (block_belief.py)."""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from momp_opt import criteria
from momp_opt.belief import predict_update_covariance
from momp_opt.config import ConfigError, load_scenario, scenario_from_dict, scenario_to_dict
from momp_opt.mission import run_mission
from momp_opt.models import SystemModel
from momp_opt.solvers.base import PlanningProblem, make_planner
from momp_opt.solvers.block_belief import BlockModel, rollout_numpy
from momp_opt.solvers.long_horizon import LongHorizonPlanner, lambda_max_lower_bound

SC = load_scenario("configs/paper_sim.toml")
MODEL = SystemModel.from_scenario(SC)
R = np.diag(SC.measurement_variances)


def prior_problem(seed: int = 0, v_limit: float | None = None, capped: bool = True) -> PlanningProblem:
    """The first planning problem of a paper_sim mission (the prior after the first update)."""
    got = []
    run_mission(SC.replace(timeout=0.1), "adaptive", seed, record=False, on_step=lambda ev: got.append(ev.problem))
    p = got[0]
    return PlanningProblem(p.mean, p.cov, p.anchor_state, p.w1, p.w2,
                           p.v_limit if v_limit is None else v_limit, speed_capped=capped)


def planner(**settings_) -> LongHorizonPlanner:
    return LongHorizonPlanner(SC.with_planner(long_horizon=settings_), model=MODEL)


# ----------------------------------------------------------------------------- the block belief


def test_block_model_composes_the_per_step_prediction_exactly():
    K = 7
    bm = BlockModel.from_model(MODEL, K)
    F = MODEL.F
    assert np.allclose(bm.Phi, np.linalg.matrix_power(F, K), rtol=0, atol=1e-12)
    u_theta, a = 0.7, 3.0
    Q = MODEL.process_covariance(a, u_theta)
    P = np.zeros_like(F)
    for _ in range(K):
        P = F @ P @ F.T + Q
    Qc = criteria_free_qc(a, u_theta)
    Q_block = bm.Q_fixed.copy()
    for i in range(2):
        for j in range(2):
            Q_block[2 * i:2 * i + 2, 2 * j:2 * j + 2] += bm.M[i, j] * Qc
    assert np.allclose(Q_block, P, rtol=1e-12, atol=1e-15)


def criteria_free_qc(a: float, theta: float) -> np.ndarray:
    e = np.array([math.cos(theta), math.sin(theta)])
    p = np.array([-e[1], e[0]])
    return SC.q_a * np.outer(e, e) + SC.q_theta * a * a * np.outer(p, p)


def test_one_step_blocks_are_the_per_step_ekf_recursion():
    """L = 1: predict + update with H at the predicted position, exactly the greedy planners' recursion."""
    prob = prior_problem()
    rng = np.random.default_rng(3)
    U = rng.uniform(-3, 3, size=(1, 25, 2))
    bm = BlockModel.from_model(MODEL, 1)
    _, _, Sig, _ = rollout_numpy(bm, MODEL, R, prob.mean, prob.cov, prob.anchor_state[:2], U, 1)
    x, P = prob.mean.copy(), prob.cov.copy()
    for j in range(U.shape[1]):
        u = U[0, j]
        x, P = predict_update_covariance(MODEL, x, P, math.hypot(*u), math.atan2(u[1], u[0]), prob.anchor_state, R)
        assert np.allclose(Sig[0, j], P[:2, :2], rtol=1e-7, atol=1e-9)


def test_casadi_rollout_equals_numpy_rollout():
    p = planner(block=1.0, sub_blocks=2)
    prob = prior_problem()
    U = np.random.default_rng(1).uniform(-2, 2, size=(3, p.M, 2))
    r_np, _, S_np, _ = rollout_numpy(p.bm, MODEL, R, prob.mean, prob.cov, prob.anchor_state[:2], U, p.sub)
    r_ca, S_ca = p.rollout(prob, U)
    assert np.allclose(r_ca, r_np, rtol=1e-12, atol=1e-9)
    assert np.allclose(S_ca, S_np, rtol=1e-8, atol=1e-8)


def test_block_update_approximates_the_per_step_recursion():
    """One K-fold-information update per 1 s block against 10 per-step updates: within 10 % on lambda_max."""
    prob = prior_problem()
    U = np.tile(np.array([[2.0, 1.0]]), (1, 20, 1))
    exact = rollout_numpy(BlockModel.from_model(MODEL, 1), MODEL, R, prob.mean, prob.cov, prob.anchor_state[:2],
                          np.repeat(U, 10, axis=1), 1)[2][0, 9::10]
    block = rollout_numpy(BlockModel.from_model(MODEL, 10), MODEL, R, prob.mean, prob.cov, prob.anchor_state[:2],
                          U, 1)[2][0]
    rel = np.abs(criteria.lambda_max(block) / criteria.lambda_max(exact) - 1.0)
    assert rel.max() < 0.10


# ----------------------------------------------------------------------------- the planner


def straight_line_optimum(D: float, M: int, tau: float, a_max: float, v_max: float) -> float:
    """min sum_j (x_j - D)^2 over block accelerations, 1-D from rest: the time-weighted arrival (cvxpy)."""
    u = cp.Variable(M)
    v = cp.hstack([tau * cp.sum(u[: j + 1]) for j in range(M)])
    x = cp.hstack([sum(tau * (tau * cp.sum(u[:i]) if i else 0) + 0.5 * tau * tau * u[i] for i in range(j + 1))
                   for j in range(M)])
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x - D)), [cp.abs(u) <= a_max, cp.abs(v) <= v_max])
    prob.solve(solver=cp.CLARABEL)
    return float(prob.value)


def test_without_the_uncertainty_term_the_plan_is_the_straight_line_optimum():
    p = planner(horizon=20.0, block=1.0, max_iter=300, nlp_starts=3)
    prob = prior_problem(capped=False, v_limit=SC.v_max)
    r0 = prob.mean[:2]
    rest = prob.mean.copy()
    rest[2:4] = 0.0
    prob = PlanningProblem(rest, prob.cov, prob.anchor_state, 1.0, 0.0, SC.v_max, speed_capped=False, certify=False)
    assert p.replan(prob)
    U = p._U
    pos = p.step_positions(rest, U)
    line = (SC.waypoint - r0) / np.linalg.norm(SC.waypoint - r0)
    off = (pos - r0) @ np.array([-line[1], line[0]])
    assert np.max(np.abs(off)) < 1e-2
    D = float(np.linalg.norm(SC.waypoint - r0))
    best = straight_line_optimum(D, p.M, 1.0, SC.a_max, SC.v_max)
    got = float(p.evaluate(prob, U[None], capped=False, certify=False)[0][0]) * SC.d ** 2
    assert got == pytest.approx(best, rel=1e-3)


def independent_violation(prob: PlanningProblem, U: np.ndarray, K: int, capped: bool) -> float:
    """Step by step with the loop's own functions: (8) with v'_max of (41) at each predicted position."""
    T = SC.T
    r, v = prob.mean[:2].copy(), prob.mean[2:4].copy()
    worst = -np.inf
    step = 0
    for u in U:
        for _ in range(K):
            a = math.hypot(*u)
            limit = prob.v_limit if step == 0 else (criteria.speed_cap(r, SC.waypoint, SC.a_max, SC.v_max)
                                                    if capped else SC.v_max)
            worst = max(worst, a - SC.a_max, math.hypot(*(v + T * u)) - limit)
            r = r + T * v + 0.5 * T * T * u
            v = v + T * u
            step += 1
    return worst


@settings(max_examples=12)
@given(st.integers(0, 10_000), st.floats(-300, 500), st.floats(-200, 400), st.floats(0, 2 * math.pi),
       st.floats(0, 19.9), st.booleans())
def test_every_t_step_of_a_stored_plan_satisfies_8_and_41(seed, x, y, heading, speed, capped):
    rng = np.random.default_rng(seed)
    prob = BASE
    mean = prob.mean.copy()
    mean[:2] = (x, y)
    mean[2:4] = speed * np.array([math.cos(heading), math.sin(heading)])
    v_limit = criteria.speed_cap(mean[:2], SC.waypoint, SC.a_max, SC.v_max) if capped else SC.v_max
    v_limit = max(v_limit, min(speed + SC.a_max * SC.T * rng.uniform(0.1, 1.0), SC.v_max))
    problem = PlanningProblem(mean, prob.cov, prob.anchor_state, 0.0, 1.0, v_limit, speed_capped=capped)
    p = PLANNER
    p.reset()
    if p.replan(problem):
        assert independent_violation(problem, p._U, p.K, capped) <= 1e-9


BASE = prior_problem()
PLANNER = planner(horizon=10.0, block=1.0)


def test_the_executed_inputs_satisfy_8_with_the_cap_of_41_at_every_step():
    sc = SC.replace(timeout=30.0)
    p = make_planner("long-horizon", sc)
    res = run_mission(sc, "adaptive", 4, planner=p, record=True)
    rec = res.record
    n = rec.t.size - 1
    for k in range(n):
        a, th = rec.input[k]
        v_limit = criteria.speed_cap(rec.estimate[k, :2], sc.waypoint, sc.a_max, sc.v_max)
        ok = criteria.satisfies_constraints(a, np.array([a * math.cos(th), a * math.sin(th)]), rec.estimate[k, 2:4],
                                            sc.T, sc.a_max, v_limit, tol=1e-9)
        assert ok or not rec.feasible[k]
    assert res.infeasible_steps == int(np.sum(~rec.feasible[:n]))


def test_the_reachability_bound_is_never_above_the_closed_loop_lambda_max():
    sc = SC.replace(timeout=60.0)
    for solver in ("grid", "long-horizon"):
        p = make_planner(solver, sc)
        seen: list[np.ndarray] = []

        def first_belief(ev, seen=seen):
            if ev.k == 0:
                seen.append(ev.belief.cov)

        res = run_mission(sc, "adaptive", 2, planner=p, record=True, on_step=first_belief)
        lam = criteria.lambda_max(res.record.position_cov)
        bound = lambda_max_lower_bound(seen[0], R, sc.T, lam.size - 1)
        assert np.all(bound <= lam[0:] * (1 + 1e-9))
        if solver == "long-horizon":
            assert p.reachability.lambda_lower_bound <= lam.min()


def test_a_failing_solver_keeps_the_best_feasible_primitive_and_counts_it(monkeypatch):
    p = planner(horizon=10.0)

    def boom(*args, **kwargs):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(p, "solve", boom)
    sc = SC.replace(timeout=5.0)
    res = run_mission(sc, "adaptive", 0, planner=p, record=False)
    assert res.steps == 50
    assert p.stats.solver_failures == p.stats.solves > 0
    assert p.stats.primitive_wins == p.stats.replans


def test_no_feasible_plan_falls_back_to_the_grid_and_is_counted(monkeypatch):
    p = planner(horizon=10.0)
    monkeypatch.setattr(p, "violation", lambda problem, U, capped: np.full(U.shape[0], 1.0))
    sc = SC.replace(timeout=2.0)
    res = run_mission(sc, "adaptive", 0, planner=p, record=False)
    assert res.steps == 20
    assert p.stats.fallbacks == 20 and res.fallback_steps == 20


def test_the_factory_rejects_a_step_count_horizon():
    with pytest.raises(ValueError, match="planner.long_horizon.horizon"):
        make_planner("long-horizon", SC, horizon=10)


@pytest.mark.parametrize(("field", "value"), [
    ("horizon", 0.0), ("block", 0.25), ("horizon", 2.5), ("solver", "fatropp"), ("max_iter", 0),
    ("objective", "greedy"), ("arrival_margin", 1.0), ("sub_blocks", 0),
])
def test_bad_long_horizon_settings_name_the_field(field, value):
    doc = scenario_to_dict(SC)
    doc["planner"]["long_horizon"] = {field: value}
    with pytest.raises((ConfigError, ValueError), match=f"long_horizon.{field}"):
        sc = scenario_from_dict(doc)
        LongHorizonPlanner(sc)


def test_default_settings_leave_the_config_document_unchanged():
    assert "long_horizon" not in scenario_to_dict(SC)["planner"]
    changed = SC.with_planner(long_horizon={"horizon": 40.0})
    assert scenario_to_dict(changed)["planner"]["long_horizon"] == {"horizon": 40.0}
    assert scenario_from_dict(scenario_to_dict(changed)).planner.long_horizon.horizon == 40.0


# ----------------------------------------------------------------------------- records and studies


def test_the_mission_record_carries_the_planners_report():
    sc = SC.replace(timeout=3.0)
    p = make_planner("long-horizon", sc)
    row = run_mission(sc, "adaptive", 0, planner=p, record=False).summary_row()
    assert row["replans"] == p.stats.replans >= 3
    assert row["reach_lambda_lower_bound"] == p.reachability.lambda_lower_bound > 0
    assert row["reach_certifiable"] in (0.0, 1.0)
    assert row["reach_radius"] == pytest.approx(math.sqrt(criteria.eta_alpha(SC.alpha)
                                                          * p.reachability.predicted_lambda_min))
    grid_row = run_mission(sc, "adaptive", 0, record=False).summary_row()
    assert all(math.isnan(grid_row[k]) for k in ("replans", "reach_radius", "reach_certifiable"))


def test_holm_adjustment_by_hand():
    from momp_opt.study import holm_adjust

    assert holm_adjust([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm_adjust([0.5, float("nan"), 0.01]) == pytest.approx([0.5, float("nan"), 0.02], nan_ok=True)
    assert holm_adjust([0.6, 0.9]) == pytest.approx([1.0, 1.0])


def test_a_study_variant_names_its_solver():
    from momp_opt.studies.certificate import split_solver

    assert split_solver(["solver=long-horizon", "planner.long_horizon.horizon=20"]) == (
        "long-horizon", ["planner.long_horizon.horizon=20"])
    assert split_solver(["estimator.kind=gsf"]) == ("grid", ["estimator.kind=gsf"])


def test_a_study_with_an_unknown_solver_exits_2_before_any_work(tmp_path, capsys):
    from momp_opt.studies import horizon_v2

    code = horizon_v2.main(["--runs", "1", "--out", str(tmp_path / "out"), "--variant", "grid:",
                            "--variant", "x: solver=nope"])
    assert code == 2
    assert "nope" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_benchmark_long_horizon_smoke(tmp_path, capsys):
    from momp_opt.studies import benchmark_long_horizon

    out = tmp_path / "bench.json"
    assert benchmark_long_horizon.main(["--horizons", "5", "--seeds", "0", "--timeout", "3",
                                        "--json", str(out)]) == 0
    import json

    rows = json.loads(out.read_text())["rows"]
    assert rows[0]["horizon_s"] == 5.0 and rows[0]["replans"] >= 1
    assert rows[0]["wall_median_ms"] > 0
    assert "| 5 | 1 |" in capsys.readouterr().out
    assert benchmark_long_horizon.main(["--horizons", "0.5"]) == 2


def test_horizon_v2_smoke(tmp_path, capsys):
    from momp_opt.studies import horizon_v2

    out = tmp_path / "hv2"
    assert horizon_v2.main(["--runs", "1", "--seed", "3", "--jobs", "1", "--out", str(out), "--config",
                            "configs/paper_sim.toml", "--variant", "grid: scenario.timeout=3",
                            "--variant", "lh: solver=long-horizon, planner.long_horizon.horizon=5, "
                            "scenario.timeout=3"]) == 0
    md = (out / "table.md").read_text()
    assert "| lh | Adaptive MOMP |" in md and "Study horizon-v2" in md
    import json

    rows = json.loads((out / "table.json").read_text())["rows"]
    lh = next(r for r in rows if r["variant"] == "lh")
    assert lh["solver"] == "long-horizon" and lh["replan_median_ms"] > 0


def test_a_mission_does_not_depend_on_what_the_process_flew_before():
    """The cached CasADi solvers keep no state between missions: same seed, same bits, any order."""
    sc = SC.replace(timeout=4.0)

    def fly(seed: int):
        res = run_mission(sc, "adaptive", seed, planner=make_planner("long-horizon", sc), record=True)
        return res.record.truth.copy(), res.record.input.copy()

    first = fly(1)
    fly(2)
    again = fly(1)
    assert np.array_equal(first[0], again[0]) and np.array_equal(first[1], again[1], equal_nan=True)
