"""NLP planners (momp_opt.solvers.nlp): constraints (8), never worse than the coarse grid, fallback, closed loop."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PAPER_SIM, assert_plan_satisfies_eq8, planning_problem
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from momp_opt import belief, criteria
from momp_opt.config import load_scenario
from momp_opt.mission import run_mission
from momp_opt.models import POS, SystemModel, accel_vector
from momp_opt.solvers.grid import GridPlanner
from momp_opt.solvers.nlp import FEAS_TOL, NLPPlanner, project_onto_discs

_SC = load_scenario(PAPER_SIM)
_MODEL = SystemModel.from_scenario(_SC)
_R = np.diag(_SC.measurement_variances)
_PLANNERS = {"ipopt": NLPPlanner(_SC, "ipopt"), "sqp": NLPPlanner(_SC, "sqp")}
_COARSE = GridPlanner(_SC, n_accel=5, n_heading=24)
_FINE = GridPlanner(_SC)
WEIGHTS = [(1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]


def _problem(pos, vel, shrink, weights, capped, anchor_shift=(0.0, 0.0)):
    return planning_problem(_SC, pos, vel, shrink, weights, capped, anchor_shift)


def _cost_of(problem, a, theta):
    """w1 J1 + w2 J2 at (a, theta) through the dense numpy reference."""
    x_pred, P = belief.predict_update_covariance(_MODEL, problem.mean, problem.cov, a, theta, problem.anchor_state, _R)
    j1 = float(np.sum((x_pred[:2] - _SC.waypoint) ** 2))
    return problem.w1 * j1 + (problem.w2 * float(np.trace(P[POS, POS])) if problem.w2 else 0.0)


def _check_eq8(res, problem):
    v = problem.mean[2:4]
    if res.feasible:
        assert res.a <= _SC.a_max + FEAS_TOL
        assert criteria.next_speed(v, accel_vector(res.a, res.theta), _SC.T) <= problem.v_limit + FEAS_TOL
        assert np.isfinite(res.cost)
    else:  # only when no input can satisfy (8): even the hardest brake leaves the speed above the limit
        assert (res.a, res.theta) == criteria.braking_input(v, _SC.T, _SC.a_max)
        assert np.linalg.norm(v) - _SC.T * _SC.a_max > problem.v_limit
        assert np.isnan(res.cost)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    x=st.floats(-100.0, 500.0),
    y=st.floats(-100.0, 400.0),
    speed_frac=st.floats(0.0, 1.0),
    heading=st.floats(-np.pi, np.pi),
    shrink=st.sampled_from([1.0, 0.1, 0.01]),
    weights=st.sampled_from(WEIGHTS),
    capped=st.booleans(),
    solver=st.sampled_from(["ipopt", "sqp"]),
)
def test_output_satisfies_eq8_and_beats_coarse_grid(x, y, speed_frac, heading, shrink, weights, capped, solver):
    vel = speed_frac * _SC.v_max * np.array([np.cos(heading), np.sin(heading)])
    problem = _problem(np.array([x, y]), vel, shrink, weights, capped)
    planner = _PLANNERS[solver]
    planner.reset()
    res = planner.plan(problem)
    _check_eq8(res, problem)
    grid = _COARSE.plan(problem)
    if grid.feasible:
        assert res.feasible
        assert res.cost <= grid.cost + 1e-9
    if res.feasible:  # the reported cost is the cost of the returned input
        assert res.cost == pytest.approx(_cost_of(problem, res.a, res.theta), rel=1e-9)



# ---------------------------------------------------------------------------- N-step plans and (8)

_HORIZON = {"ipopt-N3": NLPPlanner(_SC, "ipopt", 3), "sqp-N4": NLPPlanner(_SC, "sqp", 4)}
_PLAN_CASES = dict(
    x=st.floats(-100.0, 500.0), y=st.floats(-100.0, 400.0), speed_frac=st.floats(0.0, 1.05),
    heading=st.floats(-np.pi, np.pi), shrink=st.sampled_from([1.0, 0.01]), weights=st.sampled_from(WEIGHTS),
    capped=st.booleans(), planner=st.sampled_from(sorted(_HORIZON)), warm=st.booleans(),
)


def _horizon_plan_satisfies_eq8(x, y, speed_frac, heading, shrink, weights, capped, planner, warm):
    vel = speed_frac * _SC.v_max * np.array([np.cos(heading), np.sin(heading)])
    problem = _problem(np.array([x, y]), vel, shrink, weights, capped)
    planner = _HORIZON[planner]
    if not warm:
        planner.reset()  # otherwise the previous example's plan is a (generally infeasible) warm start
    res = planner.plan(problem)
    assert_plan_satisfies_eq8(_SC, planner, problem, res)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(**_PLAN_CASES)
def test_horizon_plan_satisfies_eq8_at_every_step(x, y, speed_frac, heading, shrink, weights, capped, planner, warm):
    """The stored N-step plan, not only u_0, satisfies (8) along its open-loop velocity (rounding only)."""
    _horizon_plan_satisfies_eq8(x, y, speed_frac, heading, shrink, weights, capped, planner, warm)


@pytest.mark.slow
@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(**_PLAN_CASES)
def test_horizon_plan_satisfies_eq8_broad(x, y, speed_frac, heading, shrink, weights, capped, planner, warm):
    _horizon_plan_satisfies_eq8(x, y, speed_frac, heading, shrink, weights, capped, planner, warm)


def test_projection_repairs_a_solver_output_at_the_constraint():
    """A solver iterate a hair outside (8) (a feasibility tolerance) is moved inside, not accepted as is."""
    planner = _HORIZON["sqp-N4"]
    v0 = np.array([19.0, 0.0])
    # u = (a_max (1 + 1e-9), 0) then a last step that would end at 20 + 1e-8 m/s
    U = np.array([[_SC.a_max * (1 + 1e-9), 0.0, 0.0, (20.0 + 1e-8 - 19.0 - _SC.T * _SC.a_max * (1 + 1e-9)) / _SC.T],
                  [0.0, 0.0, 0.0, 0.0]])
    P, worst = planner._project(U, v0, 20.0)
    v = v0 + _SC.T * np.cumsum(P, axis=1).T
    assert worst <= 0.0 and np.all(np.hypot(P[0], P[1]) <= _SC.a_max) and np.all(np.hypot(v[:, 0], v[:, 1]) <= 20.0)
    assert np.allclose(P, U, atol=1e-6)  # a projection: the plan barely moves
    assert np.array_equal(P[:, 1:3], U[:, 1:3])  # inputs that satisfy (8) are kept bit for bit


_DISC_CASES = dict(
    u=st.tuples(st.floats(-20, 20), st.floats(-20, 20)),
    discs=st.lists(st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(0.0, 12.0)), min_size=1, max_size=3),
)


@settings(max_examples=60, deadline=None)
@given(**_DISC_CASES)
def test_project_onto_discs_is_the_euclidean_projection(u, discs):
    """Against an independent conic solve (cvxpy + Clarabel) of min ||p - u|| s.t. p in every disc."""
    _check_disc_projection(u, discs)


@pytest.mark.slow
@settings(max_examples=2000, deadline=None)
@given(**_DISC_CASES)
def test_project_onto_discs_broad(u, discs):
    _check_disc_projection(u, discs)


def _check_disc_projection(u, discs):
    import cvxpy as cp

    u = np.array(u)
    centres, radii = [np.array(d[:2]) for d in discs], [d[2] for d in discs]
    p = project_onto_discs(u, centres, radii)
    q = cp.Variable(2)
    prob = cp.Problem(cp.Minimize(cp.norm(q - u)), [cp.norm(q - c) <= r for c, r in zip(centres, radii, strict=True)])
    prob.solve(solver=cp.CLARABEL)
    if p is None:
        # empty intersection (up to the conic solver's tolerance on tangent discs)
        assert prob.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE) or min(
            r1 + r2 - np.linalg.norm(c1 - c2) for c1, r1 in zip(centres, radii, strict=True)
            for c2, r2 in zip(centres, radii, strict=True)) < 1e-6
        return
    for c, r in zip(centres, radii, strict=True):  # to rounding: 1e-12 relative to the magnitudes involved
        assert np.linalg.norm(p - c) <= r + 1e-11 * (r + np.linalg.norm(c) + np.linalg.norm(p))
    assert prob.status == cp.OPTIMAL
    assert np.linalg.norm(p - u) <= prob.value + 1e-6  # in every disc and no farther than the optimum


@pytest.mark.parametrize("solver", ["ipopt", "sqp"])
@pytest.mark.parametrize("weights", WEIGHTS)
def test_greedy_cost_not_above_coarse_grid(solver, weights):
    """Random beliefs (seeded), warm start carried across them as in closed loop."""
    rng = np.random.default_rng(11)
    planner = _PLANNERS[solver]
    planner.reset()
    for _ in range(4):
        problem = _problem(rng.uniform(-50, 450, 2), rng.uniform(-10, 10, 2), rng.choice([1.0, 0.05]), weights,
                           bool(rng.integers(2)), rng.normal(0, 5, 2))
        res = planner.plan(problem)
        grid = _COARSE.plan(problem)
        _check_eq8(res, problem)
        assert grid.feasible and res.feasible
        assert res.cost <= grid.cost + 1e-9


def test_nlp_improves_on_grid_somewhere():
    """The continuous optimum is typically off the grid: strictly better than the paper's fine grid."""
    problem = _problem(np.array([10.0, 5.0]), np.array([3.0, 1.0]), 1.0, (1.0, 1.0), False)
    res = _PLANNERS["ipopt"].plan(problem)
    assert res.cost < _FINE.plan(problem).cost - 1e-6
    sqp = _PLANNERS["sqp"].plan(problem)
    assert sqp.cost == pytest.approx(res.cost, rel=1e-9)


