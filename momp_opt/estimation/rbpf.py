"""Rao-Blackwellised particle filter for radio SLAM: particles over positions, a Kalman filter over the rest.

The pseudorange (14) is nonlinear only in the positions: given the UAV's position r and the unknown
SOPs' positions r_s,j, z_j = ||r - r_s,j|| + c dt_r - c dt_s,j + v_j is *linear* in the clocks, and the
dynamics (13) are linear in everything. So the joint state splits into the nonlinear part
x_n = (r, r_s,1, ..., r_s,m) (2 + 2m numbers) and the linear part x_l (velocities and clocks), and the
posterior factorises as p(x_l | x_n,0:k, z_0:k) p(x_n,0:k | z_0:k): a Kalman filter per particle of
position trajectories (the marginalised particle filter of Schon, Gustafsson & Nordlund 2005). No
pseudorange is ever linearised, so the filter has none of the EKF's linearisation bias; with enough
particles it is the exact posterior, which makes it the precision ceiling a real UAV could reach.

Each particle i carries a Gaussian N(m_i, P) over the *whole* state (13) whose position entries are its
sampled positions (their rows and columns of P are zero). The Riccati recursion of x_l given x_n does
not depend on the particle (the clocks' measurement matrix, F and Q(u) are common to all), so P is
shared and a step costs O(N n) for N particles:

- :func:`rbpf_predict` -- the time update (13) of every particle's Gaussian; then the UAV's new
  position is drawn from its predictive marginal (the exact proposal: the weights are unchanged) and
  the Gaussian conditioned on it, which is the marginalised filter's use of the dynamics of x_n as a
  measurement of x_l (the SOPs are static, their positions are not redrawn);
- :func:`rbpf_update` -- the pseudoranges (14): per particle the innovation z - h(m_i), one shared gain
  and Joseph-form covariance, and the weights multiplied by N(z; h(m_i), H P H^T + R);
- :func:`systematic_resample` and :func:`liu_west_move` -- when the effective sample size falls below
  ``resample_threshold`` N, systematic resampling (Kitagawa 1996), then the static positions are moved
  by the Liu & West (2001) kernel, which keeps the cloud's mean and covariance and restores the
  diversity resampling takes away (the linear states follow along the cloud's regression);
- :class:`ParticleBelief` -- the belief, a :class:`~momp_opt.estimation.mixture.GaussianMixture`
  whose components are the particles (zero position covariance), so planners and records read its
  moment-matched Gaussian unchanged;
- the certificate (42) over the particles is :func:`momp_opt.criteria.particle_miss_bound`: an
  exact (Clopper-Pearson) upper confidence bound on the miss probability from the particles' miss
  share and effective sample size, so the Monte Carlo error cannot make it declare.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from momp_opt.config import RBPFSettings
from momp_opt.estimation.ekf import Gaussian, measurement_covariance, symmetrize
from momp_opt.estimation.mixture import GaussianMixture
from momp_opt.models import POS, SOP_DIM, UAV_DIM, SystemModel, pseudorange_stacked, transition_mean_stacked

#: Stream tag of the filter's own random numbers (mixed with the mission seed; the truth's noise never
#: sees them, so every estimator flies on the same common random numbers).
RBPF_STREAM = 0x52425046


def position_index(n_sops: int) -> np.ndarray:
    """Indices of x_n = (r, r_s,1, ..., r_s,m) in the joint state (13). Shape (2 + 2m,)."""
    idx = [0, 1]
    for j in range(n_sops):
        s = UAV_DIM + SOP_DIM * j
        idx += [s, s + 1]
    return np.array(idx)


def clock_measurement_matrix(n_sops: int) -> np.ndarray:
    """H_l of (14) given the positions: d z_j / d x = +1 on c dt_r, -1 on c dt_s,j (anchor row: +1 only).

    Shape (m+1, n). Its position columns are zero: a particle's positions are known, so the
    pseudorange's dependence on them is in h(m_i), not in the gain.
    """
    n = UAV_DIM + SOP_DIM * n_sops
    H = np.zeros((n_sops + 1, n))
    H[:, 4] = 1.0
    for j in range(n_sops):
        H[j + 1, UAV_DIM + SOP_DIM * j + 2] = -1.0
    return H


def psd_factor(P: np.ndarray) -> np.ndarray:
    """L with L L^T = P for a symmetric PSD P (Cholesky, or the eigen-factor when P is singular)."""
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(symmetrize(P))
        return V * np.sqrt(np.clip(w, 0.0, None))


def condition_on(means: np.ndarray, P: np.ndarray, idx: np.ndarray, values: np.ndarray):
    """Condition N(m_i, P) on x[idx] = values_i, for every particle (the Gaussian conditional).

    m_i + P[:, idx] P[idx, idx]^+ (values_i - m_i[idx]) and P - P[:, idx] P[idx, idx]^+ P[idx, :], with
    the entries ``idx`` then set exactly (values, zero rows and columns). A pseudo-inverse, so a block
    that is already known (zero) is conditioned on without effect.

    Parameters
    ----------
    means : (N, n)
    P : (n, n) shared covariance
    idx : (q,) indices
    values : (N, q)

    Returns
    -------
    means : (N, n)
    P : (n, n)
    """
    G = P[:, idx] @ np.linalg.pinv(P[np.ix_(idx, idx)], hermitian=True)
    out = means + (values - means[:, idx]) @ G.T
    out[:, idx] = values
    Pc = symmetrize(P - G @ P[idx, :])
    Pc[idx, :] = 0.0
    Pc[:, idx] = 0.0
    return out, Pc


def effective_sample_size(weights: np.ndarray) -> float:
    """Kish's effective sample size 1 / sum_i w_i^2 of normalised weights."""
    return float(1.0 / np.sum(weights * weights))


