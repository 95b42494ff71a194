"""First-estimates Jacobian EKF (FEJ-EKF) for radio SLAM (paper eqs. 13-14).

The paper's EKF (Section III-F) linearises the pseudoranges (14) at the predicted mean
x(k|k-1), so the SOP positions in the measurement Jacobian H move with every update. In EKF SLAM
this makes the linearised system appear to gain information along directions the nonlinear system
cannot observe, and the filter becomes overconfident (inconsistent). Huang, Mourikis &
Roumeliotis [1]_ evaluate every Jacobian that involves a landmark at that landmark's *first
estimate*, so that all of them share one linearisation point for it and the observability
properties of the linearised system match those of the nonlinear one.

Here the dynamics (13) are linear, so the propagation Jacobian is exact and needs no change; the
change is in H of (14) alone. For each unknown SOP j the line-of-sight unit vector

.. math::

    u_j = \\frac{\\hat r(k|k-1) - \\bar r_{s_j}}{\\lVert \\hat r(k|k-1) - \\bar r_{s_j} \\rVert}

enters both the UAV-position block (+u_j^T) and the SOP-position block (-u_j^T) of row j, with
\\bar r_{s_j} the SOP's first estimate and \\hat r(k|k-1) the UAV's predicted position (as in [1]_,
where the robot part is linearised at its latest, predicted, estimate). The clock entries of H are
constants (+1, -1) and the anchor row involves no unknown emitter, so both are the EKF's. The
innovation is still z - h(x(k|k-1)) at the current predicted mean, and the update is the EKF's
Joseph form (:func:`~momp_opt.estimation.ekf.ekf_update_stacked` with ``jacobian_sop_positions``).

Which estimate is "first". An unknown SOP enters the state with a prior x_s(0|-1) (Table I) and is
first observed by the initial update at k = 0. The default first estimate is the SOP position mean
of that first posterior, x_s(0|0): it is the first estimate the filter itself produces from data,
the analogue of [1]_'s landmark initialised from its first observation, and it has absorbed the
k = 0 pseudoranges. The initial update itself can only linearise at the prior mean (it is exactly
the EKF's update). ``first_estimate="prior"`` uses x_s(0|-1) instead, so that every update,
k = 0 included, shares one SOP linearisation point.

Where the first estimates live. The filter object keeps no per-mission state: the first
estimates are carried in the belief, a :class:`FirstEstimatesGaussian` (a
:class:`~momp_opt.estimation.ekf.Gaussian` with one more field), which :meth:`FirstEstimatesEKF.predict`
and :meth:`FirstEstimatesEKF.update` pass on. An update given a plain ``Gaussian`` (no first
estimates; the mission loop's initial belief x(0|-1)) is the initial update: it is the EKF's and
captures the first estimates. Reusing one filter object across missions is therefore safe, as is
flying several missions with it at once. A caller that rebuilds a plain ``Gaussian(mean, cov)``
from a belief mid-mission drops the first estimates, and the next update captures new ones.

References
----------
.. [1] G. P. Huang, A. I. Mourikis and S. I. Roumeliotis, "Observability-based rules for
   designing consistent EKF SLAM estimators", The International Journal of Robotics Research,
   29(5), 502-528, 2010.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from momp_opt.estimation.ekf import (
    Gaussian,
    ekf_predict_stacked,
    ekf_update_stacked,
    measurement_covariance,
    sop_positions_of,
)
from momp_opt.models import SystemModel

#: The choices of ``first_estimate`` of :class:`FirstEstimatesEKF`.
FIRST_ESTIMATES = ("posterior", "prior")


@dataclass(frozen=True)
class FirstEstimatesGaussian(Gaussian):
    """A Gaussian belief N(mean, cov) over the joint state (13) that carries the SOPs' first estimates.

    Everything that reads a :class:`~momp_opt.estimation.ekf.Gaussian` (``mean``, ``cov``) reads
    it unchanged; only :class:`FirstEstimatesEKF` looks at ``first_sop_positions``.

    Attributes
    ----------
    mean : ndarray (n,)
    cov : ndarray (n, n)
    first_sop_positions : ndarray (m, 2)
        First estimate (x, y) of each unknown SOP, SOP j in row j (read-only), at which the
        Jacobian of (14) is evaluated.
    """

    first_sop_positions: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.first_sop_positions is None:
            raise ValueError("FirstEstimatesGaussian: first_sop_positions is required (use Gaussian without it)")
        first = np.array(self.first_sop_positions, dtype=float, copy=True)
        if first.ndim != 2 or first.shape[1] != 2:
            raise ValueError(f"first_sop_positions: expected shape (m, 2), got {first.shape}")
        first.setflags(write=False)
        object.__setattr__(self, "first_sop_positions", first)


def first_sop_positions(belief: Gaussian) -> np.ndarray | None:
    """The first SOP position estimates a belief carries, (m, 2), or None for a plain Gaussian."""
    return getattr(belief, "first_sop_positions", None)


class FirstEstimatesEKF:
    """EKF with first-estimates Jacobians for the unknown SOP positions (Huang et al. 2010).

    Same interface as :class:`~momp_opt.estimation.ekf.ExtendedKalmanFilter`. The prediction is
    the EKF's exact linear prediction through (13); the update is the EKF's Joseph-form update of
    (14) with H evaluated at (UAV predicted position, SOPs' first estimates) and the innovation at
    the predicted mean (see the module docstring for the choice of first estimate and for where it
    is kept).

    Parameters
    ----------
    model : SystemModel
        Dynamics (13) and pseudorange model (14).
    R : ndarray (m+1,) or (m+1, m+1)
        Measurement noise variances (anchor first) or the full covariance.
    first_estimate : {"posterior", "prior"}, default "posterior"
        ``"posterior"``: each SOP's position mean after the initial update, x_s(0|0);
        ``"prior"``: the prior mean x_s(0|-1) the initial update is linearised at.

    Notes
    -----
    The filter holds no per-mission state; the first estimates travel in the returned
    :class:`FirstEstimatesGaussian` beliefs. :meth:`update` on a plain ``Gaussian`` is the
    initial update (identical to the EKF's) and captures them.
    """

    name = "fej-ekf"

    def __init__(self, model: SystemModel, R: np.ndarray, *, first_estimate: str = "posterior"):
        if first_estimate not in FIRST_ESTIMATES:
            raise ValueError(f"first_estimate must be one of {list(FIRST_ESTIMATES)} (got {first_estimate!r})")
        self.model = model
        self.R = measurement_covariance(R)
        self.first_estimate = first_estimate

    def predict(self, belief: Gaussian, a: float, theta: float) -> Gaussian:
        """Propagate the belief with input u = (a, theta) through (13): x(k+1|k), Sigma(k+1|k).

        Bit-for-bit the EKF's prediction (:func:`~momp_opt.estimation.ekf.ekf_predict_stacked`,
        B = 1); the first estimates, if the belief has them, are passed on.
        """
        a, theta = float(a), float(theta)
        mean, cov = ekf_predict_stacked(
            self.model, belief.mean[None], belief.cov[None], np.array([a]),
            np.array([math.cos(theta)]), np.array([math.sin(theta)]),
        )
        first = first_sop_positions(belief)
        if first is None:
            return Gaussian(mean[0], cov[0])
        return FirstEstimatesGaussian(mean[0], cov[0], first)

    def update(self, belief: Gaussian, z: np.ndarray, anchor_state: np.ndarray) -> tuple[Gaussian, float]:
        """Fuse pseudoranges z (anchor first) of (14); returns the posterior and the NIS.

        Parameters
        ----------
        belief : Gaussian
            x(k|k-1), Sigma(k|k-1). A :class:`FirstEstimatesGaussian`: H at its first SOP
            estimates. A plain ``Gaussian``: the initial update, linearised at the mean as the EKF
            does, and the first estimates are captured (see ``first_estimate``).
        z : (m+1,) pseudoranges, anchor first
        anchor_state : (4,) known anchor state

        Returns
        -------
        posterior : FirstEstimatesGaussian
        nis : float
            nu^T S^-1 nu with nu = z - h(x(k|k-1)) and S = H Sigma(k|k-1) H^T + R for the H used.
        """
        m = self.model.n_sops
        first = first_sop_positions(belief)
        mean, cov, nis = ekf_update_stacked(
            self.model, self.R, belief.mean[None], belief.cov[None], np.asarray(z, dtype=float)[None],
            np.asarray(anchor_state, dtype=float)[None],
            jacobian_sop_positions=None if first is None else first[None],
        )
        if first is None:
            source = mean if self.first_estimate == "posterior" else belief.mean[None]
            first = sop_positions_of(source, m)[0]
        return FirstEstimatesGaussian(mean[0], cov[0], first), float(nis[0])