class _Raising:
    def __call__(self, **kwargs):
        raise RuntimeError("injected solver failure")

    def stats(self):
        return {"success": True}


class _NaN:
    def __init__(self, success=True):
        self.success = success

    def __call__(self, x0, **kwargs):
        x = np.full_like(np.asarray(x0, dtype=float), np.nan) if self.success else np.asarray(x0) * 0.5
        return {"x": x, "f": np.nan if self.success else 1.0}

    def stats(self):
        return {"success": False if not self.success else True, "return_status": "injected"}


@pytest.mark.parametrize("fake", [_Raising(), _NaN(), _NaN(success=False)], ids=["raise", "nan", "no-success"])
def test_solver_failure_falls_back_to_grid(monkeypatch, fake):
    planner = NLPPlanner(_SC, "ipopt")
    monkeypatch.setattr(planner, "_solver", fake)
    problem = _problem(np.array([50.0, 20.0]), np.array([2.0, 4.0]), 1.0, (1.0, 1.0), True)
    res = planner.plan(problem)
    assert res.fallback and res.feasible
    _check_eq8(res, problem)
    # the grid's answer: the better of the scenario's grid and the coarse grid
    best = min(_FINE.plan(problem).cost, _COARSE.plan(problem).cost)
    assert res.cost == pytest.approx(best, rel=1e-12)
    assert planner.stats.fallbacks == 1 and planner.stats.failures == planner.stats.solves >= 1


