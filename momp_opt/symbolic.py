"""Symbolic (CasADi SX) open-loop belief propagation over an N-step input sequence.

This is the differentiable counterpart of :func:`momp_opt.belief.predict_update_covariance`,
chained N times, for gradient-based planners (:mod:`momp_opt.solvers.nlp`). For a belief
x(k|k), Sigma(k|k) and inputs u_k, ..., u_{k+N-1} it returns, for j = 1..N,

- the open-loop predicted UAV mean x_r(k+j|k) = [F x + Gamma g_r(u)]_r of (3)/(13) (no
  measurement enters the mean: the future measurements are unknown at planning time), and
- the UAV position block of Sigma(k+j|k+j) after predict + update, eqs. (13)-(14): the
  prediction F Sigma F^T + G Q(u) G^T with Q_pv(u) of (4), the pseudorange Jacobian (14) taken at
  the predicted mean (unknown-SOP positions from the current estimate; they are static under F),
  and the update Sigma - (H Sigma)^T S^-1 (H Sigma), S = H Sigma H^T + R.

Decision variables are the acceleration vectors u = g_r(a, theta) = [a_x, a_y] of (1), which
removes the atan2 of the polar parametrisation. In these coordinates the actuation spectrum (5) is

    Q_c(u) = q_a e e^T + q_theta a^2 e_perp e_perp^T,
    q_theta a^2 e_perp e_perp^T = q_theta [[a_y^2, -a_x a_y], [-a_x a_y, a_x^2]]   (polynomial),
    q_a e e^T = q_a u u^T / |u|^2                                                (singular at u = 0).

The heading of a zero acceleration is undefined, so no smooth function equals q_a e e^T for all
u. We use the smoothed, trace-preserving form

    q_a (u u^T + (eps^2 / 2) I) / (|u|^2 + eps^2),      eps = :data:`SMOOTH_EPS`,

which is smooth everywhere, has trace q_a exactly, equals q_a I / 2 (the heading average) at
u = 0, and differs from q_a e e^T by q_a eps^2 / (a^2 + eps^2) (I/2 - e e^T), i.e. by a relative
1e-6 at a = 1e-3 and 1e-12 at a = 1 on the q_a term alone. Since Q_pv enters Sigma_r(k+1|k+1) with
the factor T^3/3 (about 3e-5 m^2 here), the resulting relative error of the outputs stays below
3e-11 for a >= 1e-3 on the paper scenario, also for covariances shrunk 1000-fold (checked against
numpy in ``tests/test_symbolic.py``; eps = 1e-5 would already give 3e-9). The price is a curvature
of order q_a / eps^2 inside the ball |u| < eps, so planners should not start a solver exactly at
u = 0 (:class:`momp_opt.solvers.nlp.NLPPlanner` moves such starts off zero).
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

from momp_opt.config import Scenario
from momp_opt.models import SOP_DIM, UAV_DIM, SystemModel

#: Smoothing of the direction-dependent q_a term of Q_c at a -> 0 (see the module docstring), m/s^2.
SMOOTH_EPS = 1e-6

_CACHE: dict[tuple, ca.Function] = {}


def smooth_actuation_covariance(u: ca.SX, q_a: float, q_theta: float, eps: float = SMOOTH_EPS) -> ca.SX:
    """Q_c(u) of eq. (5) as a smooth function of the acceleration vector u = [a_x, a_y].

    Parameters
    ----------
    u : SX (2, 1)
    q_a, q_theta : float
        Acceleration and heading noise spectra.
    eps : float
        Smoothing of the q_a e e^T term (exact for eps = 0 and u != 0).

    Returns
    -------
    SX (2, 2)
    """
    ux, uy = u[0], u[1]
    den = ux * ux + uy * uy + eps * eps
    half = 0.5 * eps * eps
    xx = q_a * (ux * ux + half) / den + q_theta * uy * uy
    yy = q_a * (uy * uy + half) / den + q_theta * ux * ux
    xy = (q_a / den - q_theta) * ux * uy
    return ca.vertcat(ca.horzcat(xx, xy), ca.horzcat(xy, yy))


def symmetric_from_lower(P_lower: ca.SX) -> ca.SX:
    """The symmetric matrix whose lower triangle is that of ``P_lower`` (upper triangle ignored)."""
    return ca.tril2symm(ca.tril(P_lower))


def cholesky_solve_lower(S: ca.SX, B: ca.SX) -> ca.SX:
    """Y = L^-1 B for the Cholesky factor S = L L^T of a small SPD S (written out, p x p)."""
    p = S.shape[0]
    L = [[None] * p for _ in range(p)]
    rows = []
    for j in range(p):
        d = S[j, j]
        for k in range(j):
            d = d - L[j][k] * L[j][k]
        L[j][j] = ca.sqrt(d)
        for i in range(j + 1, p):
            acc = S[i, j]
            for k in range(j):
                acc = acc - L[i][k] * L[j][k]
            L[i][j] = acc / L[j][j]
        y = B[j, :]
        for k in range(j):
            y = y - L[j][k] * rows[k]
        rows.append(y / L[j][j])
    return ca.vertcat(*rows)


def pseudorange_jacobian(x: ca.SX, anchor_pos: ca.SX, n_sops: int) -> ca.SX:
    """Jacobian of the pseudoranges (14) at the joint state x, anchor row first. SX (m+1, n).

    d h / d r_r = unit line-of-sight vector from the SOP to the UAV, d h / d(c dt_r) = 1,
    d h / d r_sj = -unit vector, d h / d(c dt_sj) = -1 (rows j >= 1 only; the anchor is known).
    """
    n = UAV_DIM + SOP_DIM * n_sops
    r = x[0:2]
    H = ca.SX(n_sops + 1, n)
    sources = [anchor_pos] + [x[UAV_DIM + SOP_DIM * j : UAV_DIM + SOP_DIM * j + 2] for j in range(n_sops)]
    for i, s in enumerate(sources):
        diff = r - s
        unit = diff / ca.sqrt(ca.sumsqr(diff))
        H[i, 0] = unit[0]
        H[i, 1] = unit[1]
        H[i, 4] = 1.0
        if i > 0:
            c = UAV_DIM + SOP_DIM * (i - 1)
            H[i, c] = -unit[0]
            H[i, c + 1] = -unit[1]
            H[i, c + 2] = -1.0
    return H


def belief_rollout(
    model: SystemModel, R: np.ndarray, x: ca.SX, P: ca.SX, anchor_pos: ca.SX, U: ca.SX, eps: float = SMOOTH_EPS
) -> tuple[ca.SX, ca.SX]:
    """Symbolic N-step open-loop predict + update of the joint belief, eqs. (3)-(5), (13)-(14).

    Parameters
    ----------
    model : SystemModel
        Supplies F, Gamma, the clock noise Q_fixed and the kernel M of Q_pv = M (x) Q_c.
    R : (m+1, m+1) measurement noise covariance
    x : SX (n, 1) x(k|k)
    P : SX (n, n) Sigma(k|k), symmetric
    anchor_pos : SX (2, 1) anchor position
    U : SX (2, N) acceleration vectors u_k .. u_{k+N-1}
    eps : float smoothing of Q_c, see :func:`smooth_actuation_covariance`

    Returns
    -------
    uav_mean : SX (6, N) x_r(k+j|k), j = 1..N
    pos_cov : SX (3, N) rows (xx, xy, yy) of Sigma_r(k+j|k+j)
    """
    F = ca.sparsify(ca.DM(model.F))
    Gamma = ca.sparsify(ca.DM(model.Gamma))
    Qfix = ca.sparsify(ca.DM(model.Q_fixed))
    Mk = model.pv_kernel
    Rm = ca.DM(R)
    N = U.shape[1]
    means, covs = [], []
    for j in range(N):
        u = U[:, j]
        x = ca.mtimes(F, x) + ca.mtimes(Gamma, u)
        Qc = smooth_actuation_covariance(u, model.q_a, model.q_theta, eps)
        Qpv = ca.vertcat(ca.horzcat(Mk[0, 0] * Qc, Mk[0, 1] * Qc), ca.horzcat(Mk[1, 0] * Qc, Mk[1, 1] * Qc))
        Q = Qfix + ca.diagcat(Qpv, ca.SX(model.dim - 4, model.dim - 4))
        P_pred = symmetric_from_lower(ca.mtimes([F, P, F.T]) + Q)
        H = pseudorange_jacobian(x, anchor_pos, model.n_sops)
        HP = ca.mtimes(H, P_pred)
        S = ca.mtimes(HP, H.T) + Rm
        Y = cholesky_solve_lower(S, HP)
        P = symmetric_from_lower(P_pred - ca.mtimes(Y.T, Y))
        means.append(x[0:UAV_DIM])
        covs.append(ca.vertcat(P[0, 0], P[1, 0], P[1, 1]))
    return ca.horzcat(*means), ca.horzcat(*covs)


def belief_cache_key(model: SystemModel, R: np.ndarray, horizon: int, eps: float = SMOOTH_EPS) -> tuple:
    """What identifies the mathematics of the N-step rollout: (m, N, eps, T, q_a, q_theta, M, clock noise, R).

    The key of the :func:`build_belief_function` cache, and part of the key of compiled objectives
    (:func:`momp_opt.solvers.jit.compiled_function`).
    """
    return (
        model.n_sops,
        int(horizon),
        float(eps),
        model.T,
        model.q_a,
        model.q_theta,
        model.pv_kernel.tobytes(),
        np.asarray(model.Q_fixed).tobytes(),
        np.ascontiguousarray(R, dtype=float).tobytes(),
    )


def build_belief_function(
    scenario: Scenario, horizon: int, eps: float = SMOOTH_EPS, model: SystemModel | None = None
) -> ca.Function:
    """The CasADi function of the N-step belief rollout for scenario ``scenario`` (cached).

    Parameters
    ----------
    scenario : Scenario
    horizon : int
        N >= 1.
    eps : float
        Smoothing of Q_c near a = 0 (module docstring).
    model : SystemModel, optional
        The scenario's model (13), if already built (else built from ``scenario``).

    Returns
    -------
    casadi.Function ``belief_N(x, P, anchor, U) -> (uav_mean, pos_cov)`` with
    ``x`` (n,), ``P`` (n, n) symmetric (only its lower triangle is read), ``anchor`` (2,) the anchor
    position, ``U`` (2, N) the acceleration vectors [a_x; a_y] (a_x = a cos theta of (1)), and
    outputs ``uav_mean`` (6, N), the open-loop predicted UAV states x_r(k+j|k), and ``pos_cov``
    (3, N), rows (xx, xy, yy) of Sigma_r(k+j|k+j), j = 1..N. Cached by (m, N, eps, T, q_a,
    q_theta, M, clock noise, R), so it is built once per scenario shape.
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1 (got {horizon})")
    model = model if model is not None else SystemModel.from_scenario(scenario)
    R = np.diag(scenario.measurement_variances)
    key = belief_cache_key(model, R, horizon, eps)
    fn = _CACHE.get(key)
    if fn is None:
        n = model.dim
        x = ca.SX.sym("x", n)
        P = ca.SX.sym("P", ca.Sparsity.lower(n))
        anchor = ca.SX.sym("anchor", 2)
        U = ca.SX.sym("U", 2, horizon)
        mean, cov = belief_rollout(model, R, x, ca.tril2symm(P), anchor, U, eps)
        fn = ca.Function(
            f"belief_{horizon}", [x, P, anchor, U], [mean, cov],
            ["x", "P", "anchor", "U"], ["uav_mean", "pos_cov"],
        )
        _CACHE[key] = fn
    return fn


