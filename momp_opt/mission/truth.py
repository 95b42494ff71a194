"""The true world of a mission: common random numbers, the truth simulator and the initial belief.

A mission is fixed by its integer seed. Three independent random streams are spawned from it:
the prior draw (the initial estimate), the process noise and the measurement noise. Each stream
is drawn as standard normals of a fixed shape *before* the mission starts, so every strategy and
solver run on the same seed sees the same realisations (common random numbers): the same initial
estimate, the same measurement noise, and the same actuation/clock noise, mapped through each
mission's own input-dependent covariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from momp_opt.config import Scenario
from momp_opt.estimation.ekf import Gaussian
from momp_opt.mission._truth_kernels import truth_step_rows
from momp_opt.models import (
    SOP_DIM,
    UAV_DIM,
    SystemModel,
    pseudorange_stacked,
    transition_pairs,
)


@dataclass(frozen=True)
class MissionNoise:
    """Pre-drawn standard-normal realisations of one mission (common random numbers).

    Attributes
    ----------
    prior : (n,) drives x_hat(0|-1) = x(0) + chol(Sigma(0|-1)) prior
    process : (K, 4 + 2 + 2 (m + 1)) per step: UAV pv (4), receiver clock (2), anchor clock (2),
        unknown-SOP clocks (2 each)
    measurement : (K + 1, m + 1) per measurement epoch, anchor first
    """

    prior: np.ndarray
    process: np.ndarray
    measurement: np.ndarray

    @classmethod
    def from_seed(cls, seed: int, scenario: Scenario) -> MissionNoise:
        """Draw the three streams of mission ``seed`` (independent of strategy and solver)."""
        prior_ss, process_ss, meas_ss = np.random.SeedSequence(seed).spawn(3)
        m, K = scenario.n_sops, scenario.n_steps
        return cls(
            prior=np.random.default_rng(prior_ss).standard_normal(scenario.state_dim),
            process=np.random.default_rng(process_ss).standard_normal((K, 6 + 2 * (m + 1))),
            measurement=np.random.default_rng(meas_ss).standard_normal((K + 1, m + 1)),
        )


def initial_truth(scenario: Scenario) -> np.ndarray:
    """True joint state x(0) = [x_r(0), x_s1(0), ..., x_sm(0)] of (13). Shape (n,)."""
    return np.concatenate([scenario.uav_state] + [s.state for s in scenario.sops])


def prior_covariance(scenario: Scenario) -> np.ndarray:
    """Block-diagonal Sigma(0|-1) = diag[Sigma_r(0|-1), Sigma_s1(0|-1), ...]. Shape (n, n)."""
    n = scenario.state_dim
    P = np.zeros((n, n))
    P[:UAV_DIM, :UAV_DIM] = scenario.uav_prior_covariance
    for j, s in enumerate(scenario.sops):
        a = UAV_DIM + SOP_DIM * j
        P[a : a + SOP_DIM, a : a + SOP_DIM] = s.prior_covariance
    return P


def _psd_factor(P: np.ndarray) -> np.ndarray:
    """A factor L with L L^T = P for PSD P (Cholesky, or eigen-factor when singular)."""
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(P)
        return V * np.sqrt(np.clip(w, 0.0, None))


def initial_belief(scenario: Scenario, noise: MissionNoise) -> Gaussian:
    """x_hat(0|-1) ~ N(x(0), Sigma(0|-1)) from the prior stream; Sigma(0|-1) block-diagonal."""
    P0 = prior_covariance(scenario)
    return Gaussian(initial_truth(scenario) + _psd_factor(P0) @ noise.prior, P0)


class TruthSimulator:
    """The true UAV, SOPs and anchor, driven by the models of Section III and a noise realisation.

    The UAV's actual acceleration is the commanded g_r(u) plus actuation noise on a and theta,
    linearised as in (2): w_pv = (L_M (x) D(u) diag(sqrt q_a, sqrt q_theta)) xi, whose covariance is
    exactly Q_pv(u) = M (x) Q_c(u) of (4)-(5) (and stays defined at a = 0). Clocks follow (9)/(11).

    Parameters
    ----------
    scenario : Scenario
    model : SystemModel
        ``SystemModel.from_scenario(scenario)``.
    noise : MissionNoise
        The mission's common random numbers.
    """

    def __init__(self, scenario: Scenario, model: SystemModel, noise: MissionNoise):
        self.sc = scenario
        self.model = model
        self.noise = noise
        self.x = initial_truth(scenario)
        self.anchor = scenario.anchor.state.copy()
        self.k = 0
        self._L_M = np.linalg.cholesky(model.pv_kernel)
        self._sqrt_q = np.sqrt([scenario.q_a, scenario.q_theta])
        self._L_clk_r = _psd_factor(model.receiver_Q)
        self._L_clk_a = _psd_factor(model.anchor_Q)
        self._L_clk_s = [_psd_factor(q) for q in model.sop_Q]
        self._L_clk_s_stack = np.array(self._L_clk_s, dtype=float).reshape(-1, 2, 2)
        self._sqrt_q = tuple(float(v) for v in self._sqrt_q)
        self._sigma = np.sqrt(scenario.measurement_variances)

    def step(self, a: float, theta: float) -> None:
        """Advance the truth one interval T under commanded input (a, theta).

        The B = 1 case of :meth:`step_stacked` (identical bits to the lockstep engine). ``x`` and
        ``anchor`` are rebound to new arrays (the previous ones are not modified).
        """
        a, theta = float(a), float(theta)
        X, anchor = self.step_stacked(
            self.x[None], self.anchor[None], self.noise.process[self.k][None], np.array([a]),
            np.array([math.cos(theta)]), np.array([math.sin(theta)]),
        )
        self.x, self.anchor = X[0], anchor[0]
        self.k += 1

    def step_stacked(
        self, X: np.ndarray, anchor: np.ndarray, xi: np.ndarray, a: np.ndarray, cos_t: np.ndarray,
        sin_t: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One truth step for B stacked missions of this scenario, elementwise (batch-invariant).

        Parameters
        ----------
        X : (B, n) true joint states; anchor : (B, 4) true anchor states
        xi : (B, 6 + 2 (m + 1)) the missions' process-noise draws for this step
        a, cos_t, sin_t : (B,) commanded acceleration and cos/sin of the heading

        Returns
        -------
        X, anchor : the states one interval T later (new arrays).

        Notes
        -----
        Compiled (:func:`momp_opt.mission._truth_kernels.truth_step_rows`): x(k+1) = F x + Gamma g_r(u)
        + the actuation noise D(u) w of (6) through the factor of M, the clock noises of (10)-(11), with
        the operations of the numpy formula in its order (the same bits).
        """
        f = np.ascontiguousarray
        return truth_step_rows(f(X, dtype=float), f(anchor, dtype=float), f(xi, dtype=float), f(a, dtype=float),
                               f(cos_t, dtype=float), f(sin_t, dtype=float), float(self.sc.T), *self._sqrt_q,
                               self._L_M, self._L_clk_r, self._L_clk_a, self._L_clk_s_stack,
                               *transition_pairs(self.model), UAV_DIM, SOP_DIM)

    def measure(self) -> np.ndarray:
        """Pseudoranges (12) at the current epoch, anchor first, with noise from R."""
        return self.measure_stacked(self.x[None], self.anchor[None], self.noise.measurement[self.k][None])[0]

    def measure_stacked(self, X: np.ndarray, anchor: np.ndarray, eps: np.ndarray) -> np.ndarray:
        """Noisy pseudoranges of B stacked missions: h(X) of (12) + sqrt(R) eps, eps (B, m+1) standard normal."""
        return pseudorange_stacked(X, anchor, self.model.n_sops)[0] + self._sigma * eps
