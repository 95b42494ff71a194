"""A diagnostic oracle: the EKF with the pseudoranges (14) linearised about the *true* state.

No UAV can run it: it reads the simulated truth. It answers one question about the certificate
(issue 11): is what remains of the over-confidence linearisation error, or something else (a
mismatch between the simulated truth and the filter's models (1)-(14), say)?

Linearised about the true state x_t, the pseudorange model is exactly affine to first order,
z = h(x_t) + H(x_t) (x - x_t) + v, and the measurement actually drawn is z = h(x_t) + v. So the
filter below, with innovation nu = z - h(x_t) - H(x_t) (x_hat - x_t) and gain from H(x_t), is the
Kalman filter of an exactly linear time-varying model whose dynamics and noises are the paper's:
if the models match the simulation its NEES is chi-square and the certificate (42) on its
covariance is exact. (Huang, Mourikis & Roumeliotis 2010 call the Jacobians-at-truth filter the
"ideal EKF"; theirs keeps the innovation z - h(x_hat), which is not exactly linear.)
"""

from __future__ import annotations

import numpy as np

from momp_opt.estimation.ekf import ExtendedKalmanFilter, Gaussian, joseph_update, linearize_pseudoranges_stacked


class TruthLinearisedEKF(ExtendedKalmanFilter):
    """The paper's EKF (prediction (13), Joseph update (14)) linearised about the true state.

    :func:`momp_opt.mission.loop.run_mission` hands it the mission's truth simulator
    (:meth:`attach_truth`) before the first update; the lockstep engine does not stack it.

    Parameters
    ----------
    model : SystemModel
    R : (m+1,) or (m+1, m+1) measurement noise
    """

    name = "oracle-ekf"

    def __init__(self, model, R):
        super().__init__(model, R)
        self._truth = None

    def attach_truth(self, truth) -> None:
        """Read the true joint state from ``truth.x`` (x(k) at the update with z(k))."""
        self._truth = truth

    def update(self, belief: Gaussian, z: np.ndarray, anchor_state: np.ndarray) -> tuple[Gaussian, float]:
        """Joseph update (14) with nu = z - h(x_t) - H(x_t)(x_hat - x_t) and H = H(x_t); returns (posterior, NIS)."""
        if self._truth is None:
            raise RuntimeError("oracle-ekf: no truth attached (it runs only inside run_mission)")
        x_t = np.asarray(self._truth.x, dtype=float)
        h_t, H = linearize_pseudoranges_stacked(self.model, x_t[None], np.asarray(anchor_state, dtype=float)[None])
        innovation = np.asarray(z, dtype=float) - h_t[0] - H[0] @ (belief.mean - x_t)
        mean, cov, nis = joseph_update(belief.mean, belief.cov, innovation, H[0], self.R)
        return Gaussian(mean, cov), nis


__all__ = ["TruthLinearisedEKF"]
