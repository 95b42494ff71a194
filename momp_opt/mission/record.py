"""What a mission leaves behind: its per-step record, its result and the consistency metrics.

:class:`StepRecord` is the per-step history (row k after the update at t = k T), :class:`MissionResult`
the outcome, assembled by :func:`mission_result` for both the one-mission loop and the lockstep
engine. :func:`nees_stacked` is the NEES / NIS quadratic form of the consistency checks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from momp_opt import criteria
from momp_opt.config import Scenario
from momp_opt.estimation.ekf import Gaussian
from momp_opt.estimation.mixture import GaussianMixture, position_components
from momp_opt.mission._record_kernels import quadratic_forms
from momp_opt.models import POS, SOP_DIM, UAV_DIM

STATUS_DECLARED = "declared"
STATUS_TIMEOUT = "timeout"
STATUS_DIVERGED = "diverged"


def nees_stacked(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """e^T P^-1 e per row for err (B, k) and cov (B, k, k), shape (B,); NaN where P is not positive definite.

    Compiled (:func:`momp_opt.mission._record_kernels.quadratic_forms`, a Cholesky factorisation
    per row); each row on its own, so the one-mission loop and the lockstep engine agree bit for bit.
    """
    return quadratic_forms(np.ascontiguousarray(err, dtype=float), np.ascontiguousarray(cov, dtype=float))


#: The most bytes of mixture components a :class:`StepRecord` holds deferred (a Gaussian row holds
#: none): past it the deferred rows are computed and dropped. A paper_sim gsf mission of 2000 steps
#: (~84 components a step, momp seed 0) holds 8.9 MiB.
DEFERRED_RADIUS_BYTES = 32 * 2**20


class _CertifiedRadius:
    """The ``certified_radius`` field of :class:`StepRecord`: an array whose deferred rows are filled when read.

    Reading it computes the rows :meth:`StepRecord.defer_certified_radius` deferred; assigning it
    (the constructor does; None is a NaN column) drops them.
    """

    def __get__(self, rec: StepRecord | None, owner: type | None = None) -> np.ndarray | None:
        if rec is None:
            return None  # the field's default, as the dataclass reads it
        if rec.__dict__["_radius_deferred"]:
            rec._compute_deferred_radii()
        return rec.__dict__["_certified_radius"]

    def __set__(self, rec: StepRecord, value: np.ndarray | None) -> None:
        rec.__dict__["_certified_radius"] = np.full(np.shape(rec.t), np.nan) if value is None else value
        rec.__dict__["_radius_deferred"] = {}
        rec.__dict__["_radius_deferred_bytes"] = 0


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
    certified_radius : (K,) m, d*(k): the smallest d for which the certificate (42) holds at 1 - alpha
        on the belief at k (its mixture form for a Gaussian-mixture belief, with the scenario's
        ``planner.stop_inflation``; :func:`momp_opt.criteria.certified_radius`). The mission may declare
        at k exactly when d*(k) <= d. Optional when constructing: NaN-filled if not given. A diagnostic
        (the stopping rule reads (48) and (42), never d*): :func:`store_step` defers it
        (:meth:`defer_certified_radius`) and the first read computes every deferred row
        (:func:`certified_radii_of`), the same bits as one call per step.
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
    certified_radius: np.ndarray | None = _CertifiedRadius()  # a field whose deferred rows are computed when read

    def defer_certified_radius(
        self, k: int, scenario: Scenario, components: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """Row k of :attr:`certified_radius` is d* of ``components``, computed when the column is first read.

        ``components`` is the belief's position marginal (w (C,), r_hat (C, 2), Sigma_r (C, 2, 2),
        :func:`momp_opt.estimation.mixture.position_components`), copied here; None for a Gaussian
        belief, whose d* is then of row k's ``estimate[:2]`` and ``position_cov`` when read (so fill
        those first, as :func:`store_step` does). A particle set (its d* is one row at a time either way,
        and its particles would outweigh the record) is computed now, as is everything deferred once
        the mixtures held pass :data:`DEFERRED_RADIUS_BYTES`. Deferring row k again replaces it.
        """
        state = self.__dict__
        previous = state["_radius_deferred"].pop(k, (None, None))[1]
        if previous is not None:
            state["_radius_deferred_bytes"] -= sum(a.nbytes for a in previous)
        if components is not None:
            w, r_hat, Sigma_r = components
            if criteria.is_particle_set(Sigma_r):
                state["_certified_radius"][k] = certified_radius_of(scenario, w, r_hat, Sigma_r)
                return
            components = (np.array(w, dtype=float), np.array(r_hat, dtype=float), np.array(Sigma_r, dtype=float))
            state["_radius_deferred_bytes"] += sum(a.nbytes for a in components)
        state["_radius_deferred"][k] = (scenario, components)
        if state["_radius_deferred_bytes"] > DEFERRED_RADIUS_BYTES:
            self._compute_deferred_radii()

    def _compute_deferred_radii(self) -> None:
        """Write d* of every deferred row into the column (:func:`certified_radii_of`, per scenario)."""
        deferred = self.__dict__["_radius_deferred"]
        self.__dict__["_radius_deferred"], self.__dict__["_radius_deferred_bytes"] = {}, 0
        out = self.__dict__["_certified_radius"]
        by_scenario: dict[int, tuple[Scenario, list[int], list]] = {}
        for k, (sc, comps) in deferred.items():
            if comps is None:  # a Gaussian belief: position_components' one component, from the row
                comps = (np.ones(1), self.estimate[k, None, :2], self.position_cov[k, None])
            rows = by_scenario.setdefault(id(sc), (sc, [], []))
            rows[1].append(k)
            rows[2].append(comps)
        for sc, rows, comps in by_scenario.values():
            out[rows] = certified_radii_of(sc, comps)

    def __getstate__(self) -> dict:  # a pickled or copied record carries its d*, not what it was deferred from
        self._compute_deferred_radii()
        return dict(self.__dict__)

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
            "certified_radius": self.certified_radius,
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


#: What an estimator that re-linearises its history reports of a mission
#: (:meth:`momp_opt.estimation.smoother.SmootherSchedule.report`): its calls, their Gauss-Newton
#: passes, how many did not converge or fell back to the filter, how many kept the restart from the
#: prior's SOP positions, and the median and longest call.
ESTIMATOR_REPORT_KEYS: tuple[str, ...] = (
    "smoother_calls", "smoother_iterations", "smoother_unconverged", "smoother_fallbacks", "smoother_restarts",
    "smoother_median_ms", "smoother_max_ms",
)

#: Keys of :attr:`MissionResult.planner_report`, columns of runs.csv and of the results store (the
#: estimator's :data:`ESTIMATOR_REPORT_KEYS` among them).
PLANNER_REPORT_KEYS: tuple[str, ...] = (
    "reach_certifiable", "reach_radius", "reach_unreachable_since", "reach_lambda_lower_bound", "replans",
    "replan_median_ms", "rollout_deviation_share", "rollout_arrival_share", "rollout_predicted_time",
    "rollout_prediction_error", "rollout_tour_share", "rollout_detour_share", "rollout_planned_share",
    *ESTIMATOR_REPORT_KEYS,
)


def planner_report(planner: object, end_time: float = math.nan) -> dict:
    """:data:`PLANNER_REPORT_KEYS` of a planner that has ``reachability`` / ``stats`` (NaN otherwise).

    A planner with ``rollout_report(end_time)`` (the rollout planner) adds its ``rollout_*`` keys:
    the share of decisions that left the greedy, switched to arrival or toured on before it, the
    declaration time its first decision predicted, and the mean of (predicted - ``end_time``) over
    its decisions.
    """
    out: dict = {}
    rollout = getattr(planner, "rollout_report", None)
    if rollout is not None:
        out.update(rollout(end_time))
    reach = getattr(planner, "reachability", None)
    if reach is not None:
        c = reach.certifiable
        out.update(reach_certifiable=math.nan if c is None else float(c), reach_radius=reach.predicted_radius,
                   reach_unreachable_since=reach.unreachable_since, reach_lambda_lower_bound=reach.lambda_lower_bound)
    stats = getattr(planner, "stats", None)
    seconds = getattr(stats, "plan_seconds", None)
    if seconds is not None:
        out.update(replans=len(seconds), replan_median_ms=1e3 * float(np.median(seconds)) if seconds else math.nan)
    return out


@dataclass
class MissionResult:
    """Outcome of one mission.

    Attributes
    ----------
    seed, strategy, solver : identification
    status : ``declared``, ``timeout`` or ``diverged``
    success : bool, true final position within d of the waypoint, whatever the status (Table II's
        success; :attr:`declared_success` is Section V's)
    end_time : float, s (the declaration time, the timeout, or the divergence time)
    final_error : ||r_hat - r|| at the end (m)
    final_distance : ||r - r_t|| at the end (m)
    final_nees : (r_hat - r)^T Sigma_r^-1 (r_hat - r) at the end (2 expected)
    infeasible_steps : steps where no input satisfied (8) and the planner braked
    fallback_steps : steps where a solver failed and its fallback planned
    steps : number of planning steps taken
    wall_time : s
    certified_radius : float, m: d* of the final belief, the smallest d for which the certificate (42)
        (its mixture form for a Gaussian-mixture belief) holds at 1 - alpha — how close the mission
        could certify it came; NaN for a diverged mission (and for results stored before it existed)
    nees_position : (steps + 1,) position NEES after each update (chi-square, 2 dof, if consistent)
    nees_state : (steps + 1,) full joint-state NEES (chi-square, n dof)
    nis : (steps + 1,) pseudorange NIS (chi-square, m + 1 dof)
    components : (steps + 1,) live components of the belief after each update (1 for a Gaussian
        belief; the Gaussian-sum filter's count after pruning, merging and its adaptive splits),
        NaN where the step was not reached; empty for results built without it
    planner_report : dict
        What the planner reports of the mission (:data:`PLANNER_REPORT_KEYS`; NaN where it says
        nothing): the long-horizon planner's reachability (whether the certificate was predicted
        reachable, the predicted best radius, when it was first predicted unreachable, the proven
        lower bound on lambda_max) and its re-plan count and median re-plan time.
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
    certified_radius: float = math.nan
    planner_report: dict = field(default_factory=dict)
    nees_position: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    nees_state: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    nis: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    components: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    record: StepRecord | None = field(default=None, repr=False)

    @property
    def declared(self) -> bool:
        """Whether the planner declared the mission complete."""
        return self.status == STATUS_DECLARED

    @property
    def declared_success(self) -> bool:
        """Section V's success: declared complete and truly within d (a timeout or divergence fails)."""
        return self.declared and bool(self.success)

    @property
    def components_mean(self) -> float:
        """Mean over the updates of the belief's live components (NaN without the series)."""
        c = self.components[np.isfinite(self.components)]
        return float(np.mean(c)) if c.size else math.nan

    @property
    def components_max(self) -> float:
        """Most live components the belief had after any update (NaN without the series)."""
        c = self.components[np.isfinite(self.components)]
        return float(np.max(c)) if c.size else math.nan

    def summary_row(self) -> dict:
        """Scalar fields, for tables."""
        return {
            "seed": self.seed,
            "strategy": self.strategy,
            "solver": self.solver,
            "status": self.status,
            "declared": self.declared,
            "success": self.success,
            "declared_success": self.declared_success,
            "end_time": self.end_time,
            "final_true_x": float(self.final_true_position[0]),
            "final_true_y": float(self.final_true_position[1]),
            "final_est_x": float(self.final_estimated_position[0]),
            "final_est_y": float(self.final_estimated_position[1]),
            "final_error": self.final_error,
            "final_distance": self.final_distance,
            "final_nees": self.final_nees,
            "certified_radius": self.certified_radius,
            **{k: self.planner_report.get(k, math.nan) for k in PLANNER_REPORT_KEYS},
            "components_mean": self.components_mean,
            "components_max": self.components_max,
            "infeasible_steps": self.infeasible_steps,
            "fallback_steps": self.fallback_steps,
            "steps": self.steps,
            "wall_time": self.wall_time,
        }


def _estimator_report(estimator: object | None) -> dict:
    if isinstance(estimator, dict):
        return estimator
    report = getattr(estimator, "report", None)
    return report() if report is not None else {}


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
    *,
    final_components: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    planner: object | None = None,
    components_series: np.ndarray | None = None,
    estimator: object | None = None,
) -> MissionResult:
    """Assemble the :class:`MissionResult` of a finished mission (shared by run_mission and the lockstep engine).

    ``k`` is the number of steps taken; ``x_true``, ``mean`` and ``cov`` are the final truth and
    belief; the per-step series are cut to their first k + 1 entries (copied).

    ``final_components`` is the final belief's UAV-position marginal as mixture components
    (w (C,), r_hat (C, 2), Sigma_r (C, 2, 2)), :func:`momp_opt.estimation.mixture.position_components`;
    by default the one Gaussian (``mean``, ``cov``). The result's ``certified_radius`` is d* of those
    components (:func:`certified_radius_of`), NaN for a diverged mission.

    ``components_series`` (at least k + 1,) is the live component count after each update, cut
    like the other series (empty if not given).

    ``estimator``: an estimator with ``report()`` (``ieks``) adds its :data:`ESTIMATOR_REPORT_KEYS`
    to the planner's report; a dict is taken as that report.
    """
    r_true = x_true[POS].copy()
    r_hat = mean[POS].copy()
    err = r_hat - r_true
    if status == STATUS_DIVERGED:
        nees = float("nan")
    else:
        nees = float(err @ np.linalg.solve(cov[POS, POS], err))
    final_distance = float(np.linalg.norm(r_true - sc.waypoint))
    if status == STATUS_DIVERGED:
        certified = float("nan")
    else:
        if final_components is None:
            final_components = (np.ones(1), mean[None, POS], cov[None, POS, POS])
        certified = certified_radius_of(sc, *final_components)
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
        certified_radius=certified,
        planner_report={**(planner_report(planner, sc.T * k) if planner is not None else {}),
                        **_estimator_report(estimator)},
        nees_position=nees_pos[: k + 1].copy(),
        nees_state=nees_full[: k + 1].copy(),
        nis=nis_series[: k + 1].copy(),
        components=np.empty(0) if components_series is None else components_series[: k + 1].copy(),
        record=record,
    )


