"""Unscented and cubature Kalman filters for radio SLAM (paper eqs. 13-14).

The dynamics (13) are linear-Gaussian, so the time update is the exact Kalman prediction (the
unscented transform of a linear map is exact); only the pseudorange update (14) uses sigma
points. The scaled unscented transform (Julier & Uhlmann; Julier 2002; Wan & van der Merwe 2000)
with ``lambda = alpha^2 (n + kappa) - n`` uses the 2n + 1 points
``x, x +/- sqrt(n + lambda) L[:, j]`` (``L L^T = P``) and weights

* ``W_m[0] = lambda / (n + lambda)``, ``W_c[0] = W_m[0] + 1 - alpha^2 + beta``,
* ``W_m[j] = W_c[j] = 1 / (2 (n + lambda))`` for j = 1..2n.

**Default: the spherical-radial cubature rule** ``alpha = 1, beta = 0, kappa = 0`` (Arasaratnam &
Haykin 2009), i.e. ``lambda = 0``: a zero-weight centre point and 2n equally weighted points at
``sqrt(n)`` standard deviations, all weights positive. The textbook ``alpha = 1e-3, beta = 2`` gives
``W_m[0] ~ -1e6`` in the n = 18 state of the paper's scenario (three unknown SOPs), which wrecks the
covariance in floating point, and ``kappa = 3 - n`` makes ``W_0`` negative; neither is advisable
here. :class:`CubatureKalmanFilter` is the UKF pinned to the cubature rule.

References
----------
.. [1] S. J. Julier and J. K. Uhlmann, "A new extension of the Kalman filter to nonlinear
   systems", Proc. SPIE 3068, Signal Processing, Sensor Fusion, and Target Recognition VI, 1997;
   "Unscented filtering and nonlinear estimation", Proc. IEEE 92(3), 401-422, 2004.
.. [2] S. J. Julier, "The scaled unscented transformation", Proc. American Control Conference,
   2002.
.. [3] E. A. Wan and R. van der Merwe, "The unscented Kalman filter for nonlinear estimation",
   Proc. IEEE AS-SPCC, 2000.
.. [4] I. Arasaratnam and S. Haykin, "Cubature Kalman filters", IEEE Transactions on Automatic
   Control, 54(6), 1254-1269, 2009.
"""

from __future__ import annotations

import numpy as np

from momp_opt.estimation.ekf import Gaussian, linear_predict, measurement_covariance, symmetrize
from momp_opt.models import POS, SOP_DIM, UAV_DIM, SystemModel, pseudorange


def unscented_weights(n: int, alpha: float, beta: float, kappa: float) -> tuple[float, np.ndarray, np.ndarray]:
    """Scaling and weights of the scaled unscented transform.

    Parameters
    ----------
    n : int
        State dimension.
    alpha, beta, kappa : float
        Spread, prior-knowledge (2 is optimal for Gaussians) and secondary scaling parameters.

    Returns
    -------
    gamma : float
        sqrt(n + lambda), the sigma-point spread in standard deviations.
    Wm, Wc : ndarray (2n+1,)
        Mean and covariance weights (centre point first).

    Raises
    ------
    ValueError
        If ``n + lambda <= 0`` (no valid sigma-point set).
    """
    lam = alpha * alpha * (n + kappa) - n
    c = n + lam
    if not (np.isfinite(c) and c > 0.0):
        raise ValueError(f"n + lambda = alpha^2 (n + kappa) must be positive (got {c!r})")
    Wm = np.full(2 * n + 1, 0.5 / c)
    Wc = Wm.copy()
    Wm[0] = lam / c
    Wc[0] = lam / c + 1.0 - alpha * alpha + beta
    return float(np.sqrt(c)), Wm, Wc


def sigma_points(mean: np.ndarray, cov: np.ndarray, gamma: float) -> np.ndarray:
    """The 2n + 1 points ``[x, x + gamma L, x - gamma L]`` (rows), ``L = chol(P)``. Shape (2n+1, n).

    Raises
    ------
    numpy.linalg.LinAlgError
        If ``cov`` is not finite or not positive definite (the filter has diverged).
    """
    if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(mean))):
        raise np.linalg.LinAlgError("sigma points: non-finite mean or covariance")
    L = np.linalg.cholesky(cov)  # raises LinAlgError when P lost positive definiteness
    D = gamma * L.T  # row j = gamma * column j of L
    return np.vstack([mean[None, :], mean + D, mean - D])


def measure_points(model, X: np.ndarray, anchor_state: np.ndarray) -> np.ndarray:
    """h(x) of (14) at each row of X, anchor first. Shape (N, p).

    Vectorised for :class:`~momp_opt.models.SystemModel` (same formula as ``SystemModel.measure``);
    any other model is evaluated point by point through its ``measure(x, anchor_state)``.
    """
    if isinstance(model, SystemModel):
        N, m = X.shape[0], model.n_sops
        sops = np.empty((N, m + 1, SOP_DIM))
        sops[:, 0] = anchor_state
        sops[:, 1:] = X[:, UAV_DIM:].reshape(N, m, SOP_DIM)
        return pseudorange(X[:, None, POS], X[:, 4:5], sops)
    return np.stack([np.asarray(model.measure(x, anchor_state), dtype=float) for x in X])


