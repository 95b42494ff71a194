"""SCP planner (momp_opt.solvers.scp): constraints (8), DPP / no recompilation, monotone runs, fallback."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PAPER_SIM, assert_plan_satisfies_eq8, planning_problem
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from momp_opt import belief, criteria
from momp_opt.config import load_scenario
from momp_opt.mission import run_mission
from momp_opt.models import POS, VEL, SystemModel, accel_vector
from momp_opt.solvers.base import make_planner
from momp_opt.solvers.grid import GridPlanner
from momp_opt.solvers.nlp import FEAS_TOL
from momp_opt.solvers.scp import RETRY_SETTINGS, ConvexSubproblem, SCPPlanner
from momp_opt.symbolic import build_belief_function

_SC = load_scenario(PAPER_SIM)
_MODEL = SystemModel.from_scenario(_SC)
_R = np.diag(_SC.measurement_variances)
_PLANNERS = {"direct": SCPPlanner(_SC), "cvxpy": SCPPlanner(_SC, backend="cvxpy")}
_COARSE = GridPlanner(_SC, n_accel=5, n_heading=24)
_FINE = GridPlanner(_SC)
WEIGHTS = [(1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]


def _problem(pos, vel, shrink, weights, capped, anchor_shift=(0.0, 0.0)):
    return planning_problem(_SC, pos, vel, shrink, weights, capped, anchor_shift)


def _random_problem(rng, weights=None):
    w = WEIGHTS[rng.integers(3)] if weights is None else weights
    return _problem(rng.uniform(-50, 450, 2), rng.uniform(-10, 10, 2), rng.choice([1.0, 0.05]), w,
                    bool(rng.integers(2)), rng.normal(0, 5, 2))


def _cost_of(problem, a, theta):
    """w1 J1 + w2 J2 at (a, theta) through the dense numpy reference."""
    x_pred, P = belief.predict_update_covariance(_MODEL, problem.mean, problem.cov, a, theta, problem.anchor_state, _R)
    j1 = float(np.sum((x_pred[:2] - _SC.waypoint) ** 2))
    return problem.w1 * j1 + (problem.w2 * float(np.trace(P[POS, POS])) if problem.w2 else 0.0)


def _eq8_violation_seq(U, v0, v_limit):
    """Largest violation of (8) along the open-loop velocity of a sequence (2, N)."""
    v, worst = np.asarray(v0, dtype=float).copy(), 0.0
    for j in range(U.shape[1]):
        v = v + _SC.T * U[:, j]
        worst = max(worst, float(np.hypot(*U[:, j])) - _SC.a_max, float(np.hypot(*v)) - v_limit)
    return worst


def _check_eq8(res, problem):
    v = problem.mean[VEL]
    if res.feasible:
        assert 0.0 <= res.a <= _SC.a_max + FEAS_TOL
        assert criteria.next_speed(v, accel_vector(res.a, res.theta), _SC.T) <= problem.v_limit + FEAS_TOL
        assert np.isfinite(res.cost)
    else:  # only when no input can satisfy (8)
        assert (res.a, res.theta) == criteria.braking_input(v, _SC.T, _SC.a_max)
        assert np.linalg.norm(v) - _SC.T * _SC.a_max > problem.v_limit


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    x=st.floats(-100.0, 500.0),
    y=st.floats(-100.0, 400.0),
    speed_frac=st.floats(0.0, 1.05),
    heading=st.floats(-np.pi, np.pi),
    shrink=st.sampled_from([1.0, 0.1, 0.01]),
    weights=st.sampled_from(WEIGHTS),
    capped=st.booleans(),
    backend=st.sampled_from(["direct", "cvxpy"]),
    warm=st.booleans(),
)
def test_output_satisfies_eq8_and_beats_coarse_grid(x, y, speed_frac, heading, shrink, weights, capped, backend,
                                                    warm):
    vel = speed_frac * _SC.v_max * np.array([np.cos(heading), np.sin(heading)])
    problem = _problem(np.array([x, y]), vel, shrink, weights, capped)
    planner = _PLANNERS[backend]
    if not warm:
        planner.reset()  # otherwise the previous example's solution is a (generally infeasible) warm start
    res = planner.plan(problem)
    _check_eq8(res, problem)
    grid = _COARSE.plan(problem)
    if grid.feasible:
        assert res.feasible and res.cost <= grid.cost + 1e-9
    if res.feasible:  # the reported cost is the cost of the returned input
        assert res.cost == pytest.approx(_cost_of(problem, res.a, res.theta), rel=1e-9)



_SCP_N3 = SCPPlanner(_SC, horizon=3)
_PLAN_CASES = dict(
    x=st.floats(-100.0, 500.0), y=st.floats(-100.0, 400.0), speed_frac=st.floats(0.0, 1.05),
    heading=st.floats(-np.pi, np.pi), shrink=st.sampled_from([1.0, 0.01]), weights=st.sampled_from(WEIGHTS),
    capped=st.booleans(), warm=st.booleans(),
)


def _scp_plan_satisfies_eq8(x, y, speed_frac, heading, shrink, weights, capped, warm):
    vel = speed_frac * _SC.v_max * np.array([np.cos(heading), np.sin(heading)])
    problem = _problem(np.array([x, y]), vel, shrink, weights, capped)
    if not warm:
        _SCP_N3.reset()
    res = _SCP_N3.plan(problem)
    assert_plan_satisfies_eq8(_SC, _SCP_N3, problem, res)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(**_PLAN_CASES)
def test_horizon_plan_satisfies_eq8_at_every_step(x, y, speed_frac, heading, shrink, weights, capped, warm):
    """The stored N-step SCP plan satisfies (8) at every step to rounding, not to Clarabel's tolerance."""
    _scp_plan_satisfies_eq8(x, y, speed_frac, heading, shrink, weights, capped, warm)


