"""Scenario loading/validation: every bad field raises ConfigError naming it; shipped configs = paper."""

from __future__ import annotations

import copy
import math
import tomllib

import numpy as np
import pytest
from conftest import PAPER_EXPERIMENT, PAPER_SIM, load_raw

from momp_opt.config import ConfigError, Scenario, load_scenario, scenario_from_dict

FULL_4x4_PSD = [[1e3, 10.0, 0.0, 0.0], [10.0, 1e3, 0.0, 0.0], [0.0, 0.0, 1e3, 1.0], [0.0, 0.0, 1.0, 1e2]]


def _set(d, path, value):
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if isinstance(d, list) else d[k]
    d[keys[-1]] = value


def _del(d, path):
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if isinstance(d, list) else d[k]
    del d[keys[-1]]


def _full_cov(d, where, matrix):
    """Replace a prior_covariance_diag by the full-matrix form ``prior_covariance = [[...]]``."""
    t = d
    for k in where:
        t = t[k]
    del t["prior_covariance_diag"]
    t["prior_covariance"] = matrix


def _expect_error(raw, field, *, contains=None):
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(raw)
    exc = info.value
    assert exc.field_path == field
    assert field in str(exc)
    assert str(exc).startswith(f"config field '{field}'")
    if contains:
        assert contains in str(exc)
    return exc


# ----------------------------------------------------------------------------- missing fields


@pytest.mark.parametrize("path,field", [
    ("uav.q_a", "uav.q_a"),
    ("uav.state", "uav.state"),
    ("uav.v_max", "uav.v_max"),
    ("mission.waypoint", "mission.waypoint"),
    ("mission.d", "mission.d"),
    ("mission.alpha", "mission.alpha"),
    ("scenario.T", "scenario.T"),
    ("scenario.timeout", "scenario.timeout"),
    ("anchor.measurement_variance", "anchor.measurement_variance"),
    ("anchor.clock_h0", "anchor.clock_h0"),
    ("sop.1.state", "sop[1].state"),
    ("sop.2.clock_h_minus2", "sop[2].clock_h_minus2"),
])
def test_missing_field(raw, path, field):
    _del(raw, path)
    _expect_error(raw, field, contains="missing")


@pytest.mark.parametrize("table", ["anchor", "scenario", "mission", "uav", "sop"])
def test_missing_table(raw, table):
    del raw[table]
    _expect_error(raw, table)


def test_missing_prior_covariance(raw):
    del raw["sop"][0]["prior_covariance_diag"]
    _expect_error(raw, "sop[0].prior_covariance")


def test_both_prior_forms_given(raw):
    raw["sop"][0]["prior_covariance"] = FULL_4x4_PSD
    _expect_error(raw, "sop[0].prior_covariance")


# ----------------------------------------------------------------------------- shapes and types


@pytest.mark.parametrize("path,value,field", [
    ("uav.state", [0.0, 0.0, 0.0, 100.0, 10.0], "uav.state"),  # Table I's five printed numbers
    ("uav.state", [0.0] * 7, "uav.state"),
    ("mission.waypoint", [400.0, 200.0, 0.0], "mission.waypoint"),
    ("anchor.state", [100.0, 250.0, 10.0], "anchor.state"),
    ("sop.0.prior_covariance_diag", [1e3, 1e3, 1e3], "sop[0].prior_covariance_diag"),
    ("uav.prior_covariance_diag", [5e3] * 5, "uav.prior_covariance_diag"),
    ("uav.state", "origin", "uav.state"),
    ("uav.state", [0.0, 0.0, True, 0.0, 0.0, 0.0], "uav.state"),
    ("uav.q_a", "0.1", "uav.q_a"),
    ("uav.q_a", True, "uav.q_a"),
    ("planner.n_accel", 2.5, "planner.n_accel"),
    ("planner.n_accel", 1, "planner.n_accel"),
    ("planner.n_heading", 2, "planner.n_heading"),
    ("scenario.name", "", "scenario.name"),
    ("scenario.pv_noise_model", "euler", "scenario.pv_noise_model"),
    ("planner.infeasible_policy", "ignore", "planner.infeasible_policy"),
])
def test_wrong_shape_or_type(raw, path, value, field):
    _set(raw, path, value)
    _expect_error(raw, field)


