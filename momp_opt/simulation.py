"""Truth simulation and the closed loop of Fig. 4: plan -> apply -> measure -> EKF -> stop test.

A mission is fixed by its integer seed. Three independent random streams are spawned from it:
the prior draw (the initial estimate), the process noise and the measurement noise. Each stream
is drawn as standard normals of a fixed shape *before* the mission starts, so every strategy and
solver run on the same seed sees the same realisations (common random numbers): the same initial
estimate, the same measurement noise, and the same actuation/clock noise, mapped through each
mission's own input-dependent covariance.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from momp_opt import criteria
from momp_opt.config import Scenario
from momp_opt.estimation import make_estimator
from momp_opt.estimation.ekf import Gaussian, covariance_is_valid
from momp_opt.models import (
    POS,
    SOP_DIM,
    UAV_DIM,
    SystemModel,
    pseudorange_stacked,
    transition_mean_stacked,
)
from momp_opt.solvers.base import Planner, PlanningProblem, make_planner
from momp_opt.strategies import Strategy

STATUS_DECLARED = "declared"
STATUS_TIMEOUT = "timeout"
STATUS_DIVERGED = "diverged"


@dataclass(frozen=True)
class MissionNoise:
    """Pre-drawn standard-normal realisations of one mission (common random numbers).

    Attributes
    ----------
    prior : (n,) drives x_hat(0|-1) = x(0) + chol(Sigma(0|-1)) prior
    process : (K, 4 + 2 + 2 (m + 1)) per step: UAV pv (4), receiver clock (2), anchor clock (2),
        unknown-SOP clocks (2 each)
    measurement : (K + 1, m + 1) per measurement epoch, anchor first
    """

    prior: np.ndarray
    process: np.ndarray
    measurement: np.ndarray

    @classmethod
    def from_seed(cls, seed: int, scenario: Scenario) -> MissionNoise:
        """Draw the three streams of mission ``seed`` (independent of strategy and solver)."""
        prior_ss, process_ss, meas_ss = np.random.SeedSequence(seed).spawn(3)
        m, K = scenario.n_sops, scenario.n_steps
        return cls(
            prior=np.random.default_rng(prior_ss).standard_normal(scenario.state_dim),
            process=np.random.default_rng(process_ss).standard_normal((K, 6 + 2 * (m + 1))),
            measurement=np.random.default_rng(meas_ss).standard_normal((K + 1, m + 1)),
        )


def initial_truth(scenario: Scenario) -> np.ndarray:
    """True joint state x(0) = [x_r(0), x_s1(0), ..., x_sm(0)] of (13). Shape (n,)."""
    return np.concatenate([scenario.uav_state] + [s.state for s in scenario.sops])


def prior_covariance(scenario: Scenario) -> np.ndarray:
    """Block-diagonal Sigma(0|-1) = diag[Sigma_r(0|-1), Sigma_s1(0|-1), ...]. Shape (n, n)."""
    n = scenario.state_dim
    P = np.zeros((n, n))
    P[:UAV_DIM, :UAV_DIM] = scenario.uav_prior_covariance
    for j, s in enumerate(scenario.sops):
        a = UAV_DIM + SOP_DIM * j
        P[a : a + SOP_DIM, a : a + SOP_DIM] = s.prior_covariance
    return P


def _psd_factor(P: np.ndarray) -> np.ndarray:
    """A factor L with L L^T = P for PSD P (Cholesky, or eigen-factor when singular)."""
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(P)
        return V * np.sqrt(np.clip(w, 0.0, None))


class TruthSimulator:
    """The true UAV, SOPs and anchor, driven by the models of Section III and a noise realisation.

    The UAV's actual acceleration is the commanded g_r(u) plus actuation noise on a and theta,
    linearised as in (2): w_pv = (L_M (x) D(u) diag(sqrt q_a, sqrt q_theta)) xi, whose covariance is
    exactly Q_pv(u) = M (x) Q_c(u) of (4)-(5) (and stays defined at a = 0). Clocks follow (9)/(11).
    """

    def __init__(self, scenario: Scenario, model: SystemModel, noise: MissionNoise):
        self.sc = scenario
        self.model = model
        self.noise = noise
        self.x = initial_truth(scenario)
        self.anchor = scenario.anchor.state.copy()
        self.k = 0
        self._L_M = np.linalg.cholesky(model.pv_kernel)
        self._sqrt_q = np.sqrt([scenario.q_a, scenario.q_theta])
        self._L_clk_r = _psd_factor(model.receiver_Q)
        self._L_clk_a = _psd_factor(model.anchor_Q)
        self._L_clk_s = [_psd_factor(q) for q in model.sop_Q]
        self._sigma = np.sqrt(scenario.measurement_variances)

    def step(self, a: float, theta: float) -> None:
        """Advance the truth one interval T under commanded input (a, theta).

        The B = 1 case of :meth:`step_stacked` (identical bits to the lockstep engine).
        """
        a, theta = float(a), float(theta)
        X, anchor = self.step_stacked(
            self.x[None], self.anchor[None], self.noise.process[self.k][None], np.array([a]),
            np.array([math.cos(theta)]), np.array([math.sin(theta)]),
        )
        self.x, self.anchor = X[0], anchor[0]
        self.k += 1

    def step_stacked(
        self, X: np.ndarray, anchor: np.ndarray, xi: np.ndarray, a: np.ndarray, cos_t: np.ndarray,
        sin_t: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One truth step for B stacked missions of this scenario, elementwise (batch-invariant).

        Parameters
        ----------
        X : (B, n) true joint states; anchor : (B, 4) true anchor states
        xi : (B, 6 + 2 (m + 1)) the missions' process-noise draws for this step
        a, cos_t, sin_t : (B,) commanded acceleration and cos/sin of the heading

        Returns
        -------
        X, anchor : the states one interval T later (new arrays).
        """
        T = self.sc.T
        sq_a, sq_t = self._sqrt_q
        L = self._L_M
        # D(u) of (6) scaled by diag(sqrt q_a, sqrt q_theta); w_pv block i = sum_j L_M[i, j] A xi_j.
        A = ((cos_t * sq_a, -a * sin_t * sq_t), (sin_t * sq_a, a * cos_t * sq_t))
        AX = [[A[r][0] * xi[:, 2 * j] + A[r][1] * xi[:, 2 * j + 1] for j in range(2)] for r in range(2)]
        ax, ay = a * cos_t, a * sin_t
        half = 0.5 * T * T
        x = transition_mean_stacked(self.model, X)
        x[:, 0] += half * ax
        x[:, 1] += half * ay
        x[:, 2] += T * ax
        x[:, 3] += T * ay
        for i in range(2):
            for r in range(2):
                x[:, 2 * i + r] += AX[r][0] * L[i, 0] + AX[r][1] * L[i, 1]
        _add_clock_noise(x, 4, self._L_clk_r, xi[:, 4], xi[:, 5])
        for j, Lj in enumerate(self._L_clk_s):
            _add_clock_noise(x, UAV_DIM + SOP_DIM * j + 2, Lj, xi[:, 8 + 2 * j], xi[:, 9 + 2 * j])
        an = anchor.copy()
        an[:, 2] += T * an[:, 3]
        _add_clock_noise(an, 2, self._L_clk_a, xi[:, 6], xi[:, 7])
        return x, an

    def measure(self) -> np.ndarray:
        """Pseudoranges (12) at the current epoch, anchor first, with noise from R."""
        return self.measure_stacked(self.x[None], self.anchor[None], self.noise.measurement[self.k][None])[0]

    def measure_stacked(self, X: np.ndarray, anchor: np.ndarray, eps: np.ndarray) -> np.ndarray:
        """Noisy pseudoranges of B stacked missions: h(X) of (12) + sqrt(R) eps, eps (B, m+1) standard normal."""
        return pseudorange_stacked(X, anchor, self.model.n_sops)[0] + self._sigma * eps


