"""Lockstep batched Monte Carlo: many missions flown together as stacked numpy arrays.

Missions of a Monte Carlo are independent and all start at k = 0, so they can advance in lockstep:
at step k every still-active mission runs the stopping test, plans, moves its truth and updates its
EKF, and all of that is done with one set of stacked array operations over the active missions
(finished missions drop out). Most of the cost of one mission step is fixed numpy call overhead on
small arrays; stacking B missions pays it once for all of them.

Exactness. :func:`run_lockstep` returns for each mission exactly what
:func:`momp_opt.mission.loop.run_mission` ``(scenario, strategy, seed, record=False)`` returns (every
field but ``wall_time``), bit for bit, whatever the batch. This holds by construction: the
one-mission path uses the same stacked kernels with a batch of one —
:func:`momp_opt.estimation.ekf.ekf_predict_stacked` / :func:`~momp_opt.estimation.ekf.ekf_update_stacked`
(the EKF, Section III-F), :meth:`momp_opt.solvers.grid.GridPlanner.plan_stacked` (the grid search of
(40) in one compiled call, :func:`momp_opt.solvers._grid_kernels.plan_rows`, one candidate of one
mission at a time),
:meth:`momp_opt.mission.truth.TruthSimulator.step_stacked` and ``measure_stacked`` (the truth of (1)-(12))
and :func:`momp_opt.mission.record.nees_stacked` — and those kernels are batch-invariant: they use only
elementwise operations across missions and numpy's per-matrix BLAS/LAPACK loops, never a reduction
across the batch axis. The scalar rules of a strategy (indicator (48)/(53), speed cap (41),
stopping test (42)) are evaluated per mission with the very functions run_mission calls
(:func:`momp_opt.mission.step.stop_test` and :func:`~momp_opt.mission.step.planning_terms`), except
where they need no call: for the built-in MOMP and adaptive MOMP at a step where (48) fails, the
test is (False, NaN) (Lemma IV.2, what ``Strategy.stop`` returns there) and the weights and the
speed cap (41) are set for all those missions at once, with the same elementwise bits. The
condition (48) of all missions comes from one call with the one-mission bits (the banks'
``indicators``), and
the anchor's next state is :func:`~momp_opt.mission.step.next_anchor_state` of the stacked
anchors. ``tests/test_lockstep.py`` checks the equality.

``wall_time`` of each result is its share of the batch's wall time, in proportion to its number of
filter updates (steps + 1), so the shares add up to the batch's wall time.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from momp_opt import criteria
from momp_opt.config import Scenario
from momp_opt.estimation.ekf import ekf_predict_stacked, ekf_update_stacked, sop_positions_of
from momp_opt.estimation.gsf import (
    collapse_stacked,
    compact_slots,
    gsf_predict_stacked,
    gsf_update_stacked,
    merge_due,
    range_nonlinearity_stacked,
    reduce_stacked,
)
from momp_opt.estimation.mixture import moment_match
from momp_opt.estimation.second_order import ekf2_update_stacked
from momp_opt.estimation.smoother import wants_restart
from momp_opt.mission.record import (
    STATUS_DECLARED,
    STATUS_DIVERGED,
    STATUS_TIMEOUT,
    MissionResult,
    mission_result,
    nees_stacked,
)
from momp_opt.mission.step import StoppingRule, next_anchor_state, planning_terms, stop_test
from momp_opt.mission.truth import MissionNoise, TruthSimulator, initial_belief, initial_truth
from momp_opt.models import POS, SystemModel
from momp_opt.registry import STRATEGIES
from momp_opt.solvers.grid import GridPlanner
from momp_opt.strategies import StopDecision, Strategy

#: The test of a step where (48) fails (Strategy.stop's answer there).
NO_STOP = StopDecision(False, float("nan"))

SOLVER = "grid"


#: Estimators the lockstep engine stacks: the paper's EKF, its first-estimates variant, the
#: Gaussian second-order EKF, the Gaussian-sum EKF with its components as one more stacked axis, and
#: ``ieks``, the EKF that re-linearises its history (mission by mission, at the steps each one chooses).
ESTIMATORS = ("ekf", "ekf2", "fej-ekf", "gsf", "ieks")


def supports(scenario: Scenario, solver: str = "grid", horizon: int = 1) -> bool:
    """Whether :func:`run_lockstep` handles these settings (else fly each mission with run_mission).

    Supported: the paper's grid search (``solver = "grid"``, greedy ``horizon = 1``, no move
    blocking, braking when (8) is infeasible) with the paper's EKF, fej-ekf, ekf2 or the Gaussian-sum EKF
    (``estimator.kind`` in :data:`ESTIMATORS`, ``gsf`` with ``jacobians = "latest"`` and no adaptive
    splitting, ``adaptive_split = false``), for all strategies and any weight mode or stopping
    inflation. An adaptive mixture's component count changes per mission and per update, which the
    padded slots here do not follow; those missions fly with run_mission, so any ``--jobs`` gives
    the same results.
    """
    planner = scenario.planner
    est = scenario.estimator
    return (
        solver == SOLVER
        and horizon == 1
        and (est.kind in ("ekf", "ekf2", "fej-ekf", "ieks")
             or (est.kind == "gsf" and est.gsf.jacobians == "latest" and not est.gsf.adaptive_split))
        and getattr(planner, "move_block", 1) == 1
        and planner.infeasible_policy == "brake"
    )


def _check_missions(missions: Sequence[tuple[str, int]]) -> list[tuple[str, int]]:
    out = []
    for i, item in enumerate(missions):
        try:
            strategy, seed = item
        except (TypeError, ValueError):
            raise ValueError(f"missions[{i}]: expected a (strategy, seed) pair, got {item!r}") from None
        if strategy not in STRATEGIES:  # any registered strategy: the batch only calls its methods
            raise ValueError(f"missions[{i}]: unknown strategy {strategy!r} (registered: "
                             f"{', '.join(STRATEGIES.names())})")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"missions[{i}]: seed must be a non-negative integer, got {seed!r}")
        out.append((strategy, int(seed)))
    return out


def _valid_rows(mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Per row: finite mean and finite positive definite covariance (as ``covariance_is_valid``)."""
    ok = np.isfinite(cov).all(axis=(1, 2)) & np.isfinite(mean).all(axis=1)
    rows = np.flatnonzero(ok)
    try:
        np.linalg.cholesky(cov[rows])
    except np.linalg.LinAlgError:  # some factorisation failed: find which, one matrix at a time
        for r in rows:
            try:
                np.linalg.cholesky(cov[r])
            except np.linalg.LinAlgError:
                ok[r] = False
    return ok