@pytest.mark.slow
@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(**_PLAN_CASES)
def test_horizon_plan_satisfies_eq8_broad(x, y, speed_frac, heading, shrink, weights, capped, warm):
    _scp_plan_satisfies_eq8(x, y, speed_frac, heading, shrink, weights, capped, warm)


@pytest.mark.parametrize("horizon", [1, 3])
def test_runs_never_end_above_their_start(horizon):
    """From random feasible starts on random beliefs: cost <= cost0, and the J2 phase does improve."""
    rng = np.random.default_rng(5)
    planner = SCPPlanner(_SC, horizon=horizon)
    improved = 0
    for _ in range(6):
        problem = _random_problem(rng)
        v0 = problem.mean[VEL]
        U0, _ = planner._project(rng.uniform(-_SC.a_max, _SC.a_max, (2, horizon)), v0, problem.v_limit)
        run = planner.solve_from(problem, U0)
        assert run.ok, run.status
        assert run.cost <= run.cost0
        assert _eq8_violation_seq(run.U, v0, problem.v_limit) <= FEAS_TOL
        # the reported costs are the horizon objective of the start and of the result
        params = planner._params(problem)
        assert run.cost == pytest.approx(planner._horizon_cost(params, run.U.ravel(order="F")), rel=1e-12)
        if _eq8_violation_seq(U0, v0, problem.v_limit) <= 0.0:
            assert run.cost0 == pytest.approx(planner._horizon_cost(params, U0.ravel(order="F")), rel=1e-12)
        improved += run.cost < run.cost0 - 1e-9 * abs(run.cost0)
    assert improved >= 4  # random starts are far from optimal: the runs move


def test_scp_matches_grid_optimum_and_improves_on_it():
    """Off-grid optimum: strictly better than the paper's 20 x 72 grid and equal to a dense local search."""
    problem = _problem(np.array([10.0, 5.0]), np.array([3.0, 1.0]), 1.0, (1.0, 1.0), False)
    res = _PLANNERS["direct"].plan(problem)
    fine = _FINE.plan(problem)
    assert res.cost < fine.cost - 1e-6
    # independent check: a dense polar grid around the SCP answer finds nothing better
    a = np.clip(res.a + np.linspace(-0.05, 0.05, 41), 0.0, _SC.a_max)
    th = res.theta + np.linspace(-0.02, 0.02, 41)
    best = min(_cost_of(problem, ai, ti) for ai in a for ti in th
               if criteria.next_speed(problem.mean[VEL], accel_vector(ai, ti), _SC.T) <= problem.v_limit)
    assert res.cost <= best + 1e-9 * abs(best)