def test_infeasible_state_brakes():
    """Fast and next to the waypoint under the cap (41): no input satisfies (8), as in test_planner."""
    problem = _problem(_SC.waypoint + np.array([0.5, 0.0]), np.array([0.0, 15.0]), 1.0, (1.0, 0.0), True)
    for planner in _PLANNERS.values():
        res = planner.plan(problem)
        assert not res.feasible and not res.fallback
        assert res.a == pytest.approx(_SC.a_max) and res.theta == pytest.approx(-np.pi / 2)
        _check_eq8(res, problem)


def test_only_braking_region_feasible():
    """Speed just above the limit, -v between two grid headings: no coarse-grid input satisfies (8), braking does."""
    heading = np.deg2rad(7.5)  # the coarse headings are 15 deg apart, -v is 7.5 deg off the nearest ones
    vel = 20.498 * np.array([np.cos(heading), np.sin(heading)])  # v - T a_max = 19.998 m/s <= v_max
    problem = _problem(np.array([100.0, 50.0]), vel, 1.0, (1.0, 1.0), False)
    assert not _COARSE.plan(problem).feasible
    for planner in _PLANNERS.values():
        res = planner.plan(problem)
        assert res.feasible
        _check_eq8(res, problem)


def test_horizon_planner():
    planner = NLPPlanner(_SC, "ipopt", horizon=3)
    assert planner.name == "ipopt-N3"
    problem = _problem(np.array([20.0, -10.0]), np.array([8.0, 6.0]), 0.1, (1.0, 1.0), True)
    res = planner.plan(problem)
    _check_eq8(res, problem)
    # never worse than the coarse grid's best candidate held over the horizon
    grid = _COARSE.plan(problem)
    seq = planner._hold_sequence(accel_vector(grid.a, grid.theta), problem.mean[2:4], problem.v_limit)
    assert res.cost <= float(planner._cost_fn(planner._params(problem), seq.ravel(order="F"))) + 1e-9
    assert planner._prev.shape == (2, 3)
    res2 = planner.plan(problem)  # warm-started from the shifted previous solution
    assert res2.cost <= res.cost * (1 + 1e-9)


