"""Constraint (8) once (momp_opt.criteria): the planners' checks call it and keep their results bit for bit.

The references below are the checks the planners made before they called :mod:`momp_opt.criteria`
(copied here): the grid's stacked mask, MoveBlocking's hold test and the NLP / SCP projection of a
plan onto (8) block by block.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import PAPER_SIM, planning_problem

from momp_opt import criteria
from momp_opt.config import load_scenario
from momp_opt.solvers.base import PlanResult
from momp_opt.solvers.blocking import MoveBlocking
from momp_opt.solvers.grid import GridPlanner
from momp_opt.solvers.multistart import PROJECTION_MARGIN, as_applied, project_onto_discs
from momp_opt.solvers.nlp import NLPPlanner

_SC = load_scenario(PAPER_SIM)
_GRID = GridPlanner(_SC)


def _rollout(v0, U, T):
    v, out = np.asarray(v0, dtype=float).copy(), []
    for j in range(U.shape[0]):
        v = v + T * U[j]
        out.append(v)
    return np.array(out)


def test_open_loop_velocities_are_the_rollout_bit_for_bit():
    rng = np.random.default_rng(0)
    for N in (1, 2, 5, 10):
        for _ in range(20):
            v0, U = rng.normal(0, 10, 2), rng.uniform(-5, 5, (N, 2))
            assert np.array_equal(criteria.open_loop_velocities(v0, U, _SC.T), _rollout(v0, U, _SC.T))
    # stacked plans, one velocity per plan or one for all
    V0, U = rng.normal(0, 10, (7, 2)), rng.uniform(-5, 5, (7, 4, 2))
    got = criteria.open_loop_velocities(V0, U, _SC.T)
    assert np.array_equal(got, np.stack([_rollout(V0[i], U[i], _SC.T) for i in range(7)]))
    assert np.array_equal(criteria.open_loop_velocities(V0[0], U, _SC.T)[3], _rollout(V0[0], U[3], _SC.T))


@pytest.mark.parametrize("norm", ["sqrt", "hypot"])
def test_constraint_violation_is_the_loop(norm):
    rng = np.random.default_rng(1)
    hyp = math.hypot if norm == "hypot" else (lambda x, y: float(np.linalg.norm(np.array([[x, y]]), axis=-1)[0]))
    for N in (1, 3, 6):
        for _ in range(50):
            v0, U = rng.normal(0, 12, 2), rng.uniform(-6, 6, (N, 2))
            a = np.array([math.hypot(*u) for u in U])
            vlim = float(rng.uniform(5, 25))
            ref = max(max(a[j] - _SC.a_max, -a[j], hyp(*v) - vlim) for j, v in enumerate(_rollout(v0, U, _SC.T)))
            got = criteria.constraint_violation(a, U, v0, _SC.T, _SC.a_max, vlim, norm)
            assert got == ref
            # one plan goes through float arithmetic, a stack through arrays: the same bits
            stacked = criteria.constraint_violation(a[None], U[None], v0[None], _SC.T, _SC.a_max, vlim, norm)
            assert stacked.shape == (1,) and stacked[0] == got
            vel = criteria.open_loop_velocities(v0, U, _SC.T)
            per_step = criteria.violation_per_step(a, vel, _SC.a_max, vlim, norm)
            assert np.array_equal(per_step, criteria.violation_per_step(a[None], vel[None], _SC.a_max, vlim, norm)[0])
            assert per_step.max() == got
            ok = all(criteria.satisfies_constraints(a[j], U[j], v, _SC.T, _SC.a_max, vlim, norm=norm)
                     for j, v in enumerate(np.vstack([v0, _rollout(v0, U, _SC.T)[:-1]])))
            assert (got <= 0.0) == ok


def test_norms():
    rng = np.random.default_rng(2)
    v, g = rng.normal(0, 20, (1000, 2)), rng.normal(0, 5, (1000, 2))
    w = v + _SC.T * g
    assert np.array_equal(criteria.next_speed(v, g, _SC.T), np.linalg.norm(w, axis=-1))
    assert np.array_equal(criteria.next_speed(v, g, _SC.T, "hypot"), [math.hypot(*x) for x in w])
    with pytest.raises(ValueError, match="norm"):
        criteria.next_speed(v, g, _SC.T, "l1")


def _problem(rng, near_limit):
    speed_frac = rng.uniform(0.97, 1.03) if near_limit else rng.uniform(0, 1)
    heading = rng.uniform(-np.pi, np.pi)
    vel = speed_frac * _SC.v_max * np.array([np.cos(heading), np.sin(heading)])
    return planning_problem(_SC, rng.uniform(-50, 450, 2), vel, 1.0, (1.0, 1.0), bool(rng.integers(2)))


def test_grid_mask_is_bit_identical():
    """The stacked mask (lockstep engine) and the one-problem mask are the explicit formula they were."""
    rng = np.random.default_rng(3)
    problems = [_problem(rng, near) for near in [True] * 30 + [False] * 10]
    mean = np.stack([p.mean for p in problems])
    v_limit = np.array([p.v_limit for p in problems])
    vx = mean[:, 2:3] + _GRID._T_g[0]
    vy = mean[:, 3:4] + _GRID._T_g[1]
    ref = np.sqrt(vx * vx + vy * vy) <= v_limit[:, None]
    got = _GRID._feasible_stacked(mean, v_limit)
    assert np.array_equal(got, ref) and 0 < ref.sum() < ref.size
    for i, p in enumerate(problems):
        old = np.linalg.norm(p.mean[2:4] + _SC.T * _GRID.accel, axis=-1) <= p.v_limit
        assert np.array_equal(_GRID.feasible(p), old) and np.array_equal(old, ref[i])


def test_move_blocking_hold_check_is_unchanged():
    """Same decisions as before on held inputs near the limits. (The old test took the norm of a 1-D
    vector, np.linalg.norm's BLAS dot, which can round the last bit differently from
    sqrt(v_x^2 + v_y^2): the two could disagree only for a speed within an ulp of v_limit.)"""
    rng = np.random.default_rng(4)
    mb = MoveBlocking(_GRID, 3, _SC.T, _SC.a_max)
    for _ in range(300):
        p = _problem(rng, True)
        a, th = float(rng.uniform(0, _SC.a_max * 1.01)), float(rng.uniform(-np.pi, np.pi))
        mb._held, mb._w1 = PlanResult(a, th, 0.0), p.w1
        u = np.array([a * math.cos(th), a * math.sin(th)])
        old = a <= _SC.a_max and float(np.linalg.norm(p.mean[2:4] + _SC.T * u)) <= p.v_limit
        assert mb._admissible(p) == old


def _old_project(planner, U, v0, v_limit):
    """The projection as NLPPlanner._project made it before (8) moved to criteria."""
    def block_violation(u, v, T, steps, a_max, v_limit):
        worst = math.hypot(u[0], u[1]) - a_max
        for _ in range(steps):
            v = v + T * u
            worst = max(worst, math.hypot(v[0], v[1]) - v_limit)
        return worst

    sc = planner.scenario
    T, a_max, K = sc.T, sc.a_max, planner.move_block
    U = np.asarray(U, dtype=float)
    out = np.empty_like(U)
    v = np.asarray(v0, dtype=float).copy()
    worst = 0.0
    shrink = 1.0 - PROJECTION_MARGIN
    for j0 in range(0, U.shape[1], K):
        L = min(K, U.shape[1] - j0)
        u = U[:, j0].copy()
        if block_violation(u, v, T, L, a_max, v_limit) > 0.0:
            centres = [np.zeros(2), -v / T, -v / (L * T)]
            radii = [shrink * a_max, shrink * v_limit / T, shrink * v_limit / (L * T)]
            p = project_onto_discs(u, centres[: 3 if L > 1 else 2], radii[: 3 if L > 1 else 2])
            if p is not None:
                u = as_applied(p)
        worst = max(worst, block_violation(u, v, T, L, a_max, v_limit))
        for j in range(j0, j0 + L):
            out[:, j] = u
            v = v + T * u
    return out, float(worst)


@pytest.mark.parametrize("horizon,block", [(1, 1), (4, 1), (5, 2), (6, 3)])
def test_plan_projection_is_bit_identical(horizon, block):
    planner = NLPPlanner(_SC, "sqp", horizon, move_block=block)
    rng = np.random.default_rng(5 + horizon)
    for i in range(200):
        v0 = rng.uniform(0.9, 1.05) * _SC.v_max * np.array([math.cos(t := rng.uniform(-3, 3)), math.sin(t)])
        v_limit = float(rng.uniform(10, _SC.v_max))
        Ub = rng.uniform(-1.1, 1.1, (2, planner.n_blocks)) * _SC.a_max
        if i % 4 == 0:  # a solver output on the speed limit of (8): the check decides at the last ulp
            Ub[:, 0] = (v_limit * (v0 / np.linalg.norm(v0)) - v0) / _SC.T
        U = planner._expand(Ub)
        got, ref = planner._project(U, v0, v_limit), _old_project(planner, U, v0, v_limit)
        assert np.array_equal(got[0], ref[0]) and got[1] == ref[1]