def test_open_loop_mean_and_j2_match_references():
    """J1's affine mean map and the CasADi J2 (+gradient) agree with the belief model and finite differences."""
    rng = np.random.default_rng(2)
    N = 3
    planner = SCPPlanner(_SC, horizon=N)
    problem = _random_problem(rng, (1.0, 1.0))
    w = rng.uniform(-3, 3, 2 * N)
    mean, _ = build_belief_function(_SC, N)(problem.mean, problem.cov, problem.anchor_state[:2],
                                            w.reshape(2, N, order="F"))
    r = np.asarray(mean)[0:2].ravel(order="F")
    np.testing.assert_allclose(planner._j1_residual(problem.mean, w), r - np.tile(_SC.waypoint, N), rtol=1e-12)
    # greedy: J2 equals the dense numpy predict + update; its gradient equals central differences
    g1 = SCPPlanner(_SC)
    p1 = _random_problem(rng, (0.0, 1.0))
    params = g1._params(p1)
    u = np.array([1.3, -2.1])
    f, grad = g1._merit(params, u, 0.0, 1.0, p1.mean)
    assert f == pytest.approx(_cost_of(p1, float(np.hypot(*u)), float(np.arctan2(u[1], u[0]))), rel=1e-10)
    h = 1e-5
    fd = [(g1._merit(params, u + h * e, 0.0, 1.0, p1.mean)[0] - g1._merit(params, u - h * e, 0.0, 1.0, p1.mean)[0])
          / (2 * h) for e in np.eye(2)]
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)


def test_subproblem_is_dpp_and_is_not_recompiled(monkeypatch):
    """DPP; cvxpy back end: the second solve reuses the cached parametric program (the reduction
    chain's ``apply`` is not called again); direct back end: no cvxpy call at all per solve."""
    planner = SCPPlanner(_SC, horizon=2)
    A = planner._A
    sub = ConvexSubproblem(2, _SC.T, _SC.a_max, A)  # fresh (uncompiled) instance
    assert sub.problem.is_dpp()
    rng = np.random.default_rng(7)

    def theta():
        return ConvexSubproblem.theta(rng.normal(size=4), 1.0, rng.uniform(-5, 5, 2), 20.0, rng.uniform(-1, 1, 4), 2.0)

    applies = []
    chain_cls = type(sub.problem._construct_chain(solver="CLARABEL"))
    original = chain_cls.apply

    def counting_apply(self, *args, **kwargs):
        applies.append(1)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(chain_cls, "apply", counting_apply)
    opts = planner.clarabel_settings
    t1 = theta()
    u1, status = sub.solve(t1, "cvxpy", opts)
    assert status == "optimal" and len(applies) == 1  # the first solve compiles
    prog = sub.problem._cache.param_prog
    assert prog is not None
    t2 = theta()
    u2, status = sub.solve(t2, "cvxpy", opts)
    assert status == "optimal"
    assert len(applies) == 1 and sub.problem._cache.param_prog is prog  # not recompiled
    assert not np.allclose(u1, u2, atol=1e-2)  # the new parameter values were used ...
    # ... and both answers are the direct back end's (an independent Clarabel call on probed data):
    # same objective; the minimiser of a nearly linear objective on a disc is only determined to
    # about sqrt(gap tolerance)
    for t, u in ((t1, u1), (t2, u2)):
        ud, status = sub.solve(t, "direct", opts)
        assert status == "Solved"
        q = t[:4]
        obj = [float(np.sum((A @ x) ** 2) + q @ x) for x in (ud, u)]
        assert obj[0] == pytest.approx(obj[1], abs=1e-8)
        np.testing.assert_allclose(ud, u, atol=1e-3)
    assert sub.builds == 1
    # direct back end in planning: no cvxpy compilation or problem-data call per solve
    planner.plan(_random_problem(rng, (1.0, 1.0)))  # the first use of the shape reads the data maps
    calls = []
    monkeypatch.setattr(type(sub.problem), "get_problem_data", lambda *a, **k: calls.append(1))
    n0 = planner.stats.subproblems
    for _ in range(2):
        assert not planner.plan(_random_problem(rng, (1.0, 1.0))).fallback
    assert calls == [] and planner.stats.subproblems >= n0 + 2 and planner.subproblem.builds == 1