def test_full_matrix_wrong_shape(raw):
    _full_cov(raw, ["sop", 0], [row[:3] for row in FULL_4x4_PSD])
    exc = _expect_error(raw, "sop[0].prior_covariance[0]")
    assert "prior_covariance" in exc.field_path
    raw2 = load_raw()
    _full_cov(raw2, ["sop", 0], FULL_4x4_PSD[:3])
    _expect_error(raw2, "sop[0].prior_covariance")


# ----------------------------------------------------------------------------- values


@pytest.mark.parametrize("path,value,field", [
    ("uav.prior_covariance_diag", [5e3, -5e3, 50.0, 50.0, 5e3, 5e2], "uav.prior_covariance_diag"),
    ("sop.1.prior_covariance_diag", [1e3, 1e3, 1e3, -1e-3], "sop[1].prior_covariance_diag"),
    ("sop.1.prior_covariance_diag", [1e3, 0.0, 1e3, 1e2], "sop[1].prior_covariance_diag"),
    ("anchor.measurement_variance", -400.0, "anchor.measurement_variance"),
    ("sop.0.measurement_variance", 0.0, "sop[0].measurement_variance"),
    ("uav.q_a", -0.1, "uav.q_a"),
    ("uav.q_theta", -1e-3, "uav.q_theta"),
    ("uav.clock_h0", -2e-19, "uav.clock_h0"),
    ("uav.v_max", 0.0, "uav.v_max"),
    ("uav.a_max", -5.0, "uav.a_max"),
    ("mission.d", -25.0, "mission.d"),
    ("scenario.T", 0.0, "scenario.T"),
    ("scenario.timeout", 0.05, "scenario.timeout"),  # shorter than one step T = 0.1
    ("planner.naive_declare_radius", 0.0, "planner.naive_declare_radius"),
])
def test_bad_values(raw, path, value, field):
    _set(raw, path, value)
    _expect_error(raw, field)


@pytest.mark.parametrize("alpha", [0.0, 1.0, 1.5, -0.05])
def test_alpha_out_of_range(raw, alpha):
    raw["mission"]["alpha"] = alpha
    _expect_error(raw, "mission.alpha")


def test_non_psd_full_covariance(raw):
    bad = copy.deepcopy(FULL_4x4_PSD)
    bad[0][1] = bad[1][0] = 2e3  # symmetric, positive diagonal, eigenvalue 1e3 - 2e3 < 0
    assert np.linalg.eigvalsh(np.array(bad)).min() < 0
    _full_cov(raw, ["sop", 1], bad)
    _expect_error(raw, "sop[1].prior_covariance", contains="positive semi-definite")


def test_non_psd_full_uav_covariance(raw):
    P = np.diag([5e3, 5e3, 50.0, 50.0, 5e3, 5e2])
    P[0, 2] = P[2, 0] = 1e3  # |corr| > 1 between r_x and v_x
    _full_cov(raw, ["uav"], P.tolist())
    _expect_error(raw, "uav.prior_covariance")


def test_non_symmetric_full_covariance(raw):
    bad = copy.deepcopy(FULL_4x4_PSD)
    bad[2][3] = 5.0  # bad[3][2] stays 1.0
    _full_cov(raw, ["sop", 2], bad)
    _expect_error(raw, "sop[2].prior_covariance", contains="symmetric")


def test_valid_full_covariance_equals_diag_form(raw):
    diag = raw["sop"][0]["prior_covariance_diag"]
    _full_cov(raw, ["sop", 0], np.diag(diag).tolist())
    full = scenario_from_dict(raw)
    ref = load_scenario(PAPER_SIM)
    np.testing.assert_array_equal(full.sops[0].prior_covariance, ref.sops[0].prior_covariance)
    raw2 = load_raw()
    _full_cov(raw2, ["sop", 0], FULL_4x4_PSD)
    np.testing.assert_array_equal(scenario_from_dict(raw2).sops[0].prior_covariance, FULL_4x4_PSD)


@pytest.mark.parametrize("old,new,field", [
    ("q_a = 0.1", "q_a = nan", "uav.q_a"),
    ("d = 25.0", "d = nan", "mission.d"),
    ("T = 0.1 ", "T = inf ", "scenario.T"),
    ("waypoint = [400.0, 200.0]", "waypoint = [400.0, nan]", "mission.waypoint"),
    ('state = [200.0, -50.0, 20.0, 0.2]', 'state = [200.0, -50.0, nan, 0.2]', "sop[0].state"),
    ("measurement_variance = 600.0", "measurement_variance = -inf", "sop[1].measurement_variance"),
])
def test_nan_and_inf_from_toml(old, new, field):
    text = PAPER_SIM.read_text()
    assert text.count(old) == 1
    doc = tomllib.loads(text.replace(old, new))
    _expect_error(doc, field)