def certified_radius_of(sc: Scenario, weights: np.ndarray, r_hat: np.ndarray, Sigma_r: np.ndarray) -> float:
    """d* of a belief's position components at the scenario's waypoint, alpha and ``planner.stop_inflation``.

    :func:`momp_opt.criteria.certified_radius` with the certificate :meth:`momp_opt.strategies.Strategy.stop`
    applies (on Sigma_r and, for kappa != 1, on kappa Sigma_r); NaN for a belief whose position marginal
    is not finite. The one place the record and the result compute it, so both agree bit for bit.
    """
    if criteria.is_particle_set(Sigma_r):
        return criteria.particle_certified_radius(weights, r_hat, sc.waypoint, sc.alpha, sc.estimator.rbpf.confidence,
                                                  sc.planner.stop_inflation)
    return float(criteria.certified_radius(weights, r_hat, Sigma_r, sc.waypoint, sc.alpha, sc.planner.stop_inflation))


def certified_radii_of(sc: Scenario, components: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """:func:`certified_radius_of` of each belief's position components (w, r_hat, Sigma_r), the same bits.

    The mixtures of C > 1 components are stacked by C, one :func:`momp_opt.criteria.certified_radius`
    call per C: its iteration is row by row (each row's bracket, steps and stopping its own, the sums
    over a row's components in their order), so a row of the stack gets the bits of its own call. A
    single Gaussian (C = 1, the float iteration of a lone call; a stack of them would run the array
    one) and a particle set are computed one at a time. Shape (len(components),).
    """
    out = np.empty(len(components))
    by_size: dict[int, list[int]] = {}
    for i, (w, _, Sigma_r) in enumerate(components):
        if np.shape(w)[0] == 1 or criteria.is_particle_set(Sigma_r):
            out[i] = certified_radius_of(sc, *components[i])
        else:
            by_size.setdefault(np.shape(w)[0], []).append(i)
    for rows in by_size.values():
        w, r_hat, Sigma_r = (np.stack([components[i][j] for i in rows]) for j in range(3))
        out[rows] = criteria.certified_radius(w, r_hat, Sigma_r, sc.waypoint, sc.alpha, sc.planner.stop_inflation)
    return out


def sop_position_index(m: int) -> np.ndarray:
    """Indices of the m unknown SOPs' positions in the joint state (13). Shape (m, 2)."""
    return np.array([[UAV_DIM + SOP_DIM * j, UAV_DIM + SOP_DIM * j + 1] for j in range(m)])


def allocate_record(rows: int, m: int) -> StepRecord:
    """A :class:`StepRecord` of ``rows`` rows for m unknown SOPs, NaN-filled (``feasible`` True)."""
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
        certified_radius=np.full(rows, nan),
    )


