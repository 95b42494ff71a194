"""Estimators of the joint UAV/SOP state (Section III-F), all with one interface.

``predict(belief, a, theta) -> Gaussian`` and ``update(belief, z, anchor_state) -> (Gaussian, nis)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from momp_opt.estimation.ekf import (
    ExtendedKalmanFilter,
    Gaussian,
    covariance_is_valid,
    joseph_update,
    kalman_predict,
)
from momp_opt.estimation.mixture import GaussianMixture, moment_match, position_components


def make_estimator(settings: Any, model: Any, R: np.ndarray) -> Any:
    """Build the estimator named by ``settings.kind`` (an ``EstimatorSettings``) for ``model``.

    Parameters
    ----------
    settings : EstimatorSettings
        ``kind`` in ``ekf`` (paper), ``ekf2`` (Gaussian second-order update,
        :mod:`momp_opt.estimation.second_order`), ``iekf``, ``ukf``, ``ckf``, ``fej-ekf`` (first-estimates
        Jacobians, :mod:`momp_opt.estimation.fej`), ``gsf`` (Gaussian-sum EKF,
        :mod:`momp_opt.estimation.gsf`), ``rbpf`` (Rao-Blackwellised particle filter,
        :mod:`momp_opt.estimation.rbpf`), ``oracle-ekf`` (a diagnostic linearised about the true
        state, :mod:`momp_opt.estimation.oracle`); ``iterations`` for the iterated EKF, ``gsf``
        (:class:`~momp_opt.config.GSFSettings`) for the Gaussian-sum filter, ``rbpf``
        (:class:`~momp_opt.config.RBPFSettings`) for the particle filter; ``ieks`` (the EKF that re-linearises
        its history, :mod:`momp_opt.estimation.smoother`) with ``smoother``
        (:class:`~momp_opt.config.SmootherSettings`).
    model : SystemModel
    R : (m+1,) measurement noise variances
    """
    kind = settings.kind
    if kind == "ekf":
        return ExtendedKalmanFilter(model, R)
    if kind == "ekf2":
        from momp_opt.estimation.second_order import SecondOrderEKF

        return SecondOrderEKF(model, R)
    if kind == "iekf":
        from momp_opt.estimation.iekf import IteratedExtendedKalmanFilter

        return IteratedExtendedKalmanFilter(model, R, max_iterations=settings.iterations, tolerance=1e-4)
    if kind == "ukf":
        from momp_opt.estimation.ukf import UnscentedKalmanFilter

        return UnscentedKalmanFilter(model, R)
    if kind == "gsf":
        from momp_opt.estimation.gsf import GaussianSumFilter

        return GaussianSumFilter(model, R, settings.gsf)
    if kind == "rbpf":
        from momp_opt.estimation.rbpf import RaoBlackwellisedParticleFilter

        return RaoBlackwellisedParticleFilter(model, R, settings.rbpf)
    if kind == "ieks":
        from momp_opt.estimation.smoother import IteratedSmootherEKF

        return IteratedSmootherEKF(model, R, settings.smoother)
    if kind == "ckf":
        from momp_opt.estimation.ukf import CubatureKalmanFilter

        return CubatureKalmanFilter(model, R)
    if kind == "fej-ekf":
        from momp_opt.estimation.fej import FirstEstimatesEKF

        return FirstEstimatesEKF(model, R)
    if kind == "oracle-ekf":
        from momp_opt.estimation.oracle import TruthLinearisedEKF

        return TruthLinearisedEKF(model, R)
    raise ValueError(f"estimator.kind: unknown {kind!r}")


__all__ = [
    "ExtendedKalmanFilter",
    "Gaussian",
    "GaussianMixture",
    "covariance_is_valid",
    "joseph_update",
    "kalman_predict",
    "make_estimator",
    "moment_match",
    "position_components",
]
