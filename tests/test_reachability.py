"""The reachability study (momp_opt/studies/reachability.py) and the arrival NLP it uses."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from momp_opt import criteria
from momp_opt.belief import predict_update_covariance
from momp_opt.config import load_scenario, load_scenario_with
from momp_opt.mission import run_mission
from momp_opt.models import SystemModel
from momp_opt.solvers.base import PlanResult
from momp_opt.solvers.long_horizon import LongHorizonPlanner
from momp_opt.studies import reachability
from momp_opt.studies.reachability import (
    best_arrival,
    exact_rollout,
    median_true_distance,
    route_family,
    truth_linearised_start,
    within_probability,
)

SC = load_scenario("configs/paper_sim.toml")
MODEL = SystemModel.from_scenario(SC)


@pytest.fixture(scope="module")
def arrival_30s() -> dict:
    return best_arrival(SC, 30.0, starts=2, iterations=20, model=MODEL)


def _planner(horizon: float) -> LongHorizonPlanner:
    return LongHorizonPlanner(SC.with_planner(long_horizon={"horizon": horizon}), model=MODEL)


def test_the_start_is_the_oracle_filters_first_posterior():
    """The truth-linearised start equals the first update of an oracle-ekf mission, to rounding."""
    got = []
    sc = load_scenario_with("configs/paper_sim.toml", ["estimator.kind=oracle-ekf", "scenario.timeout=0.1"])
    run_mission(sc, "adaptive", 0, record=False, on_step=lambda ev: got.append(ev.problem))
    start = truth_linearised_start(SC, MODEL)
    np.testing.assert_allclose(start.cov, got[0].cov, rtol=1e-9, atol=1e-9)
    assert start.v_limit == pytest.approx(got[0].v_limit)
    np.testing.assert_allclose(start.anchor_state, got[0].anchor_state)


def test_the_exact_rollout_is_the_per_step_ekf_recursion():
    p = _planner(3.0)
    prob = truth_linearised_start(SC, MODEL)
    U = route_family(p, prob)[:3]
    r, Sig = exact_rollout(p, prob, U)
    R = np.diag(SC.measurement_variances)
    for s in range(3):
        x, P = prob.mean.copy(), prob.cov.copy()
        for j, u in enumerate(U[s]):
            for _ in range(p.K):
                x, P = predict_update_covariance(MODEL, x, P, math.hypot(*u), math.atan2(u[1], u[0]),
                                                 prob.anchor_state, R)
            np.testing.assert_allclose(r[s, j + 1], x[:2], rtol=1e-9, atol=1e-6)
            np.testing.assert_allclose(Sig[s, j], P[:2, :2], rtol=1e-6, atol=1e-8)


def test_the_best_arrival_satisfies_8_and_41_at_every_step(arrival_30s):
    prob = truth_linearised_start(SC, MODEL)
    r, v = prob.mean[:2].copy(), prob.mean[2:4].copy()
    worst, step = -np.inf, 0
    for u in np.asarray(arrival_30s["inputs"]):
        for _ in range(10):
            limit = prob.v_limit if step == 0 else criteria.speed_cap(r, SC.waypoint, SC.a_max, SC.v_max)
            worst = max(worst, math.hypot(*u) - SC.a_max, math.hypot(*(v + SC.T * u)) - limit)
            r, v = r + SC.T * v + 0.5 * SC.T ** 2 * u, v + SC.T * u
            step += 1
    assert worst <= 1e-9
    assert arrival_30s["violation"] <= 0.0


def test_the_proven_bound_is_never_above_the_lambda_max_reached(arrival_30s):
    assert arrival_30s["lambda_lower_bound"] <= arrival_30s["lambda_max"]
    assert arrival_30s["lower_bound_radius"] <= arrival_30s["d_star"]


def test_the_arrival_nlp_improves_on_its_start_in_the_certificates_terms():
    """From the direct route (which arrives within the 40 s), the arrival NLP ends with a smaller
    certified radius d* of (42) at the last block (the offset from the waypoint included)."""
    p = _planner(40.0)
    prob = truth_linearised_start(SC, MODEL)
    start = route_family(p, prob)[0]  # direct

    def dstar(U):
        r, Sig = exact_rollout(p, prob, U[None])
        return float(criteria.certified_radius(np.ones(1), r[0, -1][None], Sig[0, -1][None], SC.waypoint, SC.alpha))

    r, _ = exact_rollout(p, prob, start[None])
    assert np.hypot(*(r[0, -1] - SC.waypoint)) < 1.0
    U = p.solve_arrival(prob, start, p.M - 1, capped=True, max_iter=30)
    assert U is not None
    assert dstar(U) < 0.8 * dstar(start)
    with pytest.raises(ValueError, match="arrival_block"):
        p.solve_arrival(prob, start, p.M, capped=True)


def test_flying_the_found_inputs_with_the_oracle_filter_reproduces_the_predicted_covariance(arrival_30s):
    """Closed loop: the oracle-ekf's Sigma_r after the 30 s of planned inputs matches the study's prediction
    (the actuation noise moves the flown path off the planned one, and lambda_max with it: within 10 %)."""
    U = np.asarray(arrival_30s["inputs"])

    class Replay:
        name = "replay"

        def __init__(self):
            self.k = 0

        def plan(self, problem):
            u = U[min(self.k // 10, len(U) - 1)]
            self.k += 1
            return PlanResult(math.hypot(*u), math.atan2(u[1], u[0]), 0.0)

    sc = load_scenario_with("configs/paper_sim.toml", ["estimator.kind=oracle-ekf", "scenario.timeout=30"])
    lams = []
    for seed in range(3):
        res = run_mission(sc, "adaptive", seed, planner=Replay())
        lams.append(criteria.lambda_max(res.record.position_cov[300]))
    assert np.allclose(lams, arrival_30s["lambda_max"], rtol=0.10)


def test_within_probability_against_scipy():
    S = np.diag([400.0, 100.0])
    # centred: P(||e|| <= d) for e ~ N(0, diag(400, 100)); independent: numerical integration over x
    d = 30.0
    xs = np.linspace(-d, d, 20001)
    py = stats.norm.cdf(np.sqrt(np.maximum(d * d - xs * xs, 0.0)) / 10.0) * 2 - 1
    exact = float(np.trapezoid(stats.norm.pdf(xs, scale=20.0) * py, xs))
    assert within_probability(np.zeros(2), S, d) == pytest.approx(exact, abs=0.01)
    assert within_probability(np.array([1e4, 0.0]), S, d) == 0.0


def test_median_true_distance_against_closed_forms():
    # an isotropic error's norm is Rayleigh (sigma); an offset one is Rice (|offset| / sigma, sigma)
    sigma = 20.0
    S = sigma ** 2 * np.eye(2)
    assert median_true_distance(np.zeros(2), S) == pytest.approx(stats.rayleigh.median(scale=sigma), rel=0.01)
    off = np.array([30.0, -40.0])
    assert median_true_distance(off, S) == pytest.approx(stats.rice.median(50.0 / sigma, scale=sigma), rel=0.01)
    # the median is where within_probability crosses one half (the same draws)
    m = median_true_distance(off, np.diag([900.0, 100.0]))
    assert within_probability(off, np.diag([900.0, 100.0]), m) == pytest.approx(0.5, abs=1e-3)


@pytest.mark.parametrize("argv, message", [
    (["--arrivals", "-5"], "--arrivals: -5 s must be a positive multiple"),
    (["--arrivals", "0.35"], "--arrivals: 0.35 s must be a positive multiple"),
    (["--arrivals", "abc"], "--arrivals: 'abc' is not a number"),
    (["--arrivals", "500"], "--arrivals: 500 s is beyond scenario.timeout = 200 s"),
    (["--iterations", "0"], "--iterations: must be >= 1"),
    (["--set", "mission.d=-1"], "mission.d"),
])
def test_bad_options_get_one_line_and_exit_2(argv, message, capsys):
    assert reachability.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_an_existing_json_is_never_overwritten(tmp_path, capsys):
    out = tmp_path / "r.json"
    out.write_text("keep")
    assert reachability.main(["--arrivals", "5", "--json", str(out)]) == 2
    assert out.read_text() == "keep"
    assert "exists" in capsys.readouterr().err


def test_smoke_writes_the_rows(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert reachability.main(["--arrivals", "5,10", "--starts", "1", "--iterations", "5", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert [r["arrival_s"] for r in doc["rows"]] == [5.0, 10.0]
    assert doc["summary"][0]["earliest_certifiable_s"] is None  # 10 s is far too early on paper_sim
    assert all(not r["certifiable"] and r["d_star"] > SC.d for r in doc["rows"])
    assert "earliest certifiable arrival found: none" in capsys.readouterr().out


def test_a_family_searches_every_environment(tmp_path, capsys):
    sweep = tmp_path / "family.toml"
    sweep.write_text(f"""