def store_step(
    rec: StepRecord, k: int, t: float, x_true: np.ndarray, bel: Gaussian | GaussianMixture, indicator: float,
    bound: float, nis: float, sop_pos_idx: np.ndarray, *, scenario: Scenario,
) -> None:
    """Fill row k of ``rec`` after the update at t = k T (the input columns are set once planned).

    Parameters
    ----------
    rec : StepRecord
    k : int
    t : float
    x_true : (n,) true joint state x(k)
    bel : Gaussian or GaussianMixture
        The posterior x_hat(k|k), Sigma(k|k) of the estimator (13)-(14) (a mixture's moment-matched
        mean and covariance are recorded; its components give the certified radius).
    indicator, bound : float
        The indicator of (48) and the certificate of (42) (NaN where not evaluated).
    nis : float
        Normalised innovation squared of the update at k.
    sop_pos_idx : (m, 2) int
        :func:`sop_position_index` of the scenario.
    scenario : Scenario
        For the certified radius d*(k) (:func:`certified_radius_of` of ``bel``'s position components),
        deferred until the column is read (:meth:`StepRecord.defer_certified_radius`).
    """
    rec.t[k] = t
    rec.truth[k] = x_true[:UAV_DIM]
    rec.estimate[k] = bel.mean[:UAV_DIM]
    rec.position_cov[k] = bel.cov[POS, POS]
    rec.sop_estimate[k] = bel.mean[sop_pos_idx]
    rec.sop_position_cov[k] = bel.cov[sop_pos_idx[:, :, None], sop_pos_idx[:, None, :]]
    rec.indicator[k] = indicator
    rec.stopping_bound[k] = bound
    rec.nis[k] = nis
    rec.defer_certified_radius(k, scenario, position_components(bel) if isinstance(bel, GaussianMixture) else None)


def trim_record(rec: StepRecord, rows: int) -> StepRecord:
    """The first ``rows`` rows of ``rec`` (views), its deferred d* rows among them still deferred."""
    stored = {**rec.__dict__, "certified_radius": rec.__dict__["_certified_radius"]}
    out = StepRecord(**{name: stored[name][:rows] for name in rec.__dataclass_fields__})
    kept = {k: v for k, v in rec.__dict__["_radius_deferred"].items() if k < rows}
    out.__dict__["_radius_deferred"] = kept
    out.__dict__["_radius_deferred_bytes"] = sum(a.nbytes for _, comps in kept.values() if comps is not None
                                                 for a in comps)
    return out


def fill_stopping_bounds(rec: StepRecord, sc: Scenario) -> None:
    """Evaluate (42) for every recorded step in one vectorised call.

    Online it was skipped where the indicator (48) proved it above alpha, and for naive, whose
    rule does not use it; rows with a non-finite covariance are left NaN.
    """
    ok = np.isfinite(rec.position_cov).all(axis=(1, 2))
    if ok.any():
        rec.stopping_bound[ok] = criteria.stopping_bound(rec.estimate[ok, :2], rec.position_cov[ok], sc.waypoint,
                                                         sc.d)