def _update_rows(model, R, mean, cov, z, anchor, first=None, second_order=False):
    """Stacked EKF update; rows whose innovation covariance is singular come back with ``failed`` set.

    ``first`` (B, m, 2): the SOP positions of first-estimates Jacobians (fej-ekf), else None.
    ``second_order``: the Gaussian second-order update (ekf2), the kernel its one-mission filter calls.
    """
    def update(rows: slice):
        if second_order:
            return ekf2_update_stacked(model, R, mean[rows], cov[rows], z[rows], anchor[rows])
        if first is None:  # the paper's EKF: its call, unchanged
            return ekf_update_stacked(model, R, mean[rows], cov[rows], z[rows], anchor[rows])
        return ekf_update_stacked(model, R, mean[rows], cov[rows], z[rows], anchor[rows], first[rows])

    try:
        new_mean, new_cov, nis = update(slice(None))
        return new_mean, new_cov, nis, np.zeros(mean.shape[0], dtype=bool)
    except np.linalg.LinAlgError:
        pass
    new_mean, new_cov = mean.copy(), cov.copy()
    nis = np.full(mean.shape[0], np.nan)
    failed = np.zeros(mean.shape[0], dtype=bool)
    for r in range(mean.shape[0]):  # the same kernel, one row at a time (identical bits)
        try:
            m, c, v = update(slice(r, r + 1))
        except np.linalg.LinAlgError:
            failed[r] = True
            continue
        new_mean[r], new_cov[r], nis[r] = m[0], c[0], v[0]
    return new_mean, new_cov, nis, failed