def _add_clock_noise(x: np.ndarray, s: int, L: np.ndarray, e0: np.ndarray, e1: np.ndarray) -> None:
    """x[:, s:s+2] += L [e0; e1], elementwise over rows."""
    x[:, s] += L[0, 0] * e0 + L[0, 1] * e1
    x[:, s + 1] += L[1, 0] * e0 + L[1, 1] * e1


def nees_stacked(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """e^T P^-1 e per row for err (B, k) and cov (B, k, k) (LAPACK solve per matrix). Shape (B,)."""
    sol = np.linalg.solve(cov, err[:, :, None])
    return (err[:, None, :] @ sol)[:, 0, 0]


@dataclass
class StepRecord:
    """Per-step history of a mission (row k = after the update at t = k T).

    Attributes
    ----------
    t : (K,) s
    truth : (K, 6) true UAV state
    estimate : (K, 6) estimated UAV state
    position_cov : (K, 2, 2) Sigma_r(k|k)
    sop_estimate : (K, m, 2) estimated unknown-SOP positions
    sop_position_cov : (K, m, 2, 2)
    input : (K, 2) the (a, theta) applied after this step (NaN on the last row)
    indicator : (K,) eta_alpha lambda_max - d^2 of (48)
    stopping_bound : (K,) 1 - F(...) of (42)
    nis : (K,) normalised innovation squared of the update
    feasible : (K,) bool, whether the planned input satisfied (8)
    """

    t: np.ndarray
    truth: np.ndarray
    estimate: np.ndarray
    position_cov: np.ndarray
    sop_estimate: np.ndarray
    sop_position_cov: np.ndarray
    input: np.ndarray
    indicator: np.ndarray
    stopping_bound: np.ndarray
    nis: np.ndarray
    feasible: np.ndarray

    def as_columns(self) -> dict[str, np.ndarray]:
        """Flat named columns for CSV export."""
        cols = {
            "t": self.t,
            **{f"true_{n}": self.truth[:, i] for i, n in enumerate(_UAV_NAMES)},
            **{f"est_{n}": self.estimate[:, i] for i, n in enumerate(_UAV_NAMES)},
            "cov_xx": self.position_cov[:, 0, 0],
            "cov_xy": self.position_cov[:, 0, 1],
            "cov_yy": self.position_cov[:, 1, 1],
            "a": self.input[:, 0],
            "theta": self.input[:, 1],
            "indicator": self.indicator,
            "stopping_bound": self.stopping_bound,
            "nis": self.nis,
            "feasible": self.feasible.astype(int),
        }
        for j in range(self.sop_estimate.shape[1]):
            cols[f"sop{j + 1}_est_x"] = self.sop_estimate[:, j, 0]
            cols[f"sop{j + 1}_est_y"] = self.sop_estimate[:, j, 1]
        for j in range(self.sop_position_cov.shape[1]):  # the SOP ellipses of a mission plot
            for e, (a, b) in (("xx", (0, 0)), ("xy", (0, 1)), ("yy", (1, 1))):
                cols[f"sop{j + 1}_cov_{e}"] = self.sop_position_cov[:, j, a, b]
        return cols


_UAV_NAMES = ("x", "y", "vx", "vy", "clk_bias", "clk_drift")


@dataclass
class MissionResult:
    """Outcome of one mission.

    Attributes
    ----------
    seed, strategy, solver : identification
    status : ``declared``, ``timeout`` or ``diverged``
    success : bool, true final position within d of the waypoint
    end_time : float, s (the declaration time, the timeout, or the divergence time)
    final_error : ||r_hat - r|| at the end (m)
    final_distance : ||r - r_t|| at the end (m)
    final_nees : (r_hat - r)^T Sigma_r^-1 (r_hat - r) at the end (2 expected)
    infeasible_steps : steps where no input satisfied (8) and the planner braked
    fallback_steps : steps where a solver failed and its fallback planned
    steps : number of planning steps taken
    wall_time : s
    nees_position : (steps + 1,) position NEES after each update (chi-square, 2 dof, if consistent)
    nees_state : (steps + 1,) full joint-state NEES (chi-square, n dof)
    nis : (steps + 1,) pseudorange NIS (chi-square, m + 1 dof)
    record : StepRecord or None
    """

    seed: int
    strategy: str
    solver: str
    status: str
    success: bool
    end_time: float
    final_true_position: np.ndarray
    final_estimated_position: np.ndarray
    final_error: float
    final_distance: float
    final_nees: float
    infeasible_steps: int
    fallback_steps: int
    steps: int
    wall_time: float
    nees_position: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    nees_state: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    nis: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    record: StepRecord | None = field(default=None, repr=False)

    @property
    def declared(self) -> bool:
        """Whether the planner declared the mission complete."""
        return self.status == STATUS_DECLARED

    def summary_row(self) -> dict:
        """Scalar fields, for tables."""
        return {
            "seed": self.seed,
            "strategy": self.strategy,
            "solver": self.solver,
            "status": self.status,
            "declared": self.declared,
            "success": self.success,
            "end_time": self.end_time,
            "final_true_x": float(self.final_true_position[0]),
            "final_true_y": float(self.final_true_position[1]),
            "final_est_x": float(self.final_estimated_position[0]),
            "final_est_y": float(self.final_estimated_position[1]),
            "final_error": self.final_error,
            "final_distance": self.final_distance,
            "final_nees": self.final_nees,
            "infeasible_steps": self.infeasible_steps,
            "fallback_steps": self.fallback_steps,
            "steps": self.steps,
            "wall_time": self.wall_time,
        }


def initial_belief(scenario: Scenario, noise: MissionNoise) -> Gaussian:
    """x_hat(0|-1) ~ N(x(0), Sigma(0|-1)) from the prior stream; Sigma(0|-1) block-diagonal."""
    P0 = prior_covariance(scenario)
    return Gaussian(initial_truth(scenario) + _psd_factor(P0) @ noise.prior, P0)


def run_mission(
    scenario: Scenario,
    strategy: str,
    seed: int,
    planner: Planner | None = None,
    record: bool = True,
) -> MissionResult:
    """Fly one mission in closed loop (Fig. 4).

    Parameters
    ----------
    scenario : Scenario
    strategy : str
        ``naive``, ``momp`` or ``adaptive``.
    seed : int
        Fixes the prior draw, process noise and measurement noise (common random numbers).
    planner : Planner, optional
        Defaults to the grid planner of the scenario.
    record : bool
        Keep the per-step history.

    Returns
    -------
    MissionResult
    """
    started = time.perf_counter()
    sc = scenario
    strat = Strategy.from_name(strategy, sc)
    planner = planner if planner is not None else make_planner("grid", sc)
    model = SystemModel.from_scenario(sc)
    ekf = make_estimator(sc.estimator, model, sc.measurement_variances)
    noise = MissionNoise.from_seed(seed, sc)
    truth = TruthSimulator(sc, model, noise)

    K = sc.n_steps
    m = sc.n_sops
    sop_pos_idx = np.array([[UAV_DIM + SOP_DIM * j, UAV_DIM + SOP_DIM * j + 1] for j in range(m)])
    rec = _allocate_record(K + 1, m) if record else None
    nees_pos = np.full(K + 1, np.nan)
    nees_full = np.full(K + 1, np.nan)
    nis_series = np.full(K + 1, np.nan)

    bel = initial_belief(sc, noise)
    bel, nis = ekf.update(bel, truth.measure(), truth.anchor)
    status = STATUS_TIMEOUT
    infeasible = fallback = 0
    k = 0
    while True:
        Sigma_r = bel.cov[POS, POS]
        if not (covariance_is_valid(bel.cov) and np.all(np.isfinite(bel.mean))):
            status = STATUS_DIVERGED
            break
        err = (truth.x - bel.mean)[None]
        nees_full[k] = nees_stacked(err, bel.cov[None])[0]
        nees_pos[k] = nees_stacked(err[:, POS], Sigma_r[None])[0]
        nis_series[k] = nis
        ind = strat.indicator_value(Sigma_r)
        decision = strat.stop(bel.mean[POS], Sigma_r, ind)
        if rec is not None:
            _store(rec, k, sc.T * k, truth.x, bel, ind, decision.bound, nis, sop_pos_idx)
        if decision.done:
            status = STATUS_DECLARED
            break
        if k >= K:
            break
        w1, w2 = strat.weights(ind)
        # The anchor is known at all times: the planner uses its (deterministic) next clock state.
        anchor_next = truth.anchor.copy()
        anchor_next[2] += sc.T * anchor_next[3]
        problem = PlanningProblem(bel.mean, bel.cov, anchor_next, w1, w2, strat.velocity_limit(bel.mean[POS]))
        plan = planner.plan(problem)
        infeasible += not plan.feasible
        fallback += plan.fallback
        if rec is not None:
            rec.input[k] = (plan.a, plan.theta)
            rec.feasible[k] = plan.feasible
        truth.step(plan.a, plan.theta)
        bel = ekf.predict(bel, plan.a, plan.theta)
        try:
            bel, nis = ekf.update(bel, truth.measure(), truth.anchor)
        except np.linalg.LinAlgError:
            k += 1
            status = STATUS_DIVERGED
            break
        k += 1

    if rec is not None:
        rec = _trim_record(rec, k + 1 if status != STATUS_DIVERGED else k)
        if rec.t.size and np.isnan(rec.stopping_bound).any():
            _fill_stopping_bounds(rec, sc)
    return mission_result(
        sc, strategy, seed, getattr(planner, "name", type(planner).__name__), status, k, truth.x, bel.mean,
        bel.cov, infeasible, fallback, time.perf_counter() - started, nees_pos, nees_full, nis_series, rec,
    )


def mission_result(
    sc: Scenario,
    strategy: str,
    seed: int,
    solver: str,
    status: str,
    k: int,
    x_true: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
    infeasible: int,
    fallback: int,
    wall_time: float,
    nees_pos: np.ndarray,
    nees_full: np.ndarray,
    nis_series: np.ndarray,
    record: StepRecord | None = None,
) -> MissionResult:
    """Assemble the :class:`MissionResult` of a finished mission (shared by run_mission and the lockstep engine).

    ``k`` is the number of steps taken; ``x_true``, ``mean`` and ``cov`` are the final truth and
    belief; the per-step series are cut to their first k + 1 entries (copied).
    """
    r_true = x_true[POS].copy()
    r_hat = mean[POS].copy()
    err = r_hat - r_true
    if status == STATUS_DIVERGED:
        nees = float("nan")
    else:
        nees = float(err @ np.linalg.solve(cov[POS, POS], err))
    final_distance = float(np.linalg.norm(r_true - sc.waypoint))
    return MissionResult(
        seed=seed,
        strategy=strategy,
        solver=solver,
        status=status,
        success=bool(final_distance <= sc.d),
        end_time=sc.T * k,
        final_true_position=r_true,
        final_estimated_position=r_hat,
        final_error=float(np.linalg.norm(err)) if np.all(np.isfinite(err)) else float("nan"),
        final_distance=final_distance,
        final_nees=nees,
        infeasible_steps=int(infeasible),
        fallback_steps=int(fallback),
        steps=int(k),
        wall_time=wall_time,
        nees_position=nees_pos[: k + 1].copy(),
        nees_state=nees_full[: k + 1].copy(),
        nis=nis_series[: k + 1].copy(),
        record=record,
    )


def _allocate_record(rows: int, m: int) -> StepRecord:
    nan = np.nan
    return StepRecord(
        t=np.full(rows, nan),
        truth=np.full((rows, 6), nan),
        estimate=np.full((rows, 6), nan),
        position_cov=np.full((rows, 2, 2), nan),
        sop_estimate=np.full((rows, m, 2), nan),
        sop_position_cov=np.full((rows, m, 2, 2), nan),
        input=np.full((rows, 2), nan),
        indicator=np.full(rows, nan),
        stopping_bound=np.full(rows, nan),
        nis=np.full(rows, nan),
        feasible=np.ones(rows, dtype=bool),
    )


def _store(rec, k, t, x_true, bel, ind, bound, nis, sop_pos_idx) -> None:
    rec.t[k] = t
    rec.truth[k] = x_true[:UAV_DIM]
    rec.estimate[k] = bel.mean[:UAV_DIM]
    rec.position_cov[k] = bel.cov[POS, POS]
    rec.sop_estimate[k] = bel.mean[sop_pos_idx]
    rec.sop_position_cov[k] = bel.cov[sop_pos_idx[:, :, None], sop_pos_idx[:, None, :]]
    rec.indicator[k] = ind
    rec.stopping_bound[k] = bound
    rec.nis[k] = nis


def _trim_record(rec: StepRecord, rows: int) -> StepRecord:
    return StepRecord(**{name: getattr(rec, name)[:rows] for name in rec.__dataclass_fields__})


def _fill_stopping_bounds(rec: StepRecord, sc: Scenario) -> None:
    """Evaluate (42) for every recorded step in one vectorised call (it was skipped online where
    the indicator proved it above alpha, and for naive, whose rule does not use it)."""
    ok = np.isfinite(rec.position_cov).all(axis=(1, 2))
    if ok.any():
        rec.stopping_bound[ok] = criteria.stopping_bound(rec.estimate[ok, :2], rec.position_cov[ok], sc.waypoint,
                                                         sc.d)