def systematic_resample(weights: np.ndarray, u: float, n_out: int | None = None) -> np.ndarray:
    """Indices of systematic resampling (Kitagawa 1996): particle i kept floor or ceil of M w_i times.

    Parameters
    ----------
    weights : (N,) normalised
    u : float in [0, 1), the one uniform draw
    n_out : int, optional
        M, the number of children (default N).

    Returns
    -------
    (M,) int indices, non-decreasing
    """
    N = weights.size
    M = N if n_out is None else int(n_out)
    edges = np.cumsum(weights)
    edges[-1] = 1.0  # round-off must not leave the last point beyond the last edge
    return np.searchsorted(edges, (u + np.arange(M)) / M, side="right").clip(max=N - 1)


def liu_west_move(
    means: np.ndarray, weights: np.ndarray, idx: np.ndarray, parents: np.ndarray, discount: float,
    xi: np.ndarray,
) -> np.ndarray:
    """Resampled particles moved by the Liu & West (2001) shrinkage kernel on the static entries ``idx``.

    With the cloud's weighted mean mu and covariance V of x[idx] before resampling, a = (3 delta - 1) /
    (2 delta) and h^2 = 1 - a^2 for the discount delta, each child of parent p becomes
    a x_p + (1 - a) mu + h L xi (L L^T = V): the moved cloud keeps mean mu and covariance V in
    expectation (a^2 V + h^2 V = V), where plain resampling would leave duplicates. The other entries
    follow the cloud's linear regression on x[idx] (B = C_(l,idx) V^+), so their correlation with the
    positions is kept. delta = 1 is plain resampling.

    Parameters
    ----------
    means : (N, n) particles before resampling
    weights : (N,) their normalised weights
    idx : (q,) the static entries
    parents : (N,) resampled indices (:func:`systematic_resample`)
    discount : float in (0, 1]
    xi : (N, q) standard normal draws

    Returns
    -------
    (N, n) the moved children
    """
    children = means[parents].copy()
    if discount >= 1.0:
        return children
    a = (3.0 * discount - 1.0) / (2.0 * discount)
    h = math.sqrt(max(1.0 - a * a, 0.0))
    mu = weights @ means
    D = means - mu
    C = (D * weights[:, None]).T @ D  # (n, n) weighted cloud covariance
    V = C[np.ix_(idx, idx)]
    x = children[:, idx]
    moved = a * x + (1.0 - a) * mu[idx] + h * xi @ psd_factor(V).T
    rest = np.setdiff1d(np.arange(means.shape[1]), idx)
    B = C[np.ix_(rest, idx)] @ np.linalg.pinv(V, hermitian=True)
    children[:, rest] += (moved - x) @ B.T
    children[:, idx] = moved
    return children