class _EKFBank:
    """B stacked EKF beliefs (the paper's estimator): the lockstep engine's view of its filters.

    With ``fej`` the first-estimates EKF: the SOP positions of the posterior of the initial update
    are kept (:class:`momp_opt.estimation.fej.FirstEstimatesEKF`'s default) and every later update
    evaluates H there. With ``second_order`` the Gaussian second-order EKF ``ekf2``
    (:func:`momp_opt.estimation.second_order.ekf2_update_stacked`, the kernel of its B = 1 filter).
    """

    def __init__(self, model: SystemModel, R: np.ndarray, priors: list, fej: bool = False,
                 second_order: bool = False):
        self.model, self.R = model, R
        self.second_order = second_order
        self.mean = np.stack([b.mean for b in priors])
        self.cov = np.stack([b.cov for b in priors])
        self.fej = fej
        self.first = None

    def components(self, r: int):
        return None

    def final_components(self, r: int):
        return None

    def live_counts(self) -> np.ndarray:
        """Live components of every row: one Gaussian each."""
        return np.ones(self.mean.shape[0])

    def indicators(self, d: float, alpha: float, kappa: float) -> np.ndarray:
        """(48) of every row, as :meth:`Strategy.indicator_value` gives it one mission at a time (elementwise)."""
        return np.asarray(criteria.indicator_condition(self.cov[:, POS, POS], d, alpha, kappa), dtype=float)

    def keep(self, keep: np.ndarray) -> None:
        self.mean, self.cov = self.mean[keep], self.cov[keep]
        if self.first is not None:
            self.first = self.first[keep]

    def predict(self, a, cos_t, sin_t) -> None:
        self.mean, self.cov = ekf_predict_stacked(self.model, self.mean, self.cov, a, cos_t, sin_t)

    def update(self, z, anchor):
        """Update every row; returns (nis, failed), failed rows keep their predicted belief."""
        mean, cov, nis, failed = _update_rows(self.model, self.R, self.mean, self.cov, z, anchor, self.first,
                                              self.second_order)
        self.pending = (mean, cov)
        return nis, failed

    def commit(self, keep: np.ndarray | None) -> None:
        mean, cov = self.pending
        self.mean, self.cov = (mean, cov) if keep is None else (mean[keep], cov[keep])
        if self.fej and self.first is None:  # the initial update: its posterior gives the first estimates
            self.first = sop_positions_of(self.mean, self.model.n_sops)
        elif self.first is not None and keep is not None:
            self.first = self.first[keep]


