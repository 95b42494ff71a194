"""Gaussian-sum EKF for radio SLAM: a bank of Joseph-form EKFs over a split prior (issue 11).

The pseudorange (14) is nonlinear across the position priors: a spread sigma perpendicular to a
line of sight of length r makes the linearised range err by about sigma^2 / 2r, comparable to the
pseudorange noise for the unknown SOPs' 32 m priors at a few hundred metres and for the UAV's own
70 m prior. The EKF then settles confidently on a wrong solution in a tail of missions, and the
certificate (42) on its covariance is kept in only ~83 % of declarations.

The Gaussian-sum filter (Alspach & Sorenson 1972) replaces the prior of (13) by a mixture whose
components are narrow where the range is most nonlinear, runs one EKF per component (the paper's
Joseph-form update, Section III-F) and reweights the components by their pseudorange likelihood:

- :func:`binomial_split` / :func:`split_along` — split a Gaussian along one direction into a
  binomial mixture with the same mean and covariance (Raitoharju, Ali-Loytty & Piche 2015);
- :func:`split_prior` — split each unknown SOP's position prior across its line of sight from the
  UAV's prior mean, then the UAV's position prior along its principal axes;
- :func:`gsf_predict_stacked` / :func:`gsf_update_stacked` — the time and measurement updates of
  B missions x C component slots, batch-invariant (the one-mission filter is the B = 1 case, so the
  lockstep engine and :func:`momp_opt.mission.loop.run_mission` give the same bits);
- :func:`runnalls_reduce` — greedy merging of close components by the Runnalls (2007) upper bound
  on the Kullback-Leibler cost, moments preserved;
- :func:`adaptive_split` — adaptive splitting (``estimator.gsf.adaptive_split``): before an update,
  a component across which a pseudorange bends by more than a threshold (the second-order term of
  (14) in noise units, :func:`range_nonlinearity_stacked`) is split across that range's line of
  sight (Huber 2011; Raitoharju, Ali-Loytty & Piche 2015), moments preserved;
- :class:`GaussianSumFilter` — the estimator object with the interface of the others.

The certificate on a mixture is the weighted sum of the components' (42) bounds
(:func:`momp_opt.criteria.mixture_stopping_bound`); the planners see the moment-matched Gaussian
(:attr:`GaussianMixture.mean` / ``cov``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from momp_opt.config import GSFSettings
from momp_opt.estimation._gsf_kernels import (
    joseph_update_rows,
    joseph_update_rows_second_order,
    predict_slots,
    sequential_row_sums,
)
from momp_opt.estimation.ekf import (
    Gaussian,
    ekf_update_stacked,
    linearize_pseudoranges_stacked,
    measurement_covariance,
    sop_positions_of,
)
from momp_opt.estimation.mixture import GaussianMixture, moment_match
from momp_opt.estimation.second_order import cross_track_rows_stacked
from momp_opt.models import POS, SOP_DIM, UAV_DIM, SystemModel, transition_pairs


def binomial_split(n_components: int, spread: float) -> tuple[np.ndarray, np.ndarray]:
    """Weights and offsets of the binomial split of N(0, 1) into ``n_components`` of std ``spread``.

    sum_k w_k N(mu_k, spread^2) with w_k = binom(M - 1, k) / 2^(M - 1) and equally spaced
    mu_k = (k - (M - 1)/2) delta, delta^2 = 4 (1 - spread^2) / (M - 1), so that the mixture has mean
    0 and variance spread^2 + sum_k w_k mu_k^2 = 1 exactly (Raitoharju et al. 2015). M = 1 is N(0, 1).

    Returns
    -------
    weights, offsets : (M,), (M,)
    """
    M = int(n_components)
    if M == 1:
        return np.ones(1), np.zeros(1)
    k = np.arange(M)
    weights = np.array([math.comb(M - 1, int(i)) for i in k], dtype=float) / 2.0 ** (M - 1)
    delta = math.sqrt(4.0 * (1.0 - spread * spread) / (M - 1))
    return weights, (k - 0.5 * (M - 1)) * delta


def split_along(
    weights: np.ndarray, means: np.ndarray, covs: np.ndarray, direction: np.ndarray, n_components: int, spread: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split every component of a mixture along a state-space direction v, moments preserved.

    For a component N(m, P), y = v^T x has variance s2 = v^T P v and x | y is linear-Gaussian with
    gain g = P v / s2. Splitting y by :func:`binomial_split` gives components
    N(m + g sqrt(s2) mu_k, P - (1 - spread^2) P v v^T P / s2) with weights w w_k; their mixture has
    mean m and covariance P.

    Parameters
    ----------
    weights : (C,)
    means : (C, n)
    covs : (C, n, n)
    direction : (n,) v (any scale)
    n_components : int, odd
    spread : float in (0, 1)

    Returns
    -------
    weights, means, covs : (C M,), (C M, n), (C M, n, n), component c's children contiguous.
    """
    Pv = covs @ direction  # (C, n)
    return _split_by(weights, means, covs, Pv, Pv @ direction, n_components, spread)