@dataclasses.dataclass(frozen=True)
class ParticleBelief(GaussianMixture):
    """The RBPF's belief: particles i with weights w_i, each N(means[i], shared_cov) over the state (13).

    A :class:`~momp_opt.estimation.mixture.GaussianMixture` whose component covariances are all the
    shared ``shared_cov`` (``covs`` is a read-only broadcast view), with zero position rows and columns:
    the particles' positions are point masses, which is how the certificate recognises them
    (:func:`momp_opt.criteria.is_particle_set`).

    Attributes
    ----------
    shared_cov : ndarray (n, n)
        Covariance of the linear states given a particle's positions.
    resamples : int
        Resampling events so far.
    """

    shared_cov: np.ndarray | None = None
    resamples: int = 0
    trace: PathTrace | None = None

    @functools.cached_property
    def _moments(self) -> tuple[np.ndarray, np.ndarray]:
        w, X = self.weights, self.means
        mean = w @ X
        D = X - mean
        return mean, symmetrize(self.shared_cov + (D * w[:, None]).T @ D)

    @property
    def ess(self) -> float:
        """Effective sample size 1 / sum_i w_i^2."""
        return effective_sample_size(self.weights)


def particle_belief(weights: np.ndarray, means: np.ndarray, P: np.ndarray, updates: int, resamples: int,
                    trace: PathTrace | None = None):
    """A :class:`ParticleBelief` with ``covs`` the read-only broadcast of the shared P."""
    P = np.array(P)
    P.setflags(write=False)
    covs = np.broadcast_to(P, (weights.size, *P.shape))
    return ParticleBelief(weights, means, covs, updates=updates, shared_cov=P, resamples=resamples, trace=trace)


@dataclasses.dataclass(frozen=True)
class PathTrace:
    """What an exact move of the positions needs (``estimator.rbpf.move = "mh"``): the particles' UAV paths and
    the shared Kalman quantities of every update so far.

    The path of particle i is r0[i] + the sum of its ancestors' increments (the ancestry is the resampling
    events' parent indices). Appending is O(1) per step; a path is rebuilt only when a move needs it.

    Attributes
    ----------
    r0 : (N, 2) each particle's UAV position at the first update (in the current particle order)
    increments : tuple of (N, 2) arrays, the UAV position change of each prediction, in the particle order
        of its time
    parents : tuple of (update index, (N,) parents) of the resampling events
    updates : tuple of (z (p,), anchor (4,), K_c (q, p), S^-1 (p, p)) per update: the pseudoranges, the
        anchor, the clock rows of the shared gain and the inverse innovation covariance
    clock_prior : (q,) the clocks' prior mean (the same for every particle)
    prior_mean, prior_cov : (2 + 2m,), (2 + 2m, 2 + 2m) the positions' prior
    """

    r0: np.ndarray
    increments: tuple
    parents: tuple
    updates: tuple
    clock_prior: np.ndarray
    prior_mean: np.ndarray
    prior_cov: np.ndarray


def clock_index(n_sops: int) -> np.ndarray:
    """Indices of the clock states (c dt_r, c dt_r', then per SOP c dt_s, c dt_s') in the joint state (13)."""
    idx = [4, 5]
    for j in range(n_sops):
        s = UAV_DIM + SOP_DIM * j
        idx += [s + 2, s + 3]
    return np.array(idx)


