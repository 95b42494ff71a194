"""The diagnostic oracle (estimator.kind = "oracle-ekf"): linearised about the simulated truth it is the
Kalman filter of an exactly linear model, so its NEES must be chi-square if the simulated truth (1)-(12)
and the filter's models (13)-(14) match. This is the test that they do."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from momp_opt.config import load_scenario
from momp_opt.estimation import make_estimator
from momp_opt.mission.lockstep import supports
from momp_opt.mission.loop import run_mission
from momp_opt.mission.record import nees_stacked
from momp_opt.mission.truth import MissionNoise, TruthSimulator, initial_belief
from momp_opt.models import POS, SystemModel

PAPER = "configs/paper_sim.toml"


@pytest.fixture(scope="module")
def paper():
    return load_scenario(PAPER)


def _fly(sc, model, seed, steps):
    """The oracle on one seed under fixed manoeuvring inputs; NEES (position, state) after each update."""
    noise = MissionNoise.from_seed(seed, sc)
    truth = TruthSimulator(sc, model, noise)
    est = make_estimator(sc.estimator, model, sc.measurement_variances)
    est.attach_truth(truth)
    bel, _ = est.update(initial_belief(sc, noise), truth.measure(), truth.anchor)
    out = []
    for k in range(steps):
        a, th = (2.0, 0.3 * k) if k % 20 < 10 else (0.5, -0.2 * k)
        truth.step(a, th)
        bel, _ = est.update(est.predict(bel, a, th), truth.measure(), truth.anchor)
        if k % 10 == 9:
            err = (truth.x - bel.mean)[None]
            out.append((nees_stacked(err[:, POS], bel.cov[None][:, POS, POS])[0], nees_stacked(err, bel.cov[None])[0]))
    return np.array(out)


def test_truth_linearised_ekf_is_consistent_so_the_models_match_the_simulation(paper):
    """200 seeds x 60 steps: the mean NEES at every tenth step is inside the chi-square 99 % band of
    the mean of 200 independent chi-square variables (position: 2 dof, joint state: n dof), and the
    pooled position NEES passes a Kolmogorov-Smirnov test against chi-square(2)."""
    sc = paper.with_estimator(kind="oracle-ekf")
    model = SystemModel.from_scenario(sc)
    runs = np.stack([_fly(sc, model, seed, 60) for seed in range(200)])  # (seeds, epochs, 2)
    n = sc.state_dim
    for col, dof in ((0, 2), (1, n)):
        lo, hi = stats.chi2.ppf([0.005, 0.995], 200 * dof) / 200
        means = runs[:, :, col].mean(axis=0)
        assert np.all((means > lo) & (means < hi)), (dof, means, lo, hi)
    assert stats.kstest(runs[:, -1, 0], stats.chi2(2).cdf).pvalue > 0.01


def test_the_oracle_flies_one_mission_at_a_time_and_reads_the_truth(paper):
    sc = paper.replace(timeout=3.0).with_estimator(kind="oracle-ekf")
    assert not supports(sc)  # the lockstep engine has no truth to give it
    r1 = run_mission(sc, "adaptive", 7, record=False)
    r2 = run_mission(sc, "adaptive", 7, record=False)
    np.testing.assert_array_equal(r1.nees_state, r2.nees_state)
    est = make_estimator(sc.estimator, SystemModel.from_scenario(sc), sc.measurement_variances)
    with pytest.raises(RuntimeError, match="no truth attached"):
        est.update(initial_belief(sc, MissionNoise.from_seed(0, sc)), np.zeros(sc.n_sops + 1), np.zeros(4))
    assert math.isfinite(float(r1.nees_position[0]))