def test_nan_inside_full_matrix(raw):
    bad = copy.deepcopy(FULL_4x4_PSD)
    bad[1][1] = float("nan")
    _full_cov(raw, ["sop", 0], bad)
    exc = _expect_error(raw, "sop[0].prior_covariance[1]")
    assert "finite" in str(exc)


# ----------------------------------------------------------------------------- unknown keys etc.


@pytest.mark.parametrize("where,key,field", [
    ([], "bogus", "bogus"),
    (["scenario"], "dt", "scenario.dt"),
    (["uav"], "q_b", "uav.q_b"),
    (["mission"], "radius", "mission.radius"),
    (["anchor"], "prior_covariance_diag", "anchor.prior_covariance_diag"),  # the anchor is known
    (["sop", 1], "colour", "sop[1].colour"),
    (["planner"], "n_speed", "planner.n_speed"),
    (["estimator"], "alpha", "estimator.alpha"),
])
def test_unknown_key(raw, where, key, field):
    t = raw
    for k in where:
        t = t[k]
    t[key] = 1.0
    _expect_error(raw, field, contains="unknown key")


def test_zero_unknown_sops(raw):
    raw["sop"] = []
    _expect_error(raw, "sop")


def test_sop_not_an_array(raw):
    raw["sop"] = raw["sop"][0]
    _expect_error(raw, "sop")


@pytest.mark.parametrize("caps", [["naive", "greedy"], "naive", [1]])
def test_unknown_strategy_in_speed_cap(raw, caps):
    raw["planner"]["speed_cap_strategies"] = caps
    _expect_error(raw, "planner.speed_cap_strategies")


@pytest.mark.parametrize("kind", ["kalman", "EKF", "particle", 3])
def test_bad_estimator_kind(raw, kind):
    raw["estimator"]["kind"] = kind
    _expect_error(raw, "estimator.kind")


def test_table_expected(raw):
    raw["uav"] = 5
    _expect_error(raw, "uav")


def test_optional_tables_default(raw):
    del raw["planner"], raw["estimator"]
    sc = scenario_from_dict(raw)
    assert sc.planner.n_accel >= 2 and sc.estimator.kind == "ekf"


def test_with_planner_validates(paper_sc):
    with pytest.raises(ConfigError) as info:
        paper_sc.with_planner(n_accel=1)
    assert info.value.field_path == "planner.n_accel"
    with pytest.raises(ConfigError) as info:
        paper_sc.with_planner(speed_cap_strategies=["momp", "fast"])
    assert info.value.field_path == "planner.speed_cap_strategies"
    sc = paper_sc.with_planner(n_accel=5, n_heading=12, speed_cap_strategies=["adaptive"])
    assert (sc.planner.n_accel, sc.planner.n_heading, sc.planner.speed_cap_strategies) == (5, 12, ("adaptive",))
    assert paper_sc.planner.n_accel == 20  # the original is untouched (frozen)


def test_load_scenario_file_errors(tmp_path):
    with pytest.raises(ConfigError) as info:
        load_scenario(tmp_path / "missing.toml")
    assert info.value.field_path == "<file>"
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario\nname = 1\n")
    with pytest.raises(ConfigError) as info:
        load_scenario(bad)
    assert info.value.field_path == "<file>" and "TOML" in str(info.value)


def test_config_error_is_value_error():
    exc = ConfigError("uav.q_a", "must be positive", -1.0)
    assert isinstance(exc, ValueError) and exc.value == -1.0 and "-1.0" in str(exc)


# ----------------------------------------------------------------------------- shipped configs


@pytest.mark.parametrize("path", [PAPER_SIM, PAPER_EXPERIMENT])
def test_shipped_configs_load(path):
    sc = load_scenario(path)
    assert isinstance(sc, Scenario)
    assert sc.source == str(path)
    assert sc.n_sops >= 1 and sc.state_dim == 6 + 4 * sc.n_sops
    assert sc.uav_prior_covariance.shape == (6, 6)
    assert all(s.prior_covariance.shape == (4, 4) for s in sc.sops)
    assert sc.anchor.prior_covariance is None


