"""Dynamics and measurement models of the UAV and the SOPs (paper eqs. 1-14).

Layout of the estimated state (13): ``x = [x_r, x_s1, ..., x_sm]`` with
``x_r = [r_x, r_y, v_x, v_y, c*dt_r, c*dt_r_dot]`` (indices 0-5) and
``x_sj = [r_x, r_y, c*dt_sj, c*dt_sj_dot]`` (indices 6+4(j-1) ...). Clocks are in metres.

All functions are small and explicit over numpy arrays; leading batch dimensions are allowed
wherever an input is ``(..., k)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from momp_opt.config import ClockSpec, Scenario

UAV_DIM = 6
SOP_DIM = 4
POS = slice(0, 2)
VEL = slice(2, 4)
PV = slice(0, 4)
CLK_R = slice(4, 6)


def sop_slice(j: int) -> slice:
    """Slice of the j-th unknown SOP (0-based) in the joint state (13)."""
    start = UAV_DIM + SOP_DIM * j
    return slice(start, start + SOP_DIM)


# --------------------------------------------------------------------------------------
# UAV position/velocity: eqs. (1)-(6)
# --------------------------------------------------------------------------------------


def F_pv(T: float) -> np.ndarray:
    """State transition of the planar double integrator, eq. (3). Shape (4, 4)."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = T
    return F


def Gamma_pv(T: float) -> np.ndarray:
    """Input matrix of the zero-order-hold acceleration, eq. (3). Shape (4, 2)."""
    return np.vstack([0.5 * T**2 * np.eye(2), T * np.eye(2)])


def accel_vector(a: np.ndarray | float, theta: np.ndarray | float) -> np.ndarray:
    """Acceleration vector g_r(u) = [a cos(theta), a sin(theta)] of eq. (1). Shape (..., 2)."""
    a = np.asarray(a, dtype=float)
    theta = np.asarray(theta, dtype=float)
    return np.stack([a * np.cos(theta), a * np.sin(theta)], axis=-1)


