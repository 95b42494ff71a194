"""Fig. 3: J_KL - J_Markov and J_W - J_Markov over time for sampled covariances, with the bounds of
Theorem IV.1.

At each step k, covariances Sigma_r with p I <= Sigma_r <= P_bar_r(k) are sampled, P_bar_r(k) the
Lemma IV.1 bound (27) from the scenario's prior and noise, p the floor of (29). The differences (22)
and (23) minus (17) are then bounded by delta1 (36) and delta2 (37). Both are drawn twice: with
zeta(kappa) = tr P_bar_r(kappa) at the horizon kappa (the constant bounds of the theorem), and with
zeta(k) = tr P_bar_r(k) (also valid at step k, since Sigma_r(k) <= P_bar_r(k) <= zeta(k) I).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.figure import Figure

from momp_opt.config import Scenario
from momp_opt.objectives import J_kl, J_markov, J_w, delta1, delta2, lemma_iv1_bound, zeta
from momp_opt.plots._common import new_figure


def sample_bounded_covariances(
    rng: np.random.Generator, upper: np.ndarray, p_lower: float, n: int
) -> np.ndarray:
    """``n`` random 2 x 2 covariances with p_lower I <= Sigma <= upper (Loewner order), as (26), (29).

    Sigma = p I + B^1/2 U diag(u) U^T B^1/2 with B = upper - p I, U a random rotation and u uniform in
    [0, 1]^2: then 0 <= Sigma - p I <= B.

    Parameters
    ----------
    rng : numpy Generator
    upper : (2, 2) symmetric matrix with upper - p_lower I positive semi-definite
    p_lower : float > 0
    n : int

    Returns
    -------
    (n, 2, 2) array.
    """
    if p_lower <= 0:
        raise ValueError(f"p_lower: must be positive, got {p_lower!r}")
    B = np.asarray(upper, dtype=float) - p_lower * np.eye(2)
    w, V = np.linalg.eigh(0.5 * (B + B.T))
    if w[0] < -1e-12 * max(abs(w[1]), 1.0):
        raise ValueError(f"upper: must dominate p_lower I (eigenvalues of upper - p I: {w.tolist()})")
    Bh = (V * np.sqrt(np.clip(w, 0.0, None))) @ V.T
    phi = rng.uniform(0.0, np.pi, n)
    c, s = np.cos(phi), np.sin(phi)
    U = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    u = rng.uniform(0.0, 1.0, (n, 2))
    C = np.einsum("nij,nj,nkj->nik", U, u, U)
    return p_lower * np.eye(2) + Bh @ C @ Bh


@dataclass
class CostBoundSamples:
    """Samples behind Fig. 3.

    Attributes
    ----------
    t : (K,) time of each step (s)
    kl_diff, w_diff : (K, S) J_KL - J_Markov and J_W - J_Markov for S sampled covariances per step
    delta1_k, delta2_k : (K,) bounds (36), (37) with zeta(k)
    delta1_kappa, delta2_kappa : float, with zeta(kappa), kappa the last step
    eps, p_lower : the theorem's epsilon and p
    """

    t: np.ndarray
    kl_diff: np.ndarray
    w_diff: np.ndarray
    delta1_k: np.ndarray
    delta2_k: np.ndarray
    delta1_kappa: float
    delta2_kappa: float
    eps: float
    p_lower: float


def cost_bound_samples(
    scenario: Scenario,
    eps: float,
    p_lower: float,
    samples: int = 20,
    steps: int | None = None,
    stride: int = 10,
    seed: int = 0,
) -> CostBoundSamples:
    """Sample covariances under (26), (29) and evaluate (22), (23) against (17), Theorem IV.1.

    Parameters
    ----------
    scenario : Scenario
        P_r(0), P_v(0) are the position and velocity blocks of Sigma_r(0|-1); T, q_a, q_theta, a_max
        enter (27).
    eps : float
        epsilon of the target N(r_t, eps^2 I), eq. (19).
    p_lower : float
        p of (29).
    samples : int
        Covariances per step (the paper: 20).
    steps : int, optional
        kappa; default the scenario's timeout / T.
    stride : int
        Evaluate every ``stride`` steps.
    seed : int

    Returns
    -------
    CostBoundSamples
    """
    if eps <= 0:
        raise ValueError(f"eps: must be positive, got {eps!r}")
    if samples < 1 or stride < 1:
        raise ValueError(f"samples, stride: must be positive, got {samples!r}, {stride!r}")
    kappa = scenario.n_steps if steps is None else int(steps)
    if kappa < 1:
        raise ValueError(f"steps: must be positive, got {steps!r}")
    P0 = scenario.uav_prior_covariance
    args = (scenario.T, P0[:2, :2], P0[2:4, 2:4], scenario.q_a, scenario.q_theta, scenario.a_max)
    ks = np.arange(0, kappa + 1, stride)
    P_bar = lemma_iv1_bound(ks, *args)
    rng = np.random.default_rng(seed)
    r_t = scenario.waypoint
    kl = np.empty((ks.size, samples))
    wd = np.empty((ks.size, samples))
    for i in range(ks.size):
        S = sample_bounded_covariances(rng, P_bar[i], p_lower, samples)
        r_hat = r_t + rng.normal(0.0, np.sqrt(np.trace(P_bar[i])), (samples, 2))
        jm = J_markov(r_hat, S, r_t)
        kl[i] = J_kl(r_hat, S, r_t, eps) - jm
        wd[i] = J_w(r_hat, S, r_t, eps) - jm
    z_k = np.trace(P_bar, axis1=-2, axis2=-1)
    z_kappa = zeta(lemma_iv1_bound(kappa, *args))
    return CostBoundSamples(
        t=ks * scenario.T,
        kl_diff=kl,
        w_diff=wd,
        delta1_k=np.array([delta1(eps, z, p_lower) for z in z_k]),
        delta2_k=np.array([delta2(eps, z) for z in z_k]),
        delta1_kappa=delta1(eps, z_kappa, p_lower),
        delta2_kappa=delta2(eps, z_kappa),
        eps=eps,
        p_lower=p_lower,
    )


def cost_bounds_figure(data: CostBoundSamples) -> Figure:
    """Fig. 3: (a) J_KL - J_Markov, (b) J_W - J_Markov over time, with +-delta1, +-delta2 (36)-(37).

    Returns
    -------
    Figure with two Axes; the samples are the scatter collections (gid ``samples``), the bounds the
    lines with gids ``delta_k`` (zeta(k)) and ``delta_kappa`` (zeta(kappa)).
    """
    fig = new_figure(11.0, 4.2)
    axes = fig.subplots(1, 2)
    panels = [
        (axes[0], data.kl_diff, data.delta1_k, data.delta1_kappa, r"$J_{KL} - J_{Markov}$", r"\delta_1", "(36)"),
        (axes[1], data.w_diff, data.delta2_k, data.delta2_kappa, r"$J_W - J_{Markov}$", r"\delta_2", "(37)"),
    ]
    for letter, (ax, diff, dk, dkap, name, sym, eq) in zip("ab", panels, strict=True):
        tt = np.repeat(data.t, diff.shape[1])
        ax.scatter(tt, diff.ravel(), s=3, color="tab:blue", alpha=0.5, label=f"{diff.shape[1]} samples per step",
                   gid="samples", rasterized=True)
        for sign in (1, -1):
            ax.plot(data.t, sign * dk, color="tab:red", lw=1.3, label=rf"$\pm{sym}$ with $\zeta(k)$" if sign > 0
                    else None, gid="delta_k")
            ax.axhline(sign * dkap, color="black", ls="--", lw=1.0, label=rf"$\pm{sym}$ with $\zeta(\kappa)$ {eq}"
                       if sign > 0 else None, gid="delta_kappa")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(name + " [m$^2$]")
        ax.set_title(f"({letter}) {name}, " + rf"$\epsilon$ = {data.eps:g}, $\underline{{p}}$ = {data.p_lower:g}",
                     fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 3))
    return fig