def test_invalid_arguments():
    with pytest.raises(ValueError):
        NLPPlanner(_SC, "snopt")
    with pytest.raises(ValueError):
        NLPPlanner(_SC, "ipopt", horizon=0)


def test_closed_loop_mission():
    sc = _SC.replace(timeout=3.0)
    planner = NLPPlanner(sc, "ipopt")
    r = run_mission(sc, "adaptive", 2, planner=planner)
    assert r.solver == "ipopt"
    assert r.steps == 30 and r.status == "timeout"
    assert r.fallback_steps == 0
    inputs = r.record.input[:-1]
    assert np.all(np.isfinite(inputs)) and np.all(inputs[:, 0] <= sc.a_max + FEAS_TOL)
    assert planner.stats.steps == 30 and planner.stats.failures == 0


@pytest.mark.parametrize("solver", ["ipopt", "sqp"])
def test_coasting_optimum_at_zero_input(solver):
    """At the waypoint at rest J1 is minimal at u = 0, where Q_c is smoothed: the coast is returned."""
    problem = _problem(_SC.waypoint.copy(), np.zeros(2), 0.1, (1.0, 0.0), True)
    res = _PLANNERS[solver].plan(problem)
    _check_eq8(res, problem)
    assert res.cost <= 1e-9 and res.a <= 1e-3


@pytest.mark.parametrize("fake", [_Raising(), _NaN()], ids=["raise", "nan"])
def test_j1_phase_solver_failure_falls_back(monkeypatch, fake):
    """w2 = 0 uses the separate J1-only solver; its failure also falls back to the grid and is counted."""
    planner = NLPPlanner(_SC, "sqp", horizon=2)
    monkeypatch.setattr(planner, "_solver_j1", fake)
    problem = _problem(np.array([50.0, 20.0]), np.array([2.0, 4.0]), 1.0, (1.0, 0.0), True)
    res = planner.plan(problem)
    assert res.fallback and res.feasible
    _check_eq8(res, problem)
    assert planner.stats.fallbacks == 1 and planner.stats.failures == planner.stats.solves >= 1
    # the general solver is untouched: a J2 problem solves normally
    res2 = planner.plan(_problem(np.array([50.0, 20.0]), np.array([2.0, 4.0]), 1.0, (0.0, 1.0), True))
    assert not res2.fallback and planner.stats.fallbacks == 1


def test_j1_only_solver_matches_general_solver():
    """With w2 = 0 the J1-only NLP and the general NLP (J2 weighted by zero) give the same plan."""
    problem = _problem(np.array([30.0, -40.0]), np.array([5.0, -2.0]), 1.0, (1.0, 0.0), True)
    planner = NLPPlanner(_SC, "ipopt", horizon=3, max_iter=200, accept_capped=False, warm_start=False)
    starts = planner._blocks(planner._hold_sequence(np.array([1.0, 1.0]), problem.mean[2:4], problem.v_limit))
    params = planner._params(problem)
    U1 = planner._nlp_solve(starts.ravel(order="F"), params, j1_only=True)
    U2 = planner._nlp_solve(starts.ravel(order="F"), params, j1_only=False)
    assert U1 is not None and U2 is not None
    c1 = float(planner._cost_fn(params, U1.ravel(order="F")))
    c2 = float(planner._cost_fn(params, U2.ravel(order="F")))
    assert c1 == pytest.approx(c2, rel=1e-7)