def input_jacobian(a: np.ndarray | float, theta: np.ndarray | float) -> np.ndarray:
    """Jacobian D_{a,theta} of g_r with respect to (a, theta), eq. (6). Shape (..., 2, 2)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -a * s], axis=-1), np.stack([s, a * c], axis=-1)], axis=-2)


def actuation_covariance(
    a: np.ndarray | float, theta: np.ndarray | float, q_a: float, q_theta: float
) -> np.ndarray:
    """Continuous-time acceleration noise spectrum Q_c = D diag(q_a, q_theta) D^T, eq. (5).

    Returns shape (..., 2, 2). Equivalent closed form: ``q_a e e^T + q_theta a^2 e_perp e_perp^T``
    with ``e = [cos theta, sin theta]``, which stays well defined at a = 0.
    """
    D = input_jacobian(a, theta)
    return (D * np.array([q_a, q_theta])) @ np.swapaxes(D, -1, -2)


def pv_noise_kernel(T: float, model: str = "continuous") -> np.ndarray:
    """Time kernel M of Q_pv = M (x) Q_c, eq. (4). Shape (2, 2).

    ``"continuous"`` gives [[T^3/3, T^2/2], [T^2/2, T]] (exact discretisation, as in (25));
    ``"paper_eq4"`` gives the T^3/2 top-left entry printed in (4).
    """
    if model not in ("continuous", "paper_eq4"):
        raise ValueError(f"unknown pv_noise_model {model!r}")
    top = T**3 / 3.0 if model == "continuous" else T**3 / 2.0
    return np.array([[top, T**2 / 2.0], [T**2 / 2.0, T]])


def Q_pv(
    a: np.ndarray | float, theta: np.ndarray | float, T: float, q_a: float, q_theta: float,
    model: str = "continuous",
) -> np.ndarray:
    """Input-dependent process noise covariance of [r, r_dot], eq. (4). Shape (..., 4, 4)."""
    return kron_kernel(pv_noise_kernel(T, model), actuation_covariance(a, theta, q_a, q_theta))


def kron_kernel(M: np.ndarray, Qc: np.ndarray) -> np.ndarray:
    """Batched Kronecker product kron(M, Q_c): block (i, j) is M[i, j] Q_c. Shape (..., 4, 4)."""
    out = M[:, None, :, None] * Qc[..., None, :, None, :]
    return out.reshape(*Qc.shape[:-2], 4, 4)


# --------------------------------------------------------------------------------------
# Clocks: eqs. (9), (11)
# --------------------------------------------------------------------------------------


def F_clk(T: float) -> np.ndarray:
    """Clock bias/drift transition of eq. (9). Shape (2, 2)."""
    return np.array([[1.0, T], [0.0, 1.0]])


def clock_spectra(clock: ClockSpec, speed_of_light: float) -> tuple[float, float]:
    """Bias and drift spectra in metres: (c^2 h0/2, c^2 2 pi^2 h_-2), below eq. (9)."""
    c2 = speed_of_light**2
    return c2 * clock.h0 / 2.0, c2 * 2.0 * np.pi**2 * clock.h_minus2


def Q_clk(S_bias: float, S_drift: float, T: float) -> np.ndarray:
    """Clock process noise covariance of eq. (9). Shape (2, 2)."""
    return np.array(
        [
            [S_bias * T + S_drift * T**3 / 3.0, S_drift * T**2 / 2.0],
            [S_drift * T**2 / 2.0, S_drift * T],
        ]
    )


# --------------------------------------------------------------------------------------
# Pseudorange: eq. (12)
# --------------------------------------------------------------------------------------


def pseudorange(r_uav: np.ndarray, clk_uav: np.ndarray | float, sop_state: np.ndarray) -> np.ndarray:
    """Noise-free pseudorange ||r_r - r_s|| + c dt_r - c dt_s of eq. (12).

    Parameters
    ----------
    r_uav : (..., 2)
    clk_uav : (...,) receiver clock bias in metres
    sop_state : (..., 4) SOP state(s) ``[r_x, r_y, c dt_s, c dt_s_dot]``
    """
    return np.linalg.norm(r_uav - sop_state[..., :2], axis=-1) + clk_uav - sop_state[..., 2]


@dataclass(frozen=True)
class SystemModel:
    """The joint linear-Gaussian dynamics (13) and pseudorange model (14) of a scenario.

    Built once per scenario; all matrices are constant except Q_pv(u), which depends on the input.

    Attributes
    ----------
    T : float
    n_sops : int
        m, the number of unknown SOPs.
    F : ndarray (n, n)
        diag[F_r, F_s, ..., F_s] of (13).
    Gamma : ndarray (n, 2)
        Input matrix of (13).
    Q_fixed : ndarray (n, n)
        Input-independent part of G Q G^T: the receiver and SOP clock blocks.
    pv_kernel : ndarray (2, 2)
        M with Q_pv(u) = M (x) Q_c(u).
    q_a, q_theta : float
    anchor_Q : ndarray (2, 2)
        Clock noise of the anchor (its truth evolves; the estimator is told its state).
    """

    T: float
    n_sops: int
    F: np.ndarray
    Gamma: np.ndarray
    Q_fixed: np.ndarray
    pv_kernel: np.ndarray
    q_a: float
    q_theta: float
    anchor_Q: np.ndarray
    receiver_Q: np.ndarray
    sop_Q: tuple[np.ndarray, ...]

    @classmethod
    def from_scenario(cls, sc: Scenario) -> SystemModel:
        """Assemble F, Gamma and the clock noise of (13) for scenario ``sc``."""
        T, m = sc.T, sc.n_sops
        n = UAV_DIM + SOP_DIM * m
        F = np.zeros((n, n))
        F[PV, PV] = F_pv(T)
        F[CLK_R, CLK_R] = F_clk(T)
        Q = np.zeros((n, n))
        rq = Q_clk(*clock_spectra(sc.uav_clock, sc.speed_of_light), T)
        Q[CLK_R, CLK_R] = rq
        sop_Q = []
        for j, sop in enumerate(sc.sops):
            s = sop_slice(j)
            F[s, s] = np.eye(SOP_DIM)
            F[s.start + 2 : s.stop, s.start + 2 : s.stop] = F_clk(T)
            qj = Q_clk(*clock_spectra(sop.clock, sc.speed_of_light), T)
            Q[s.start + 2 : s.stop, s.start + 2 : s.stop] = qj
            sop_Q.append(qj)
        Gamma = np.zeros((n, 2))
        Gamma[PV] = Gamma_pv(T)
        for arr in (F, Q, Gamma):
            arr.setflags(write=False)
        return cls(
            T=T,
            n_sops=m,
            F=F,
            Gamma=Gamma,
            Q_fixed=Q,
            pv_kernel=pv_noise_kernel(T, sc.pv_noise_model),
            q_a=sc.q_a,
            q_theta=sc.q_theta,
            anchor_Q=Q_clk(*clock_spectra(sc.anchor.clock, sc.speed_of_light), T),
            receiver_Q=rq,
            sop_Q=tuple(sop_Q),
        )

    @property
    def dim(self) -> int:
        """State dimension n = 6 + 4m."""
        return self.F.shape[0]

    def Q_pv(self, a: np.ndarray | float, theta: np.ndarray | float) -> np.ndarray:
        """Q_pv(u) of eq. (4) for this scenario. Shape (..., 4, 4)."""
        return kron_kernel(self.pv_kernel, actuation_covariance(a, theta, self.q_a, self.q_theta))

    def process_covariance(self, a: float, theta: float) -> np.ndarray:
        """Full G Q G^T of (13) for input u = (a, theta). Shape (n, n)."""
        c, s = math.cos(theta), math.sin(theta)
        # Q_c = q_a e e^T + q_theta a^2 e_perp e_perp^T, the scalar form of (5).
        qt = self.q_theta * a * a
        Qc = np.array([[self.q_a * c * c + qt * s * s, (self.q_a - qt) * c * s],
                       [(self.q_a - qt) * c * s, self.q_a * s * s + qt * c * c]])
        Q = self.Q_fixed.copy()
        M = self.pv_kernel
        Q[0:2, 0:2] = M[0, 0] * Qc  # kron(M, Q_c) written out, block by block
        Q[0:2, 2:4] = M[0, 1] * Qc
        Q[2:4, 0:2] = M[1, 0] * Qc
        Q[2:4, 2:4] = M[1, 1] * Qc
        return Q

    def predict_mean(self, x: np.ndarray, a: float, theta: float) -> np.ndarray:
        """Mean prediction F x + Gamma g_r(u) of (13). Shape (n,)."""
        out = self.F @ x
        ax, ay = a * math.cos(theta), a * math.sin(theta)
        half = 0.5 * self.T * self.T
        out[0] += half * ax
        out[1] += half * ay
        out[2] += self.T * ax
        out[3] += self.T * ay
        return out

    def _sop_states(self, x: np.ndarray, anchor_state: np.ndarray) -> np.ndarray:
        sops = np.empty((self.n_sops + 1, SOP_DIM))
        sops[0] = anchor_state
        sops[1:] = x[UAV_DIM:].reshape(self.n_sops, SOP_DIM)
        return sops

    def measure(self, x: np.ndarray, anchor_state: np.ndarray) -> np.ndarray:
        """Noise-free measurement vector h(x) of (14), anchor first. Shape (m+1,)."""
        return pseudorange(x[POS], x[4], self._sop_states(x, anchor_state))

    def measure_and_jacobian(self, x: np.ndarray, anchor_state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """h(x) of (14) and its Jacobian at x, anchor first. Shapes (m+1,), (m+1, n)."""
        sops = self._sop_states(x, anchor_state)
        diff = x[POS] - sops[:, :2]
        rng = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        unit = diff / rng[:, None]
        m = self.n_sops
        H = np.zeros((m + 1, self.dim))
        H[:, 0:2] = unit
        H[:, 4] = 1.0
        rows = np.arange(1, m + 1)
        cols = UAV_DIM + SOP_DIM * np.arange(m)
        H[rows, cols] = -unit[1:, 0]
        H[rows, cols + 1] = -unit[1:, 1]
        H[rows, cols + 2] = -1.0
        return rng + x[4] - sops[:, 2], H

    def jacobian(self, x: np.ndarray, anchor_state: np.ndarray) -> np.ndarray:
        """Jacobian of h at x, eq. (14). Shape (m+1, n)."""
        return self.measure_and_jacobian(x, anchor_state)[1]


def measurement_jacobian(
    r_uav: np.ndarray, x: np.ndarray, anchor_state: np.ndarray, n_sops: int
) -> np.ndarray:
    """Pseudorange Jacobians for a batch of UAV positions, the SOP estimates taken from ``x``.

    Parameters
    ----------
    r_uav : (B, 2)
        UAV positions at which to linearise (e.g. each candidate's predicted position).
    x : (n,)
        Joint state providing the unknown-SOP positions.
    anchor_state : (4,)
        Known anchor state.
    n_sops : int

    Returns
    -------
    H : (B, m+1, n)
        Row 0 is the anchor, row j the j-th unknown SOP: d h / d r_r = unit vector from the SOP to
        the UAV, d h / d(c dt_r) = 1, d h / d r_sj = -unit vector, d h / d(c dt_sj) = -1.
    """
    B = r_uav.shape[0]
    n = UAV_DIM + SOP_DIM * n_sops
    sop_pos = np.vstack([anchor_state[None, :2], x[UAV_DIM:].reshape(n_sops, SOP_DIM)[:, :2]])
    diff = r_uav[:, None, :] - sop_pos[None, :, :]
    unit = diff / np.linalg.norm(diff, axis=-1, keepdims=True)
    H = np.zeros((B, n_sops + 1, n))
    H[:, :, 0:2] = unit
    H[:, :, 4] = 1.0
    for j in range(n_sops):
        s = UAV_DIM + SOP_DIM * j
        H[:, j + 1, s : s + 2] = -unit[:, j + 1]
        H[:, j + 1, s + 2] = -1.0
    return H


# --------------------------------------------------------------------------------------
# Stacked (batch-invariant) kernels shared by the one-mission path and the lockstep engine
# --------------------------------------------------------------------------------------
#
# Every function below acts on a leading batch axis B (one row per mission) with elementwise
# numpy operations (and, where noted, numpy's per-matrix BLAS/LAPACK loops), so the value computed
# for one mission does not depend on which other missions share the batch: the one-mission code
# paths call them with B = 1 and :mod:`momp_opt.mission.lockstep` with B > 1, and both give identical bits.


def transition_pairs(model: SystemModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """F = I + N with N sparse: rows r, columns c and values v of N's entries (cached on the model).

    F of (13) is the identity plus T on (position, velocity) and (clock bias, clock drift) pairs;
    this is checked, and it lets F x and F P F^T be written as a few elementwise operations.
    """
    cached = model.__dict__.get("_transition_pairs")
    if cached is not None:
        return cached
    F = model.F
    if not np.array_equal(np.diag(F), np.ones(F.shape[0])):
        raise ValueError("transition_pairs: F must have a unit diagonal")
    off = F - np.eye(F.shape[0])
    rows, cols = np.nonzero(off)
    if len(set(rows.tolist())) != rows.size or set(rows.tolist()) & set(cols.tolist()):
        raise ValueError("transition_pairs: F must have at most one off-diagonal entry per row, outside their columns")
    out = (rows, cols, off[rows, cols])
    object.__setattr__(model, "_transition_pairs", out)
    return out


def transition_mean_stacked(model: SystemModel, X: np.ndarray) -> np.ndarray:
    """F x of (13) for stacked states X (B, n), written out elementwise. Shape (B, n)."""
    rows, cols, vals = transition_pairs(model)
    out = X.copy()
    out[:, rows] = X[:, rows] + vals * X[:, cols]
    return out


def transition_cov_stacked(model: SystemModel, P: np.ndarray) -> np.ndarray:
    """F P F^T of (13) for stacked covariances P (B, n, n), written out elementwise. Shape (B, n, n)."""
    rows, cols, vals = transition_pairs(model)
    A = P.copy()
    A[:, rows, :] = P[:, rows, :] + vals[:, None] * P[:, cols, :]
    out = A.copy()
    out[:, :, rows] = A[:, :, rows] + vals * A[:, :, cols]
    return out


def sop_positions_stacked(X: np.ndarray, anchor_state: np.ndarray, n_sops: int) -> tuple[np.ndarray, ...]:
    """Emitter x, y and clock bias per row, anchor first: three arrays (B, m+1) from X (B, n), anchor (B, 4)."""
    B = X.shape[0]
    out = []
    for a in range(3):
        s = np.empty((B, n_sops + 1))
        s[:, 0] = anchor_state[:, a]
        s[:, 1:] = X[:, UAV_DIM + a :: SOP_DIM]
        out.append(s)
    return tuple(out)


def pseudorange_stacked(
    X: np.ndarray, anchor_state: np.ndarray, n_sops: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pseudoranges (12) of stacked joint states and the line-of-sight unit vectors of (14).

    Parameters
    ----------
    X : (B, n) joint states (13)
    anchor_state : (B, 4) anchor states
    n_sops : int

    Returns
    -------
    h : (B, m+1) ||r - r_s|| + c dt_r - c dt_s, anchor first
    ux, uy : (B, m+1) components of (r - r_s) / ||r - r_s||
    """
    sx, sy, sclk = sop_positions_stacked(X, anchor_state, n_sops)
    dx = X[:, 0:1] - sx
    dy = X[:, 1:2] - sy
    rng = np.sqrt(dx * dx + dy * dy)
    return rng + X[:, 4:5] - sclk, dx / rng, dy / rng


def jacobian_stacked(ux: np.ndarray, uy: np.ndarray, n: int) -> np.ndarray:
    """Pseudorange Jacobians (14) from the unit vectors of :func:`pseudorange_stacked`. Shape (B, m+1, n)."""
    B, p = ux.shape
    H = np.zeros((B, p, n))
    H[:, :, 0] = ux
    H[:, :, 1] = uy
    H[:, :, 4] = 1.0
    for j in range(1, p):
        s = UAV_DIM + SOP_DIM * (j - 1)
        H[:, j, s] = -ux[:, j]
        H[:, j, s + 1] = -uy[:, j]
        H[:, j, s + 2] = -1.0
    return H


def process_noise_blocks_stacked(
    model: SystemModel, a: np.ndarray, cos_t: np.ndarray, sin_t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entries (xx, xy, yy) of Q_c(u) of (5) per row, the scalar form of :meth:`SystemModel.process_covariance`.

    ``cos_t``/``sin_t`` are cos(theta), sin(theta) computed by the caller (with :func:`math.cos`, so
    every path uses the same rounding). Shapes (B,).
    """
    c, s, q_a = cos_t, sin_t, model.q_a
    qt = model.q_theta * a * a
    return q_a * c * c + qt * s * s, (q_a - qt) * c * s, q_a * s * s + qt * c * c
