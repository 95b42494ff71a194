"""Estimators of the joint UAV/SOP state (Section III-F)."""

from momp_opt.estimation.ekf import (
    ExtendedKalmanFilter,
    Gaussian,
    covariance_is_valid,
    joseph_update,
    kalman_predict,
)

__all__ = ["ExtendedKalmanFilter", "Gaussian", "covariance_is_valid", "joseph_update", "kalman_predict"]