def test_planners_share_one_subproblem_per_shape():
    assert SCPPlanner(_SC).subproblem is _PLANNERS["direct"].subproblem
    assert SCPPlanner(_SC, horizon=2).subproblem is not _PLANNERS["direct"].subproblem


def _check_fallback(planner, problem):
    res = planner.plan(problem)
    assert res.fallback and res.feasible
    _check_eq8(res, problem)
    best = min(_FINE.plan(problem).cost, _COARSE.plan(problem).cost)  # the grid's answer
    assert res.cost == pytest.approx(best, rel=1e-12)
    assert planner.stats.fallbacks == 1 and planner.stats.failures == planner.stats.solves >= 1


def test_subproblem_failure_falls_back_and_is_counted(monkeypatch):
    planner = SCPPlanner(_SC)
    monkeypatch.setattr(planner, "_subproblem", lambda theta: (None, "injected"))
    planner.stats.subproblem_failures = 0
    _check_fallback(planner, _problem(np.array([50.0, 20.0]), np.array([2.0, 4.0]), 1.0, (1.0, 1.0), True))
    assert planner.stats.subproblem_failures == planner.stats.solves


def test_almost_solved_is_retried_at_default_tolerances(monkeypatch):
    """Clarabel stopping "almost solved" at the tight tolerances: one retry at 1e-8, counted, no fallback."""
    planner = SCPPlanner(_SC)
    sub = planner.subproblem
    original = sub.solve
    seen = []

    def flaky(theta, backend, settings):
        seen.append(settings["tol_gap_rel"])
        if settings["tol_gap_rel"] < RETRY_SETTINGS[0]["tol_gap_rel"]:
            return None, "AlmostSolved"
        return original(theta, backend, settings)

    monkeypatch.setattr(sub, "solve", flaky)
    problem = _problem(np.array([50.0, 20.0]), np.array([2.0, 4.0]), 1.0, (1.0, 1.0), True)
    res = planner.plan(problem)
    assert not res.fallback and planner.stats.failures == 0
    assert planner.stats.relaxed == planner.stats.subproblems >= 1 and len(seen) == 2 * planner.stats.subproblems
    _check_eq8(res, problem)
    assert res.cost <= _COARSE.plan(problem).cost


def test_degenerate_speed_limit_subproblem_is_solved():
    """A J1-phase subproblem from a closed-loop mission (seed 52): speed at the limit of (8), cost gradient
    nearly along the velocity. Clarabel stops "almost solved" with and without its default tolerances; the
    retry without equilibration solves it, and the answer satisfies (8) and beats the cone's other points."""
    theta = np.array([-1.833033636131859, 0.009069705890131844, 1.0, 20.004287105640135, 0.016690561388753453,
                      20.0, -0.044337677087042976, 0.5990226616771113, 10.0])
    planner = SCPPlanner(_SC)
    x, status = planner._subproblem(theta)
    assert x is not None and status == "Solved" and planner.stats.relaxed == 1
    q, v0, vlim = theta[:2], theta[3:5], theta[5]
    assert np.hypot(*x) <= _SC.a_max + FEAS_TOL and np.hypot(*(v0 + _SC.T * x)) <= vlim + FEAS_TOL
    # independent check: the objective on a dense polar grid of the feasible set is not lower
    A = planner._A
    rr, tt = np.meshgrid(np.linspace(0, _SC.a_max, 200), np.linspace(-np.pi, np.pi, 721))
    pts = np.stack([rr.ravel() * np.cos(tt.ravel()), rr.ravel() * np.sin(tt.ravel())], axis=1)
    pts = pts[np.hypot(*(v0[:, None] + _SC.T * pts.T)) <= vlim]
    grid_obj = np.sum((pts @ A.T) ** 2, axis=1) + pts @ q
    assert float(np.sum((A @ x) ** 2) + q @ x) <= grid_obj.min() + 1e-9


