"""User code plugs a planner into the registry and flies it: make_planner, run_mission, Monte Carlo."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from momp_opt import criteria
from momp_opt.mission import run_mission
from momp_opt.models import SystemModel
from momp_opt.registry import PLANNERS
from momp_opt.solvers import base
from momp_opt.solvers.base import make_planner, planner_names, register_planner
from momp_opt.study import run_monte_carlo

PLUGINS = Path(__file__).parent / "plugins"


@pytest.fixture
def toy(monkeypatch):
    monkeypatch.syspath_prepend(str(PLUGINS))
    monkeypatch.setenv("PYTHONPATH", str(PLUGINS))  # for worker processes started fresh
    import toy_planner

    yield toy_planner
    PLANNERS.unregister("toy")
    sys.modules.pop("toy_planner", None)


def test_a_registered_planner_is_reachable_by_name(toy, short_sc):
    assert "toy" in planner_names() and base.SOLVER_NAMES[-1] == "toy"
    assert planner_names()[:4] == ("grid", "ipopt", "sqp", "scp")
    model = SystemModel.from_scenario(short_sc)
    planner = make_planner("toy", short_sc, model=model)
    assert isinstance(planner, toy.ToyPlanner) and planner.model is model
    with pytest.raises(ValueError, match="toy planner is greedy"):
        make_planner("toy", short_sc, 2)


def test_a_registered_planner_flies_a_mission(toy, paper_sc):
    sc = paper_sc.replace(timeout=20.0)
    r = run_mission(sc, "adaptive", 0, planner=make_planner("toy", sc))
    assert r.solver == "toy" and r.steps > 0 and r.fallback_steps == 0
    rec = r.record
    a, th = rec.input[:-1, 0], rec.input[:-1, 1]
    g = np.stack([a * np.cos(th), a * np.sin(th)], axis=-1)
    for k in np.flatnonzero(rec.feasible[:-1]):  # the inputs it chose satisfy (8) under the cap (41)
        v_limit = criteria.speed_cap(rec.estimate[k, :2], sc.waypoint, sc.a_max, sc.v_max)
        assert criteria.satisfies_constraints(a[k], g[k], rec.estimate[k, 2:4], sc.T, sc.a_max, v_limit, tol=1e-9)
    # it heads for the waypoint: closer at the end than at the start
    assert np.linalg.norm(rec.truth[-1, :2] - sc.waypoint) < np.linalg.norm(rec.truth[0, :2] - sc.waypoint)


def test_a_registered_planner_flies_through_monte_carlo(toy, short_sc):
    sc = short_sc.replace(timeout=3.0)
    res = run_monte_carlo(sc, ["naive", "adaptive"], runs=2, seed=0, jobs=2, solver="toy", progress=False,
                          plugins=["toy_planner"])
    assert res.summary["solver"] == "toy"
    assert len(res.rows) == 4 and all(row["status"] in ("declared", "timeout") for row in res.rows)


def test_register_planner_rules():
    with pytest.raises(ValueError, match="already registered"):
        register_planner("grid", lambda *a, **k: None)
    with pytest.raises(ValueError, match="unknown name 'nope'.*registered: grid, ipopt, sqp, scp"):
        make_planner("nope", None)
    with pytest.raises(ValueError, match="horizon"):
        make_planner("grid", None, 0)