def _split_by(
    weights: np.ndarray, means: np.ndarray, covs: np.ndarray, Pv: np.ndarray, s2: np.ndarray, n_components: int,
    spread: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The binomial split of every component c given P_c v_c (C, n) and v_c^T P_c v_c (C,), moments preserved."""
    w_k, mu_k = binomial_split(n_components, spread)
    shift = Pv / np.sqrt(s2)[:, None]  # g sqrt(s2)
    new_means = means[:, None, :] + mu_k[None, :, None] * shift[:, None, :]
    shrink = (1.0 - spread * spread) * Pv[:, :, None] * Pv[:, None, :] / s2[:, None, None]
    new_covs = np.repeat((covs - shrink)[:, None], len(w_k), axis=1)
    new_covs = 0.5 * (new_covs + np.swapaxes(new_covs, -1, -2))
    n = means.shape[1]
    return (weights[:, None] * w_k[None, :]).reshape(-1), new_means.reshape(-1, n), new_covs.reshape(-1, n, n)


def split_prior(prior: Gaussian, n_sops: int, sop_split: int, uav_split: int, spread: float) -> GaussianMixture:
    """The prior x_hat(0|-1), Sigma(0|-1) of (13) split where the pseudoranges (14) bend most.

    First each unknown SOP's position prior across the line of sight from the UAV's prior mean to
    the SOP's prior mean (the direction along which the range is nonlinear; splitting along it
    changes nothing, the issue's probe found), ``sop_split`` components each; then the UAV's
    position prior along each eigenvector of Sigma_r(0|-1), ``uav_split`` components each. The
    mixture has ``sop_split ** n_sops * uav_split ** 2`` components and exactly the prior's mean and
    covariance.

    Returns
    -------
    GaussianMixture
        Its ``first_means`` are the split means (the components' first estimates).
    """
    n = prior.mean.shape[0]
    w, m, P = np.ones(1), prior.mean[None].copy(), prior.cov[None].copy()
    r = prior.mean[POS]
    if sop_split > 1:
        for j in range(n_sops):
            i = UAV_DIM + SOP_DIM * j
            los = prior.mean[i : i + 2] - r
            los = los / np.linalg.norm(los)
            v = np.zeros(n)
            v[i], v[i + 1] = -los[1], los[0]  # across the line of sight
            w, m, P = split_along(w, m, P, v, sop_split, spread)
    if uav_split > 1:
        _, axes = np.linalg.eigh(prior.cov[POS, POS])
        for e in axes.T:
            v = np.zeros(n)
            v[POS] = e
            w, m, P = split_along(w, m, P, v, uav_split, spread)
    return GaussianMixture(w, m, P, first_means=m.copy(), updates=0)


def _sequential_sum(W: np.ndarray) -> np.ndarray:
    """sum over the last axis of (B, C), one column at a time (the same bits whatever C's padding)."""
    return sequential_row_sums(np.ascontiguousarray(W, dtype=float))


def normalize_weights(W: np.ndarray) -> np.ndarray:
    """Rows of (B, C) non-negative weights divided by their sums (sequential, batch-invariant)."""
    return W / _sequential_sum(W)[:, None]


def gsf_predict_stacked(
    model: SystemModel, means: np.ndarray, covs: np.ndarray, alive: np.ndarray,
    a: np.ndarray, cos_t: np.ndarray, sin_t: np.ndarray,
    out: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Time update (13) of every live component of B missions (C slots each) under its mission's input.

    Parameters
    ----------
    model : SystemModel
    means : (B, C, n)
    covs : (B, C, n, n)
    alive : (B, C) bool, the slots holding a component
    a, cos_t, sin_t : (B,) the missions' inputs
    out : (means, covs), optional
        C-contiguous float arrays of the same shapes, not overlapping the inputs, to write the live
        slots into; their dead slots are left as they are (not copied). The lockstep engine passes
        its spare buffers, so a step allocates nothing and never touches a dead slot.

    Returns
    -------
    means, covs : ``out``, or new arrays of the same shapes (dead slots copied from the inputs)

    Notes
    -----
    Compiled (:func:`momp_opt.estimation._gsf_kernels.predict_slots`): each live slot gets the bits
    :func:`~momp_opt.estimation.ekf.ekf_predict_stacked` gives its row.
    """
    rows, cols, vals = transition_pairs(model)
    f = np.ascontiguousarray
    means, covs = f(means, dtype=float), f(covs, dtype=float)
    M2, P2 = (np.empty_like(means), np.empty_like(covs)) if out is None else _checked_out(out, means, covs)
    predict_slots(means, covs, f(alive, dtype=bool), f(a, dtype=float), f(cos_t, dtype=float),
                  f(sin_t, dtype=float), rows, cols, vals, model.Q_fixed, model.pv_kernel, float(model.T),
                  float(model.q_a), float(model.q_theta), M2, P2, out is None)
    return M2, P2


def _checked_out(out, means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The output buffers of a stacked GSF step, checked: shapes, C order, no overlap with the inputs."""
    M2, P2 = out
    for buf, src in ((M2, means), (P2, covs)):
        if (buf.shape != src.shape or buf.dtype != np.float64 or not buf.flags.c_contiguous
                or np.shares_memory(buf, means) or np.shares_memory(buf, covs)):
            raise ValueError(f"gsf: an output buffer of shape {buf.shape} must be a separate C-contiguous float "
                             f"array of shape {src.shape}")
    return M2, P2


def joseph_update_stacked(
    mean: np.ndarray, cov: np.ndarray, innovation: np.ndarray, H: np.ndarray, R_diag: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Joseph-form Kalman measurement update of stacked beliefs, with log det S for the weights.

    P+ = (I - K H) P (I - K H)^T + K R K^T with K = P H^T S^-1 and S = H P H^T + R (the update of
    :func:`~momp_opt.estimation.ekf.joseph_update`), evaluated as A = P - K (H P),
    P+ = A - (A H^T) K^T + K R K^T: no n x n x n product, only products with the p measurements
    on one side (numpy's stacked matmul is fast for those), so a component costs about half a dense
    Joseph update. It agrees with the dense kernel to rounding (about 1e-15 relative on the paper's
    scenario).

    Parameters
    ----------
    mean : (B, n), cov : (B, n, n) prior x(k|k-1), Sigma(k|k-1)
    innovation : (B, p) z - h(x(k|k-1))
    H : (B, p, n) measurement Jacobians
    R_diag : (p,) measurement noise variances (R is diagonal, eq. (12))

    Returns
    -------
    mean, cov, nis, logdet : (B, n), (B, n, n), (B,), (B,)
        The posterior, nu^T S^-1 nu and log det S per row.

    Raises
    ------
    numpy.linalg.LinAlgError
        If an innovation covariance is not positive definite (callers re-run rows one by one).
    """
    nu = innovation
    Ht = np.swapaxes(H, -1, -2)
    HP = H @ cov  # (B, p, n)
    S = HP @ Ht
    S = 0.5 * (S + np.swapaxes(S, -1, -2)) + np.diag(R_diag)
    L = np.linalg.cholesky(S)  # raises for a row that is not positive definite
    logdet = 2.0 * np.log(np.diagonal(L, axis1=-2, axis2=-1)).sum(axis=-1)
    S_inv = np.linalg.inv(S)  # with p = 4, inverse and products beat LAPACK's solve with n + 1 columns
    Kt = S_inv @ HP  # K^T = S^-1 H P
    K = np.swapaxes(Kt, -1, -2)
    s_inv_nu = (S_inv @ nu[:, :, None])[:, :, 0]
    A = cov - K @ HP
    new_cov = A - (A @ Ht) @ Kt + (K * R_diag) @ Kt
    new_cov = 0.5 * (new_cov + np.swapaxes(new_cov, -1, -2))
    new_mean = mean + (K @ nu[:, :, None])[:, :, 0]
    nis = (nu * s_inv_nu).sum(axis=1)
    return new_mean, new_cov, nis, logdet


def pseudorange_linearisation(model: SystemModel):
    """The linearisation of (14) every component uses, as a callable for :func:`gsf_update_stacked`.

    ``linearise(means (R, n), anchor (R, 4), sop_positions (R, m, 2) or None) -> (h (R, p), H (R, p, n))``:
    the pseudoranges at each component's predicted mean, and their Jacobian there, or with the SOPs at
    ``sop_positions`` (the components' first estimates, :func:`linearize_pseudoranges_stacked`).
    """

    def linearise(mean, anchor_state, sop_positions=None):
        return linearize_pseudoranges_stacked(model, mean, anchor_state, sop_positions)

    return linearise


def iterated_linearisation(linearise, R_diag, m, P, z, anchor, sop_positions=None, iterations=1):
    """The innovation and Jacobian of the last of ``iterations`` Gauss-Newton relinearisations, stacked.

    The iterated EKF update (Bell & Cathey 1993; :func:`momp_opt.estimation.iekf.iterated_update`)
    of each row: x_0 = m, x_{i+1} = m + K_i (z - h(x_i) - H_i (m - x_i)) with H_i the Jacobian of
    (14) at x_i. Returns nu = z - h(x_N) - H_N (m - x_N) and H_N for N = iterations - 1, so that the
    Joseph update with (nu, H_N) has mean x_{N+1}; ``iterations = 1`` is the EKF's z - h(m), H(m).

    Parameters
    ----------
    linearise : callable, as :func:`gsf_update_stacked`'s
    R_diag : (p,)
    m : (R, n), P : (R, n, n) the predicted rows
    z : (R, p), anchor : (R, 4)
    sop_positions : (R, m, 2), optional, first-estimates Jacobians
    iterations : int >= 1

    Returns
    -------
    nu : (R, p), H : (R, p, n)
    """
    def lin(x):
        return linearise(x, anchor) if sop_positions is None else linearise(x, anchor, sop_positions)

    h, H = lin(m)
    nu = z - h
    x = m
    for _ in range(iterations - 1):
        HP = H @ P
        S = HP @ np.swapaxes(H, -1, -2) + np.diag(R_diag)
        x = m + (np.swapaxes(HP, -1, -2) @ np.linalg.solve(0.5 * (S + np.swapaxes(S, -1, -2)), nu[:, :, None]))[:, :, 0]
        h, H = lin(x)
        nu = z - h - (H @ (m - x)[:, :, None])[:, :, 0]
    return nu, H


def gsf_update_stacked(
    model: SystemModel, R: np.ndarray, weights: np.ndarray, means: np.ndarray, covs: np.ndarray,
    alive: np.ndarray, z: np.ndarray, anchor_state: np.ndarray, weight_floor: float, linearise=None,
    jacobian_sop_positions: np.ndarray | None = None, iterations: int = 1,
    out: tuple[np.ndarray, np.ndarray] | None = None, second_order: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Measurement update (14) of B missions' mixtures: one Joseph EKF per component, likelihood weights.

    Each live component i is updated by the paper's Joseph-form EKF (the compiled
    :func:`momp_opt.estimation._gsf_kernels.joseph_update_rows`, equal to
    :func:`joseph_update_stacked` to rounding) and reweighted
    by its predictive likelihood, w_i <- w_i N(nu_i; 0, S_i) / sum_j w_j N(nu_j; 0, S_j), computed as
    log w_i - (nis_i + log det S_i) / 2 (the common (2 pi)^(-p/2) cancels). Components whose weight
    falls below ``weight_floor`` are pruned (the heaviest is always kept) and the rest
    renormalised. A component whose update fails (singular S) or whose result is not finite is
    dropped; a mission left without components is ``failed``. Dead slots are zeroed so that sums
    over padded slots add exact zeros.

    Parameters
    ----------
    model : SystemModel
    R : (m+1, m+1)
    weights : (B, C) prior weights (0 in dead slots)
    means : (B, C, n) x_i(k|k-1)
    covs : (B, C, n, n) Sigma_i(k|k-1)
    alive : (B, C) bool
    z : (B, m+1) pseudoranges, anchor first
    anchor_state : (B, 4)
    weight_floor : float
    linearise : callable, optional
        (means (R, n), anchor (R, 4)) -> (h (R, p), H (R, p, n)) for the live rows; default the
        pseudoranges (14) at each component's mean (:func:`pseudorange_linearisation`). Any
        measurement model can be given (the linear-Gaussian case is the Kalman filter's).
    jacobian_sop_positions : (B, C, m, 2), optional
        Per component, the SOP positions H is evaluated at (first-estimates Jacobians).
    iterations : int
        Gauss-Newton relinearisations of each component's update (:func:`iterated_linearisation`);
        1 is the EKF's; the likelihood weight uses the last linearisation's innovation.
    out : (means, covs), optional
        Buffers as :func:`gsf_predict_stacked`'s ``out``: the live posteriors are written into them
        and every other slot is left as it is (garbage the caller never reads, as its weight is 0).
    second_order : bool
        Each component's update is the Gaussian second-order update of the pseudoranges (14)
        (:mod:`momp_opt.estimation.second_order`): innovation nu_i - diag(V_i) / 2 and innovation
        covariance S_i + (V_i o V_i) / 2 with V_i = W_i P_i W_i^T (p, p) of the component's predicted
        covariance, the likelihood weight with those. Only with the default ``linearise`` and
        ``iterations = 1`` (the second-order terms are of the range (14) about the predicted mean).

    Returns
    -------
    weights, means, covs, alive
        The posterior mixtures (new arrays, or ``out``; without ``out`` dead slots hold zeros).
    nis : (B,)
        sum_i w_i(k|k-1) nis_i, the components' NIS averaged with the predictive weights (NaN for a
        failed mission).
    """
    B, C, n = means.shape
    if second_order and (linearise is not None or iterations != 1):
        raise ValueError("gsf: second_order needs the pseudorange linearisation (14) and iterations = 1")
    rows = np.flatnonzero(alive.reshape(-1))
    owner = rows // C
    if linearise is None:
        linearise = pseudorange_linearisation(model)
    sop_rows = None
    if jacobian_sop_positions is not None:
        sop_rows = jacobian_sop_positions.reshape(B * C, *jacobian_sop_positions.shape[2:])[rows]
    R_diag = np.diagonal(R).copy()
    m_rows = means.reshape(B * C, n)[rows]
    P_rows = covs.reshape(B * C, n, n)[rows] if iterations > 1 else None  # the EKF's nu, H need no P
    try:
        nu_r, H_r = iterated_linearisation(linearise, R_diag, m_rows, P_rows, z[owner], anchor_state[owner],
                                           sop_rows, iterations)
    except np.linalg.LinAlgError:  # a singular S while iterating: those rows fail in the update below
        nu_r, H_r = iterated_linearisation(linearise, R_diag, m_rows, P_rows, z[owner], anchor_state[owner],
                                           sop_rows, 1)
    means, covs = np.ascontiguousarray(means, dtype=float), np.ascontiguousarray(covs, dtype=float)
    if out is None:
        new_means, new_covs = np.zeros_like(means), np.zeros_like(covs)
    else:
        new_means, new_covs = _checked_out(out, means, covs)
    if second_order:  # the Hessians' rows at each component's predicted mean; V, bias and Delta in the kernel
        W_r = cross_track_rows_stacked(model, m_rows, anchor_state[owner])
        nis_r, logdet, failed = joseph_update_rows_second_order(
            means, covs, rows, np.ascontiguousarray(nu_r, dtype=float), np.ascontiguousarray(H_r, dtype=float),
            W_r, R_diag, new_means, new_covs)
    else:
        nis_r, logdet, failed = joseph_update_rows(
            means, covs, rows, np.ascontiguousarray(nu_r, dtype=float), np.ascontiguousarray(H_r, dtype=float),
            R_diag, new_means, new_covs)
    loglik = np.full(B * C, -np.inf)
    loglik[rows] = np.where(failed, -np.inf, -0.5 * (nis_r + logdet))
    nis_slot = np.zeros(B * C)
    nis_slot[rows] = np.where(failed, 0.0, nis_r)
    loglik = loglik.reshape(B, C)
    live = alive & np.isfinite(loglik)
    with np.errstate(divide="ignore"):
        logw = np.where(live, np.log(np.where(live, weights, 1.0)) + loglik, -np.inf)
    top = logw.max(axis=1)
    ok = np.isfinite(top)
    W = np.where(live, np.exp(logw - np.where(ok, top, 0.0)[:, None]), 0.0)
    W[~ok] = 0.0
    W[~ok, 0] = 1.0  # placeholder for failed missions (reported through nis = NaN and alive all False)
    W = normalize_weights(W)
    heaviest = np.zeros_like(live)
    heaviest[np.arange(B), np.argmax(W, axis=1)] = True
    live = live & ((W >= weight_floor) | heaviest) & ok[:, None]
    W = np.where(live, W, 0.0)
    W[~ok, 0] = 1.0
    W = normalize_weights(W)
    W[~ok] = 0.0
    prior_w = np.where(alive, weights, 0.0)
    nis = _sequential_sum(prior_w * nis_slot.reshape(B, C))
    nis[~ok] = np.nan
    if out is None:
        pruned = rows[~live.reshape(-1)[rows]]
        new_means.reshape(B * C, n)[pruned] = 0.0
        new_covs.reshape(B * C, n, n)[pruned] = 0.0
    return W, new_means, new_covs, live, nis


def range_nonlinearity_stacked(
    model: SystemModel, R_diag: np.ndarray, mean: np.ndarray, cov: np.ndarray, anchor_state: np.ndarray,
) -> np.ndarray:
    """How far each pseudorange (14) bends across a Gaussian belief, in units of its noise.

    The range rho = ||r - r_s|| has Hessian (I - u u^T) / rho in the relative position r - r_s, so
    linearising it at the mean errs by about v_perp / (2 rho) on average, where v_perp = u_perp^T
    Cov(r - r_s) u_perp is the variance across the line of sight u (Cov(r - r_s) = Sigma_rr + Sigma_ss
    - Sigma_rs - Sigma_sr for an unknown SOP; Sigma_rr for the anchor). The measure is that
    second-order term over the pseudorange's noise standard deviation,
    eta_j = v_perp,j / (2 rho_j sqrt(R_jj)), the kind of criterion Huber (2011) splits on, used here
    the other way round (``docs/estimators.md`` §4.1 measures what collapsing at a threshold costs:
    the bias repeats at every step, so even 0.1-0.3 matters).

    Parameters
    ----------
    model : SystemModel
    R_diag : (m+1,) pseudorange noise variances, anchor first
    mean : (B, n), cov : (B, n, n) the beliefs (for a mixture, its moment-matched Gaussian)
    anchor_state : (B, 4)

    Returns
    -------
    eta : (B, m+1), anchor first
    """
    from momp_opt.models import sop_positions_stacked

    sx, sy, _ = sop_positions_stacked(mean, anchor_state, model.n_sops)
    dx, dy = mean[:, 0:1] - sx, mean[:, 1:2] - sy
    rho = np.sqrt(dx * dx + dy * dy)
    with np.errstate(divide="ignore", invalid="ignore"):  # a belief on an emitter: eta is NaN (never collapses)
        px, py = -dy / rho, dx / rho  # u_perp
    n = mean.shape[1]
    D = np.zeros((model.n_sops + 1, 2, n))  # r - r_s = D x (the anchor's position is known)
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    for j in range(model.n_sops):
        s = UAV_DIM + SOP_DIM * j
        D[j + 1, 0, s] = D[j + 1, 1, s + 1] = -1.0
    C = np.einsum("pin,bnm,pjm->bpij", D, cov, D)  # (B, m+1, 2, 2)
    v_perp = px * px * C[..., 0, 0] + 2.0 * px * py * C[..., 0, 1] + py * py * C[..., 1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return v_perp / (2.0 * rho * np.sqrt(np.asarray(R_diag, dtype=float)))


def component_nonlinearity(
    model: SystemModel, R_diag: np.ndarray, means: np.ndarray, covs: np.ndarray, anchor_state: np.ndarray,
) -> np.ndarray:
    """:func:`range_nonlinearity_stacked` of C components at one anchor state, from the covariances' 2 x 2 blocks.

    eta_ij = v_perp,ij / (2 rho_ij sigma_j) with Cov(r - r_sj) = Sigma_rr + Sigma_ss - Sigma_rs - Sigma_sr
    read off the blocks directly (no product with the selection matrices: the adaptive split tests
    every component at every update, and the dense form costs as much as the update itself). Equal
    to :func:`range_nonlinearity_stacked` to rounding (``tests/test_gsf_adaptive.py``).

    Parameters
    ----------
    model : SystemModel
    R_diag : (m+1,)
    means : (C, n), covs : (C, n, n) the components' predicted beliefs
    anchor_state : (4,)

    Returns
    -------
    eta : (C, m+1), anchor first (NaN for a component on an emitter)
    """
    from momp_opt.models import sop_positions_stacked

    C = means.shape[0]
    sx, sy, _ = sop_positions_stacked(means, np.broadcast_to(anchor_state, (C, 4)), model.n_sops)
    dx, dy = means[:, 0:1] - sx, means[:, 1:2] - sy
    rho = np.sqrt(dx * dx + dy * dy)
    cxx = np.empty_like(rho)
    cxy = np.empty_like(rho)
    cyy = np.empty_like(rho)
    cxx[:, 0], cxy[:, 0], cyy[:, 0] = covs[:, 0, 0], covs[:, 0, 1], covs[:, 1, 1]  # the anchor's position is known
    for j in range(model.n_sops):
        i = UAV_DIM + SOP_DIM * j
        cxx[:, j + 1] = covs[:, 0, 0] + covs[:, i, i] - covs[:, 0, i] - covs[:, i, 0]
        cxy[:, j + 1] = covs[:, 0, 1] + covs[:, i, i + 1] - covs[:, 0, i + 1] - covs[:, i, 1]
        cyy[:, j + 1] = covs[:, 1, 1] + covs[:, i + 1, i + 1] - covs[:, 1, i + 1] - covs[:, i + 1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):  # a component on an emitter: NaN (never split)
        px, py = -dy / rho, dx / rho
        v_perp = px * px * cxx + 2.0 * px * py * cxy + py * py * cyy
        return v_perp / (2.0 * rho * np.sqrt(np.asarray(R_diag, dtype=float)))


def cross_track_directions(model: SystemModel, means: np.ndarray, anchor_state: np.ndarray,
                           which: np.ndarray) -> np.ndarray:
    """The state-space direction across the line of sight of one pseudorange (14) per component.

    For pseudorange j (0 the anchor, j >= 1 unknown SOP j) at component mean m, v = D_j^T u_perp
    with u_perp the unit vector across the line of sight from the SOP to the UAV and D_j x = r - r_sj
    (the UAV's position alone for the anchor, whose position is known). Then v^T P v is exactly the
    v_perp,j of :func:`range_nonlinearity_stacked`, the variance along which the range (14) bends.

    Parameters
    ----------
    model : SystemModel
    means : (C, n)
    anchor_state : (4,)
    which : (C,) int, the pseudorange of each component, anchor first

    Returns
    -------
    v : (C, n)
    """
    from momp_opt.models import sop_positions_stacked

    C, n = means.shape
    sx, sy, _ = sop_positions_stacked(means, np.broadcast_to(anchor_state, (C, 4)), model.n_sops)
    rows = np.arange(C)
    dx, dy = means[:, 0] - sx[rows, which], means[:, 1] - sy[rows, which]
    rho = np.sqrt(dx * dx + dy * dy)
    v = np.zeros((C, n))
    v[:, 0], v[:, 1] = -dy / rho, dx / rho
    sop = which >= 1
    col = UAV_DIM + SOP_DIM * (which[sop] - 1)
    v[rows[sop], col], v[rows[sop], col + 1] = dy[sop] / rho[sop], -dx[sop] / rho[sop]
    return v


def split_along_each(
    weights: np.ndarray, means: np.ndarray, covs: np.ndarray, directions: np.ndarray, n_components: int,
    spread: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`split_along` with one direction per component (the adaptive split's).

    Component c is split along ``directions[c]`` into the binomial mixture of
    :func:`binomial_split`: children N(m + g sqrt(s2) mu_k, P - (1 - spread^2) P v v^T P / s2), weights
    w w_k, with s2 = v^T P v and g = P v / s2, whose mixture has exactly the parent's mean and
    covariance; along v each child's variance is spread^2 s2.

    Returns
    -------
    weights, means, covs : (C M,), (C M, n), (C M, n, n), component c's children contiguous.
    """
    Pv = np.einsum("cij,cj->ci", covs, directions)
    return _split_by(weights, means, covs, Pv, np.einsum("ci,ci->c", Pv, directions), n_components, spread)


def adaptive_split(
    model: SystemModel, R_diag: np.ndarray, mixture: GaussianMixture, anchor_state: np.ndarray, threshold: float,
    n_components: int, spread: float, max_depth: int, max_components: int,
) -> tuple[GaussianMixture, int]:
    """Split the components across which a pseudorange (14) bends too much (adaptive Gaussian sum).

    Before the update (14), the EKF of component i linearises the ranges at its predicted mean; its
    error is, on average, the second-order term eta_ij = v_perp,ij / (2 rho_ij sigma_j) of
    :func:`range_nonlinearity_stacked` (:func:`component_nonlinearity`), in noise standard
    deviations, of the component's own mean and covariance. A component whose worst eta_ij
    exceeds ``threshold`` is split across that pseudorange's line of sight
    (:func:`cross_track_directions`, :func:`split_along_each`): each child's variance along it is
    ``spread**2`` times the parent's, and so is (about) its eta_ij. The children are tested
    again, up to ``max_depth`` splits along a lineage (Huber 2011's adaptive splitting on a
    nonlinearity measure; Raitoharju, Ali-Loytty & Piche 2015's binomial split). A
    split keeps the mixture's mean and covariance. The children of a component take its place, in
    order, and inherit its first estimate.

    When a round would take the mixture past ``max_components``, the components with the largest
    w_i eta_i (the weighted linearisation error) split first, as many as fit.

    Parameters
    ----------
    model : SystemModel
    R_diag : (m+1,) pseudorange noise variances, anchor first
    mixture : GaussianMixture
        The predicted mixture x_i(k|k-1), Sigma_i(k|k-1); ``depths`` None is all 0.
    anchor_state : (4,)
    threshold : float
    n_components : int, odd >= 3
    spread : float in (0, 1)
    max_depth, max_components : int

    Returns
    -------
    mixture : GaussianMixture
        With ``depths`` set (the input itself when nothing split and ``depths`` was set).
    splits : int
        The number of components split.
    """
    w, m, P = mixture.weights, mixture.means, mixture.covs
    first = mixture.first_means
    C = w.shape[0]
    depth = np.zeros(C, dtype=np.int64) if mixture.depths is None else mixture.depths
    anchor = np.asarray(anchor_state, dtype=float)
    splits = 0
    for _ in range(max_depth):
        eta = component_nonlinearity(model, R_diag, m, P, anchor)
        eta = np.where(np.isfinite(eta), eta, -np.inf)  # a component on an emitter is not split
        which = np.argmax(eta, axis=1)
        worst = eta[np.arange(C), which]
        cand = np.flatnonzero((worst > threshold) & (depth < max_depth))
        room = (max_components - C) // (n_components - 1)
        if cand.size == 0 or room <= 0:
            break
        if cand.size > room:  # the largest weighted linearisation errors first, then in order
            order = np.argsort(-(w[cand] * worst[cand]), kind="stable")
            cand = np.sort(cand[order[:room]])
        cw, cm, cP = split_along_each(w[cand], m[cand], P[cand], cross_track_directions(model, m[cand], anchor,
                                                                                        which[cand]),
                                      n_components, spread)
        counts = np.ones(C, dtype=np.int64)
        counts[cand] = n_components
        src = np.repeat(np.arange(C), counts)  # each new slot's parent, in order
        child = np.repeat(np.isin(np.arange(C), cand), counts)
        w, m, P = w[src], m[src], P[src]
        w[child], m[child], P[child] = cw, cm, cP
        depth = depth[src] + child
        if first is not None:
            first = first[src]
        C = w.shape[0]
        splits += cand.size
    if splits == 0 and mixture.depths is not None:
        return mixture, 0
    return GaussianMixture(w, m, P, first_means=first, updates=mixture.updates, depths=depth), splits


def collapse_stacked(
    weights: np.ndarray, means: np.ndarray, covs: np.ndarray, alive: np.ndarray, mean: np.ndarray,
    cov: np.ndarray, nonlinearity: np.ndarray, threshold: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Replace a mixture by its moment-matched Gaussian once no pseudorange bends across it.

    A mission whose worst range nonlinearity (:func:`range_nonlinearity_stacked` of its
    moment-matched belief) is at most ``threshold`` has little linearisation error left for the
    components to resolve; its mixture becomes the one component N(mean, cov), with the same first
    two moments (the means' spread included, so the certificate on it is the more cautious one).
    From then on the mission runs the paper's EKF. ``threshold = 0`` never collapses.

    Parameters
    ----------
    weights, means, covs, alive : (B, C), (B, C, n), (B, C, n, n), (B, C) the mixtures
    mean, cov : (B, n), (B, n, n) their moment-matched Gaussians (:func:`moment_match`)
    nonlinearity : (B, m+1) eta of each pseudorange
    threshold : float

    Returns
    -------
    weights, means, covs, alive : the mixtures, collapsed rows in slot 0 (new arrays)
    collapsed : (B,) bool, the rows collapsed here (those with more than one component)
    """
    collapsed = (nonlinearity.max(axis=1) <= threshold) & (alive.sum(axis=1) > 1)
    if not collapsed.any():
        return weights, means, covs, alive, collapsed
    W, M, P, A = weights.copy(), means.copy(), covs.copy(), alive.copy()
    W[collapsed], M[collapsed], P[collapsed], A[collapsed] = 0.0, 0.0, 0.0, False
    W[collapsed, 0], M[collapsed, 0], P[collapsed, 0], A[collapsed, 0] = 1.0, mean[collapsed], cov[collapsed], True
    return W, M, P, A, collapsed


def merge_pair_cost(w: np.ndarray, m: np.ndarray, P: np.ndarray, i: np.ndarray, j: np.ndarray,
                    logdet: np.ndarray) -> np.ndarray:
    """Runnalls's upper bound on the KL cost of merging components i and j (pairs as index arrays).

    B(i, j) = [(w_i + w_j) log det P_ij - w_i log det P_i - w_j log det P_j] / 2 with P_ij the
    covariance of the moment-preserving merge (Runnalls 2007, eq. 21).
    """
    wi, wj = w[i], w[j]
    _, Pij = _merge_moments(wi, wj, m[i], m[j], P[i], P[j])
    return 0.5 * ((wi + wj) * np.linalg.slogdet(Pij)[1] - wi * logdet[i] - wj * logdet[j])


def _merge_moments(wi, wj, mi, mj, Pi, Pj):
    """Mean and covariance of the moment-preserving merge of (stacks of) two weighted components."""
    ws = wi + wj
    a, b = (wi / ws)[..., None], (wj / ws)[..., None]
    mean = a * mi + b * mj
    e = mi - mj
    cov = a[..., None] * Pi + b[..., None] * Pj + (a * b)[..., None] * e[..., :, None] * e[..., None, :]
    return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2))


def runnalls_reduce(
    w: np.ndarray, m: np.ndarray, P: np.ndarray, threshold: float, max_components: int,
    first: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Greedy Runnalls reduction of one mixture: merge the cheapest pair while it is cheap or too many.

    Repeatedly merges the pair of least :func:`merge_pair_cost` while that cost is below
    ``threshold`` or more than ``max_components`` remain. Each merge preserves the mixture's mean
    and covariance (the merged component has the pair's first two moments). The merged component
    takes the lower index; order is otherwise kept.

    Parameters
    ----------
    w : (C,), m : (C, n), P : (C, n, n)
    first : (C, n), optional
        The components' first estimates; a merged component's is the weighted mean of the pair's.

    Returns
    -------
    w, m, P, first of the reduced mixture (new arrays; ``first`` None if not given).
    """
    w, m, P, first, _ = runnalls_reduce_grouped(w, m, P, threshold, max_components, first)
    return w, m, P, first


def runnalls_reduce_grouped(
    w: np.ndarray, m: np.ndarray, P: np.ndarray, threshold: float, max_components: int,
    first: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """:func:`runnalls_reduce`, and which reduced component each input component ended in.

    Returns
    -------
    w, m, P, first : as :func:`runnalls_reduce`'s
    group : (C,) int, the index in the reduced mixture of the component input component i was merged
        into (i's own index there if it was kept as it was)
    """
    C = w.shape[0]
    w, m, P = w.copy(), m.copy(), P.copy()
    first = None if first is None else first.copy()
    into = np.arange(C)
    if C < 2 or (threshold <= 0.0 and C <= max_components):
        return w, m, P, first, into
    logdet = np.linalg.slogdet(P)[1]
    cost = np.full((C, C), np.inf)
    iu, ju = np.triu_indices(C, 1)
    for s in range(0, iu.size, 4096):  # bounded memory: a chunk of pairs at a time
        cost[iu[s:s + 4096], ju[s:s + 4096]] = merge_pair_cost(w, m, P, iu[s:s + 4096], ju[s:s + 4096], logdet)
    alive = np.ones(C, dtype=bool)
    count = C
    while count > 1:
        flat = int(np.argmin(cost))
        i, j = divmod(flat, C)
        if not (cost[i, j] < threshold or count > max_components):
            break
        m[i], P[i] = _merge_moments(w[i], w[j], m[i], m[j], P[i], P[j])
        if first is not None:
            first[i] = (w[i] * first[i] + w[j] * first[j]) / (w[i] + w[j])
        w[i] = w[i] + w[j]
        alive[j] = False
        into[into == j] = i
        count -= 1
        cost[j, :] = cost[:, j] = np.inf
        logdet[i] = np.linalg.slogdet(P[i])[1]
        others = np.flatnonzero(alive)
        others = others[others != i]
        if others.size:
            lo, hi = np.minimum(others, i), np.maximum(others, i)
            cost[lo, hi] = merge_pair_cost(w, m, P, lo, hi, logdet)
    rank = np.cumsum(alive) - 1  # a kept component's index in the reduced mixture
    return w[alive], m[alive], P[alive], (None if first is None else first[alive]), rank[into]


def reduce_stacked(
    weights: np.ndarray, means: np.ndarray, covs: np.ndarray, alive: np.ndarray, threshold: float,
    max_components: int, first: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """:func:`runnalls_reduce` of each mission's live components, written back to its first slots in order.

    Shapes as :func:`gsf_update_stacked`'s; ``first`` (B, C, n) the first estimates, if kept. Returns
    new arrays, or the inputs themselves when no mission has anything to merge.
    """
    counts = alive.sum(axis=1)
    due = (counts >= 2) & ((threshold > 0.0) | (counts > max_components))
    if not due.any():  # nothing to merge: the inputs as they are (no copy of the slots)
        return weights, means, covs, alive, first
    W, M, P, A = weights.copy(), means.copy(), covs.copy(), alive.copy()
    F = None if first is None else first.copy()
    for b in np.flatnonzero(due):
        idx = np.flatnonzero(A[b])
        w, m, c, f = runnalls_reduce(W[b, idx], M[b, idx], P[b, idx], threshold, max_components,
                                     None if F is None else F[b, idx])
        W[b], M[b], P[b], A[b] = 0.0, 0.0, 0.0, False
        k = w.shape[0]
        W[b, :k], M[b, :k], P[b, :k], A[b, :k] = w, m, c, True
        if F is not None:
            F[b] = 0.0
            F[b, :k] = f
    return W, M, P, A, F


def compact_slots(*arrays: np.ndarray, alive: np.ndarray) -> tuple[np.ndarray, ...]:
    """Move each mission's live slots to the front, in order, and drop slots no mission uses.

    The live components keep their order, so every sum over components gives the same bits.
    Returns the arrays (B, C', ...) followed by the new ``alive`` (B, C').
    """
    order = np.argsort(~alive, axis=1, kind="stable")
    width = max(int(alive.sum(axis=1).max()), 1)
    order = order[:, :width]
    out = []
    for arr in arrays:
        idx = order.reshape(order.shape + (1,) * (arr.ndim - 2))
        out.append(np.take_along_axis(arr, idx, axis=1))
    return (*out, np.take_along_axis(alive, order, axis=1))


def merge_due(updates: int, merge_interval: int) -> bool:
    """Whether the merging pass runs after the ``updates``-th measurement update (every interval)."""
    return updates % merge_interval == 0


class GaussianSumFilter:
    """Gaussian-sum EKF over the joint UAV/SOP state (Section III-F), beliefs are :class:`GaussianMixture`.

    :meth:`initialize` splits the Gaussian prior (:func:`split_prior`); :meth:`predict` and
    :meth:`update` are the B = 1 case of :func:`gsf_predict_stacked` / :func:`gsf_update_stacked`
    followed, every ``merge_interval`` updates, by :func:`runnalls_reduce`. With one component (no
    split) it is the EKF to rounding (the compiled component kernel groups its products
    differently); with ``adaptive_split`` a one-component mixture's update is the EKF's own kernel,
    so it is the EKF bit for bit until a component splits (:func:`adaptive_split`, before the
    update of (14)).

    Parameters
    ----------
    model : SystemModel
    R : (m+1,) or (m+1, m+1) measurement noise
    settings : GSFSettings
        ``[estimator.gsf]`` (default: :class:`momp_opt.config.GSFSettings`'s defaults).
    """

    name = "gsf"

    def __init__(self, model: SystemModel, R: np.ndarray, settings=None):
        self.model = model
        self.R = measurement_covariance(R)
        self.settings = settings if settings is not None else GSFSettings()

    def initialize(self, prior: Gaussian) -> GaussianMixture:
        """Split the prior x_hat(0|-1), Sigma(0|-1) into the filter's starting mixture."""
        s = self.settings
        return split_prior(prior, self.model.n_sops, s.sop_split, s.uav_split, s.split_spread)

    def _as_mixture(self, belief) -> GaussianMixture:
        return belief if isinstance(belief, GaussianMixture) else self.initialize(belief)

    def predict(self, belief: GaussianMixture, a: float, theta: float) -> GaussianMixture:
        """Propagate every component with input u = (a, theta), eq. (13); weights unchanged."""
        b = self._as_mixture(belief)
        C = b.n_components
        means, covs = gsf_predict_stacked(
            self.model, b.means[None], b.covs[None], np.ones((1, C), dtype=bool), np.array([float(a)]),
            np.array([math.cos(float(theta))]), np.array([math.sin(float(theta))]),
        )
        return GaussianMixture(b.weights, means[0], covs[0], first_means=b.first_means, updates=b.updates,
                               depths=b.depths)

    def update(self, belief: GaussianMixture, z: np.ndarray, anchor_state: np.ndarray) -> tuple[GaussianMixture, float]:
        """Fuse pseudoranges z (anchor first), eq. (14): per-component EKF, likelihood weights, pruning.

        Raises
        ------
        numpy.linalg.LinAlgError
            When every component's update failed (the filter has diverged).
        """
        b = self._as_mixture(belief)
        s = self.settings
        adaptive = s.adaptive_split
        if adaptive:
            if math.isfinite(s.split_threshold):  # split where this update's linearisation of (14) would err
                b, _ = adaptive_split(self.model, np.diagonal(self.R), b, anchor_state, s.split_threshold,
                                      s.split_components, s.split_spread, s.max_split_depth, s.max_components)
            elif b.depths is None:
                b = dataclasses.replace(b, depths=np.zeros(b.n_components, dtype=np.int64))
            if b.n_components == 1 and s.iterations == 1 and not s.second_order and s.jacobians == "latest":
                return self._ekf_update(b, z, anchor_state)
        C = b.n_components
        fej = s.jacobians == "first" and b.updates >= 1 and b.first_means is not None
        W, M, P, A, nis = gsf_update_stacked(
            self.model, self.R, b.weights[None], b.means[None], b.covs[None], np.ones((1, C), dtype=bool),
            np.asarray(z, dtype=float)[None], np.asarray(anchor_state, dtype=float)[None], s.weight_floor,
            jacobian_sop_positions=sop_positions_of(b.first_means, self.model.n_sops)[None] if fej else None,
            iterations=s.iterations, second_order=s.second_order,
        )
        if not A.any():
            raise np.linalg.LinAlgError("gsf: every component's update failed")
        updates = b.updates + 1
        keep = A[0]
        w, m, c = W[0, keep], M[0, keep], P[0, keep]
        # First estimates (as fej-ekf): each component's posterior after the initial update, k = 0.
        first = m.copy() if b.updates == 0 else (b.first_means[keep] if b.first_means is not None else None)
        depth = b.depths[keep] if adaptive else None
        if merge_due(updates, s.merge_interval):
            if adaptive:  # a merged component is as deep as its deepest part: no split-merge cycle beyond the cap
                C0 = w.shape[0]
                w, m, c, first, group = runnalls_reduce_grouped(w, m, c, s.merge_threshold, s.max_components, first)
                if w.shape[0] < C0:
                    merged = np.zeros(w.shape[0], dtype=np.int64)
                    np.maximum.at(merged, group, depth)
                    depth = merged
            else:
                w, m, c, first = runnalls_reduce(w, m, c, s.merge_threshold, s.max_components, first)
        if s.collapse_nonlinearity > 0.0 and w.shape[0] > 1:
            mean, cov = moment_match(w[None], m[None], c[None])
            eta = range_nonlinearity_stacked(self.model, np.diagonal(self.R), mean, cov,
                                             np.asarray(anchor_state, dtype=float)[None])
            if eta.max() <= s.collapse_nonlinearity:
                if first is not None:
                    first = (w[:, None] * first).sum(axis=0)[None]
                if depth is not None:
                    depth = depth.max(keepdims=True)
                w, m, c = np.ones(1), mean, cov
        return GaussianMixture(w, m, c, first_means=first, updates=updates, depths=depth), float(nis[0])

    def _ekf_update(self, b: GaussianMixture, z: np.ndarray, anchor_state: np.ndarray) -> tuple[GaussianMixture, float]:
        """A one-component adaptive mixture's update (14): the paper's EKF kernel itself.

        While nothing is nonlinear enough to split, the adaptive filter *is* the EKF (Section
        III-F), bit for bit: :func:`momp_opt.estimation.ekf.ekf_update_stacked`, the kernel of
        :class:`~momp_opt.estimation.ekf.ExtendedKalmanFilter` (the compiled component kernel groups
        its products differently and agrees only to rounding). A singular innovation covariance
        raises, as the EKF's does.
        """
        mean, cov, nis = ekf_update_stacked(self.model, self.R, b.means, b.covs, np.asarray(z, dtype=float)[None],
                                            np.asarray(anchor_state, dtype=float)[None])
        first = mean.copy() if b.updates == 0 else b.first_means
        return (GaussianMixture(np.ones(1), mean, cov, first_means=first, updates=b.updates + 1, depths=b.depths),
                float(nis[0]))


__all__ = [
    "GaussianSumFilter",
    "adaptive_split",
    "binomial_split",
    "collapse_stacked",
    "compact_slots",
    "component_nonlinearity",
    "cross_track_directions",
    "gsf_predict_stacked",
    "gsf_update_stacked",
    "iterated_linearisation",
    "joseph_update_stacked",
    "merge_due",
    "merge_pair_cost",
    "moment_match",
    "normalize_weights",
    "pseudorange_linearisation",
    "range_nonlinearity_stacked",
    "reduce_stacked",
    "runnalls_reduce",
    "runnalls_reduce_grouped",
    "split_along",
    "split_along_each",
    "split_prior",
]
