"""[planner.nlp] / [planner.scp]: defaults, validation with dotted paths, round trips, reaching the planners."""

from __future__ import annotations

import copy
import dataclasses
import inspect

import pytest
from conftest import PAPER_SIM

from momp_opt.config import (
    ConfigError,
    NLPSettings,
    SCPSettings,
    load_scenario,
    load_scenario_with,
    scenario_from_dict,
    scenario_to_dict,
)
from momp_opt.models import SystemModel
from momp_opt.solvers.base import make_planner
from momp_opt.solvers.blocking import MoveBlocking
from momp_opt.solvers.jit import JIT_ENV, jit_enabled
from momp_opt.solvers.nlp import NLPPlanner
from momp_opt.solvers.scp import SCPPlanner

_SC = load_scenario(PAPER_SIM)


def _defaults(cls) -> dict:
    return {k: p.default for k, p in inspect.signature(cls.__init__).parameters.items()
            if p.default is not inspect.Parameter.empty}


@pytest.mark.parametrize("settings,planner", [(NLPSettings, NLPPlanner), (SCPSettings, SCPPlanner)])
def test_defaults_are_the_constructor_defaults(settings, planner):
    ctor = _defaults(planner)
    for f in dataclasses.fields(settings):
        expected = ctor[f.name]
        got = getattr(settings(), f.name)
        if f.name == "hessian":
            assert ctor[f.name] is None and got == "auto"  # None = "auto" in the constructor
        elif f.name == "warm_grid_starts":
            assert ctor[f.name] is None and got == 0  # the constructor's None means 0
        elif f.name == "jit":
            assert ctor[f.name] is None and got is False  # None: the environment variable, else off
        else:
            assert got == expected, f.name


def test_default_document_has_no_solver_tables():
    """The document (hence the config hash) of a scenario on default solver settings is unchanged."""
    doc = scenario_to_dict(_SC)
    assert "nlp" not in doc["planner"] and "scp" not in doc["planner"]
    assert scenario_from_dict(doc).planner == _SC.planner


def test_round_trip_of_changed_fields(raw):
    raw["planner"] = {"nlp": {"max_iter": 20, "coarse_grid": [4, 12], "hessian": "exact", "jit": True},
                      "scp": {"backend": "cvxpy", "init_radius": 2.5, "ftol_rel": 0.0}}
    sc = scenario_from_dict(raw)
    assert sc.planner.nlp == NLPSettings(max_iter=20, coarse_grid=(4, 12), hessian="exact", jit=True)
    assert sc.planner.scp == SCPSettings(backend="cvxpy", init_radius=2.5, ftol_rel=0.0)
    doc = scenario_to_dict(sc)
    assert doc["planner"]["nlp"] == {"coarse_grid": [4, 12], "hessian": "exact", "max_iter": 20, "jit": True}
    assert doc["planner"]["scp"] == {"backend": "cvxpy", "init_radius": 2.5, "ftol_rel": 0.0}
    again = scenario_from_dict(copy.deepcopy(doc))
    assert again.planner == sc.planner and scenario_to_dict(again) == doc


@pytest.mark.parametrize("table,field,value,message", [
    ("nlp", "n_starts", 0, "must be >= 1"),
    ("nlp", "warm_grid_starts", -1, "must be >= 0"),
    ("nlp", "coarse_grid", [5], "two integers"),
    ("nlp", "coarse_grid", "5x24", "two integers"),
    ("nlp", "coarse_grid[0]", [1, 24], "must be >= 2"),
    ("nlp", "coarse_grid[1]", [5, 2.5], "must be an integer"),
    ("nlp", "coarse_grid[1]", [3, 40000], "exceeds the limit"),
    ("nlp", "hessian", "bfgs", "must be one of"),
    ("nlp", "warm_start", 1, "must be true or false"),
    ("nlp", "max_iter", 0, "must be >= 1"),
    ("nlp", "accept_capped", "yes", "must be true or false"),
    ("nlp", "jit", "1", "must be true or false"),
    ("nlp", "solver_options", {}, "unknown key"),
    ("scp", "n_starts", 0, "must be >= 1"),
    ("scp", "backend", "ecos", "must be one of"),
    ("scp", "max_iter", 1.5, "must be an integer"),
    ("scp", "init_radius", 0.0, "must be positive"),
    ("scp", "min_radius", -1e-9, "must be non-negative"),
    ("scp", "ftol_abs", float("inf"), "must be finite"),
    ("scp", "ftol_rel", True, "must be a number"),
])
def test_bad_values_name_the_dotted_field(raw, table, field, value, message):
    key = field.partition("[")[0]
    raw["planner"] = {table: {key: value}}
    with pytest.raises(ConfigError, match=message) as err:
        scenario_from_dict(raw)
    assert err.value.field_path == f"planner.{table}.{field}"


def test_a_solver_table_must_be_a_table(raw):
    raw["planner"] = {"nlp": 3}
    with pytest.raises(ConfigError) as err:
        scenario_from_dict(raw)
    assert err.value.field_path == "planner.nlp"


