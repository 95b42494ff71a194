"""Re-linearising the mission's history: the iterated extended Kalman smoother (issue 33).

The EKF of Section III-F linearises each pseudorange (14) once, at the estimate of its step; the
Jacobians of the first seconds, taken hundreds of metres from the truth, stay in its covariance for
the rest of the mission, and the certificate of Theorem IV.2 on that covariance is then optimistic.
A batch Gauss-Newton over the whole history re-linearises every past measurement at the best
estimate of the whole path: the iterated extended Kalman smoother (Bell 1994; Sarkka & Svensson,
*Bayesian Filtering and Smoothing*, the iterated smoothers). Each iteration is a Kalman filter of the
model linearised at the previous iterate's trajectory plus a Rauch-Tung-Striebel pass of the means
(:func:`momp_opt.estimation._smoother_kernels.smoother_pass`); a line search on the batch MAP
objective (:func:`~momp_opt.estimation._smoother_kernels.batch_cost`) keeps the cost from rising,
and a pass that fails leaves the filter's belief as it was.

:func:`relinearise` runs the iterations for one mission of a :class:`MissionHistory`; the
estimator ``ieks`` (:class:`IteratedSmootherEKF`) is the paper's EKF that keeps its history and,
when :class:`SmootherSchedule` says so, continues from the re-linearised posterior at the last
step. The mission loop (:func:`momp_opt.mission.loop.run_mission`) and the lockstep engine
(:mod:`momp_opt.mission.lockstep`) both call :func:`relinearise` mission by mission, so a mission's
result does not depend on its batch.

With the trajectory set to the truth, one pass's posterior at the last step is the
truth-linearised oracle's (:class:`momp_opt.estimation.oracle.TruthLinearisedEKF`); with the
trajectory held fixed a pass is the Kalman filter and RTS smoother of the model linearised there
(``tests/test_smoother.py``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from momp_opt.config import SmootherSettings
from momp_opt.estimation._smoother_kernels import batch_cost, smoother_pass
from momp_opt.estimation.ekf import ExtendedKalmanFilter, Gaussian
from momp_opt.models import SOP_DIM, UAV_DIM, SystemModel, transition_pairs


def position_indices(n_sops: int) -> np.ndarray:
    """Indices of the UAV's and the unknown SOPs' positions in the joint state (13)."""
    sops = [UAV_DIM + SOP_DIM * j + i for j in range(n_sops) for i in (0, 1)]
    return np.array([0, 1, *sops], dtype=np.int64)


class MissionHistory:
    """What a mission has measured and done, kept for re-linearisation: one row per mission.

    For mission i at step k: the prior x(0|-1), Sigma(0|-1), the inputs u(0..k-1), the pseudoranges
    z(0..k) with the anchor's states, and the linearisation trajectory (the filter's posterior
    means, replaced by the smoothed ones after each call of :func:`relinearise`).

    Parameters
    ----------
    n_missions : int
    n_steps : int
        Room for K steps (K + 1 updates) to begin with; the arrays grow when a mission goes further.
    n : int
        State dimension (13).
    p : int
        Pseudoranges per step (m + 1).
    """

    def __init__(self, n_missions: int, n_steps: int, n: int, p: int):
        B, K = n_missions, max(int(n_steps), 1)
        self.prior_mean = np.zeros((B, n))
        self.prior_cov = np.zeros((B, n, n))
        self.a = np.zeros((B, K))
        self.cos_t = np.zeros((B, K))
        self.sin_t = np.zeros((B, K))
        self.z = np.zeros((B, K + 1, p))
        self.anchor = np.zeros((B, K + 1, 4))
        self.lin = np.zeros((B, K + 1, n))

    def _room(self, k: int) -> None:
        """Make room for the update of step k (and the input u(k - 1))."""
        K = self.a.shape[1]
        if k <= K:
            return
        extra = max(k, 2 * K) - K
        for name in ("a", "cos_t", "sin_t", "z", "anchor", "lin"):
            arr = getattr(self, name)
            pad = np.zeros((arr.shape[0], extra, *arr.shape[2:]))
            setattr(self, name, np.concatenate([arr, pad], axis=1))

    def record_prior(self, i: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> None:
        """The prior of missions ``i`` (before the update with z(0))."""
        self.prior_mean[i] = mean
        self.prior_cov[i] = cov

    def record_input(self, i: np.ndarray, k: int, a: np.ndarray, cos_t: np.ndarray, sin_t: np.ndarray) -> None:
        """The input u(k) applied from step k to k + 1."""
        self._room(k + 1)
        self.a[i, k], self.cos_t[i, k], self.sin_t[i, k] = a, cos_t, sin_t

    def record_update(self, i: np.ndarray, k: int, z: np.ndarray, anchor: np.ndarray, mean: np.ndarray) -> None:
        """The update of step k: its pseudoranges, the anchor's state and the filter's posterior mean."""
        self._room(k)
        self.z[i, k], self.anchor[i, k], self.lin[i, k] = z, anchor, mean


@dataclass
class SmootherOutcome:
    """One call of :func:`relinearise`.

    Attributes
    ----------
    mean : (n,), cov : (n, n)
        The re-linearised posterior at the last step (the filter's belief when ``fell_back``).
    iterations : int
        Forward-backward passes run.
    converged : bool
        The last accepted step moved no position (UAV or SOP, any step) by more than the tolerance.
    fell_back : bool
        The first pass failed (a covariance lost positive definiteness or a value was not finite):
        the filter's belief is kept.
    costs : list of float
        The batch MAP objective of each accepted iterate (non-increasing).
    moves : list of float
        The largest position change (m) each pass proposed.
    seconds : float
        Wall time of the call.
    restarted : bool
        The restart from the prior's SOP positions found a lower objective and was kept.
    """

    mean: np.ndarray
    cov: np.ndarray
    iterations: int
    converged: bool
    fell_back: bool
    costs: list[float]
    moves: list[float]
    seconds: float
    restarted: bool = False


class StopTest(Protocol):
    """What :class:`SmootherSchedule` reads of a stopping test (a :class:`momp_opt.strategies.StopDecision`)."""

    done: bool
    bound: float


class _ModelArrays:
    """The model's constants in the layout of the compiled passes (built once per model and R)."""

    def __init__(self, model: SystemModel, R: np.ndarray):
        rows, cols, vals = transition_pairs(model)
        self.t_rows = np.ascontiguousarray(rows, dtype=np.int64)
        self.t_cols = np.ascontiguousarray(cols, dtype=np.int64)
        self.t_vals = np.ascontiguousarray(vals, dtype=float)
        self.Q_fixed = np.ascontiguousarray(model.Q_fixed, dtype=float)
        self.pv = np.ascontiguousarray(model.pv_kernel, dtype=float)
        self.Minv = np.linalg.inv(self.pv)
        self.W_clock = np.linalg.pinv(self.Q_fixed)
        self.R = np.ascontiguousarray(R, dtype=float)
        self.Rinv = np.linalg.inv(self.R)
        self.T, self.q_a, self.q_theta = float(model.T), float(model.q_a), float(model.q_theta)
        self.n_sops = model.n_sops
        self.positions = position_indices(model.n_sops)


def model_arrays(model: SystemModel, R: np.ndarray) -> _ModelArrays:
    """The constants :func:`relinearise` needs, for ``model`` and the noise covariance R of (12)."""
    return _ModelArrays(model, np.asarray(R, dtype=float))


def _workspace(k: int, n: int) -> tuple[np.ndarray, ...]:
    """Buffers of :func:`~momp_opt.estimation._smoother_kernels.smoother_pass` for a history of k steps."""
    return np.empty((k + 1, n)), np.empty((k + 1, n)), np.empty((k + 1, n, n)), np.empty((max(k, 1), n, n))


def _pass(arr: _ModelArrays, hist: MissionHistory, i: int, k: int, lin: np.ndarray, work=None):
    n = lin.shape[1]
    xs = np.empty_like(lin)
    xK = np.empty(n)
    PK = np.empty((n, n))
    work = _workspace(k, n) if work is None else work
    ok = smoother_pass(hist.prior_mean[i], hist.prior_cov[i], hist.a[i, :k], hist.cos_t[i, :k], hist.sin_t[i, :k],
                       hist.z[i, : k + 1], hist.anchor[i, : k + 1], lin, arr.t_rows, arr.t_cols, arr.t_vals,
                       arr.Q_fixed, arr.pv, arr.T, arr.q_a, arr.q_theta, arr.R, arr.n_sops, xs, xK, PK, *work)
    return ok, xs, xK, PK


def trajectory_cost(arr: _ModelArrays, hist: MissionHistory, i: int, k: int, X: np.ndarray,
                    P0inv: np.ndarray | None = None) -> float:
    """The batch MAP objective of trajectory X (k + 1, n) for mission i's history up to step k."""
    if P0inv is None:
        P0inv = np.linalg.inv(hist.prior_cov[i])
    return float(batch_cost(X, hist.prior_mean[i], P0inv, hist.a[i, :k], hist.cos_t[i, :k], hist.sin_t[i, :k],
                            hist.z[i, : k + 1], hist.anchor[i, : k + 1], arr.Rinv, arr.W_clock, arr.Minv,
                            arr.t_rows, arr.t_cols, arr.t_vals, arr.T, arr.q_a, arr.q_theta, arr.n_sops))


@dataclass
class _Run:
    """One Gauss-Newton run from one initial trajectory (see :func:`relinearise`)."""

    X: np.ndarray
    mean: np.ndarray | None
    cov: np.ndarray | None
    costs: list[float]
    moves: list[float]
    passes: int
    converged: bool

    @property
    def cost(self) -> float:
        return self.costs[-1] if self.costs and self.mean is not None else math.inf


def _gauss_newton(arr: _ModelArrays, hist: MissionHistory, i: int, k: int, settings: SmootherSettings,
                  X: np.ndarray, P0inv: np.ndarray, work) -> _Run:
    """The iterations of :func:`relinearise` from the initial trajectory X; ``mean`` None: no usable pass."""
    pos = arr.positions
    cost = math.inf
    costs: list[float] = []
    moves: list[float] = []
    mean = cov = None
    converged = False
    passes = 0
    while passes < settings.max_iterations:
        ok, Xn, xK, PK = _pass(arr, hist, i, k, X, work)
        passes += 1
        if not ok:
            break
        Jn = trajectory_cost(arr, hist, i, k, Xn, P0inv)
        if not math.isfinite(Jn):
            break
        step = float(np.max(np.abs(Xn[:, pos] - X[:, pos])))
        moves.append(step)
        if Jn <= cost * (1.0 + 1e-12) or not costs:
            X, cost, mean, cov = Xn, Jn, xK, PK
            costs.append(Jn)
            if step <= settings.tolerance:
                converged = True
                break
            continue
        mean, cov = X[-1].copy(), PK  # the pass's covariance is linearised at X itself
        if step <= settings.tolerance:
            converged = True
            break
        for gamma in (0.5, 0.25, 0.125, 0.0625):
            Xt = X + gamma * (Xn - X)
            Jt = trajectory_cost(arr, hist, i, k, Xt, P0inv)
            if Jt <= cost:
                X, cost = Xt, Jt
                costs.append(Jt)
                mean = None  # the next pass linearises at Xt and gives its posterior
                break
        else:
            break  # no shorter step decreases the objective: a minimum to the line search's resolution
    if mean is None and costs:  # the last accepted iterate came from the line search: its posterior
        ok, _, xK, PK = _pass(arr, hist, i, k, X, work)
        passes += 1
        mean, cov = (X[-1].copy(), PK) if ok else (None, None)
        converged = converged and ok
    return _Run(X, mean, cov, costs, moves, passes, converged and mean is not None)


def prior_sop_start(arr: _ModelArrays, hist: MissionHistory, i: int, X: np.ndarray) -> np.ndarray:
    """A copy of trajectory X with every unknown SOP's position, at every step, at its prior mean."""
    out = X.copy()
    for j in range(arr.n_sops):
        s = UAV_DIM + SOP_DIM * j
        out[:, s : s + 2] = hist.prior_mean[i, s : s + 2]
    return out


def relinearise(arr: _ModelArrays, hist: MissionHistory, i: int, k: int, settings: SmootherSettings,
                filter_mean: np.ndarray, filter_cov: np.ndarray, lin: np.ndarray | None = None) -> SmootherOutcome:
    """Gauss-Newton over mission i's history up to step k, from its linearisation trajectory.

    Iteration j runs :func:`~momp_opt.estimation._smoother_kernels.smoother_pass` linearised at the
    current iterate X_j and proposes its smoothed means X~. The first proposal is taken (the
    filter's trajectory, whose SOP positions move from step to step, is not a trajectory of (13));
    after it a proposal whose batch MAP objective is higher than X_j's is shortened by halving
    (a backtracking line search, down to 1/16), and the iterations stop when none decreases it. They
    stop, converged, when an accepted step moves no UAV or SOP position at any step by more than
    ``settings.tolerance``, or after ``settings.max_iterations`` passes. The posterior at step k is
    the last pass's: linearised at the accepted iterate.

    With ``settings.restart = "every-call"`` a second run starts from the result with every unknown
    SOP's position at its prior mean, x(0|-1), the point no linearisation has moved yet; the run
    with the lower objective is kept (a local minimum inherited from the first seconds' Jacobians,
    an SOP tens of metres off, has a higher one: docs/results/smoother.md). With ``"declaration"``
    the mission loop runs that second start only before a declaration (:func:`restart_from_prior`).

    Parameters
    ----------
    arr : the model's constants (:func:`model_arrays`)
    hist : MissionHistory
    i : int
        The mission's row.
    k : int
        The last step of the history (the current one).
    settings : SmootherSettings
    filter_mean, filter_cov : (n,), (n, n)
        The filter's belief at step k, kept if no pass succeeds.
    lin : (k + 1, n), optional
        The initial trajectory; default ``hist.lin[i, :k + 1]``. The accepted iterate is written
        back into ``hist.lin[i, :k + 1]``.

    Returns
    -------
    SmootherOutcome
    """
    started = time.perf_counter()
    X = np.ascontiguousarray(hist.lin[i, : k + 1] if lin is None else lin, dtype=float)
    run = _gauss_newton(arr, hist, i, k, settings, X, np.linalg.inv(hist.prior_cov[i]), _workspace(k, X.shape[1]))
    if run.mean is None:
        out = SmootherOutcome(np.array(filter_mean, dtype=float), np.array(filter_cov, dtype=float), run.passes,
                              False, True, run.costs, run.moves, 0.0)
    else:
        hist.lin[i, : k + 1] = run.X
        out = SmootherOutcome(np.array(run.mean, dtype=float), np.array(run.cov, dtype=float), run.passes,
                              run.converged, False, run.costs, run.moves, 0.0)
    if settings.restart == "every-call":
        second = restart_from_prior(arr, hist, i, k, settings, out)
        if second is not None:
            out = dataclasses.replace(second if second.restarted else out,
                                      iterations=out.iterations + second.iterations, restarted=second.restarted)
    out.seconds = time.perf_counter() - started
    return out


def restart_from_prior(arr: _ModelArrays, hist: MissionHistory, i: int, k: int, settings: SmootherSettings,
                       outcome: SmootherOutcome) -> SmootherOutcome | None:
    """Gauss-Newton from the last result with the unknown SOPs at their prior means (the second start).

    ``outcome`` is the :func:`relinearise` call at step k whose accepted trajectory is in
    ``hist.lin[i, :k + 1]``. Returns the second run's outcome (its trajectory written back) when its
    batch objective is lower, else None (nothing changed).
    """
    if outcome.fell_back or not outcome.costs:
        return None
    started = time.perf_counter()
    X = np.ascontiguousarray(hist.lin[i, : k + 1], dtype=float)
    P0inv = np.linalg.inv(hist.prior_cov[i])
    run = _gauss_newton(arr, hist, i, k, settings, prior_sop_start(arr, hist, i, X), P0inv, _workspace(k, X.shape[1]))
    seconds = time.perf_counter() - started
    if not run.cost < outcome.costs[-1] * (1.0 - 1e-9):
        return SmootherOutcome(outcome.mean, outcome.cov, run.passes, outcome.converged, False, outcome.costs,
                               outcome.moves, seconds, False)
    hist.lin[i, : k + 1] = run.X
    return SmootherOutcome(np.array(run.mean, dtype=float), np.array(run.cov, dtype=float), run.passes,
                           run.converged, False, run.costs, run.moves, seconds, True)


def wants_restart(settings: SmootherSettings, schedule: SmootherSchedule, k: int, decision: StopTest) -> bool:
    """Whether step k runs :func:`restart_from_prior`: ``restart = "declaration"`` and a declaration is near.

    That is: the belief was re-linearised, to convergence, at this step, and the strategy's
    certificate passes on it.
    """
    return (settings.restart == "declaration" and schedule.fresh(k) and bool(decision.done)
            and math.isfinite(decision.bound))


@dataclass
class SmootherSchedule:
    """When a mission re-linearises, and what it did: one per mission (its state is the mission's).

    ``due`` says whether step k calls the smoother: on a schedule (every ``settings.interval`` s of
    mission time, from ``settings.interval_from`` s on), and when the trigger fires
    (``"certificate"``: the strategy's certificate (42) would declare on the filter's belief;
    ``"switch"``: that, or the necessary condition (48) starts to hold, where adaptive MOMP's
    weights (53) switch to the waypoint; ``"indicator"``: (48) holds), at most once per
    ``settings.min_interval`` s. ``allows`` vetoes a certificate's declaration unless the belief
    was re-linearised, to convergence, at that very step: every declaration is made on a
    re-linearised posterior.

    Parameters
    ----------
    settings : SmootherSettings
    T : float
        The sampling interval, s.
    """

    settings: SmootherSettings
    T: float
    last_call: int = -(10**9)
    fresh_step: int = -1
    held: bool = False
    calls: int = 0
    iterations: int = 0
    unconverged: int = 0
    fallbacks: int = 0
    restarts: int = 0
    seconds: list[float] = field(default_factory=list)

    def _steps(self, seconds: float) -> int:
        return max(1, int(round(seconds / self.T)))

    def _from_step(self) -> int:
        """The first step of the schedule (``settings.interval_from`` s of mission time)."""
        return int(round(self.settings.interval_from / self.T))

    def due(self, k: int, indicator: float, decision: StopTest) -> bool:
        """Whether step k re-linearises, given the filter's stopping test there (called once per step)."""
        s = self.settings
        since = k - self.last_call
        holds, onset = indicator <= 0.0, indicator <= 0.0 and not self.held
        self.held = holds
        if s.interval > 0.0 and k > 0 and since >= self._steps(s.interval) and k >= self._from_step():
            return True
        if since < self._steps(s.min_interval):
            return False
        certifies = bool(decision.done) and math.isfinite(decision.bound)
        if s.trigger == "certificate":
            return certifies
        if s.trigger == "switch":
            return certifies or onset
        return holds

    def allows(self, k: int, decision: StopTest) -> bool:
        """Whether a declaration at step k may stand (always, where no certificate was evaluated)."""
        return not math.isfinite(decision.bound) or self.fresh_step == k

    def fresh(self, k: int) -> bool:
        """Whether the belief at step k is the converged re-linearised one."""
        return self.fresh_step == k

    def note(self, k: int, outcome: SmootherOutcome) -> None:
        """Record a call at step k."""
        self.last_call = k
        self.calls += 1
        self.iterations += outcome.iterations
        self.unconverged += not outcome.converged
        self.fallbacks += outcome.fell_back
        self.restarts += getattr(outcome, "restarted", False)
        self.seconds.append(outcome.seconds)
        if outcome.converged and not outcome.fell_back:
            self.fresh_step = k

    def note_restart(self, k: int, outcome: SmootherOutcome) -> None:
        """Record the second start at step k (:func:`restart_from_prior`): part of that step's call."""
        self.iterations += outcome.iterations
        self.seconds[-1] += outcome.seconds
        if outcome.restarted:
            self.restarts += 1
            if outcome.converged:
                self.fresh_step = k
            else:
                self.fresh_step = -1
                self.unconverged += 1

    def report(self) -> dict:
        """The ``smoother_*`` keys of a mission's record (:data:`momp_opt.mission.record.ESTIMATOR_REPORT_KEYS`)."""
        ms = 1e3 * np.asarray(self.seconds)
        return {
            "smoother_calls": float(self.calls),
            "smoother_iterations": float(self.iterations),
            "smoother_unconverged": float(self.unconverged),
            "smoother_fallbacks": float(self.fallbacks),
            "smoother_restarts": float(self.restarts),
            "smoother_median_ms": float(np.median(ms)) if ms.size else math.nan,
            "smoother_max_ms": float(np.max(ms)) if ms.size else math.nan,
        }


class IteratedSmootherEKF(ExtendedKalmanFilter):
    """``ieks``: the paper's EKF that keeps its history and re-linearises it (:func:`relinearise`).

    Prediction (13) and update (14) are the EKF's, bit for bit; the history of one mission is kept
    in a :class:`MissionHistory`. :func:`momp_opt.mission.loop.run_mission` asks its
    :attr:`schedule` when to call :meth:`relinearise`, and continues from the posterior it returns.

    Parameters
    ----------
    model : SystemModel
    R : (m+1,) or (m+1, m+1) measurement noise
    settings : SmootherSettings
    n_steps : int
        Room for this many steps to begin with (the history grows beyond).
    """

    name = "ieks"

    def __init__(self, model: SystemModel, R: np.ndarray, settings: SmootherSettings, n_steps: int = 2000):
        super().__init__(model, R)
        self.settings = settings
        self.arrays = model_arrays(model, self.R)
        self.history = MissionHistory(1, n_steps, model.dim, self.R.shape[0])
        self.schedule = SmootherSchedule(settings, model.T)
        self.k = -1  # the step of the last update

    def initialize(self, belief: Gaussian) -> Gaussian:
        """Record the prior x(0|-1), Sigma(0|-1); the belief is unchanged."""
        self.history.record_prior(0, belief.mean, belief.cov)
        return belief

    def predict(self, belief: Gaussian, a: float, theta: float) -> Gaussian:
        """The EKF's prediction; the input u(k) is recorded."""
        self.history.record_input(0, self.k, float(a), math.cos(float(theta)), math.sin(float(theta)))
        return super().predict(belief, a, theta)

    def update(self, belief: Gaussian, z: np.ndarray, anchor_state: np.ndarray) -> tuple[Gaussian, float]:
        """The EKF's update; z, the anchor state and the posterior mean are recorded."""
        post, nis = super().update(belief, z, anchor_state)
        self.k += 1
        self.history.record_update(0, self.k, z, anchor_state, post.mean)
        return post, nis

    def relinearise(self, belief: Gaussian) -> Gaussian:
        """Re-linearise the history up to the current step; the posterior to continue from."""
        out = relinearise(self.arrays, self.history, 0, self.k, self.settings, belief.mean, belief.cov)
        self.schedule.note(self.k, out)
        self.last = out
        return Gaussian(out.mean, out.cov)

    def restart(self, belief: Gaussian) -> Gaussian:
        """:func:`restart_from_prior` after this step's call: its posterior if it found a lower objective."""
        out = restart_from_prior(self.arrays, self.history, 0, self.k, self.settings, self.last)
        if out is None:
            return belief
        self.schedule.note_restart(self.k, out)
        return Gaussian(out.mean, out.cov) if out.restarted else belief

    def report(self) -> dict:
        """The mission's ``smoother_*`` record keys."""
        return self.schedule.report()


__all__ = [
    "IteratedSmootherEKF",
    "MissionHistory",
    "SmootherOutcome",
    "SmootherSchedule",
    "model_arrays",
    "position_indices",
    "prior_sop_start",
    "relinearise",
    "restart_from_prior",
    "trajectory_cost",
    "wants_restart",
]
