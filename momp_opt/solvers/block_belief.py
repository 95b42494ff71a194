"""Block-level belief propagation for long-horizon planning: numpy (batched over plans) and CasADi.

A long-horizon plan holds the acceleration vector u_j = g_r(a_j, theta_j) of (1) constant over
block j of K steps (tau = K T seconds). Over a block, with the input constant:

- the mean follows (3) exactly: r' = r + tau v + tau^2/2 u, v' = v + tau u;
- the prediction of (13) over the K steps is exact: Phi = F^K and
  Q_K(u) = sum_{i<K} F^i G Q(u) G^T F^iT, computed from the per-step model (the clock blocks and
  M_K = sum A^i M A^iT of Q_pv = M (x) Q_c(u), eq. (4));
- the K pseudorange updates (14) are replaced by one update with the K-fold information, H taken
  at the mean of the block's K predicted positions and R / K (the usual maximum-likelihood-
  observation assumption of belief-space planning: future measurements equal their predictions,
  so the mean does not move and the covariance does not depend on their values).

The block may be split into ``sub`` sub-blocks of L = K / sub steps, each one predict over L
steps and one update with R / L. With L = 1 this is exactly the per-step EKF covariance recursion
the greedy planners use (:func:`momp_opt.belief.predict_update_covariance`, H at the predicted
position); ``tests/test_long_horizon.py`` checks that, and measures the approximation of L > 1.

The same arithmetic is written twice: :func:`rollout_numpy` for many plans at once (evaluating the
route primitives, checking a solver's answer, the reachability estimate) and
:func:`rollout_casadi` inside the NLP of :mod:`momp_opt.solvers.long_horizon`.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from momp_opt.models import SOP_DIM, UAV_DIM, SystemModel
from momp_opt.symbolic import SMOOTH_EPS, cholesky_solve_lower, smooth_actuation_covariance, symmetric_from_lower


@dataclass(frozen=True)
class BlockModel:
    """The per-sub-block matrices of the long-horizon rollout (module docstring).

    Attributes
    ----------
    steps : int
        L, sampling intervals per sub-block.
    tau : float
        L T, s.
    Phi : (n, n) F^L
    Q_fixed : (n, n) sum_{i<L} F^i Q_clk F^iT (the clock noise over L steps)
    M : (2, 2) M_L = sum_{i<L} A^i M A^iT, with Q_pv over L steps = M_L (x) Q_c(u)
    R_inv_scale : float
        L: the update uses R / L.
    mid_v, mid_u : float
        The mean of the sub-block's L predicted positions is r + mid_v v + mid_u u.
    """

    steps: int
    tau: float
    Phi: np.ndarray
    Q_fixed: np.ndarray
    M: np.ndarray
    R_inv_scale: float
    mid_v: float
    mid_u: float

    @classmethod
    def from_model(cls, model: SystemModel, steps: int) -> BlockModel:
        """Compose ``steps`` intervals of the model (13) with the input held constant."""
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        T = model.T
        F = model.F
        Phi = np.eye(model.dim)
        Qf = np.zeros_like(F)
        A = np.array([[1.0, T], [0.0, 1.0]])
        Ai = np.eye(2)
        M = np.zeros((2, 2))
        for _ in range(steps):  # sum over i < L of F^i Q F^iT, in the order the steps compose
            Qf = F @ Qf @ F.T + model.Q_fixed
            M = A @ M @ A.T + model.pv_kernel
            Phi = F @ Phi
            Ai = A @ Ai
        L = steps
        return cls(steps=L, tau=L * T, Phi=Phi, Q_fixed=Qf, M=M, R_inv_scale=float(L),
                   mid_v=T * (L + 1) / 2.0, mid_u=T * T * (L + 1) * (2 * L + 1) / 12.0)


def smoothed_lambda_max(xx, xy, yy, eps: float = 1e-9):
    """lambda_max of [[xx, xy], [xy, yy]] in closed form, with eps^2 under the root (CasADi or numpy)."""
    half = 0.5 * (xx - yy)
    root = (ca.sqrt if isinstance(xx, (ca.SX, ca.MX)) else np.sqrt)(half * half + xy * xy + eps * eps)
    return 0.5 * (xx + yy) + root


def _jacobian_rows_np(r: np.ndarray, sop_xy: np.ndarray, n: int) -> np.ndarray:
    """Pseudorange Jacobians (14) at UAV positions r (S, 2), emitters sop_xy (S, m+1, 2). (S, m+1, n)."""
    diff = r[:, None, :] - sop_xy
    unit = diff / np.linalg.norm(diff, axis=-1, keepdims=True)
    S, p = unit.shape[:2]
    H = np.zeros((S, p, n))
    H[:, :, 0:2] = unit
    H[:, :, 4] = 1.0
    for j in range(1, p):
        c = UAV_DIM + SOP_DIM * (j - 1)
        H[:, j, c:c + 2] = -unit[:, j]
        H[:, j, c + 2] = -1.0
    return H


def _qc_np(u: np.ndarray, q_a: float, q_theta: float, eps: float = SMOOTH_EPS) -> np.ndarray:
    """Q_c(u) of (5) for acceleration vectors u (S, 2), the smoothed form of :mod:`momp_opt.symbolic`."""
    ux, uy = u[:, 0], u[:, 1]
    den = ux * ux + uy * uy + eps * eps
    half = 0.5 * eps * eps
    out = np.empty((u.shape[0], 2, 2))
    out[:, 0, 0] = q_a * (ux * ux + half) / den + q_theta * uy * uy
    out[:, 1, 1] = q_a * (uy * uy + half) / den + q_theta * ux * ux
    out[:, 0, 1] = out[:, 1, 0] = (q_a / den - q_theta) * ux * uy
    return out


def rollout_numpy(
    bm: BlockModel, model: SystemModel, R: np.ndarray, mean: np.ndarray, cov: np.ndarray,
    anchor_xy: np.ndarray, U: np.ndarray, sub: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Open-loop block rollout of many plans: UAV position/velocity and position covariance at block ends.

    Parameters
    ----------
    bm : BlockModel
        Of one sub-block (L steps); a block is ``sub`` sub-blocks.
    model : SystemModel
    R : (m+1, m+1) pseudorange noise covariance, diagonal
    mean : (n,) x_hat(k|k); cov : (n, n) Sigma(k|k)
    anchor_xy : (2,) anchor position
    U : (S, M, 2) block inputs of S plans
    sub : int
        Sub-blocks per block.

    Returns
    -------
    r : (S, M + 1, 2) positions at the block ends (index 0: now)
    v : (S, M + 1, 2) velocities
    Sigma_r : (S, M, 2, 2) UAV position covariance at the end of each block
    P : (S, n, n) the joint covariance at the end of the plan
    """
    S, Mb, _ = U.shape
    n = model.dim
    m = model.n_sops
    sop_xy = np.concatenate([anchor_xy[None], mean[UAV_DIM:].reshape(m, SOP_DIM)[:, :2]])[None].repeat(S, 0)
    Rinv = np.diag(R)[None, :] / bm.R_inv_scale  # the diagonal of R / L
    P = np.broadcast_to(cov, (S, n, n)).copy()
    r = np.empty((S, Mb + 1, 2))
    v = np.empty((S, Mb + 1, 2))
    r[:, 0], v[:, 0] = mean[0:2], mean[2:4]
    Sig = np.empty((S, Mb, 2, 2))
    Phi = bm.Phi
    rc, vc = r[:, 0].copy(), v[:, 0].copy()
    for j in range(Mb):
        u = U[:, j]
        Qc = _qc_np(u, model.q_a, model.q_theta)
        for _ in range(sub):
            Q = np.broadcast_to(bm.Q_fixed, (S, n, n)).copy()
            for a in range(2):
                for b in range(2):
                    Q[:, 2 * a:2 * a + 2, 2 * b:2 * b + 2] += bm.M[a, b] * Qc
            P = Phi @ P @ Phi.T + Q
            rbar = rc + bm.mid_v * vc + bm.mid_u * u
            H = _jacobian_rows_np(rbar, sop_xy, n)
            HP = H @ P
            Sm = HP @ np.swapaxes(H, 1, 2) + Rinv[:, :, None] * np.eye(m + 1)
            P = P - np.swapaxes(HP, 1, 2) @ np.linalg.solve(Sm, HP)
            P = 0.5 * (P + np.swapaxes(P, 1, 2))
            rc = rc + bm.tau * vc + 0.5 * bm.tau**2 * u
            vc = vc + bm.tau * u
        r[:, j + 1], v[:, j + 1] = rc, vc
        Sig[:, j] = P[:, 0:2, 0:2]
    return r, v, Sig, P