def test_paper_sim_matches_table_I(paper_sc):
    """Numbers typed from Table I of the paper (Section V-A)."""
    sc = paper_sc
    np.testing.assert_array_equal(sc.waypoint, [400, 200])
    np.testing.assert_array_equal(sc.anchor.state, [100, 250, 10, 0.1])
    np.testing.assert_array_equal([s.state for s in sc.sops],
                                  [[200, -50, 20, 0.2], [300, 300, 30, 0.3], [-50, 150, 40, 0.4]])
    np.testing.assert_allclose(sc.uav_prior_covariance, 5e3 * np.diag([1, 1, 1e-2, 1e-2, 1, 1e-1]), rtol=1e-15)
    for s in sc.sops:
        np.testing.assert_allclose(s.prior_covariance, 1e3 * np.diag([1, 1, 1, 1e-1]), rtol=1e-15)
    assert (sc.uav_clock.h0, sc.uav_clock.h_minus2) == (2e-19, 2e-20)
    assert (sc.anchor.clock.h0, sc.anchor.clock.h_minus2) == (8e-20, 4e-23)
    assert all((s.clock.h0, s.clock.h_minus2) == (8e-20, 4e-23) for s in sc.sops)
    assert (sc.q_a, sc.q_theta) == (0.1, 0.004)
    np.testing.assert_array_equal(sc.measurement_variances, [400, 500, 600, 700])
    assert (sc.v_max, sc.a_max) == (20.0, 5.0)
    assert sc.T == 0.1
    assert math.isclose(1 - sc.alpha, 0.95)
    assert sc.d == 25.0
    assert sc.timeout == 200.0 and sc.n_steps == 2000  # Section V: missions stopped at 200 s
    assert sc.n_sops == 3 and sc.state_dim == 18
    assert sc.planner.naive_declare_radius == 5.0  # Section V-A
    assert sc.speed_of_light == 299_792_458.0


def test_paper_experiment_matches_table_III():
    sc = load_scenario(PAPER_EXPERIMENT)
    np.testing.assert_allclose(sc.waypoint, [-21.27, -334.5])
    assert (sc.d, sc.v_max, sc.a_max, sc.T, sc.alpha) == (50.0, 12.0, 3.0, 0.1, 0.05)
    assert sc.n_sops == 2
    np.testing.assert_allclose(sc.uav_state, [-1.6617, -26.98, 0, 0, 0, 0])
    np.testing.assert_allclose(sc.anchor.state, [-3762, -2496, 0, -0.8302])
    np.testing.assert_allclose([s.state for s in sc.sops], [[765.4, 4927, 0, -0.2814], [380.7, 1611.8, 0, -1.0416]])
    np.testing.assert_allclose(sc.uav_prior_covariance, 1e4 * np.diag([1, 1, 1e-2, 1e-2, 1e-4, 1e-6]), rtol=1e-12)
    for s in sc.sops:
        np.testing.assert_allclose(s.prior_covariance, 1e3 * np.diag([1, 1, 1e-3, 1e-5]), rtol=1e-12)
    np.testing.assert_array_equal(sc.measurement_variances, [400, 400, 400])


@pytest.mark.parametrize("value", [0.5, 0.0, -1.0, float("nan")])
def test_stop_inflation_below_one(raw, value):
    raw["planner"]["stop_inflation"] = value
    _expect_error(raw, "planner.stop_inflation")


# ----------------------------------------------------------------------------- stated size limits


@pytest.mark.parametrize("m", [1, 3, 7])
def test_mission_memory_bytes_counts_what_a_mission_allocates(m):
    """The bound's arithmetic is the arrays run_mission draws and allocates before its first step."""
    from momp_opt.config import mission_memory_bytes
    from momp_opt.mission.record import allocate_record
    from momp_opt.mission.truth import MissionNoise

    raw = load_raw()
    raw["sop"] = [dict(raw["sop"][j % 3]) for j in range(m)]
    raw["scenario"]["timeout"] = 3.0
    sc = scenario_from_dict(raw)
    K = sc.n_steps
    noise = MissionNoise.from_seed(0, sc)
    rec = allocate_record(K + 1, m)
    allocated = (noise.process.nbytes + noise.measurement.nbytes + 3 * 8 * (K + 1)
                 + sum(getattr(rec, f).nbytes for f in rec.__dataclass_fields__))
    assert mission_memory_bytes(K, m) == allocated