[sweep]
name = "tiny"
scenario = "{(Path.cwd() / 'configs/paper_sim.toml').as_posix()}"
strategies = ["adaptive"]
seeds = {{ start = 0, count = 1 }}

[family]
environments = 2
seed = 7
n_sops = [1, 2]
sop_region = {{ x = [-300.0, 700.0], y = [-300.0, 700.0] }}
waypoint_distance = [300.0, 700.0]
""")
    out = tmp_path / "r.json"
    assert reachability.main(["--family", str(sweep), "--arrivals", "5", "--starts", "0", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert [r["environment"] for r in doc["rows"]] == [0, 1]
    assert [s["environment"] for s in doc["summary"]] == [0, 1]
    assert "environments certifiable by 5 s (found): 0 of 2" in capsys.readouterr().out
    assert reachability.main(["--family", str(tmp_path / "missing.toml"), "--arrivals", "5"]) == 2


def test_greedy_paths_join_the_search_and_never_make_it_worse():
    paths = reachability.greedy_paths(SC, [0], MODEL)
    assert paths[0].shape[1] == 2 and paths[0].shape[0] > 300
    assert np.all(np.hypot(*paths[0].T) <= SC.a_max + 1e-9)
    blocks = reachability.block_average(paths[0], 10, 3)
    np.testing.assert_allclose(blocks[1], paths[0][10:20].mean(axis=0))
    without = best_arrival(SC, 30.0, starts=0, model=MODEL)
    with_greedy = best_arrival(SC, 30.0, starts=0, iterations=10, model=MODEL, paths=paths)
    assert with_greedy["d_star"] <= without["d_star"]
    assert with_greedy["nlp_solves"] == 1
