"""Gaussian-mixture beliefs: the representation the Gaussian-sum filter carries (issue 11).

A :class:`GaussianMixture` is sum_i w_i N(m_i, P_i) over the joint state (13). Its ``mean`` and
``cov`` are the moment-matched Gaussian (the mixture's own first two moments, the spread of the
means included), so every consumer of a :class:`~momp_opt.estimation.ekf.Gaussian` belief — the
planners' J2 of (39), NEES, the records — reads a mixture without knowing it is one. Only the
certificate looks at the components (:func:`position_components`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from momp_opt.estimation._gsf_kernels import moment_match_slots
from momp_opt.models import POS


def moment_match(weights: np.ndarray, means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of sum_i w_i N(m_i, P_i), batch-invariant.

    mean = sum_i w_i m_i and cov = sum_i w_i (P_i + (m_i - mean)(m_i - mean)^T): the moments of the
    mixture itself, so merging all components into this one Gaussian preserves them exactly.

    The sums run over components in order, one component at a time, so a mission's moments do not
    depend on how many other missions (or zero-weight padding slots) are in its batch
    (``x + 0.0 == x``). A row whose one non-zero weight is exactly 1 is that component, bit for bit
    (its covariance symmetrised). Compiled: :func:`momp_opt.estimation._gsf_kernels.moment_match_slots`.

    Parameters
    ----------
    weights : (..., C) non-negative, summing to 1 over the last axis
    means : (..., C, n)
    covs : (..., C, n, n)

    Returns
    -------
    mean : (..., n)
    cov : (..., n, n)
    """
    weights = np.asarray(weights, dtype=float)
    lead, (C, n) = weights.shape[:-1], means.shape[-2:]
    W = np.ascontiguousarray(weights.reshape(-1, C))
    M = np.ascontiguousarray(np.asarray(means, dtype=float).reshape(-1, C, n))
    P = np.ascontiguousarray(np.asarray(covs, dtype=float).reshape(-1, C, n, n))
    mean, cov = moment_match_slots(W, M, P)
    return mean.reshape(*lead, n), cov.reshape(*lead, n, n)


@dataclass(frozen=True)
class GaussianMixture:
    """A Gaussian-mixture belief sum_i w_i N(means[i], covs[i]) over the joint state (13).

    Attributes
    ----------
    weights : ndarray (C,)
        Component weights, non-negative, summing to 1.
    means : ndarray (C, n)
    covs : ndarray (C, n, n)
    first_means : ndarray (C, n) or None
        Each component's first estimate, kept for first-estimates Jacobians (``jacobians = "first"``).
    updates : int
        Measurement updates the mixture has been through (the filter merges every few).
    depths : ndarray (C,) of int or None
        Each component's adaptive split depth (how many adaptive splits made it,
        ``estimator.gsf.max_split_depth``); None when the filter does not split adaptively.
    mean, cov : ndarray (n,), (n, n)
        The moment-matched Gaussian (:func:`moment_match`), computed once, when first read.
    """

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    first_means: np.ndarray | None = None
    updates: int = 0
    depths: np.ndarray | None = None

    @functools.cached_property
    def _moments(self) -> tuple[np.ndarray, np.ndarray]:
        return moment_match(self.weights, self.means, self.covs)

    @property
    def mean(self) -> np.ndarray:
        """The mixture's mean sum_i w_i m_i, (n,) (computed once, on first use)."""
        return self._moments[0]

    @property
    def cov(self) -> np.ndarray:
        """The mixture's covariance, the spread of the means included, (n, n) (computed once)."""
        return self._moments[1]

    @property
    def n_components(self) -> int:
        """C, the number of components."""
        return int(self.weights.shape[0])


def position_components(belief) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The UAV-position marginal of a belief as mixture components: (w, r_hat, Sigma_r).

    A :class:`~momp_opt.estimation.ekf.Gaussian` is the one-component case.

    Returns
    -------
    weights : (C,)
    r_hat : (C, 2)
    Sigma_r : (C, 2, 2)
    """
    if isinstance(belief, GaussianMixture):
        return belief.weights, belief.means[:, POS], belief.covs[:, POS, POS]
    return np.ones(1), belief.mean[None, POS], belief.cov[None, POS, POS]