def uav_paths(trace: PathTrace) -> np.ndarray:
    """Every particle's UAV path at the updates so far, rebuilt from its ancestry. Shape (N, k + 1, 2)."""
    k = len(trace.increments)
    N = trace.r0.shape[0]
    events = dict(trace.parents)
    ids = np.arange(N)
    steps = np.empty((N, k + 1, 2))
    steps[:, 0] = 0.0
    for t in range(k, 0, -1):
        if t in events:  # the increment of update t is indexed in the order before its resampling
            ids = events[t][ids]
        steps[:, t] = trace.increments[t - 1][ids]
    return trace.r0[:, None, :] + np.cumsum(steps, axis=1)


def clock_replay(
    model: SystemModel, trace: PathTrace, paths: np.ndarray, sops: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman filter of the clocks alone, given UAV paths and SOP positions: log-likelihood and last mean.

    Given the positions, the pseudorange (14) is z = rho(r, r_s) + H_c c - c dt_anchor e_0 + v, linear in the
    clocks c, whose dynamics are F_c, and no velocity enters it; the Riccati recursion is the shared one, so
    its gains K_c and S^-1 are those stored in ``trace``. The mean recursion c+ = c- + K_c nu, c- = F_c c+ is
    replayed for every row, and sum_t -nu_t^T S_t^-1 nu_t / 2 is the log-likelihood of all the pseudoranges
    (up to a constant the same for every row).

    Parameters
    ----------
    model : SystemModel
    trace : PathTrace
    paths : (B, k + 1, 2) UAV paths
    sops : (B, m, 2) SOP positions

    Returns
    -------
    loglik : (B,)
    clocks : (B, q) the filtered clock means after the last update
    """
    cidx = clock_index(model.n_sops)
    Fc = model.F[np.ix_(cidx, cidx)]
    Hc = _clock_matrix(model.n_sops)[:, cidx]
    B = paths.shape[0]
    c = np.broadcast_to(trace.clock_prior, (B, cidx.size)).copy()
    loglik = np.zeros(B)
    for t, (z, anchor, Kc, S_inv) in enumerate(trace.updates):
        if t:
            c = c @ Fc.T
        r = paths[:, t]
        rho = np.empty((B, model.n_sops + 1))
        rho[:, 0] = np.hypot(r[:, 0] - anchor[0], r[:, 1] - anchor[1])
        rho[:, 1:] = np.hypot(r[:, None, 0] - sops[:, :, 0], r[:, None, 1] - sops[:, :, 1])
        nu = z - rho - c @ Hc.T
        nu[:, 0] += anchor[2]
        loglik -= 0.5 * np.einsum("ij,jk,ik->i", nu, S_inv, nu)
        c = c + nu @ Kc.T
    return loglik, c


def mh_move(
    model: SystemModel, means: np.ndarray, trace: PathTrace, scale: float, rng: np.random.Generator
) -> tuple[np.ndarray, PathTrace, float]:
    """One Metropolis-Hastings step per particle on (a rigid shift of its UAV path, its SOP positions).

    The target is the posterior of the positions given all pseudoranges, p(r_0) p(r_s) L(z_0:k | path, r_s)
    (the velocities integrate out unchanged: a rigid shift of the path keeps every increment). The
    proposal is a Gaussian random walk with ``scale``^2 times the cloud's covariance of (r_k, r_s); L is
    :func:`clock_replay`. An accepted particle takes the shifted path, the new SOP positions and the clock
    means of the replay; a rejected one the replay's clock means of its own path and SOPs.

    Returns
    -------
    means : (N, n) the moved particles
    trace : PathTrace with the moved r0
    acceptance : float, the share of particles that moved
    """
    N = means.shape[0]
    idx = position_index(model.n_sops)
    cidx = clock_index(model.n_sops)
    x = means[:, idx]  # (N, 2 + 2m): current UAV position and SOP positions
    V = np.cov(x.T) + 1e-9 * np.eye(idx.size)
    step = scale * rng.standard_normal((N, idx.size)) @ psd_factor(V).T
    paths = uav_paths(trace)
    both = np.concatenate([paths, paths + step[:, None, :2]])
    sops = np.concatenate([x[:, 2:], x[:, 2:] + step[:, 2:]]).reshape(2 * N, model.n_sops, 2)
    loglik, clocks = clock_replay(model, trace, both, sops)
    start = np.concatenate([np.c_[trace.r0, x[:, 2:]], np.c_[trace.r0 + step[:, :2], x[:, 2:] + step[:, 2:]]])
    d = start - trace.prior_mean
    logprior = -0.5 * np.einsum("ij,jk,ik->i", d, np.linalg.inv(trace.prior_cov), d)
    log_ratio = (loglik[N:] + logprior[N:]) - (loglik[:N] + logprior[:N])
    accept = np.log(rng.random(N)) < log_ratio
    out = means.copy()
    moved = x + step
    out[np.ix_(accept, idx)] = moved[accept]
    # every particle's clocks are the replay's for the path and SOPs it keeps (the filter's own, unless a
    # shift of its path came before this move)
    out[:, cidx] = np.where(accept[:, None], clocks[N:], clocks[:N])
    r0 = np.where(accept[:, None], trace.r0 + step[:, :2], trace.r0)
    return out, dataclasses.replace(trace, r0=r0), float(accept.mean())


def rbpf_initialize(
    prior: Gaussian, n_sops: int, n_particles: int, rng: np.random.Generator, trace: bool = False
) -> ParticleBelief:
    """Draw the particles' positions from the prior x_hat(0|-1), Sigma(0|-1) of (13); equal weights.

    Each particle's Gaussian is the prior conditioned on its positions (:func:`condition_on`). With
    ``trace`` the belief keeps the :class:`PathTrace` an exact move needs.
    """
    idx = position_index(n_sops)
    L = psd_factor(prior.cov[np.ix_(idx, idx)])
    values = prior.mean[idx] + rng.standard_normal((n_particles, idx.size)) @ L.T
    means, P = condition_on(np.repeat(prior.mean[None], n_particles, axis=0), prior.cov, idx, values)
    path = None
    if trace:
        path = PathTrace(r0=values[:, :2].copy(), increments=(), parents=(), updates=(),
                         clock_prior=prior.mean[clock_index(n_sops)].copy(), prior_mean=prior.mean[idx].copy(),
                         prior_cov=prior.cov[np.ix_(idx, idx)].copy())
    return particle_belief(np.full(n_particles, 1.0 / n_particles), means, P, 0, 0, path)


def rbpf_predict(
    model: SystemModel, belief: ParticleBelief, a: float, theta: float, rng: np.random.Generator
) -> ParticleBelief:
    """Time update (13) of every particle, then the UAV's new position drawn and conditioned on.

    m_i <- F m_i + Gamma g_r(u), P <- F P F^T + Q(u); r_i ~ N(m_i[r], P[r, r]) (the particle's exact
    predictive, so its weight is unchanged) and N(m_i, P) conditioned on it. The SOPs' positions are
    static (no process noise), so they stay what they were.
    """
    a, theta = float(a), float(theta)
    ax, ay = a * math.cos(theta), a * math.sin(theta)
    T = model.T
    X = transition_mean_stacked(model, belief.means)
    X[:, 0] += 0.5 * T * T * ax
    X[:, 1] += 0.5 * T * T * ay
    X[:, 2] += T * ax
    X[:, 3] += T * ay
    P = symmetrize(model.F @ belief.shared_cov @ model.F.T + model.process_covariance(a, theta))
    r = X[:, POS] + rng.standard_normal((X.shape[0], 2)) @ psd_factor(P[POS, POS]).T
    trace = belief.trace
    if trace is not None:
        trace = dataclasses.replace(trace, increments=(*trace.increments, r - belief.means[:, POS]))
    X, P = condition_on(X, P, np.arange(2), r)
    return particle_belief(belief.weights, X, P, belief.updates, belief.resamples, trace)


def reweight(
    model: SystemModel, belief: ParticleBelief, z: np.ndarray, anchor_state: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pseudoranges' (14) likelihood weights of every particle, before any resampling.

    Returns
    -------
    h : (N, m+1) h(m_i), exact at the particle's positions
    nu : (N, m+1) z - h(m_i)
    S, S_inv : (m+1, m+1) the shared innovation covariance H_l P H_l^T + R and its inverse
    weights : (N,) w_i N(nu_i; 0, S), normalised (in logs)

    Raises
    ------
    numpy.linalg.LinAlgError
        When every particle's likelihood underflows (the filter has lost the truth).
    """
    X, P, w = belief.means, belief.shared_cov, belief.weights
    anchor = np.broadcast_to(np.asarray(anchor_state, dtype=float), (w.size, SOP_DIM))
    h = pseudorange_stacked(X, anchor, model.n_sops)[0]
    nu = np.asarray(z, dtype=float) - h
    H = _clock_matrix(model.n_sops)
    S = symmetrize(H @ (P @ H.T) + R)
    S_inv = np.linalg.inv(S)
    logw = np.log(np.maximum(w, 1e-300)) - 0.5 * np.einsum("ij,jk,ik->i", nu, S_inv, nu)
    logw -= logw.max()
    out = np.exp(logw)
    total = out.sum()
    if not (np.isfinite(total) and total > 0.0):
        raise np.linalg.LinAlgError("rbpf: every particle's likelihood underflowed")
    return h, nu, S, S_inv, out / total


def rbpf_update(
    model: SystemModel, belief: ParticleBelief, z: np.ndarray, anchor_state: np.ndarray, R: np.ndarray,
    settings: RBPFSettings, rng: np.random.Generator,
) -> tuple[ParticleBelief, float]:
    """Fuse the pseudoranges z (anchor first), eq. (14), into every particle; resample when degenerate.

    nu_i = z - h(m_i) (exact: h is evaluated at the particle's positions, linear in its clocks),
    S = H_l P H_l^T + R, K = P H_l^T S^-1, m_i <- m_i + K nu_i, P <- (I - K H_l) P (I - K H_l)^T + K R K^T,
    w_i <- w_i N(nu_i; 0, S) (normalised, in logs). Then, if the effective sample size is below
    ``settings.resample_threshold`` N, :func:`systematic_resample` and :func:`liu_west_move`.

    Returns
    -------
    belief : ParticleBelief
    nis : float
        nu^T S_bar^-1 nu of the moment-matched predicted pseudorange (mean sum_i w_i h(m_i), covariance
        S + the weighted spread of h(m_i)).

    Raises
    ------
    numpy.linalg.LinAlgError
        When every particle's likelihood underflows (the filter has lost the truth).
    """
    n_sops = model.n_sops
    X, P, w = belief.means, belief.shared_cov, belief.weights
    N = w.size
    h, nu, S, S_inv, w_new = reweight(model, belief, z, anchor_state, R)
    H = _clock_matrix(n_sops)
    K = (P @ H.T) @ S_inv
    h_bar = w @ h
    Dh = h - h_bar
    S_bar = S + (Dh * w[:, None]).T @ Dh
    nu_bar = np.asarray(z, dtype=float) - h_bar
    nis = float(nu_bar @ np.linalg.solve(S_bar, nu_bar))
    X = X + nu @ K.T
    IKH = np.eye(P.shape[0]) - K @ H
    P = symmetrize(IKH @ P @ IKH.T + K @ R @ K.T)
    idx = position_index(n_sops)
    P[idx, :] = 0.0
    P[:, idx] = 0.0
    resamples = belief.resamples
    trace = belief.trace
    if trace is not None:
        record = (np.asarray(z, dtype=float).copy(), np.asarray(anchor_state, dtype=float).copy(),
                  K[clock_index(n_sops)], S_inv)
        trace = dataclasses.replace(trace, updates=(*trace.updates, record))
    if effective_sample_size(w_new) < settings.resample_threshold * N:
        # a start with more particles than ``particles`` halves at each resampling down to it
        n_out = max(settings.particles, N // 2) if N > settings.particles else N
        parents = systematic_resample(w_new, float(rng.random()), n_out)
        if trace is not None:  # move = "mh" / "liu-west+mh": the exact move of the positions
            trace = dataclasses.replace(trace, r0=trace.r0[parents],
                                        parents=(*trace.parents, (len(trace.increments), parents)))
            children = X[parents]
            if settings.move == "liu-west+mh":
                # the Liu-West kernel on the UAV's position alone (the velocity following the cloud's
                # regression), as a rigid shift of each path, then the exact move
                moved = liu_west_move(X, w_new, np.arange(2), parents, settings.discount,
                                      rng.standard_normal((n_out, 2)))
                trace = dataclasses.replace(trace, r0=trace.r0 + moved[:, :2] - children[:, :2])
                children[:, :4] = moved[:, :4]
            X, trace, _ = mh_move(model, children, trace, settings.mh_scale, rng)
        else:
            X = liu_west_move(X, w_new, idx, parents, settings.discount, rng.standard_normal((n_out, idx.size)))
        w_new = np.full(n_out, 1.0 / n_out)
        resamples += 1
    return particle_belief(w_new, X, P, belief.updates + 1, resamples, trace), nis


@functools.cache
def _clock_matrix(n_sops: int) -> np.ndarray:
    H = clock_measurement_matrix(n_sops)
    H.setflags(write=False)
    return H


class RaoBlackwellisedParticleFilter:
    """``rbpf``: the marginalised particle filter over positions, a shared Kalman filter over the rest.

    :func:`momp_opt.mission.loop.run_mission` seeds it with the mission's seed (:meth:`seed`) before
    :meth:`initialize`; its draws are its own stream, so the truth's noise is the same for every
    estimator. Missions with it fly one at a time (not in lockstep).

    Parameters
    ----------
    model : SystemModel
    R : (m+1,) or (m+1, m+1) measurement noise
    settings : RBPFSettings, optional
    """

    name = "rbpf"

    def __init__(self, model: SystemModel, R: np.ndarray, settings: RBPFSettings | None = None):
        self.model = model
        self.R = measurement_covariance(R)
        self.settings = settings if settings is not None else RBPFSettings()
        self._rng: np.random.Generator | None = None

    def seed(self, seed: int) -> None:
        """Start the filter's random stream from the mission seed (and the stream tag :data:`RBPF_STREAM`)."""
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), RBPF_STREAM]))

    @property
    def rng(self) -> np.random.Generator:
        if self._rng is None:
            raise RuntimeError("rbpf: not seeded (call seed(mission_seed) first; run_mission does)")
        return self._rng

    def initialize(self, prior: Gaussian) -> ParticleBelief:
        """The particles drawn from the prior x_hat(0|-1), Sigma(0|-1) (:func:`rbpf_initialize`)."""
        s = self.settings
        return rbpf_initialize(prior, self.model.n_sops, max(s.particles, s.initial_particles), self.rng,
                               trace=s.move != "liu-west")

    def _as_particles(self, belief) -> ParticleBelief:
        return belief if isinstance(belief, ParticleBelief) else self.initialize(belief)

    def predict(self, belief, a: float, theta: float) -> ParticleBelief:
        """Time update (13) with input u = (a, theta) (:func:`rbpf_predict`)."""
        return rbpf_predict(self.model, self._as_particles(belief), a, theta, self.rng)

    def update(self, belief, z: np.ndarray, anchor_state: np.ndarray) -> tuple[ParticleBelief, float]:
        """Measurement update (14) and resampling (:func:`rbpf_update`); returns (posterior, NIS)."""
        return rbpf_update(self.model, self._as_particles(belief), z, anchor_state, self.R, self.settings, self.rng)


__all__ = [
    "RBPF_STREAM",
    "ParticleBelief",
    "PathTrace",
    "RaoBlackwellisedParticleFilter",
    "clock_index",
    "clock_measurement_matrix",
    "clock_replay",
    "condition_on",
    "effective_sample_size",
    "liu_west_move",
    "mh_move",
    "position_index",
    "rbpf_initialize",
    "rbpf_predict",
    "rbpf_update",
    "reweight",
    "systematic_resample",
    "uav_paths",
]
