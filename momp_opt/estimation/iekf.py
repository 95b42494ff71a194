"""Iterated extended Kalman filter for radio SLAM (paper eqs. 13-14).

The dynamics (13) are linear, so the time update is the exact Kalman prediction shared with
:class:`~momp_opt.estimation.ekf.ExtendedKalmanFilter`. Only the pseudorange model (14) is
nonlinear; the iterated EKF (IEKF) relinearises it about successive posterior iterates, which is
the Gauss-Newton method for the maximum a posteriori estimate of one measurement update
(Bell & Cathey, 1993).

References
----------
.. [1] B. M. Bell and F. W. Cathey, "The iterated Kalman filter update as a Gauss-Newton method",
   IEEE Transactions on Automatic Control, 38(2), 294-297, 1993.
.. [2] Y. Bar-Shalom, X. R. Li and T. Kirubarajan, *Estimation with Applications to Tracking and
   Navigation*, Wiley, 2001, Sec. 10.3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from momp_opt.estimation.ekf import Gaussian, joseph_update, linear_predict, measurement_covariance, symmetrize
from momp_opt.models import SystemModel


@dataclass(frozen=True)
class IteratedUpdate:
    """Result of :func:`iterated_update`.

    Attributes
    ----------
    mean : ndarray (n,)
    cov : ndarray (n, n)
    nis : float
        nu^T S^-1 nu of the innovation of the final linearisation (see :func:`iterated_update`).
    iterations : int
        Number of Gauss-Newton steps taken (1 = plain EKF update).
    converged : bool
        True when the last step norm fell below the tolerance.
    """

    mean: np.ndarray
    cov: np.ndarray
    nis: float
    iterations: int
    converged: bool


def iterated_update(
    model,
    mean: np.ndarray,
    cov: np.ndarray,
    z: np.ndarray,
    anchor_state: np.ndarray,
    R: np.ndarray,
    max_iterations: int = 10,
    tolerance: float = 1e-6,
) -> IteratedUpdate:
    """Iterated EKF measurement update (Gauss-Newton on the MAP cost of one update).

    Starting from ``x_0 = x(k|k-1)`` the iterates are

    .. math::

        x_{i+1} = \\hat x + K_i \\left(z - h(x_i) - H_i (\\hat x - x_i)\\right), \\qquad
        K_i = P H_i^\\top (H_i P H_i^\\top + R)^{-1},

    with ``H_i`` the Jacobian of the pseudorange model (14) at ``x_i`` and ``\\hat x, P`` the
    predicted mean and covariance. The loop stops once ``||x_{i+1} - x_i|| < tolerance`` or after
    ``max_iterations`` steps; the first step is exactly the EKF update. The posterior covariance is
    the Joseph form ``(I - K H) P (I - K H)^T + K R K^T`` with the last ``H_i`` and ``K_i``.

    Parameters
    ----------
    model : SystemModel or compatible
        Needs ``measure_and_jacobian(x, anchor_state) -> (h, H)``.
    mean : (n,)
        Predicted mean x(k|k-1).
    cov : (n, n)
        Predicted covariance Sigma(k|k-1).
    z : (p,)
        Pseudoranges, anchor first.
    anchor_state : (4,)
        Known anchor state.
    R : (p, p)
        Measurement noise covariance.
    max_iterations : int
        At least 1.
    tolerance : float
        Stopping threshold on the Euclidean norm of the step x_{i+1} - x_i (state units, m).

    Returns
    -------
    IteratedUpdate
        Posterior mean and covariance, and the NIS ``nu^T S^-1 nu`` with the innovation of the
        final linearisation ``nu = z - h(x_i) - H_i (x_hat - x_i)`` and ``S = H_i P H_i^T + R``
        (so that the posterior mean is ``x_hat + K_i nu``). For a linear measurement, or on the
        first iteration, this is the EKF's ``z - h(x_hat)``.
    """
    x_i = mean
    converged = False
    iterations = 0
    for _ in range(max_iterations):
        iterations += 1
        h, H = model.measure_and_jacobian(x_i, anchor_state)
        nu = z - h - H @ (mean - x_i)
        PHt = cov @ H.T
        S = symmetrize(H @ PHt + R)
        K = np.linalg.solve(S, PHt.T).T
        x_next = mean + K @ nu
        step = float(np.linalg.norm(x_next - x_i))
        x_i = x_next
        if not np.isfinite(step):
            raise np.linalg.LinAlgError("iterated EKF update produced a non-finite iterate")
        if step < tolerance:
            converged = True
            break
    # Joseph form with the last (H, K); joseph_update recomputes K from the same H, so its mean is
    # the last iterate x_i.
    new_mean, new_cov, nis = joseph_update(mean, cov, nu, H, R)
    return IteratedUpdate(new_mean, new_cov, nis, iterations, converged)


class IteratedExtendedKalmanFilter:
    """Iterated EKF on the joint UAV/SOP state of (13)-(14) with a known anchor.

    Same interface as :class:`~momp_opt.estimation.ekf.ExtendedKalmanFilter`. The prediction is
    the exact linear Kalman prediction of (13); the update relinearises the pseudoranges (14) by
    Gauss-Newton iterations (Bell & Cathey, 1993), see :func:`iterated_update`.

    Parameters
    ----------
    model : SystemModel
        Dynamics (13) and pseudorange model (14).
    R : ndarray (m+1,) or (m+1, m+1)
        Measurement noise variances (anchor first) or the full covariance.
    max_iterations : int, default 10
        Maximum number of Gauss-Newton steps per update (1 reproduces the EKF).
    tolerance : float, default 1e-6
        Stop when the norm of the step between iterates is below this (m).

    Notes
    -----
    :meth:`update` returns the NIS of the innovation of the final linearisation (equal to the
    EKF's NIS ``z - h(x(k|k-1))`` for a linear measurement or a single iteration).
    """

    name = "iekf"

    def __init__(self, model: SystemModel, R: np.ndarray, *, max_iterations: int = 10, tolerance: float = 1e-6):
        if int(max_iterations) != max_iterations or max_iterations < 1:
            raise ValueError(f"max_iterations must be an integer >= 1 (got {max_iterations!r})")
        if not (np.isfinite(tolerance) and tolerance >= 0.0):
            raise ValueError(f"tolerance must be finite and non-negative (got {tolerance!r})")
        self.model = model
        self.R = measurement_covariance(R)
        self.max_iterations = int(max_iterations)
        self.tolerance = float(tolerance)

    def predict(self, belief: Gaussian, a: float, theta: float) -> Gaussian:
        """Propagate the belief with input u = (a, theta): x(k+1|k), Sigma(k+1|k) of (13)."""
        return linear_predict(self.model, belief, a, theta)

    def update(self, belief: Gaussian, z: np.ndarray, anchor_state: np.ndarray) -> tuple[Gaussian, float]:
        """Fuse pseudoranges z (anchor first) by iterated relinearisation; returns posterior and NIS."""
        res = iterated_update(
            self.model, belief.mean, belief.cov, np.asarray(z, dtype=float), anchor_state, self.R,
            self.max_iterations, self.tolerance,
        )
        return Gaussian(res.mean, res.cov), res.nis