@functools.lru_cache(maxsize=16)
def lower_triangle(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the nonzeros of ``casadi.Sparsity.lower(n)``, in CasADi's (column-major) order.

    ``P[lower_triangle(n)]`` are the nonzeros of the ``P`` argument of :func:`build_belief_function`
    as a sparse lower-triangular SX (read-only arrays, shared).
    """
    rows, cols = ca.Sparsity.lower(n).get_triplet()
    out = (np.asarray(rows), np.asarray(cols))
    for a in out:
        a.setflags(write=False)
    return out


def planning_parameters(
    mean: np.ndarray, cov: np.ndarray, anchor_state: np.ndarray, w1: float, w2: float, v_limit: float
) -> np.ndarray:
    """The parameter vector p of the symbolic planning functions (NLP and SCP objectives of (39)-(40)).

    p = (x_hat(k|k), the lower triangle of Sigma(k|k) in :func:`lower_triangle` order, the anchor
    position, w1, w2, v_limit), v_limit = v_max or v'_max of (41).
    """
    return np.concatenate([mean, cov[lower_triangle(mean.shape[0])], anchor_state[:2], [w1, w2, v_limit]])


def pos_cov_matrices(pos_cov: np.ndarray) -> np.ndarray:
    """Reshape the (3, N) ``pos_cov`` output (rows xx, xy, yy) into (N, 2, 2) matrices."""
    c = np.asarray(pos_cov, dtype=float).reshape(3, -1)
    out = np.empty((c.shape[1], 2, 2))
    out[:, 0, 0], out[:, 1, 1] = c[0], c[2]
    out[:, 0, 1] = out[:, 1, 0] = c[1]
    return out