class _SmootherBank(_EKFBank):
    """B stacked ``ieks`` beliefs: the paper's EKF that keeps each mission's history and re-linearises it.

    Prediction and update are :class:`_EKFBank`'s; each mission's history lives in one row of a
    :class:`~momp_opt.estimation.smoother.MissionHistory` (indexed by the mission, not by the row, so
    missions that finish drop out without a copy) and its :class:`~momp_opt.estimation.smoother.SmootherSchedule`
    says when :meth:`relinearise` runs :func:`~momp_opt.estimation.smoother.relinearise`, mission
    by mission, exactly as :class:`~momp_opt.estimation.smoother.IteratedSmootherEKF` does in
    run_mission.
    """

    def __init__(self, model: SystemModel, R: np.ndarray, priors: list, settings, n_steps: int):
        from momp_opt.estimation.smoother import MissionHistory, SmootherSchedule, model_arrays

        super().__init__(model, R, priors)
        self.settings = settings
        self.arrays = model_arrays(model, R)
        self.rows = np.arange(len(priors))  # the mission index of each row
        self.history = MissionHistory(len(priors), n_steps, model.dim, R.shape[0])
        self.history.record_prior(self.rows, self.mean, self.cov)
        self.schedules = [SmootherSchedule(settings, model.T) for _ in priors]
        self.last: dict = {}  # each mission's latest call (its second start compares with it)
        self.k = -1

    def keep(self, keep: np.ndarray) -> None:
        super().keep(keep)
        self.rows = self.rows[keep]

    def predict(self, a, cos_t, sin_t) -> None:
        self.history.record_input(self.rows, self.k, a, cos_t, sin_t)
        super().predict(a, cos_t, sin_t)

    def update(self, z, anchor):
        self.pending_data = (z, anchor)
        return super().update(z, anchor)

    def commit(self, keep: np.ndarray | None) -> None:
        z, anchor = self.pending_data
        rows = self.rows if keep is None else self.rows[keep]
        super().commit(keep)
        self.k += 1
        self.rows = rows
        self.history.record_update(rows, self.k, z if keep is None else z[keep],
                                   anchor if keep is None else anchor[keep], self.mean)

    def schedule(self, r: int):
        return self.schedules[self.rows[r]]

    def relinearise(self, r: int) -> None:
        """Re-linearise row r's history up to the current step; the row continues from the result."""
        from momp_opt.estimation.smoother import relinearise

        i = int(self.rows[r])
        out = relinearise(self.arrays, self.history, i, self.k, self.settings, self.mean[r], self.cov[r])
        self.schedules[i].note(self.k, out)
        self.last[i] = out
        self.mean[r], self.cov[r] = out.mean, out.cov

    def restart(self, r: int) -> bool:
        """The second start after row r's call at this step; whether it moved the belief."""
        from momp_opt.estimation.smoother import restart_from_prior

        i = int(self.rows[r])
        out = restart_from_prior(self.arrays, self.history, i, self.k, self.settings, self.last[i])
        if out is None:
            return False
        self.schedules[i].note_restart(self.k, out)
        if out.restarted:
            self.mean[r], self.cov[r] = out.mean, out.cov
        return out.restarted

    def report(self, i: int) -> dict:
        return self.schedules[i].report()