def test_iteration_cap_counted_and_guarded():
    """A capped solve is used (counted as capped, not a failure) only with accept_capped; it never beats (8)."""
    problem = _problem(np.array([20.0, -10.0]), np.array([8.0, 6.0]), 0.1, (0.0, 1.0), True)
    capped = NLPPlanner(_SC, "sqp", horizon=3, max_iter=1, accept_capped=True)
    res = capped.plan(problem)
    _check_eq8(res, problem)
    assert capped.stats.capped >= 1 and capped.stats.failures == 0 and not res.fallback
    grid = _COARSE.plan(problem)
    seq = capped._hold_sequence(accel_vector(grid.a, grid.theta), problem.mean[2:4], problem.v_limit)
    assert res.cost <= float(capped._cost_fn(capped._params(problem), seq.ravel(order="F"))) + 1e-9
    strict = NLPPlanner(_SC, "sqp", horizon=3, max_iter=1, accept_capped=False)
    res = strict.plan(problem)
    assert res.fallback and strict.stats.failures == strict.stats.solves and strict.stats.fallbacks == 1
    _check_eq8(res, problem)


def test_horizon_defaults_are_real_time():
    from momp_opt.solvers.nlp import RTI_MAX_ITER

    p1, p5 = _PLANNERS["sqp"], NLPPlanner(_SC, "sqp", horizon=5)
    assert p1.max_iter > RTI_MAX_ITER and not p1.accept_capped and p1.warm_grid_starts == 0
    assert p5.max_iter == RTI_MAX_ITER and p5.accept_capped and p5.warm_grid_starts == 0


def test_compiled_objective_matches_sx(tmp_path, monkeypatch):
    """jit=True (generated C, cached on disk) plans the same inputs as the SX virtual machine."""
    monkeypatch.setenv("MOMP_JIT_CACHE", str(tmp_path))
    jit = NLPPlanner(_SC, "sqp", horizon=1, jit=True)
    libs = list(tmp_path.glob("*.so"))
    assert len(libs) == 1
    sx = NLPPlanner(_SC, "sqp", horizon=1, jit=False)
    rng = np.random.default_rng(5)
    for _ in range(3):
        problem = _problem(rng.uniform(-50, 450, 2), rng.uniform(-10, 10, 2), 0.1, (0.0, 1.0), False)
        a, b = jit.plan(problem), sx.plan(problem)
        assert a.cost == pytest.approx(b.cost, rel=1e-9)
        assert a.a == pytest.approx(b.a, abs=1e-6) and a.theta == pytest.approx(b.theta, abs=1e-6)
    again = NLPPlanner(_SC, "sqp", horizon=1, jit=True)  # loaded from the cache, nothing recompiled
    assert list(tmp_path.glob("*.so")) == libs and again.jit


def test_compiled_objective_with_exact_hessian(tmp_path, monkeypatch):
    """MOMP_NLP_JIT=1 with greedy IPOPT (exact Hessian by default): the compiled library carries the
    second derivatives the Hessian of the Lagrangian needs, and the plans are those of the SX solver."""
    monkeypatch.setenv("MOMP_JIT_CACHE", str(tmp_path))
    monkeypatch.setenv("MOMP_NLP_JIT", "1")
    jit = NLPPlanner(_SC, "ipopt")
    assert jit.jit and jit.hessian == "exact"
    libs = sorted(tmp_path.glob("*.so"))
    assert len(libs) == 1
    sx = NLPPlanner(_SC, "ipopt", jit=False)
    rng = np.random.default_rng(7)
    for _ in range(3):
        problem = _problem(rng.uniform(-50, 450, 2), rng.uniform(-10, 10, 2), 0.1, (0.0, 1.0), False)
        a, b = jit.plan(problem), sx.plan(problem)
        assert a.cost == pytest.approx(b.cost, rel=1e-9)
        assert a.a == pytest.approx(b.a, abs=1e-6) and a.theta == pytest.approx(b.theta, abs=1e-6)
    assert jit.stats.failures == 0 and jit.stats.solves >= 3 and jit.stats.grid_wins < 3  # the NLP did solve
    # the first-order library (limited-memory Hessian) is a separate file; the second-order one is reused
    NLPPlanner(_SC, "sqp", jit=True)
    NLPPlanner(_SC, "ipopt", jit=True)
    assert len(list(tmp_path.glob("*.so"))) == 2 and set(libs) <= set(tmp_path.glob("*.so"))