def test_largest_timeout_stated_is_accepted_and_one_step_more_is_not(raw):
    from momp_opt.config import MAX_MISSION_BYTES, mission_memory_bytes

    raw["scenario"]["timeout"] = 1e6
    with pytest.raises(ConfigError, match="scenario.timeout") as info:
        scenario_from_dict(raw)
    largest = float(str(info.value).split("timeout for this scenario is ")[1].split(" s")[0].replace(",", ""))
    raw["scenario"]["timeout"] = largest
    sc = scenario_from_dict(raw)
    assert mission_memory_bytes(sc.n_steps, sc.n_sops) <= MAX_MISSION_BYTES
    assert sc.timeout >= 3000.0  # the studies' longest timeouts stay well inside the bound
    raw["scenario"]["timeout"] = largest + sc.T
    _expect_error(raw, "scenario.timeout", contains="MiB of noise and records")


def test_too_many_sops(raw):
    from momp_opt.config import MAX_SOPS

    raw["sop"] = [dict(raw["sop"][0], name=f"s{j}") for j in range(MAX_SOPS)]
    assert scenario_from_dict(raw).n_sops == MAX_SOPS
    raw["sop"].append(dict(raw["sop"][0], name="one-more"))
    _expect_error(raw, "sop", contains=f"at most {MAX_SOPS}")


def test_largest_particle_count_stated_is_accepted_and_one_more_is_not(raw):
    """estimator.rbpf.particles: the arrays of N particles over the 6 + 4m state are bounded (issue 34, item 6)."""
    from momp_opt.config import MAX_PARTICLE_BYTES, particle_memory_bytes

    raw["estimator"] = {"kind": "rbpf", "rbpf": {"particles": 1_000_000_000}}
    exc = _expect_error(raw, "estimator.rbpf.particles", contains="1,000,000,000 particles over the 18-number state")
    assert "1.2 TiB" in str(exc) and "limit 1 GiB" in str(exc) and "MAX_PARTICLE_BYTES" in str(exc)
    largest = int(str(exc).split("count for this scenario is ")[1].split(" ")[0].replace(",", ""))
    assert particle_memory_bytes(largest, 3) <= MAX_PARTICLE_BYTES < particle_memory_bytes(largest + 1, 3)
    assert largest >= 10 * 32_000  # well above the largest start studied (docs/results/rbpf.md)
    raw["estimator"]["rbpf"]["particles"] = largest
    assert scenario_from_dict(raw).estimator.rbpf.particles == largest
    raw["estimator"]["rbpf"]["particles"] = largest + 1
    _expect_error(raw, "estimator.rbpf.particles", contains=f"is {largest:,}")


def test_particle_limit_names_the_larger_start_and_follows_the_sops(raw):
    raw["estimator"] = {"rbpf": {"particles": 1000, "initial_particles": 10**7}}
    _expect_error(raw, "estimator.rbpf.initial_particles", contains="10,000,000 particles")
    raw["estimator"] = {"rbpf": {"particles": 10**400}}  # no 400-digit number in the message
    exc = _expect_error(raw, "estimator.rbpf.particles", contains="an integer of 401 digits")
    assert len(str(exc)) < 400
    raw["estimator"] = {"rbpf": {"particles": 100_000}}  # accepted with three SOPs, not with 64
    assert scenario_from_dict(copy.deepcopy(raw)).estimator.rbpf.particles == 100_000
    raw["sop"] = [dict(raw["sop"][0], name=f"s{j}") for j in range(64)]
    _expect_error(raw, "estimator.rbpf.particles", contains="262-number state of 64 unknown SOPs")


def test_with_estimator_checks_the_particle_memory(raw):
    sc = scenario_from_dict(raw)
    assert sc.with_estimator(kind="rbpf", rbpf={"particles": 10_000}).estimator.rbpf.particles == 10_000
    with pytest.raises(ConfigError, match="estimator.rbpf.particles"):
        sc.with_estimator(kind="rbpf", rbpf={"particles": 10**9})


def test_deepest_nesting_skips_strings_and_comments():
    from momp_opt.config import deepest_nesting

    text = 'a = "[[[[" # [[[[\n[t]\nb = [[1, \'[[[\'], {x = [2]}]\nc = """\n[[[[[\n"""\n'
    assert deepest_nesting(text) == (3, 3, "t.b")


@pytest.mark.parametrize("head", ["sop[-1]", "sop[3]", "sop[x]", "sop[1", "sop[\uff11]"])
def test_set_field_refuses_sop_indices_outside_the_list(head):
    from momp_opt.config import set_field

    with pytest.raises(ConfigError, match=r"sop\[0\] to sop\[2\]"):
        set_field(load_raw(), f"{head}.measurement_variance", 1.0)