def test_set_reaches_the_solver_tables():
    sc = load_scenario_with(PAPER_SIM, ["planner.nlp.max_iter=7", "planner.scp.backend=cvxpy"])
    assert sc.planner.nlp.max_iter == 7 and sc.planner.scp.backend == "cvxpy"
    with pytest.raises(ConfigError) as err:
        load_scenario_with(PAPER_SIM, ["planner.nlp.max_iter=0"])
    assert err.value.field_path == "planner.nlp.max_iter"


def test_with_planner_merges_or_replaces_a_table():
    sc = _SC.with_planner(nlp={"max_iter": 20})
    assert sc.planner.nlp == NLPSettings(max_iter=20)
    sc = sc.with_planner(nlp={"n_starts": 3})
    assert sc.planner.nlp == NLPSettings(max_iter=20, n_starts=3)
    assert sc.with_planner(nlp=NLPSettings()).planner.nlp == NLPSettings()
    with pytest.raises(ConfigError, match="planner.scp.max_iter"):
        _SC.with_planner(scp={"max_iter": 0})


def test_make_planner_reads_the_nlp_settings(monkeypatch):
    monkeypatch.delenv(JIT_ENV, raising=False)
    sc = _SC.with_planner(nlp={"n_starts": 3, "warm_grid_starts": 1, "coarse_grid": [4, 12], "hessian": "exact",
                               "warm_start": False, "max_iter": 7, "accept_capped": False})
    p = make_planner("sqp", sc, 3)
    assert isinstance(p, NLPPlanner) and p.name == "sqp-N3"
    assert (p.n_starts, p.warm_grid_starts, p.coarse.n_candidates, p.hessian, p.warm_start, p.max_iter,
            p.accept_capped, p.jit) == (3, 1, 1 + 3 * 12, "exact", False, 7, False, False)
    d = make_planner("ipopt", _SC, 2)  # defaults: as the constructor's
    ref = NLPPlanner(_SC, "ipopt", 2)
    assert (d.n_starts, d.warm_grid_starts, d.coarse.n_candidates, d.hessian, d.max_iter, d.accept_capped) == (
        ref.n_starts, ref.warm_grid_starts, ref.coarse.n_candidates, ref.hessian, ref.max_iter, ref.accept_capped)
    blocked = make_planner("sqp", sc.with_planner(move_block=2), 4)
    assert isinstance(blocked, MoveBlocking) and blocked.planner.move_block == 2


def test_make_planner_reads_the_scp_settings():
    sc = _SC.with_planner(scp={"n_starts": 2, "coarse_grid": [3, 8], "warm_start": False, "backend": "cvxpy",
                               "max_iter": 5, "init_radius": 1.5, "min_radius": 1e-6, "ftol_abs": 1e-7,
                               "ftol_rel": 1e-10})
    p = make_planner("scp", sc, 2)
    assert isinstance(p, SCPPlanner) and p.name == "scp-N2"
    assert (p.n_starts, p.coarse.n_candidates, p.warm_start, p.backend, p.max_iter, p.init_radius, p.min_radius,
            p.ftol_abs, p.ftol_rel) == (2, 1 + 2 * 8, False, "cvxpy", 5, 1.5, 1e-6, 1e-7, 1e-10)
    d, ref = make_planner("scp", _SC), SCPPlanner(_SC)
    assert (d.n_starts, d.backend, d.max_iter, d.init_radius, d.min_radius, d.ftol_abs, d.ftol_rel) == (
        ref.n_starts, ref.backend, ref.max_iter, ref.init_radius, ref.min_radius, ref.ftol_abs, ref.ftol_rel)


def test_the_environment_overrides_planner_nlp_jit(monkeypatch):
    monkeypatch.delenv(JIT_ENV, raising=False)
    assert jit_enabled(False) is False and jit_enabled(True) is True
    monkeypatch.setenv(JIT_ENV, "1")
    assert jit_enabled(False) is True
    monkeypatch.setenv(JIT_ENV, "0")
    assert jit_enabled(True) is False
    monkeypatch.setenv(JIT_ENV, "")  # empty: not set
    assert jit_enabled(True) is True
    # and make_planner goes through it: the variable turns compilation off for planner.nlp.jit = true
    monkeypatch.setenv(JIT_ENV, "0")
    assert make_planner("sqp", _SC.with_planner(nlp={"jit": True})).jit is False


@pytest.mark.parametrize("solver,horizon", [("grid", 1), ("sqp", 2), ("scp", 1)])
def test_planners_use_the_model_handed_to_them(solver, horizon):
    model = SystemModel.from_scenario(_SC)
    p = make_planner(solver, _SC, horizon, model=model)
    assert p.model is model
    if solver != "grid":
        assert p.coarse.model is model and p.fallback.model is model
    fresh = make_planner(solver, _SC, horizon)
    assert fresh.model is not model and fresh.model.dim == model.dim