class _GSFBank:
    """B stacked Gaussian-sum beliefs: components as one more stacked axis (C slots per mission).

    The same kernels as :class:`momp_opt.estimation.gsf.GaussianSumFilter` (its B = 1 case), with
    each mission's live components kept in order, so sums over components give the bits of the
    one-mission filter. ``mean``/``cov`` are the moment-matched beliefs.

    Dead slots (weight 0, ``A`` False) hold whatever was there: every reader skips them. The time
    and measurement updates write the live slots into a spare pair of buffers, which then swaps with
    the current one, so a step allocates no (B, C, n, n) array and touches no dead slot; the
    predicted mixture stays intact until the next prediction, for a mission whose update failed.
    """

    def __init__(self, model: SystemModel, R: np.ndarray, priors: list, settings):
        from momp_opt.estimation.gsf import split_prior

        self.model, self.R, self.s = model, R, settings
        mixtures = [split_prior(b, model.n_sops, settings.sop_split, settings.uav_split, settings.split_spread)
                    for b in priors]
        self.W = np.stack([g.weights for g in mixtures])
        self.M = np.stack([g.means for g in mixtures])
        self.P = np.stack([g.covs for g in mixtures])
        self.A = np.ones(self.W.shape, dtype=bool)
        self.updates = 0
        self._spare: tuple[np.ndarray, np.ndarray] | None = None
        self._moments()

    def _spare_for(self, M: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The spare buffers, (re)allocated when the slots changed shape (missions ended, compaction)."""
        if self._spare is None or self._spare[1].shape != P.shape:
            self._spare = (np.empty_like(M), np.empty_like(P))
        return self._spare

    def _moments(self) -> None:
        self.mean, self.cov = moment_match(self.W, self.M, self.P)

    def components(self, r: int):
        live = self.A[r]
        return self.W[r, live], self.M[r, :, POS][live], self.P[r, :, POS, POS][live]

    final_components = components

    def live_counts(self) -> np.ndarray:
        """Live components of every row (as ``GaussianMixture.n_components`` of the one-mission filter)."""
        return self.A.sum(axis=1).astype(float)

    def indicators(self, d: float, alpha: float, kappa: float) -> np.ndarray:
        """The mixture condition of every row from its padded slots, with the bits of its live components alone.

        :func:`momp_opt.criteria.mixture_indicator_condition` sums one present component after
        another, so the padding changes nothing; a single slot is (48) of that component, as for a
        one-component mixture. Dead slots hold weight 0 (:func:`momp_opt.estimation.gsf.gsf_update_stacked`).
        """
        return np.asarray(criteria.mixture_indicator_condition(self.W, self.P[:, :, POS, POS], d, alpha, kappa),
                          dtype=float).reshape(self.W.shape[0])

    def keep(self, keep: np.ndarray) -> None:
        self.W, self.M, self.P, self.A = self.W[keep], self.M[keep], self.P[keep], self.A[keep]
        self.mean, self.cov = self.mean[keep], self.cov[keep]

    def predict(self, a, cos_t, sin_t) -> None:
        out = self._spare_for(self.M, self.P)
        self._spare = (self.M, self.P)
        self.M, self.P = gsf_predict_stacked(self.model, self.M, self.P, self.A, a, cos_t, sin_t, out=out)

    def update(self, z, anchor):
        W, M, P, A, nis = gsf_update_stacked(self.model, self.R, self.W, self.M, self.P, self.A, z, anchor,
                                             self.s.weight_floor, iterations=self.s.iterations,
                                             out=self._spare_for(self.M, self.P), second_order=self.s.second_order)
        self.updates += 1
        if merge_due(self.updates, self.s.merge_interval):
            W, M, P, A, _ = reduce_stacked(W, M, P, A, self.s.merge_threshold, self.s.max_components)
        mean, cov = moment_match(W, M, P)  # the posterior beliefs (unchanged by a collapse)
        if self.s.collapse_nonlinearity > 0.0:
            eta = range_nonlinearity_stacked(self.model, np.diagonal(self.R), mean, cov, anchor)
            W, M, P, A, _ = collapse_stacked(W, M, P, A, mean, cov, eta, self.s.collapse_nonlinearity)
        self.pending = (W, M, P, A, mean, cov)
        failed = ~A.any(axis=1)
        if failed.any():  # a failed mission keeps its predicted mixture (its moments are reported)
            self._moments()
        return nis, failed

    def commit(self, keep: np.ndarray | None) -> None:
        W, M, P, A, mean, cov = self.pending
        if keep is not None:
            W, M, P, A, mean, cov = W[keep], M[keep], P[keep], A[keep], mean[keep], cov[keep]
        if A.size and A.sum(axis=1).max() < 0.75 * A.shape[1]:  # drop slots no mission uses any more
            W, M, P, A = compact_slots(W, M, P, alive=A)
        if P is self._spare[1]:  # the update's buffers become the current ones; the predicted, the spare
            self._spare = (self.M, self.P)
        self.W, self.M, self.P, self.A = W, M, P, A
        self.mean, self.cov = mean, cov


def run_lockstep(
    scenario: Scenario,
    missions: Sequence[tuple[str, int]],
    solver: str = "grid",
    horizon: int = 1,
    model: SystemModel | None = None,
) -> list[MissionResult]:
    """Fly many (strategy, seed) missions in lockstep and return their results in input order.

    Parameters
    ----------
    scenario : Scenario
    missions : sequence of (strategy, seed)
        ``strategy`` in ``naive``, ``momp``, ``adaptive``; ``seed`` fixes the mission's common random
        numbers exactly as in run_mission. Strategies may be mixed in one batch.
    solver, horizon : str, int
        Must satisfy :func:`supports` (the grid search, greedy).
    model : SystemModel, optional
        ``SystemModel.from_scenario(scenario)`` if the caller has it (built here otherwise).

    Returns
    -------
    list of MissionResult
        Element i equals ``run_mission(scenario, *missions[i], record=False)`` in every field except
        ``wall_time``, which is the mission's share of the batch's wall time (proportional to
        steps + 1). ``record`` is None.

    Notes
    -----
    Memory is about 0.3 MB per mission for the pre-drawn noise (paper scenario, 2000 steps) plus
    the stacked beliefs (the grid planner evaluates J2 one candidate at a time, see
    :meth:`~momp_opt.solvers.grid.GridPlanner.plan_stacked`), so a batch of a few dozen to a few
    hundred missions is fine. A mission whose filter diverges ends with status ``diverged`` exactly
    as in run_mission; the others are unaffected.
    """
    if not supports(scenario, solver, horizon):
        raise ValueError(
            f"run_lockstep: unsupported settings (solver={solver!r}, horizon={horizon!r}, "
            f"estimator.kind={scenario.estimator.kind!r}); use run_mission per mission"
        )
    missions = _check_missions(missions)
    started = time.perf_counter()
    sc = scenario
    n_total = len(missions)
    if n_total == 0:
        return []
    if model is None:
        model = SystemModel.from_scenario(sc)
    planner = GridPlanner(sc, model=model)
    R = np.diag(np.asarray(sc.measurement_variances, dtype=float))
    strategies = {name: Strategy.from_name(name, sc) for name in {s for s, _ in missions}}
    noises = [MissionNoise.from_seed(seed, sc) for _, seed in missions]
    truth = TruthSimulator(sc, model, noises[0])  # its constants drive the stacked truth of every mission
    process = np.stack([nz.process for nz in noises])
    measurement = np.stack([nz.measurement for nz in noises])
    K = sc.n_steps
    T = sc.T

    # State of the active missions (compacted as missions finish); ids index the input order.
    ids = np.arange(n_total)
    X = np.tile(initial_truth(sc), (n_total, 1))
    anchor = np.tile(np.asarray(sc.anchor.state, dtype=float), (n_total, 1))
    beliefs = [initial_belief(sc, nz) for nz in noises]
    if sc.estimator.kind == "gsf":
        bank = _GSFBank(model, R, beliefs, sc.estimator.gsf)
    elif sc.estimator.kind == "ieks":
        bank = _SmootherBank(model, R, beliefs, sc.estimator.smoother, K)
    else:
        bank = _EKFBank(model, R, beliefs, fej=sc.estimator.kind == "fej-ekf", second_order=sc.estimator.kind == "ekf2")
    smoothing = isinstance(bank, _SmootherBank)
    z = truth.measure_stacked(X, anchor, measurement[:, 0])
    nis, failed = bank.update(z, anchor)
    if failed.any():  # run_mission lets this first update raise; so does the lockstep path
        raise np.linalg.LinAlgError(f"initial update failed for missions {ids[failed].tolist()}")
    bank.commit(None)

    nees_pos = np.full((n_total, K + 1), np.nan)
    nees_full = np.full((n_total, K + 1), np.nan)
    nis_series = np.full((n_total, K + 1), np.nan)
    comp_series = np.full((n_total, K + 1), np.nan)
    infeasible = np.zeros(n_total, dtype=np.int64)
    results: list[MissionResult | None] = [None] * n_total
    finish_args: dict[int, tuple] = {}

    def finish(rows: np.ndarray, status: str, k: int) -> None:
        for r in rows:
            i = int(ids[r])
            at_end = smoothing and sc.estimator.smoother.at_end
            if at_end and status != STATUS_DIVERGED and not bank.schedule(r).fresh(k):
                bank.relinearise(r)  # run_mission's final re-linearisation: d* of the re-linearised belief
                err = X[r] - bank.mean[r]
                nees_full[i, k] = nees_stacked(err[None], bank.cov[r][None])[0]
                nees_pos[i, k] = nees_stacked(err[None, POS], bank.cov[r][None, POS, POS])[0]
            finish_args[i] = (status, k, X[r].copy(), bank.mean[r].copy(), bank.cov[r].copy(),
                              bank.final_components(r))

    rules = [StoppingRule(sc.stopping, sc.alpha, K) for _ in range(n_total)]
    # Missions whose strategy is a built-in one (Strategy's own methods): MOMP, or adaptive MOMP with
    # the indicator weights of (53). Their steps where (48) fails need no call per mission.
    kinds = [strategies[name] for name, _ in missions]
    is_momp = np.array([type(st) is Strategy and st.name == "momp" for st in kinds])
    quick_kind = is_momp | np.array([type(st) is Strategy and st.name == "adaptive"
                                     and sc.planner.weight_mode == "indicator" for st in kinds])
    speed_capped = np.array([bool(getattr(st, "speed_capped", False)) for st in kinds])
    k = 0
    while ids.size:
        mean, cov = bank.mean, bank.cov
        ok = _valid_rows(mean, cov)
        if not ok.all():
            finish(np.flatnonzero(~ok), STATUS_DIVERGED, k)
        keep = ok.copy()
        rows = np.flatnonzero(ok)
        w1 = np.zeros(ids.size)
        w2 = np.zeros(ids.size)
        v_limit = np.zeros(ids.size)
        indicators = bank.indicators(sc.d, sc.alpha, sc.planner.stop_inflation)

        def test(r: int, indicators: np.ndarray, ids: np.ndarray = ids):
            strat = strategies[missions[ids[r]][0]]
            r_hat = bank.mean[r, POS]
            if type(strat).indicator_value is not Strategy.indicator_value:  # a plugin's own (48)
                return stop_test(strat, r_hat, bank.cov[r, POS, POS], bank.components(r))
            ind = float(indicators[r])
            # Strategy.stop reads a mixture's components only where (48) holds.
            lazy = ind > 0.0 and type(strat).stop is Strategy.stop
            return stop_test(strat, r_hat, bank.cov[r, POS, POS], None if lazy else bank.components(r), ind)

        # Where (48) fails, a built-in MOMP or adaptive MOMP test is (False, NaN) without a call
        # (Lemma IV.2; Strategy.stop returns exactly that): those rows take the stacked path below.
        quick = ok & quick_kind[ids] & (np.asarray(indicators) > 0.0)
        tests = {int(r): test(r, indicators) for r in rows if not quick[r]}
        if smoothing:  # re-linearise where each mission's schedule says (run_mission's order), then test again
            due = [int(r) for r in rows if bank.schedule(r).due(k, *(tests[int(r)] if int(r) in tests
                                                                     else (float(indicators[r]), NO_STOP)))]
            for r in due:
                bank.relinearise(r)
            if due:
                indicators = bank.indicators(sc.d, sc.alpha, sc.planner.stop_inflation)
                for r in due:
                    tests[r] = test(r, indicators)
                    quick[r] = False
            near = [r for r in due if wants_restart(bank.settings, bank.schedule(r), k, tests[r][1])]
            moved = [r for r in near if bank.restart(r)]  # the second start, before a declaration
            if moved:
                indicators = bank.indicators(sc.d, sc.alpha, sc.planner.stop_inflation)
                for r in moved:
                    tests[r] = test(r, indicators)
        mean, cov = bank.mean, bank.cov
        if rows.size:
            err = X[rows] - mean[rows]
            nees_full[ids[rows], k] = nees_stacked(err, cov[rows])
            nees_pos[ids[rows], k] = nees_stacked(err[:, POS], cov[rows][:, POS, POS])
            nis_series[ids[rows], k] = nis[rows]
            comp_series[ids[rows], k] = bank.live_counts()[rows]
        for r in tests:
            strat = strategies[missions[ids[r]][0]]
            r_hat = mean[r, POS]
            ind, decision = tests[r]
            if rules[ids[r]].declare(k, decision) and (not smoothing or bank.schedule(r).allows(k, decision)):
                keep[r] = False
                finish(np.array([r]), STATUS_DECLARED, k)
                continue
            if k >= K:
                keep[r] = False
                finish(np.array([r]), STATUS_TIMEOUT, k)
                continue
            w1[r], w2[r], v_limit[r] = planning_terms(strat, r_hat, ind)
        fast = np.flatnonzero(quick)
        if fast.size:
            # planning_terms of these rows: MOMP (1, 1), adaptive MOMP (1(Sigma), 1 - 1(Sigma)) = (0, 1)
            # where (48) fails; v'_max of (41) where the strategy is capped (the same elementwise bits).
            if sc.stopping.rule == "confirm":  # a failed test resets the streak
                for r in fast:
                    rules[ids[r]].declare(k, NO_STOP)
            if k >= K:
                keep[fast] = False
                for r in fast:
                    finish(np.array([r]), STATUS_TIMEOUT, k)
            else:
                momp_rows = is_momp[ids[fast]]
                w1[fast] = np.where(momp_rows, 1.0, 0.0)
                w2[fast] = 1.0
                capped = speed_capped[ids[fast]]
                v_limit[fast] = sc.v_max
                if capped.any():
                    v_limit[fast[capped]] = criteria.speed_cap(mean[fast[capped]][:, POS], sc.waypoint, sc.a_max,
                                                               sc.v_max)
        if not keep.all():
            ids, X, anchor = ids[keep], X[keep], anchor[keep]
            bank.keep(keep)
            w1, w2, v_limit = w1[keep], w2[keep], v_limit[keep]
        if not ids.size:
            break
        # The anchor is known: the planner uses its deterministic next clock state.
        plan = planner.plan_stacked(bank.mean, bank.cov, next_anchor_state(anchor, T), w1, w2, v_limit)
        infeasible[ids] += ~plan.feasible
        X, anchor = truth.step_stacked(X, anchor, process[ids, k], plan.a, plan.cos_t, plan.sin_t)
        bank.predict(plan.a, plan.cos_t, plan.sin_t)
        z = truth.measure_stacked(X, anchor, measurement[ids, k + 1])
        nis, failed = bank.update(z, anchor)
        k += 1
        keep = None
        if failed.any():  # run_mission: LinAlgError in the update -> diverged after k + 1 steps
            finish(np.flatnonzero(failed), STATUS_DIVERGED, k)
            keep = ~failed
            ids, X, anchor, nis = ids[keep], X[keep], anchor[keep], nis[keep]
        bank.commit(keep)

    wall = time.perf_counter() - started
    total_updates = sum(args[1] + 1 for args in finish_args.values())
    for i, (strategy, seed) in enumerate(missions):
        status, k_i, x_i, m_i, c_i, comps = finish_args[i]
        # d* is of the final belief's own components, as run_mission's (its position_components): a
        # Gaussian sum certifies by its mixture bound, not by its moment-matched Gaussian. The EKF
        # banks give None, mission_result's one-Gaussian default, which is run_mission's too.
        results[i] = mission_result(
            sc, strategy, seed, planner.name, status, k_i, x_i, m_i, c_i, int(infeasible[i]), 0,
            wall * (k_i + 1) / total_updates, nees_pos[i], nees_full[i], nis_series[i],
            final_components=comps, components_series=comp_series[i],
            estimator=bank.report(i) if smoothing else None,
        )
    return results  # type: ignore[return-value]