def test_no_progress_falls_back_and_is_counted(monkeypatch):
    """A merit function that rises in every direction (injected): no step is accepted."""
    planner = SCPPlanner(_SC, max_iter=8)
    original = planner._merit
    start = {}

    def worse(params, w, w1, w2, mean):
        f, g = original(params, w, w1, w2, mean)
        key = start.setdefault("w", w.copy())
        return f + 1e3 * float(np.sum((w - key) ** 2) > 0.0) * (1.0 + float(np.sum((w - key) ** 2))), g

    monkeypatch.setattr(planner, "_merit", worse)
    _check_fallback(planner, _problem(np.array([50.0, 20.0]), np.array([2.0, 4.0]), 1.0, (1.0, 1.0), True))
    assert planner.stats.no_progress == planner.stats.solves and planner.stats.accepted == 0


def test_infeasible_state_brakes():
    """Fast and next to the waypoint under the cap (41): no input satisfies (8)."""
    problem = _problem(_SC.waypoint + np.array([0.5, 0.0]), np.array([0.0, 15.0]), 1.0, (1.0, 0.0), True)
    res = _PLANNERS["direct"].plan(problem)
    assert not res.feasible and not res.fallback
    assert res.a == pytest.approx(_SC.a_max) and res.theta == pytest.approx(-np.pi / 2)


def test_horizon_planner_warm_start():
    planner = make_planner("scp", _SC, 3)
    assert isinstance(planner, SCPPlanner) and planner.name == "scp-N3"
    problem = _problem(np.array([20.0, -10.0]), np.array([8.0, 6.0]), 0.1, (1.0, 1.0), True)
    res = planner.plan(problem)
    _check_eq8(res, problem)
    grid = _COARSE.plan(problem)
    seq = planner._hold_sequence(accel_vector(grid.a, grid.theta), problem.mean[VEL], problem.v_limit)
    assert res.cost <= planner._horizon_cost(planner._params(problem), seq.ravel(order="F")) + 1e-9
    assert planner._prev.shape == (2, 3)
    res2 = planner.plan(problem)  # warm-started from the shifted previous solution
    assert res2.cost <= res.cost * (1 + 1e-9)


def test_invalid_arguments():
    with pytest.raises(ValueError, match="backend"):
        SCPPlanner(_SC, backend="ecos")
    with pytest.raises(ValueError, match="horizon"):
        SCPPlanner(_SC, horizon=0)
    with pytest.raises(ValueError, match="max_iter"):
        SCPPlanner(_SC, max_iter=0)
    with pytest.raises(ValueError, match="init_radius"):
        SCPPlanner(_SC, init_radius=-1.0)
    with pytest.raises(ValueError, match="tol_gapp"):
        SCPPlanner(_SC, clarabel_settings={"tol_gapp": 1e-9})
    with pytest.raises(ValueError, match="move_block"):
        SCPPlanner(_SC.with_planner(move_block=2))


def test_closed_loop_mission():
    sc = _SC.replace(timeout=3.0)
    planner = make_planner("scp", sc)
    r = run_mission(sc, "adaptive", 2, planner=planner)
    assert r.solver == "scp" and r.steps == 30 and r.status == "timeout"
    assert r.fallback_steps == 0 and planner.stats.failures == 0 and planner.stats.steps == 30
    inputs = r.record.input[:-1]
    assert np.all(np.isfinite(inputs)) and np.all(inputs[:, 0] <= sc.a_max + FEAS_TOL)