def unscented_update(
    model,
    mean: np.ndarray,
    cov: np.ndarray,
    z: np.ndarray,
    anchor_state: np.ndarray,
    R: np.ndarray,
    gamma: float,
    Wm: np.ndarray,
    Wc: np.ndarray,
):
    """Sigma-point measurement update.

    ``z_hat = sum W_m h(X_i)``, ``S = sum W_c (Z_i - z_hat)(.)^T + R``,
    ``P_xz = sum W_c (X_i - x)(Z_i - z_hat)^T``, ``K = P_xz S^-1``, ``x+ = x + K (z - z_hat)`` and
    ``P+ = P - K S K^T`` (symmetrised).

    Parameters
    ----------
    model : SystemModel or compatible (``measure(x, anchor_state)``)
    mean : (n,)
    cov : (n, n)
    z : (p,)
    anchor_state : (4,)
    R : (p, p)
    gamma : float
    Wm, Wc : (2n+1,)
        From :func:`unscented_weights`.

    Returns
    -------
    mean : (n,)
    cov : (n, n)
    nis : float
        nu^T S^-1 nu with ``nu = z - z_hat``.

    Raises
    ------
    numpy.linalg.LinAlgError
        If the prior covariance is not positive definite or S is singular.
    """
    X = sigma_points(mean, cov, gamma)
    Z = measure_points(model, X, anchor_state)
    z_hat = Wm @ Z
    dZ = Z - z_hat
    dX = X - mean
    dZw = dZ * Wc[:, None]
    S = symmetrize(dZw.T @ dZ + R)
    Pxz = dX.T @ dZw
    nu = z - z_hat
    sol = np.linalg.solve(S, np.column_stack([Pxz.T, nu]))
    K = sol[:, :-1].T
    new_cov = symmetrize(cov - K @ S @ K.T)
    return mean + K @ nu, new_cov, float(nu @ sol[:, -1])


class UnscentedKalmanFilter:
    """Unscented Kalman filter on the joint UAV/SOP state of (13)-(14) with a known anchor.

    Same interface as :class:`~momp_opt.estimation.ekf.ExtendedKalmanFilter`. The prediction is
    the exact linear Kalman prediction of (13); the update is the scaled unscented transform of the
    pseudorange model (14) (Julier & Uhlmann 1997/2004), see :func:`unscented_update`.

    Parameters
    ----------
    model : SystemModel
        Dynamics (13) and pseudorange model (14).
    R : ndarray (m+1,) or (m+1, m+1)
        Measurement noise variances (anchor first) or the full covariance.
    alpha : float, default 1.0
        Sigma-point spread.
    beta : float, default 0.0
        Weight on the centre point's covariance contribution (2 is the Gaussian-optimal choice of
        the scaled UT; 0 with alpha = 1, kappa = 0 is the cubature rule).
    kappa : float, default 0.0
        Secondary scaling.

    Notes
    -----
    **The defaults alpha = 1, beta = 0, kappa = 0 are the third-degree spherical-radial cubature
    rule** (Arasaratnam & Haykin 2009): zero centre weight, 2n points at sqrt(n) standard
    deviations with weights 1/(2n), all non-negative. They are chosen because the classical small
    alpha (1e-3) gives centre weights ~ -1e6 in n = 18 dimensions. ``beta = 2`` with ``alpha = 1``
    is also well behaved (Wc[0] = 2).

    If the covariance handed to :meth:`update` is not positive definite (its Cholesky factor fails)
    or is not finite, :class:`numpy.linalg.LinAlgError` is raised so that the caller can mark the
    run diverged.
    """

    name = "ukf"

    def __init__(self, model: SystemModel, R: np.ndarray, *, alpha: float = 1.0, beta: float = 0.0, kappa: float = 0.0):
        self.model = model
        self.R = measurement_covariance(R)
        if not (np.isfinite(alpha) and alpha > 0.0):
            raise ValueError(f"alpha must be positive (got {alpha!r})")
        self.alpha, self.beta, self.kappa = float(alpha), float(beta), float(kappa)
        self.gamma, self.Wm, self.Wc = unscented_weights(model.dim, self.alpha, self.beta, self.kappa)

    def predict(self, belief: Gaussian, a: float, theta: float) -> Gaussian:
        """Propagate the belief with input u = (a, theta): x(k+1|k), Sigma(k+1|k) of (13).

        Exact: the unscented transform of the linear map (13) equals the Kalman prediction.
        """
        return linear_predict(self.model, belief, a, theta)

    def update(self, belief: Gaussian, z: np.ndarray, anchor_state: np.ndarray) -> tuple[Gaussian, float]:
        """Fuse pseudoranges z (anchor first) through sigma points; returns the posterior and the NIS."""
        mean, cov, nis = unscented_update(
            self.model, belief.mean, belief.cov, np.asarray(z, dtype=float), anchor_state, self.R,
            self.gamma, self.Wm, self.Wc,
        )
        return Gaussian(mean, cov), nis


class CubatureKalmanFilter(UnscentedKalmanFilter):
    """Cubature Kalman filter (Arasaratnam & Haykin 2009) on (13)-(14).

    The UKF with alpha = 1, beta = 0, kappa = 0: 2n cubature points ``x +/- sqrt(n) L[:, j]`` with
    equal weights 1/(2n) (the centre point carries zero weight). Same interface as
    :class:`~momp_opt.estimation.ekf.ExtendedKalmanFilter`; takes no options.

    Parameters
    ----------
    model : SystemModel
    R : ndarray (m+1,) or (m+1, m+1)
    """

    name = "ckf"

    def __init__(self, model: SystemModel, R: np.ndarray):
        super().__init__(model, R, alpha=1.0, beta=0.0, kappa=0.0)