def rollout_casadi(
    bm: BlockModel, model: SystemModel, R: np.ndarray, x: ca.SX, P: ca.SX, anchor_xy: ca.SX,
    r_start: list[ca.SX], v_start: list[ca.SX], U: ca.SX, sub: int = 1,
) -> ca.SX:
    """The covariance part of :func:`rollout_numpy` for one plan, symbolic (multiple shooting).

    ``r_start[j]``, ``v_start[j]`` are the (decision or expression) position and velocity at the
    start of block j; ``U`` (2, M) the block inputs. Returns (3, M): rows (xx, xy, yy) of Sigma_r at
    each block end.
    """
    n, m = model.dim, model.n_sops
    Phi = ca.sparsify(ca.DM(bm.Phi))
    Qfix = ca.DM(bm.Q_fixed)
    Rm = ca.DM(np.diag(np.diag(R) / bm.R_inv_scale))
    sources = [anchor_xy] + [x[UAV_DIM + SOP_DIM * j: UAV_DIM + SOP_DIM * j + 2] for j in range(m)]
    out = []
    for j in range(U.shape[1]):
        u = U[:, j]
        Qc = smooth_actuation_covariance(u, model.q_a, model.q_theta)
        Qpv = ca.vertcat(ca.horzcat(bm.M[0, 0] * Qc, bm.M[0, 1] * Qc), ca.horzcat(bm.M[1, 0] * Qc, bm.M[1, 1] * Qc))
        Q = Qfix + ca.diagcat(Qpv, ca.SX(n - 4, n - 4))
        rc, vc = r_start[j], v_start[j]
        for _ in range(sub):
            P = symmetric_from_lower(ca.mtimes([Phi, P, Phi.T]) + Q)
            rbar = rc + bm.mid_v * vc + bm.mid_u * u
            H = ca.SX(m + 1, n)
            for i, s in enumerate(sources):
                diff = rbar - s
                unit = diff / ca.sqrt(ca.sumsqr(diff))
                H[i, 0], H[i, 1], H[i, 4] = unit[0], unit[1], 1.0
                if i > 0:
                    c = UAV_DIM + SOP_DIM * (i - 1)
                    H[i, c], H[i, c + 1], H[i, c + 2] = -unit[0], -unit[1], -1.0
            HP = ca.mtimes(H, P)
            Y = cholesky_solve_lower(ca.mtimes(HP, H.T) + Rm, HP)
            P = symmetric_from_lower(P - ca.mtimes(Y.T, Y))
            rc = rc + bm.tau * vc + 0.5 * bm.tau**2 * u
            vc = vc + bm.tau * u
        out.append(ca.vertcat(P[0, 0], P[1, 0], P[1, 1]))
    return ca.horzcat(*out)


__all__ = ["BlockModel", "rollout_casadi", "rollout_numpy", "smoothed_lambda_max"]
