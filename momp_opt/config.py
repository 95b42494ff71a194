"""Scenario configuration: TOML loading and validation.

A scenario is data (``configs/*.toml``). :func:`load_scenario` reads it, checks every field
(presence, type, shape, finiteness, sign, symmetric positive semi-definite covariances, no
unknown keys) and returns an immutable :class:`Scenario`. Any problem raises
:class:`ConfigError` naming the dotted field path and the offending value *before* any
simulation work starts.

State conventions (paper Section III): the UAV state is
``[r_x, r_y, v_x, v_y, c*dt_r, c*dt_r_dot]`` (m, m, m/s, m/s, m, m/s) and an SOP state is
``[r_x, r_y, c*dt_s, c*dt_s_dot]``; clocks are carried in metres (speed of light times the
clock bias), as in the paper's Table I.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from momp_opt.registry import STRATEGIES

SPEED_OF_LIGHT = 299_792_458.0
STRATEGY_NAMES = ("naive", "momp", "adaptive")
ESTIMATOR_KINDS = ("ekf", "ekf2", "iekf", "ukf", "ckf", "fej-ekf", "gsf", "rbpf", "ieks", "oracle-ekf")
#: Sub-tables of ``[estimator]``: one settings table per estimator that has its own settings.
ESTIMATOR_SUBTABLES = ("gsf", "rbpf", "smoother")
#: What makes the re-linearising smoother run (``estimator.smoother.trigger``).
SMOOTHER_TRIGGERS = ("certificate", "switch", "indicator")
#: Second starts of the re-linearising smoother (``estimator.smoother.restart``).
SMOOTHER_RESTARTS = ("none", "declaration", "every-call")
#: Stopping rules (``[stopping].rule``): when a passing certificate becomes a declaration.
STOP_RULES = ("paper", "confirm", "spending")
#: Jacobians a Gaussian-sum filter's components linearise at (``estimator.gsf.jacobians``).
GSF_JACOBIANS = ("latest", "first")
#: What follows a resampling in the particle filter (``estimator.rbpf.move``).
RBPF_MOVES = ("liu-west", "mh", "liu-west+mh")
PV_NOISE_MODELS = ("continuous", "paper_eq4")
INFEASIBLE_POLICIES = ("brake",)
WEIGHT_MODES = ("indicator", "sigmoid")
#: Hessians of the Lagrangian the NLP planners accept (``planner.nlp.hessian``); "auto" picks per solver.
NLP_HESSIANS = ("auto", "exact", "limited-memory")
#: How the SCP planner solves its convex subproblem (``planner.scp.backend``).
SCP_BACKENDS = ("direct", "cvxpy")
#: Sub-tables of ``[planner]``: one settings table per local solver.
PLANNER_SUBTABLES = ("nlp", "scp", "long_horizon", "rollout", "planned_arrival")
#: What seeds a rollout decision's draws besides ``planner.rollout.seed`` and the step (``planner.rollout.draws``).
ROLLOUT_DRAWS = ("belief", "mission")
#: What the rollout planner's arrival flies (``planner.rollout.arrival_mode``).
ROLLOUT_ARRIVAL_MODES = ("direct", "terminal")
#: Candidate policies the rollout planner may score besides the greedy's own (``planner.rollout.candidates``).
ROLLOUT_CANDIDATES = ("direct", "inform", "mix")
#: NLP solvers of the long-horizon planner (``planner.long_horizon.solver``).
LONG_HORIZON_SOLVERS = ("sqp", "ipopt")
#: Objectives of the long-horizon planner (``planner.long_horizon.objective``).
LONG_HORIZON_OBJECTIVES = ("phased", "mission")
#: QP solvers of the long-horizon planner's SQP (``planner.long_horizon.qpsol``).
LONG_HORIZON_QPSOLS = ("daqp", "qrqp", "osqp")
#: Transcriptions of the long-horizon NLP (``planner.long_horizon.transcription``).
LONG_HORIZON_TRANSCRIPTIONS = ("multiple", "single")

# Stated limits, checked on load so that a typo fails in one line instead of exhausting memory.
# The grid search evaluates every candidate of every mission of a lockstep batch at once; 50,000
# candidates is twice the finest grid studied (80 x 288 = 23,040).
MAX_GRID_CANDIDATES = 50_000
# Seeds are stored as SQLite INTEGERs (signed 64 bit).
MAX_SEED = 2**63 - 1
# Unknown SOPs of one scenario (the ``[[sop]]`` array, and a family's ``n_sops``). The estimated
# state has 6 + 4m entries and every step updates its (6 + 4m)^2 covariance, so a step costs O(m^3):
# 64 SOPs (a 262-state filter) is sixteen times the largest family studied (n_sops = [1, 4]).
MAX_SOPS = 64
# A mission draws its noise for every step up to the timeout and allocates its per-step series and
# record before it starts (mission_memory_bytes); a timeout whose arrays exceed this is refused on
# load instead of failing in the allocation. 64 MiB is 13,500 s of paper_sim (T = 0.1 s, three
# SOPs), four times the longest timeouts studied (3,000 s); a lockstep batch holds up to
# batch_size missions' noise at once.
MAX_MISSION_BYTES = 64 * 2**20
# The RBPF (estimator.rbpf) carries one Gaussian mean over the whole state, 6 + 4m float64 numbers,
# per particle, and a step holds about RBPF_PARTICLE_ARRAYS such (N, 6 + 4m) arrays at once (the
# moved and resampled copies, the innovations, the moment matching): a paper_sim mission's peak
# traced memory grew by 8.7 of them per particle from 100,000 to 300,000 particles. A particle
# count whose arrays (particle_memory_bytes) exceed this is refused on load instead of failing in
# the first allocation. 1 GiB is some 830,000 particles of paper_sim (three SOPs, n = 18), 26
# times the largest start studied (32,000 initial_particles, docs/results/rbpf.md); every worker
# of a Monte Carlo holds its own mission's.
MAX_PARTICLE_BYTES = 2**30
RBPF_PARTICLE_ARRAYS = 9


FILE_FIELD = "<file>"  # ConfigError.field_path of a file that cannot be read as TOML at all


class ConfigError(ValueError):
    """A scenario or run setting is missing, malformed or out of range.

    The message always starts with the dotted field path, e.g. ``uav.q_a``.
    """

    def __init__(self, field_path: str, message: str, value: Any = dataclasses.MISSING):
        self.field_path = field_path
        self.reason = message
        self.value = value
        if field_path == FILE_FIELD:  # the file itself: name it, there is no field to name
            super().__init__(f"{value}: {message}")
        else:
            shown = "" if value is dataclasses.MISSING else f" (got {value!r})"
            super().__init__(f"config field '{field_path}': {message}{shown}")

    def line(self, source: str | Path) -> str:
        """The one line a command prints: the file, then the field (once each)."""
        return str(self) if self.field_path == FILE_FIELD else f"{source}: {self}"


# --------------------------------------------------------------------------------------
# Data classes
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ClockSpec:
    """Power-law coefficients of an oscillator (seconds-based, as in Table I).

    Attributes
    ----------
    h0 : float
        White frequency coefficient :math:`h_0` (s). :math:`S_{\\delta t} = h_0/2`.
    h_minus2 : float
        Random-walk frequency coefficient :math:`h_{-2}` (1/s).
        :math:`S_{\\dot{\\delta t}} = 2\\pi^2 h_{-2}`.
    """

    h0: float
    h_minus2: float


@dataclass(frozen=True)
class SOPSpec:
    """A terrestrial transmitter (signal of opportunity).

    Attributes
    ----------
    name : str
        Label used in records and plots.
    state : ndarray, shape (4,)
        True initial state ``[r_x, r_y, c*dt, c*dt_dot]`` (m, m, m, m/s).
    clock : ClockSpec
        Oscillator coefficients of this transmitter.
    measurement_variance : float
        Pseudorange noise variance :math:`\\sigma_j^2` (m^2), a diagonal entry of R (eq. 12).
    prior_covariance : ndarray, shape (4, 4), or None
        :math:`\\Sigma_{s_j}(0|-1)` for an unknown SOP; ``None`` for the anchor, whose state is
        known to the estimator at all times.
    """

    name: str
    state: np.ndarray
    clock: ClockSpec
    measurement_variance: float
    prior_covariance: np.ndarray | None = None


@dataclass(frozen=True)
class NLPSettings:
    """Settings of the NLP planners ``ipopt`` / ``sqp`` (``[planner.nlp]``; :mod:`momp_opt.solvers.nlp`).

    The defaults are those of :class:`momp_opt.solvers.nlp.NLPPlanner`; ``None`` picks the
    horizon-dependent default. Every step is started from the coarse grid (or the shifted previous
    plan) and never does worse than it (:mod:`momp_opt.solvers.multistart`).

    Attributes
    ----------
    n_starts : int
        Best feasible coarse-grid candidates the NLP is started from on a cold start.
    warm_grid_starts : int
        Grid candidates started from besides the shifted previous solution on a warm start.
    coarse_grid : (int, int)
        (n_accel, n_heading) of the coarse grid of the starts and of the safety net.
    hessian : str
        ``"auto"`` (exact for greedy IPOPT, limited-memory BFGS otherwise), ``"exact"`` or
        ``"limited-memory"``.
    warm_start : bool
        Also start from the previous step's solution, shifted by one block.
    max_iter : int or None
        Iteration cap of IPOPT / SQP; None: 200 / 100 at N = 1, ``RTI_MAX_ITER`` = 10 at N > 1.
    accept_capped : bool or None
        Use the iterate of a solve stopped by ``max_iter``; None: True for N > 1, False for N = 1.
    jit : bool
        Evaluate the objective of (39) and its derivatives as compiled C (gcc, cached on disk). The
        environment variable ``MOMP_NLP_JIT`` (``1`` on, anything else off), when set, overrides it.
    """

    n_starts: int = 2
    warm_grid_starts: int = 0
    coarse_grid: tuple[int, int] = (5, 24)
    hessian: str = "auto"
    warm_start: bool = True
    max_iter: int | None = None
    accept_capped: bool | None = None
    jit: bool = False


@dataclass(frozen=True)
class SCPSettings:
    """Settings of the SCP planner ``scp`` (``[planner.scp]``; :mod:`momp_opt.solvers.scp`).

    The defaults are those of :class:`momp_opt.solvers.scp.SCPPlanner`.

    Attributes
    ----------
    n_starts : int
        Best feasible coarse-grid candidates the SCP is started from on a cold start.
    coarse_grid : (int, int)
        (n_accel, n_heading) of the coarse grid of the starts and of the safety net.
    warm_start : bool
        Also start from the previous step's solution, shifted by one step.
    backend : str
        ``"direct"`` (Clarabel on the precomputed conic data) or ``"cvxpy"`` (``problem.solve``).
    max_iter : int
        Convex subproblems per SCP run.
    init_radius : float or None
        Initial trust-region radius (m/s^2, 2-norm over the stacked inputs); None: a_max.
    min_radius : float
        A run stops when the trust region falls below this.
    ftol_abs, ftol_rel : float
        Convergence when the predicted decrease is at most ftol_abs + ftol_rel |f|.
    """

    n_starts: int = 1
    coarse_grid: tuple[int, int] = (5, 24)
    warm_start: bool = True
    backend: str = "direct"
    max_iter: int = 30
    init_radius: float | None = None
    min_radius: float = 1e-9
    ftol_abs: float = 1e-9
    ftol_rel: float = 1e-13


@dataclass(frozen=True)
class LongHorizonSettings:
    """Settings of the long-horizon planner ``long-horizon`` (``[planner.long_horizon]``;
    :mod:`momp_opt.solvers.long_horizon`).

    Attributes
    ----------
    objective : str
        ``"phased"`` (default): inform (shrink lambda_max over the horizon) until the direct route is
        predicted to arrive with (48) met, then arrive (time-weighted J1); ``"mission"``: one
        objective, time-weighted J1 plus the soft (48) at every block.
    horizon : float
        Look-ahead, s (a multiple of ``block``).
    block : float
        Inputs are piecewise constant over blocks of this length, s (a multiple of T).
    replan : float
        Re-plan at least this often, s (a multiple of T).
    sub_blocks : int
        Covariance updates per block (divides the block's steps; block / T of them is the exact
        per-step recursion).
    solver : str
        ``"sqp"`` (CasADi sqpmethod, daqp QPs) or ``"ipopt"``; both limited-memory.
    qpsol : str
        QP solver of ``sqp``: ``"daqp"`` (dense), ``"qrqp"``, or ``"osqp"`` (sparse).
    transcription : str
        ``"multiple"`` shooting (block-end states are variables) or ``"single"``.
    max_iter : int
        Iteration budget of one NLP solve (warm started; a capped solve's iterate is used if feasible).
    nlp_starts : int
        NLP solves per re-plan, started from the best starts by cost (the shifted previous plan and
        the route primitives); 0 flies the best primitive.
    uncertainty_weight : float
        rho: weight of the soft (48) term; 0 plans the straight arrival only.
    terminal_weight : float
        c_M: weight of the last block's terms (the rest of the mission beyond the horizon).
    softness : float
        Width of the smooth max(0, s) of the soft (48), in units of d^2.
    replan_distance : float or None
        Re-plan when the estimate departs from the planned position by more than this, m (None: d).
    via_offset : float
        Via points pass this far from each SOP's estimate, m; legs switch within it.
    loiter_radius : float or None
        Radius of the ``loiter`` primitive around the waypoint, m (None: d).
    reach_interval : float
        ``mission`` objective: the reachability estimate (an NLP minimising lambda_max) is refreshed
        this often, s.
    arrival_horizon : float
        ``phased``: how far ahead the direct route is rolled out to predict lambda_max on arrival, s.
    arrival_radius : float or None
        ``phased``: arrival is within this distance of the waypoint, m (None: d / 2).
    arrival_margin : float
        ``phased``: arrive when eta_alpha lambda_max on arrival <= (1 - margin) d^2.
    inform_distance_weight : float
        ``phased``: weight of J1 in the inform phase (keeps the information tour near the waypoint).
    sop_clearance : float
        Penalise planned block ends closer than this to an unknown SOP's estimate, m (0: off): near a
        transmitter the pseudorange's linearisation across its position prior is worst.
    best_effort_margin : float
        When the certificate is predicted unreachable, the objective's target radius is the
        predicted best one with this relative margin on its square.
    """

    objective: str = "phased"
    horizon: float = 20.0
    block: float = 1.0
    replan: float = 1.0
    sub_blocks: int = 1
    solver: str = "sqp"
    qpsol: str = "daqp"
    transcription: str = "single"
    max_iter: int = 10
    nlp_starts: int = 1
    uncertainty_weight: float = 1.0
    terminal_weight: float = 1.0
    softness: float = 0.1
    replan_distance: float | None = None
    via_offset: float = 50.0
    loiter_radius: float | None = None
    reach_interval: float = 10.0
    arrival_horizon: float = 60.0
    arrival_radius: float | None = None
    arrival_margin: float = 0.2
    inform_distance_weight: float = 0.01
    sop_clearance: float = 0.0
    best_effort_margin: float = 0.1


@dataclass(frozen=True)
class RolloutSettings:
    """Settings of the rollout planner ``rollout`` (``[planner.rollout]``; :mod:`momp_opt.mission.rollout`).

    Defaults chosen on calibration seeds >= 10000 (``docs/results/rollout.md``).

    Attributes
    ----------
    epoch_steps : int
        Steps T between decisions; the chosen candidate policy is flown until the next decision.
    scenarios : int
        K: truths drawn from the posterior, the same K (with their noise) for every candidate.
    horizon : float
        Truncation depth of a rollout, s (cut at the mission's timeout); an undeclared rollout ends
        with the terminal cost.
    stride : int
        The rollouts run at the interval stride T with the pseudorange variances divided by stride
        (one update carries the information of stride epochs); 1 simulates every epoch.
    coarse_grid : (int, int)
        [n_accel, n_heading] of the greedy grid inside the rollouts.
    candidates : tuple of str
        Candidate policies besides the greedy's own (always scored): ``"direct"`` (J1 only under
        the strategy's speed limit (8)/(41)), ``"inform"`` (J2 only), ``"mix"`` (w1 = 1, w2 = each
        of ``mix_weights``).
    mix_weights : tuple of float
        The w2 of the ``"mix"`` candidates (J1 and J2 both in m^2); read only with ``"mix"``.
    safeguard_z : float
        Deviate from the greedy only when the paired mean improvement over the K scenarios exceeds
        this many standard errors (``inf``: never deviate).
    wrong_penalty : float
        Cost added to a rollout that declares with its truth farther than d from the waypoint, s.
    timeout_penalty : float
        Cost added to a rollout that reaches the mission's timeout undeclared, s.
    terminal_cost : (float, float, float, float)
        Coefficients of the terminal cost-to-go of a truncated rollout, s, on the features
        :data:`momp_opt.mission.rollout.TERMINAL_FEATURES` of its last belief (1, distance / v_max,
        info = max(0, s) / d^2 with s the condition (48), info / (1 + info)); fitted by ``momp study
        rollout-terminal`` on the greedy's missions of calibration seeds.
    arrival : bool
        When no scenario of any candidate declares before the timeout, fly to the waypoint (J1
        under (41)) instead.
    arrival_w2 : float
        The weight of J2 in arrival's w1 J1 + w2 J2 of (40), w1 = 1: 0 flies to the estimated
        waypoint; 1 (the default since issue 35) minimises J_Markov (17), tr Sigma_r +
        ||r_hat - r_t||^2, the expected squared true distance one step ahead (it keeps the position
        information up while arriving).
    arrival_horizon : float
        Within this many seconds of the timeout the rollouts are not truncated but run to it, so
        that arrival is decided on simulated outcomes (at least ``horizon``; 60 s at v_max = 20 m/s
        is 1.2 km of flight to the waypoint).
    arrival_mode : str
        What arrival flies: ``"direct"`` the estimated waypoint at once (J1, ``arrival_w2``, under
        (41)); ``"terminal"`` (issue 35) the best of the policies "follow the greedy for tau, then
        approach as direct does", tau = i / arrival_tours of the remaining time (i = 0 ..
        arrival_tours, the last never approaching), scored on the same K scenarios by the true
        distance to the waypoint at the end of the mission (the timeout or a declaration) plus
        ``arrival_time_weight`` times the end time; it tours only when its paired mean improvement
        over approaching now exceeds ``safeguard_z`` standard errors. It is entered within
        ``terminal_horizon`` of the timeout when none of those policies declares in any scenario
        (the greedy to the timeout among them); otherwise the candidates decide, as with
        ``"direct"``. The default since issue 35 (calibrated on seeds >= 1000 of the random family
        and >= 10000 of Table III).
    arrival_tours : int
        ``terminal``: tau = 0 and ``arrival_tours`` later starts are scored.
    terminal_horizon : float
        ``terminal``: within this many seconds of the timeout terminal arrival may be entered, s.
    arrival_time_weight : float
        ``terminal``: the time cost added to the true final distance, m per s (a tie-breaker).
    arrival_detours : tuple of float
        ``terminal``: detour policies scored beside the tours, from the geometry of the emitters:
        for each fraction f here and each of the 2 (m + 1) headings perpendicular to the lines of
        sight from the estimated position to the anchor and to each SOP's estimate (where the
        bearing to that emitter turns fastest), fly that heading (J1 of (40) toward a point beyond
        reach, w2 = 0, under the strategy's limit (8)/(41)) for f of the remaining time, then
        approach. Empty (the default): no detours.
    arrival_incumbent : bool
        ``terminal``: also score the previous decision's choice (a tour or a detour) with the mission
        step of its approach kept, so that a policy chosen at one decision can be flown to its end
        rather than re-planned from the new remaining time at every decision (the incumbent of a
        rollout algorithm); the mission approaches at that step, also between decisions. False
        (the default): each decision scores the fractions of the remaining time only.
    arrival_planned : bool
        ``terminal``: also score the planned arrival path of ``[planner.planned_arrival]``
        (:class:`PlannedArrivalSettings`; the path arriving at the waypoint at the timeout with the
        smallest d* of (42) on the mission's belief, searched on that planner's schedule), tracked on
        each scenario's estimate to the timeout; the mission tracks it while it is chosen. False
        (the default): not scored.
    seed : int
        Mixed into every decision's generator.
    draws : str
        What else seeds a decision's generator, besides ``seed`` and the step index: ``"mission"``
        (the default since issue 35) the mission's seed (the draws depend on the mission alone, not
        on the last bit of the belief; outside ``run_mission``, where no seed is given, the belief's
        bytes); ``"belief"`` the belief's bytes (the draws of the figures in docs/results/rollout.md
        measured before issue 35; a last-bit difference in the filter's arithmetic redraws every
        scenario).
    """

    epoch_steps: int = 20
    scenarios: int = 8
    horizon: float = 60.0
    stride: int = 10
    coarse_grid: tuple[int, int] = (6, 24)
    candidates: tuple[str, ...] = ("direct", "inform", "mix")
    mix_weights: tuple[float, ...] = (30.0,)
    safeguard_z: float = 1.0
    wrong_penalty: float = 200.0
    timeout_penalty: float = 100.0
    terminal_cost: tuple[float, float, float, float] = (27.621, 0.806, 1.750, 72.015)
    arrival: bool = True
    arrival_w2: float = 1.0
    arrival_horizon: float = 60.0
    arrival_mode: str = "terminal"
    arrival_tours: int = 6
    terminal_horizon: float = 120.0
    arrival_time_weight: float = 0.01
    arrival_detours: tuple[float, ...] = ()
    arrival_incumbent: bool = False
    arrival_planned: bool = False
    seed: int = 0
    draws: str = "mission"


@dataclass(frozen=True)
class PlannedArrivalSettings:
    """Settings of the planned-arrival planner ``planned-arrival`` (``[planner.planned_arrival]``;
    :mod:`momp_opt.solvers.planned_arrival`).

    Attributes
    ----------
    block : float
        The plan's inputs are piecewise constant over blocks of this length, s (a multiple of T).
    starts : int
        Arrival NLP solves per search, from the best routes by the block rollout (0: the best route).
    iterations : int
        SQP iterations of one arrival NLP solve.
    replan : float
        Search again from the current belief this often, s (a multiple of T; 0: plan once).
    omega : float
        Natural frequency of the tracking law between searches, rad/s (critically damped).
    tours : int
        Greedy information tours that also start the first search's arrival NLP: adaptive MOMP
        (the grid, the EKF) flown in simulation for the time left, from the belief (its mean the
        simulated truth, seeds 0 .. tours - 1; :mod:`momp_opt.mission.tours`). 0: none.
    """

    block: float = 5.0
    starts: int = 4
    iterations: int = 60
    replan: float = 50.0
    omega: float = 0.15
    tours: int = 0


@dataclass(frozen=True)
class PlannerSettings:
    """Settings of the greedy planners (Section IV-C).

    Attributes
    ----------
    n_accel : int
        Number of acceleration levels of the exhaustive grid, evenly spaced in [0, a_max]
        (a = 0 is included once, as a single "coast" candidate).
    n_heading : int
        Number of headings, evenly spaced in [-pi, pi).
    speed_cap_strategies : tuple of str
        Strategies whose velocity limit is the adaptive cap v'_max of eq. (41); the others use
        v_max. The paper introduces (41) with the adaptive MOMP problem (40) and its Fig. 6 shows
        plain MOMP circling the waypoint at speed, which the cap would prevent; Table II's 27.5 s
        for naive implies naive was capped. Default: ``("naive", "adaptive")``.
    naive_declare_radius : float
        The naive strategy declares the mission complete when ||r_hat - r_t|| <= this (m).
    infeasible_policy : str
        What to do when no input satisfies (8) under v'_max (the estimate jumped and v'_max
        shrank faster than a_max*T can brake): ``"brake"`` applies the input that minimises the
        next speed (full braking, or the exact stop if it is within reach). Counted per run.
    stop_inflation : float
        kappa >= 1. The MOMP strategies use kappa * Sigma_r in the indicator (53) and declare done
        only when both the paper's test (42) on Sigma_r and the same test on kappa * Sigma_r hold.
        1.0 (default) is the paper's rule; a kappa measured from filter consistency makes the
        certificate conservative (see ``studies/estimator_consistency.py``).
    move_block : int
        K >= 1: hold each planned input K steps and re-plan every K steps (earlier when the held
        input would violate (8) or the weights changed); the N-step NLP planners also make their
        inputs piecewise constant over blocks of K steps. 1 (default) re-plans every step, as
        the paper does.
    weight_mode : str
        How adaptive MOMP weights J1 and J2: ``"indicator"`` (default) is the paper's hard switch
        w1 = 1(Sigma) of (53); ``"sigmoid"`` is the smooth extension the paper suggests,
        w1 = 1 / (1 + exp(s / weight_width)), w2 = 1 - w1, with s = eta_alpha kappa lambda_max - d^2
        the indicator value of (48). The stopping rule is unchanged.
    weight_width : float
        Width of the sigmoid weight in m^2 (only read when ``weight_mode = "sigmoid"``).
    nlp : NLPSettings
        ``[planner.nlp]``: the IPOPT / SQP planners.
    scp : SCPSettings
        ``[planner.scp]``: the SCP planner.
    long_horizon : LongHorizonSettings
        ``[planner.long_horizon]``: the long-horizon planner.
    rollout : RolloutSettings
        ``[planner.rollout]``: the rollout planner.
    planned_arrival : PlannedArrivalSettings
        ``[planner.planned_arrival]``: the planned-arrival planner.
    """

    n_accel: int = 20
    n_heading: int = 72
    speed_cap_strategies: tuple[str, ...] = ("naive", "adaptive")
    naive_declare_radius: float = 5.0
    infeasible_policy: str = "brake"
    stop_inflation: float = 1.0
    move_block: int = 1
    weight_mode: str = "indicator"
    weight_width: float = 10.0
    nlp: NLPSettings = field(default_factory=NLPSettings)
    scp: SCPSettings = field(default_factory=SCPSettings)
    long_horizon: LongHorizonSettings = field(default_factory=LongHorizonSettings)
    rollout: RolloutSettings = field(default_factory=RolloutSettings)
    planned_arrival: PlannedArrivalSettings = field(default_factory=PlannedArrivalSettings)


@dataclass(frozen=True)
class GSFSettings:
    """Settings of the Gaussian-sum filter ``gsf`` (``[estimator.gsf]``; :mod:`momp_opt.estimation.gsf`).

    The prior (13) is split into components where the pseudorange (14) is most nonlinear across
    it: each unknown SOP's position prior across its line of sight from the UAV's prior mean, and
    the UAV's position prior along its principal axes. Each split is the binomial split of a
    Gaussian along one direction (mean and covariance preserved). Defaults: see
    ``docs/estimators.md`` (chosen on calibration seeds disjoint from the evaluation seeds).

    Attributes
    ----------
    sop_split : int
        Components per unknown SOP across its line of sight (odd, 1 = no split).
    uav_split : int
        Components per principal axis of the UAV's position prior (odd, 1 = no split); the UAV
        contributes ``uav_split ** 2`` components.
    split_spread : float
        Standard deviation of each split component as a fraction of the prior's along the split
        direction, in (0, 1).
    weight_floor : float
        Components whose weight falls below this are pruned (the rest renormalised), in [0, 1).
    merge_threshold : float
        Two components are merged (moments preserved) when the Runnalls upper bound on the
        Kullback-Leibler cost of merging them is below this; 0 disables merging.
    merge_interval : int
        Steps between merging passes (merging is the only pass that compares components pairwise).
    max_components : int
        Upper bound on the number of components after a merging pass (the cheapest merges first).
    jacobians : str
        ``"latest"``: each component's EKF linearises at its own predicted mean; ``"first"``: the
        SOP positions in the Jacobian are the component's first estimates (FEJ per component).
    collapse_nonlinearity : float
        After each update, a mixture whose moment-matched Gaussian no pseudorange bends across by
        more than this many noise standard deviations (the second-order term of (14),
        :func:`momp_opt.estimation.gsf.range_nonlinearity_stacked`) becomes that one Gaussian, and
        the mission goes on with the EKF; 0 never collapses.
    iterations : int
        Gauss-Newton relinearisations of each component's update of (14) (the iterated EKF's, Bell
        & Cathey 1993); 1 is the paper's EKF update.
    second_order : bool
        Each component's update is the Gaussian second-order update of (14) (the bias and
        covariance of the range's quadratic term, :mod:`momp_opt.estimation.second_order`) instead
        of the EKF's; needs ``iterations = 1``.
    adaptive_split : bool
        Adaptive splitting (issue 26; default off): components are split during the mission where
        the pseudorange (14) bends across them (``split_threshold``), and while the mixture has one
        component its update is the paper's EKF kernel itself (so with ``sop_split = uav_split = 1``
        and ``split_threshold = inf`` the filter is ``ekf``, bit for bit). Missions with it fly one
        at a time (not in lockstep).
    split_threshold : float
        With ``adaptive_split``: before each update (14), a component across which some
        pseudorange bends by more than this many noise standard deviations (eta_j of
        :func:`momp_opt.estimation.gsf.range_nonlinearity_stacked`, of the component's own mean and
        covariance) is split across that pseudorange's line of sight (the binomial split, moments
        preserved), and its children are tested again; ``inf`` never splits.
    split_components : int
        Children of one adaptive split (odd, 3 to 9).
    max_split_depth : int
        Adaptive splits along one component's lineage, at most (>= 1): a child of a child of a
        split component has depth 2. ``max_components`` also caps the count a split may reach.
    """

    sop_split: int = 3
    uav_split: int = 3
    split_spread: float = 0.6716
    weight_floor: float = 1e-4
    merge_threshold: float = 0.0
    merge_interval: int = 10
    max_components: int = 1000
    jacobians: str = "latest"
    collapse_nonlinearity: float = 0.0
    iterations: int = 1
    second_order: bool = False
    adaptive_split: bool = False
    split_threshold: float = 0.1
    split_components: int = 3
    max_split_depth: int = 6


@dataclass(frozen=True)
class RBPFSettings:
    """Settings of the Rao-Blackwellised particle filter ``rbpf`` (``[estimator.rbpf]``; issue 26).

    Particles over the UAV's and the unknown SOPs' positions, a Kalman filter over the velocities
    and clocks (:mod:`momp_opt.estimation.rbpf`); the certificate (42) over the particles is an
    upper confidence bound on the miss probability (:func:`momp_opt.criteria.particle_miss_bound`).

    Attributes
    ----------
    particles : int
        N, the number of particles (>= 10).
    initial_particles : int
        Particles drawn from the prior (0: ``particles``); a larger start halves at each
        resampling until it is down to ``particles``, so the first, most informative updates of
        the broad prior have more particles.
    resample_threshold : float
        Resample when the effective sample size 1 / sum w_i^2 falls below this fraction of N, in (0, 1].
    discount : float
        The Liu & West (2001) discount delta of the kernel that moves the static positions after a
        resampling, in [0.5, 1]: the kernel's shrinkage is a = (3 delta - 1) / (2 delta) and its
        spread h^2 = 1 - a^2 of the cloud's covariance; 1 is plain resampling (no move).
    confidence : float
        Confidence of the Clopper-Pearson bound that turns the particles' miss share into the
        certificate's miss probability, with the effective sample size as the count, in [0.5, 1).
    move : str
        What follows a resampling: ``"liu-west"``, the Liu-West kernel (``discount``); ``"mh"``, one
        exact Metropolis-Hastings step per particle on a rigid shift of its UAV path and its SOP
        positions, the likelihood of every pseudorange so far replayed through the clocks' Kalman
        filter (:func:`momp_opt.estimation.rbpf.mh_move`); ``"liu-west+mh"``, the Liu-West kernel on
        the UAV's position alone (a rigid shift of its path, the velocity following the cloud's
        regression), then that exact step.
    mh_scale : float
        With ``move = "mh"``: the random-walk proposal's covariance is ``mh_scale``^2 times the
        cloud's, > 0.
    """

    particles: int = 1000
    initial_particles: int = 0
    resample_threshold: float = 0.5
    discount: float = 0.7
    confidence: float = 0.95
    move: str = "liu-west"
    mh_scale: float = 0.5


@dataclass(frozen=True)
class SmootherSettings:
    """Settings of the re-linearising smoother of ``ieks`` (``[estimator.smoother]``; issue 33).

    The iterated extended Kalman smoother over the mission's whole history
    (:mod:`momp_opt.estimation.smoother`): Gauss-Newton passes, each a Kalman filter linearised at
    the previous iterate's trajectory and a Rauch-Tung-Striebel pass, with a line search on the
    batch MAP objective; the filter continues from the re-linearised posterior at the last step.

    Attributes
    ----------
    trigger : str
        ``"certificate"``: re-linearise when the strategy's certificate (42) would declare on the
        filter's belief; a declaration then stands only if the certificate still holds on the
        converged re-linearised posterior of that step. ``"switch"`` (default): that, and when the
        necessary condition (48) starts to hold on the filter's belief (where adaptive MOMP's
        weights (53) switch from information to the waypoint), so the planner does not head for the
        waypoint on an over-confident belief. ``"indicator"``: whenever (48) holds. Chosen on
        calibration seeds 2000-2199 (docs/results/smoother.md).
    min_interval : float
        At most one triggered call per this much mission time, s (> 0); between calls the trigger
        vetoes the declaration.
    interval : float
        Also re-linearise on a schedule, every this many seconds of mission time (0: never).
    interval_from : float
        The schedule starts at this mission time, s (0: from the start). With the timeout minus a
        window it re-linearises only the last approach, where the UAV navigates to the waypoint
        on its estimate (docs/results/arrival.md § (l): in Table III no closer, 50 / 50).
    at_end : bool
        Re-linearise the final belief of a mission that ends without a converged re-linearisation
        at its last step (a timeout, naive's declaration), so its certified radius d* and final
        NEES are of the re-linearised posterior.
    max_iterations : int
        Forward-backward passes per call (>= 1).
    tolerance : float
        Converged when an accepted Gauss-Newton step moves no UAV or SOP position at any step of the
        history by more than this, m (> 0).
    restart : str
        The second start: Gauss-Newton again from the result with every unknown SOP's position at
        its prior mean, the run with the lower batch objective kept (a local minimum inherited from
        the first seconds' linearisations has a higher one). ``"declaration"`` (default): only
        before a declaration, when the certificate passes on the re-linearised belief;
        ``"every-call"``: at every call; ``"none"``: never.
    """

    trigger: str = "switch"
    min_interval: float = 1.0
    interval: float = 0.0
    interval_from: float = 0.0
    at_end: bool = True
    max_iterations: int = 10
    tolerance: float = 0.05
    restart: str = "declaration"


@dataclass(frozen=True)
class StoppingSettings:
    """When the mission is declared complete (``[stopping]``; :mod:`momp_opt.mission.step`).

    The certificate (42) (or its mixture form) is tested at every step; declaring at the first
    step it passes makes the declaration time a stopping time. ``docs/estimators.md`` explains
    when that is honest and what the other rules buy.

    Attributes
    ----------
    rule : str
        ``"paper"``: declare at the first step the certificate holds (Section IV-E, default);
        ``"confirm"``: declare once it has held at each of the last ``confirm_steps`` steps;
        ``"spending"``: the integrity risk alpha is spent over the mission's test epochs, one every
        ``spending_interval`` steps up to the timeout: at an epoch the test is the certificate at
        alpha / J with J the number of epochs (a union bound over the declaration time).
    confirm_steps : int
        Window of ``"confirm"``, in steps (>= 1; 1 is the paper's rule).
    spending_interval : int
        Steps between test epochs of ``"spending"`` (>= 1).
    level : float
        With ``"paper"`` or ``"confirm"``: the level alpha' <= ``mission.alpha`` at which the
        certificate (42) is tested (0: ``mission.alpha``, the paper). ``mission.alpha`` stays the
        promise: the certified radius d* and the declared precision are judged against it. A level
        below alpha is a calibrated stopping rule (``momp study honesty --calibrate`` picks the
        largest alpha' whose upper confidence bound on the wrong-declaration share is <= alpha on
        calibration seeds, Learn-then-Test), to be evaluated on other seeds.
    """

    rule: str = "paper"
    confirm_steps: int = 20
    spending_interval: int = 50
    level: float = 0.0


@dataclass(frozen=True)
class EstimatorSettings:
    """Estimator choice (Section III-F).

    Attributes
    ----------
    kind : str
        ``"ekf"``: the paper's extended Kalman filter with Joseph-form update (default);
        ``"ekf2"``: the Gaussian second-order EKF (the update of (14) with the range's second-order
        bias and covariance terms, :mod:`momp_opt.estimation.second_order`);
        ``"iekf"``: iterated EKF (Gauss-Newton relinearisation of the update);
        ``"ukf"``: unscented Kalman filter; ``"ckf"``: cubature Kalman filter; ``"fej-ekf"``: the EKF
        with first-estimates Jacobians for the SOP positions (Huang, Mourikis & Roumeliotis 2010);
        ``"gsf"``: Gaussian-sum EKF (one Joseph-form EKF per component) certified with the mixture;
        ``"rbpf"``: Rao-Blackwellised particle filter (particles over the positions, a Kalman filter
        over velocities and clocks), certified over its particles;
        ``"ieks"``: the paper's EKF that re-linearises its whole history with an iterated extended
        Kalman smoother (:mod:`momp_opt.estimation.smoother`) and continues from it;
        ``"oracle-ekf"``: a diagnostic, the EKF linearised about the simulated *true* state
        (:mod:`momp_opt.estimation.oracle`; no real UAV can run it).
    iterations : int
        Maximum Gauss-Newton iterations of the iterated EKF update.
    gsf : GSFSettings
        ``[estimator.gsf]``: the Gaussian-sum filter.
    rbpf : RBPFSettings
        ``[estimator.rbpf]``: the Rao-Blackwellised particle filter.
    smoother : SmootherSettings
        ``[estimator.smoother]``: the re-linearising smoother of ``ieks``.
    """

    kind: str = "ekf"
    iterations: int = 20
    gsf: GSFSettings = field(default_factory=GSFSettings)
    rbpf: RBPFSettings = field(default_factory=RBPFSettings)
    smoother: SmootherSettings = field(default_factory=SmootherSettings)


@dataclass(frozen=True)
class Scenario:
    """Everything that defines a mission, validated.

    Attributes
    ----------
    name : str
        Scenario label.
    T : float
        Sampling interval (s).
    timeout : float
        Mission timeout (s); a mission not declared complete by then ends as a timeout.
    waypoint : ndarray, shape (2,)
        Waypoint r_t (m).
    d : float
        Distance tolerance around the waypoint (m), eq. (15).
    alpha : float
        Allowed miss probability, eq. (15); the certificate is at confidence 1 - alpha.
    v_max, a_max : float
        Speed (m/s) and acceleration (m/s^2) limits of (7).
    q_a, q_theta : float
        Power spectra of the actuation noise on acceleration ((m/s^2)^2) and heading (rad^2),
        eq. (5).
    uav_state : ndarray, shape (6,)
        True initial UAV state x_r(0).
    uav_prior_covariance : ndarray, shape (6, 6)
        Sigma_r(0|-1); the initial estimate is drawn from N(x_r(0), Sigma_r(0|-1)).
    uav_clock : ClockSpec
        Receiver oscillator.
    anchor : SOPSpec
        The known SOP.
    sops : tuple of SOPSpec
        The m >= 1 unknown SOPs.
    speed_of_light : float
        c (m/s) used to convert clock spectra to metres.
    pv_noise_model : str
        ``"continuous"``: top-left block of Q_pv is T^3/3 Q_c, the exact discretisation of
        white-noise acceleration and the form used in (25); ``"paper_eq4"``: T^3/2 Q_c as printed
        in (4).
    planner : PlannerSettings
    estimator : EstimatorSettings
    stopping : StoppingSettings
        ``[stopping]``: when a passing certificate is declared.
    source : str
        Path the scenario was loaded from ("" if built in code).
    """

    name: str
    T: float
    timeout: float
    waypoint: np.ndarray
    d: float
    alpha: float
    v_max: float
    a_max: float
    q_a: float
    q_theta: float
    uav_state: np.ndarray
    uav_prior_covariance: np.ndarray
    uav_clock: ClockSpec
    anchor: SOPSpec
    sops: tuple[SOPSpec, ...]
    speed_of_light: float = SPEED_OF_LIGHT
    pv_noise_model: str = "continuous"
    planner: PlannerSettings = field(default_factory=PlannerSettings)
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    stopping: StoppingSettings = field(default_factory=StoppingSettings)
    source: str = ""

    @property
    def n_sops(self) -> int:
        """Number m of unknown SOPs."""
        return len(self.sops)

    @property
    def state_dim(self) -> int:
        """Dimension 6 + 4m of the estimated state (13)."""
        return 6 + 4 * self.n_sops

    @property
    def n_steps(self) -> int:
        """Number of planning steps until the timeout."""
        return int(round(self.timeout / self.T))

    @property
    def measurement_variances(self) -> np.ndarray:
        """Diagonal of R, anchor first (eq. 12), shape (m+1,)."""
        return np.array([self.anchor.measurement_variance] + [s.measurement_variance for s in self.sops])

    def replace(self, **changes: Any) -> Scenario:
        """Return a copy with some top-level fields (or ``planner=`` / ``estimator=``) replaced."""
        return dataclasses.replace(self, **changes)

    def with_planner(self, **changes: Any) -> Scenario:
        """Return a copy with some planner settings replaced (validated).

        ``nlp=`` / ``scp=`` take a settings object (replacing the table) or a mapping of some of
        its fields (merged into it), e.g. ``with_planner(nlp={"max_iter": 20})``.
        """
        raw = dataclasses.asdict(self.planner)
        for key in PLANNER_SUBTABLES:
            if key in changes:
                value = changes.pop(key)
                raw[key] = (dataclasses.asdict(value) if dataclasses.is_dataclass(value)
                            else {**raw[key], **value} if isinstance(value, Mapping) else value)
        raw.update(changes)
        raw["speed_cap_strategies"] = list(raw["speed_cap_strategies"])
        return self.replace(planner=_parse_planner(raw, "planner"))

    def with_stopping(self, **changes: Any) -> Scenario:
        """Return a copy with some ``[stopping]`` settings replaced (validated)."""
        raw = {**dataclasses.asdict(self.stopping), **changes}
        return self.replace(stopping=_parse_stopping(raw, "stopping", self.alpha))

    def with_estimator(self, **changes: Any) -> Scenario:
        """Return a copy with some estimator settings replaced (validated).

        ``gsf=`` / ``rbpf=`` take a :class:`GSFSettings` / :class:`RBPFSettings` or a mapping of some of
        its fields (merged into it), e.g. ``with_estimator(kind="gsf", gsf={"sop_split": 5})``.
        """
        raw = dataclasses.asdict(self.estimator)
        for key in ESTIMATOR_SUBTABLES:
            if key in changes:
                value = changes.pop(key)
                raw[key] = (dataclasses.asdict(value) if dataclasses.is_dataclass(value)
                            else {**raw[key], **value} if isinstance(value, Mapping) else value)
        raw.update(changes)
        estimator = _parse_estimator(raw, "estimator")
        check_particle_memory(estimator.rbpf, len(self.sops))
        return self.replace(estimator=estimator)


# --------------------------------------------------------------------------------------
# Field readers: each names the dotted path in its error.
# --------------------------------------------------------------------------------------


def _take(table: Mapping[str, Any], key: str, path: str, default: Any = dataclasses.MISSING) -> Any:
    if key in table:
        return table[key]
    if default is dataclasses.MISSING:
        raise ConfigError(f"{path}.{key}" if path else key, "required field is missing")
    return default


def _check_keys(table: Any, allowed: set[str], path: str) -> None:
    if not isinstance(table, Mapping):
        raise ConfigError(path, "must be a table", table)
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(
            f"{path}.{unknown[0]}" if path else unknown[0],
            f"unknown key (allowed: {', '.join(sorted(allowed))})",
            table[unknown[0]],
        )


def _real(value: Any, path: str, *, positive: bool = False, nonnegative: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(path, "must be a number", value)
    try:
        x = float(value)
    except OverflowError:  # a TOML integer beyond any float, e.g. 10**400 (not shown: it may be very long)
        raise ConfigError(path, f"must be finite (an integer of {len(str(abs(value))):,} digits is beyond any "
                          "floating-point number)") from None
    if not math.isfinite(x):
        raise ConfigError(path, "must be finite", value)
    if positive and x <= 0:
        raise ConfigError(path, "must be positive", value)
    if nonnegative and x < 0:
        raise ConfigError(path, "must be non-negative", value)
    return x


def mission_memory_bytes(n_steps: int, n_sops: int) -> int:
    """Bytes one mission allocates before its first step, for ``n_steps`` steps and ``n_sops`` SOPs.

    What :func:`momp_opt.mission.run_mission` draws and allocates up front, all float64: the
    process noise (K, 8 + 2m) and measurement noise (K + 1, m + 1) of
    :class:`momp_opt.mission.truth.MissionNoise`, the three NEES / NIS series (K + 1,) and the
    per-step record (K + 1 rows of 23 + 6m numbers and a bool,
    :func:`momp_opt.mission.record.allocate_record`). The lockstep engine holds two copies of the
    noise but no record, which is less for every m.

    Parameters
    ----------
    n_steps : int
        K, the timeout in steps (:attr:`Scenario.n_steps`).
    n_sops : int
        m, the number of unknown SOPs.

    Returns
    -------
    int
    """
    K, m = int(n_steps), int(n_sops)
    noise = 8 * (K * (8 + 2 * m) + (K + 1) * (m + 1))
    series = 8 * 3 * (K + 1)
    record = (K + 1) * (8 * (23 + 6 * m) + 1)
    return noise + series + record


def _bytes(n: float) -> str:
    if not math.isfinite(n):
        return "an unbounded amount"
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20)):
        if n >= size:
            return f"{n / size:,.1f}".removesuffix(".0") + f" {unit}"
    return f"{n / 2**10:,.1f}".removesuffix(".0") + " KiB"


def check_mission_memory(T: float, timeout: float, n_sops: int, path: str = "scenario.timeout",
                         value: Any = dataclasses.MISSING) -> None:
    """Refuse a timeout whose pre-allocated arrays (:func:`mission_memory_bytes`) exceed :data:`MAX_MISSION_BYTES`.

    Parameters
    ----------
    T, timeout : float
        Sampling interval and timeout (s); the mission has ``round(timeout / T)`` steps.
    n_sops : int
        Unknown SOPs of the scenario (the largest a family draws, for a family).
    path : str
        Field the error names.
    value : Any, optional
        Value the error shows (default: ``timeout``).

    Raises
    ------
    ConfigError
        Naming ``path``, the value, the memory needed and the largest accepted timeout.
    """
    ratio = timeout / T  # inf for e.g. T = 1e-300, timeout = 1e300: refused like any other excess
    steps = int(round(ratio)) if math.isfinite(ratio) else None
    need = math.inf if steps is None else mission_memory_bytes(steps, n_sops)
    if need <= MAX_MISSION_BYTES:
        return
    per_step = mission_memory_bytes(1, n_sops) - mission_memory_bytes(0, n_sops)
    largest = (MAX_MISSION_BYTES - mission_memory_bytes(0, n_sops)) // per_step
    shown = "over 1e308" if steps is None else f"{steps:,}"
    raise ConfigError(path, f"{shown} steps of T = {T:g} s would make one mission with {n_sops} unknown SOPs "
                      f"allocate {_bytes(need)} of noise and records before its first step (limit "
                      f"{_bytes(MAX_MISSION_BYTES)}); the largest accepted timeout for this scenario is "
                      f"{largest * T:,.6g} s", timeout if value is dataclasses.MISSING else value)


def particle_memory_bytes(n_particles: int, n_sops: int) -> int:
    """Bytes the RBPF's particle arrays take within a step, for ``n_particles`` particles and ``n_sops`` SOPs.

    :data:`RBPF_PARTICLE_ARRAYS` float64 arrays of shape (N, 6 + 4m): each particle's mean over the
    joint state (13), its moved and resampled copies and the per-particle innovations
    (:mod:`momp_opt.estimation.rbpf`). The shared covariance, (6 + 4m)^2, is left out.

    Parameters
    ----------
    n_particles : int
        N, the most particles the filter holds (``max(particles, initial_particles)``).
    n_sops : int
        m, the number of unknown SOPs.

    Returns
    -------
    int
    """
    return RBPF_PARTICLE_ARRAYS * 8 * int(n_particles) * (6 + 4 * int(n_sops))


def check_particle_memory(rbpf: RBPFSettings, n_sops: int, path: str = "estimator.rbpf") -> None:
    """Refuse a particle count whose arrays (:func:`particle_memory_bytes`) exceed :data:`MAX_PARTICLE_BYTES`.

    The filter starts with ``max(particles, initial_particles)`` particles; the error names whichever
    field that is.

    Raises
    ------
    ConfigError
        Naming ``path.particles`` (or ``path.initial_particles``), the value, the memory needed and the
        largest accepted count for this scenario.
    """
    field, count = ("initial_particles", rbpf.initial_particles) if rbpf.initial_particles > rbpf.particles \
        else ("particles", rbpf.particles)
    need = particle_memory_bytes(count, n_sops)
    if need <= MAX_PARTICLE_BYTES:
        return
    largest = MAX_PARTICLE_BYTES // particle_memory_bytes(1, n_sops)
    digits = len(str(count))
    shown = f"{count:,}" if digits <= 30 else f"an integer of {digits:,} digits"
    raise ConfigError(f"{path}.{field}", f"{shown} particles over the {6 + 4 * n_sops}-number state of {n_sops} "
                      f"unknown SOPs would hold {_bytes(need if need < 2**1000 else math.inf)} of particle arrays "
                      f"(limit {_bytes(MAX_PARTICLE_BYTES)}, config.MAX_PARTICLE_BYTES); the largest accepted "
                      f"count for this scenario is {largest:,}", count if digits <= 30 else dataclasses.MISSING)


def _integer(value: Any, path: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(path, "must be an integer", value)
    if value < minimum:
        raise ConfigError(path, f"must be >= {minimum}", value)
    return int(value)


def _boolean(value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(path, "must be true or false", value)
    return value


def _choice(value: Any, path: str, choices: Sequence[str]) -> str:
    if value not in choices:
        raise ConfigError(path, f"must be one of {list(choices)}", value)
    return value


def _grid_size(n_accel: int, n_heading: int, accel_path: str, heading_path: str) -> None:
    """The grid (n_accel - 1) x n_heading + 1 stays within :data:`MAX_GRID_CANDIDATES` (error on the larger factor)."""
    candidates = (n_accel - 1) * n_heading + 1
    if candidates > MAX_GRID_CANDIDATES:
        where, value = (accel_path, n_accel) if n_accel - 1 > n_heading else (heading_path, n_heading)
        raise ConfigError(where, f"the grid (n_accel - 1) x n_heading + 1 = {candidates:,} candidates exceeds "
                          f"the limit of {MAX_GRID_CANDIDATES:,}", value)


def _vector(value: Any, path: str, length: int) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or any(
        isinstance(v, bool) or not isinstance(v, (int, float)) for v in value
    ):
        raise ConfigError(path, f"must be a list of {length} numbers", value)
    arr = np.asarray(value, dtype=float)
    if arr.shape != (length,):
        raise ConfigError(path, f"must have length {length}, has {arr.size}", value)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(path, "must be finite", value)
    return arr


def _covariance(table: Mapping[str, Any], path: str, dim: int) -> np.ndarray:
    """Read ``prior_covariance`` (full matrix) or ``prior_covariance_diag`` (its diagonal)."""
    has_full = "prior_covariance" in table
    has_diag = "prior_covariance_diag" in table
    if has_full == has_diag:
        raise ConfigError(
            f"{path}.prior_covariance",
            "give exactly one of 'prior_covariance' (matrix) or 'prior_covariance_diag'",
        )
    if has_diag:
        diag = _vector(table["prior_covariance_diag"], f"{path}.prior_covariance_diag", dim)
        if np.any(diag < 0):
            raise ConfigError(f"{path}.prior_covariance_diag", "variances must be non-negative", list(diag))
        cov = np.diag(diag)
        where = f"{path}.prior_covariance_diag"
    else:
        raw = table["prior_covariance"]
        where = f"{path}.prior_covariance"
        if not isinstance(raw, (list, tuple)) or len(raw) != dim:
            raise ConfigError(where, f"must be a {dim}x{dim} matrix (list of {dim} rows)", raw)
        cov = np.vstack([_vector(row, f"{where}[{i}]", dim) for i, row in enumerate(raw)])
        if not np.allclose(cov, cov.T, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(cov).max())):
            raise ConfigError(where, "must be symmetric", raw)
    eig_min = float(np.linalg.eigvalsh(cov).min())
    if eig_min < -1e-12 * max(1.0, float(np.abs(cov).max())):
        raise ConfigError(where, f"must be positive semi-definite (smallest eigenvalue {eig_min:.3g})")
    if not np.all(np.diag(cov) > 0):
        raise ConfigError(where, "every prior variance must be positive (an unknown state needs a prior)")
    return cov


def _clock(table: Mapping[str, Any], path: str) -> ClockSpec:
    return ClockSpec(
        h0=_real(_take(table, "clock_h0", path), f"{path}.clock_h0", nonnegative=True),
        h_minus2=_real(_take(table, "clock_h_minus2", path), f"{path}.clock_h_minus2", nonnegative=True),
    )


def _parse_sop(table: Any, path: str, *, anchor: bool, default_name: str) -> SOPSpec:
    allowed = {"name", "state", "clock_h0", "clock_h_minus2", "measurement_variance"}
    if not anchor:
        allowed |= {"prior_covariance", "prior_covariance_diag"}
    _check_keys(table, allowed, path)
    name = _take(table, "name", path, default_name)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{path}.name", "must be a non-empty string", name)
    return SOPSpec(
        name=name,
        state=_vector(_take(table, "state", path), f"{path}.state", 4),
        clock=_clock(table, path),
        measurement_variance=_real(
            _take(table, "measurement_variance", path), f"{path}.measurement_variance", positive=True
        ),
        prior_covariance=None if anchor else _covariance(table, path, 4),
    )


def _parse_planner(table: Any, path: str) -> PlannerSettings:
    defaults = PlannerSettings()
    _check_keys(table, {f.name for f in dataclasses.fields(PlannerSettings)}, path)
    caps = _take(table, "speed_cap_strategies", path, list(defaults.speed_cap_strategies))
    if not isinstance(caps, (list, tuple)) or any(c not in STRATEGIES for c in caps):
        raise ConfigError(
            f"{path}.speed_cap_strategies", f"must be a list drawn from {list(STRATEGIES.names())}", caps
        )
    policy = _take(table, "infeasible_policy", path, defaults.infeasible_policy)
    if policy not in INFEASIBLE_POLICIES:
        raise ConfigError(f"{path}.infeasible_policy", f"must be one of {list(INFEASIBLE_POLICIES)}", policy)
    weight_mode = _take(table, "weight_mode", path, defaults.weight_mode)
    if weight_mode not in WEIGHT_MODES:
        raise ConfigError(f"{path}.weight_mode", f"must be one of {list(WEIGHT_MODES)}", weight_mode)
    n_accel = _integer(_take(table, "n_accel", path, defaults.n_accel), f"{path}.n_accel", 2)
    n_heading = _integer(_take(table, "n_heading", path, defaults.n_heading), f"{path}.n_heading", 3)
    _grid_size(n_accel, n_heading, f"{path}.n_accel", f"{path}.n_heading")
    return PlannerSettings(
        n_accel=n_accel,
        n_heading=n_heading,
        speed_cap_strategies=tuple(caps),
        naive_declare_radius=_real(
            _take(table, "naive_declare_radius", path, defaults.naive_declare_radius),
            f"{path}.naive_declare_radius",
            positive=True,
        ),
        infeasible_policy=policy,
        stop_inflation=_at_least_one(
            _take(table, "stop_inflation", path, defaults.stop_inflation), f"{path}.stop_inflation"
        ),
        move_block=_integer(_take(table, "move_block", path, defaults.move_block), f"{path}.move_block", 1),
        weight_mode=weight_mode,
        weight_width=_real(
            _take(table, "weight_width", path, defaults.weight_width), f"{path}.weight_width", positive=True
        ),
        nlp=_parse_nlp(table.get("nlp", {}), f"{path}.nlp"),
        scp=_parse_scp(table.get("scp", {}), f"{path}.scp"),
        long_horizon=_parse_long_horizon(table.get("long_horizon", {}), f"{path}.long_horizon"),
        rollout=_parse_rollout(table.get("rollout", {}), f"{path}.rollout"),
        planned_arrival=_parse_planned_arrival(table.get("planned_arrival", {}), f"{path}.planned_arrival"),
    )


def _coarse_grid(value: Any, path: str) -> tuple[int, int]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
        raise ConfigError(path, "must be a list [n_accel, n_heading] of two integers", value)
    n_accel = _integer(value[0], f"{path}[0]", 2)
    n_heading = _integer(value[1], f"{path}[1]", 3)
    _grid_size(n_accel, n_heading, f"{path}[0]", f"{path}[1]")
    return n_accel, n_heading


def _terminal_cost(value: Any, path: str) -> tuple[float, float, float, float]:
    """``planner.rollout.terminal_cost``: four finite coefficients (a fitted intercept may be negative)."""
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 4:
        raise ConfigError(path, "must be a list of four numbers [c_1, c_distance, c_info, c_saturated]", value)
    out = tuple(_real(c, f"{path}[{i}]") for i, c in enumerate(value))
    for i, c in enumerate(out):
        if abs(c) > 1e6:
            raise ConfigError(f"{path}[{i}]", "must lie within [-1e6, 1e6] s", c)
    return out  # type: ignore[return-value]


def _parse_nlp(table: Any, path: str) -> NLPSettings:
    """``[planner.nlp]``: :class:`NLPSettings`, every field checked, errors naming ``planner.nlp.<field>``."""
    d = NLPSettings()
    _check_keys(table, {f.name for f in dataclasses.fields(NLPSettings)}, path)
    max_iter, capped = table.get("max_iter"), table.get("accept_capped")  # None (asdict): the default
    return NLPSettings(
        n_starts=_integer(_take(table, "n_starts", path, d.n_starts), f"{path}.n_starts", 1),
        warm_grid_starts=_integer(_take(table, "warm_grid_starts", path, d.warm_grid_starts),
                                  f"{path}.warm_grid_starts", 0),
        coarse_grid=_coarse_grid(_take(table, "coarse_grid", path, list(d.coarse_grid)), f"{path}.coarse_grid"),
        hessian=_choice(_take(table, "hessian", path, d.hessian), f"{path}.hessian", NLP_HESSIANS),
        warm_start=_boolean(_take(table, "warm_start", path, d.warm_start), f"{path}.warm_start"),
        max_iter=None if max_iter is None else _integer(max_iter, f"{path}.max_iter", 1),
        accept_capped=None if capped is None else _boolean(capped, f"{path}.accept_capped"),
        jit=_boolean(_take(table, "jit", path, d.jit), f"{path}.jit"),
    )


def _parse_scp(table: Any, path: str) -> SCPSettings:
    """``[planner.scp]``: :class:`SCPSettings`, every field checked, errors naming ``planner.scp.<field>``."""
    d = SCPSettings()
    _check_keys(table, {f.name for f in dataclasses.fields(SCPSettings)}, path)
    radius = table.get("init_radius")  # None (asdict): the default
    return SCPSettings(
        n_starts=_integer(_take(table, "n_starts", path, d.n_starts), f"{path}.n_starts", 1),
        coarse_grid=_coarse_grid(_take(table, "coarse_grid", path, list(d.coarse_grid)), f"{path}.coarse_grid"),
        warm_start=_boolean(_take(table, "warm_start", path, d.warm_start), f"{path}.warm_start"),
        backend=_choice(_take(table, "backend", path, d.backend), f"{path}.backend", SCP_BACKENDS),
        max_iter=_integer(_take(table, "max_iter", path, d.max_iter), f"{path}.max_iter", 1),
        init_radius=None if radius is None else _real(radius, f"{path}.init_radius", positive=True),
        min_radius=_real(_take(table, "min_radius", path, d.min_radius), f"{path}.min_radius", nonnegative=True),
        ftol_abs=_real(_take(table, "ftol_abs", path, d.ftol_abs), f"{path}.ftol_abs", nonnegative=True),
        ftol_rel=_real(_take(table, "ftol_rel", path, d.ftol_rel), f"{path}.ftol_rel", nonnegative=True),
    )


def _real_readers(table: Any, path: str, defaults: Any) -> tuple[Callable[[str], float], Callable[[str], float]]:
    """``(positive, nonnegative)``: read field ``name`` of ``table`` (default from ``defaults``) as a real
    number > 0 or >= 0, errors naming ``path.name``."""

    def positive(name: str) -> float:
        return _real(_take(table, name, path, getattr(defaults, name)), f"{path}.{name}", positive=True)

    def nonnegative(name: str) -> float:
        return _real(_take(table, name, path, getattr(defaults, name)), f"{path}.{name}", nonnegative=True)

    return positive, nonnegative


def _parse_long_horizon(table: Any, path: str) -> LongHorizonSettings:
    """``[planner.long_horizon]``: :class:`LongHorizonSettings`, every field checked, errors naming the field."""
    d = LongHorizonSettings()
    _check_keys(table, {f.name for f in dataclasses.fields(LongHorizonSettings)}, path)

    pos, nonneg = _real_readers(table, path, d)

    def optional(name: str) -> float | None:
        value = table.get(name)
        return None if value is None else _real(value, f"{path}.{name}", positive=True)

    horizon, block = pos("horizon"), pos("block")
    if horizon < block or abs(round(horizon / block) * block - horizon) > 1e-9 * horizon:
        raise ConfigError(f"{path}.horizon", f"must be a positive multiple of block = {block} s", horizon)
    if horizon / block > 400:
        raise ConfigError(f"{path}.horizon", f"at most 400 blocks of {block} s", horizon)
    margin = nonneg("arrival_margin")
    if margin >= 1.0:
        raise ConfigError(f"{path}.arrival_margin", "must be below 1", margin)
    return LongHorizonSettings(
        objective=_choice(_take(table, "objective", path, d.objective), f"{path}.objective", LONG_HORIZON_OBJECTIVES),
        horizon=horizon, block=block, replan=pos("replan"),
        sub_blocks=_integer(_take(table, "sub_blocks", path, d.sub_blocks), f"{path}.sub_blocks", 1),
        solver=_choice(_take(table, "solver", path, d.solver), f"{path}.solver", LONG_HORIZON_SOLVERS),
        qpsol=_choice(_take(table, "qpsol", path, d.qpsol), f"{path}.qpsol", LONG_HORIZON_QPSOLS),
        transcription=_choice(_take(table, "transcription", path, d.transcription), f"{path}.transcription",
                              LONG_HORIZON_TRANSCRIPTIONS),
        max_iter=_integer(_take(table, "max_iter", path, d.max_iter), f"{path}.max_iter", 1),
        nlp_starts=_integer(_take(table, "nlp_starts", path, d.nlp_starts), f"{path}.nlp_starts", 0),
        uncertainty_weight=nonneg("uncertainty_weight"), terminal_weight=nonneg("terminal_weight"),
        softness=pos("softness"), replan_distance=optional("replan_distance"), via_offset=pos("via_offset"),
        loiter_radius=optional("loiter_radius"), reach_interval=pos("reach_interval"),
        best_effort_margin=nonneg("best_effort_margin"), arrival_horizon=pos("arrival_horizon"),
        arrival_radius=optional("arrival_radius"), arrival_margin=margin,
        inform_distance_weight=nonneg("inform_distance_weight"), sop_clearance=nonneg("sop_clearance"),
    )


def _parse_planned_arrival(table: Any, path: str) -> PlannedArrivalSettings:
    """``[planner.planned_arrival]``: :class:`PlannedArrivalSettings`, every field checked, errors naming the field.

    That ``block`` and ``replan`` are multiples of ``scenario.T`` is checked when the planner is built.
    """
    d = PlannedArrivalSettings()
    _check_keys(table, {f.name for f in dataclasses.fields(PlannedArrivalSettings)}, path)
    pos, nonneg = _real_readers(table, path, d)
    starts = _integer(_take(table, "starts", path, d.starts), f"{path}.starts", 0)
    if starts > 64:
        raise ConfigError(f"{path}.starts", "at most 64 (each is an NLP solve per search)", starts)
    iterations = _integer(_take(table, "iterations", path, d.iterations), f"{path}.iterations", 1)
    if iterations > 10_000:
        raise ConfigError(f"{path}.iterations", "at most 10,000", iterations)
    tours = _integer(_take(table, "tours", path, d.tours), f"{path}.tours", 0)
    if tours > 64:
        raise ConfigError(f"{path}.tours", "at most 64 (each is a simulated mission and an NLP solve)", tours)
    return PlannedArrivalSettings(block=pos("block"), starts=starts, iterations=iterations, replan=nonneg("replan"),
                                  omega=pos("omega"), tours=tours)


def _parse_rollout(table: Any, path: str) -> RolloutSettings:
    """``[planner.rollout]``: :class:`RolloutSettings`, every field checked, errors naming the field."""
    d = RolloutSettings()
    _check_keys(table, {f.name for f in dataclasses.fields(RolloutSettings)}, path)

    pos, nonneg = _real_readers(table, path, d)

    candidates = _take(table, "candidates", path, list(d.candidates))
    if (isinstance(candidates, (str, bytes)) or not isinstance(candidates, Sequence)
            or any(c not in ROLLOUT_CANDIDATES for c in candidates) or len(set(candidates)) != len(candidates)):
        raise ConfigError(f"{path}.candidates", f"must be a list of distinct names from {list(ROLLOUT_CANDIDATES)}",
                          candidates)
    mix = _take(table, "mix_weights", path, list(d.mix_weights))
    if isinstance(mix, (str, bytes)) or not isinstance(mix, Sequence) or len(mix) > 16:
        raise ConfigError(f"{path}.mix_weights", "must be a list of at most 16 positive numbers", mix)
    mix = tuple(_real(w, f"{path}.mix_weights[{i}]", positive=True) for i, w in enumerate(mix))
    if "mix" in candidates and not mix:
        raise ConfigError(f"{path}.mix_weights", "must be non-empty when candidates has \"mix\"", list(mix))
    z = _take(table, "safeguard_z", path, d.safeguard_z)
    # inf is the documented "never deviate"; any other value must be a finite non-negative number
    z = math.inf if isinstance(z, float) and z == math.inf else _real(z, f"{path}.safeguard_z", nonnegative=True)
    scenarios = _integer(_take(table, "scenarios", path, d.scenarios), f"{path}.scenarios", 2)
    if scenarios > 256:
        raise ConfigError(f"{path}.scenarios", "at most 256 (each scenario is a stacked rollout per candidate)",
                          scenarios)
    horizon = pos("horizon")
    if horizon > 10_000.0:
        raise ConfigError(f"{path}.horizon", "at most 10,000 s", horizon)
    arrival_horizon = nonneg("arrival_horizon")
    if arrival_horizon > 10_000.0:
        raise ConfigError(f"{path}.arrival_horizon", "at most 10,000 s", arrival_horizon)
    stride = _integer(_take(table, "stride", path, d.stride), f"{path}.stride", 1)
    if stride > 100:
        raise ConfigError(f"{path}.stride", "at most 100 steps", stride)
    epoch = _integer(_take(table, "epoch_steps", path, d.epoch_steps), f"{path}.epoch_steps", 1)
    if epoch > 100_000:
        raise ConfigError(f"{path}.epoch_steps", "at most 100,000 steps", epoch)
    seed = _integer(_take(table, "seed", path, d.seed), f"{path}.seed", 0)
    if seed >= 2**63:
        raise ConfigError(f"{path}.seed", "must be below 2**63", seed)
    draws = _take(table, "draws", path, d.draws)
    if draws not in ROLLOUT_DRAWS:
        raise ConfigError(f"{path}.draws", f"must be one of {list(ROLLOUT_DRAWS)}", draws)
    arrival_mode = _take(table, "arrival_mode", path, d.arrival_mode)
    if arrival_mode not in ROLLOUT_ARRIVAL_MODES:
        raise ConfigError(f"{path}.arrival_mode", f"must be one of {list(ROLLOUT_ARRIVAL_MODES)}", arrival_mode)
    terminal_horizon = nonneg("terminal_horizon")
    if terminal_horizon > 10_000.0:
        raise ConfigError(f"{path}.terminal_horizon", "at most 10,000 s", terminal_horizon)
    tours = _integer(_take(table, "arrival_tours", path, d.arrival_tours), f"{path}.arrival_tours", 1)
    if tours > 64:
        raise ConfigError(f"{path}.arrival_tours", "at most 64 (each tour length is a stacked rollout per scenario)",
                          tours)
    detours = _take(table, "arrival_detours", path, list(d.arrival_detours))
    if isinstance(detours, (str, bytes)) or not isinstance(detours, Sequence) or len(detours) > 8:
        raise ConfigError(f"{path}.arrival_detours", "must be a list of at most 8 fractions in (0, 1)", detours)
    detours = tuple(_real(f, f"{path}.arrival_detours[{i}]", positive=True) for i, f in enumerate(detours))
    for i, f in enumerate(detours):
        if f >= 1.0:
            raise ConfigError(f"{path}.arrival_detours[{i}]", "must be below 1 (a fraction of the remaining time)", f)
    return RolloutSettings(
        epoch_steps=epoch, scenarios=scenarios, horizon=horizon, stride=stride,
        coarse_grid=_coarse_grid(_take(table, "coarse_grid", path, list(d.coarse_grid)), f"{path}.coarse_grid"),
        candidates=tuple(candidates), mix_weights=mix, safeguard_z=z, wrong_penalty=nonneg("wrong_penalty"),
        timeout_penalty=nonneg("timeout_penalty"),
        terminal_cost=_terminal_cost(_take(table, "terminal_cost", path, list(d.terminal_cost)),
                                     f"{path}.terminal_cost"),
        arrival=_boolean(_take(table, "arrival", path, d.arrival), f"{path}.arrival"), seed=seed,
        arrival_horizon=arrival_horizon, arrival_w2=nonneg("arrival_w2"), draws=draws,
        arrival_mode=arrival_mode, arrival_tours=tours, terminal_horizon=terminal_horizon,
        arrival_time_weight=nonneg("arrival_time_weight"), arrival_detours=detours,
        arrival_incumbent=_boolean(_take(table, "arrival_incumbent", path, d.arrival_incumbent),
                                   f"{path}.arrival_incumbent"),
        arrival_planned=_boolean(_take(table, "arrival_planned", path, d.arrival_planned),
                                 f"{path}.arrival_planned"),
    )


def _at_least_one(value: Any, path: str) -> float:
    x = _real(value, path, positive=True)
    if x < 1.0:
        raise ConfigError(path, "must be >= 1 (an inflation can only make the test more conservative)", value)
    return x


def _settings_table(table: Any, cls: type, path: str) -> Any:
    """The defaults of settings dataclass ``cls`` once ``table`` is checked to be a table of its fields."""
    if not isinstance(table, Mapping):
        raise ConfigError(path, "must be a table", table)
    _check_keys(table, {f.name for f in dataclasses.fields(cls)}, path)
    return cls()


def _parse_stopping(table: Any, path: str, alpha: float | None = None) -> StoppingSettings:
    """``[stopping]``: :class:`StoppingSettings`, every field checked, errors naming ``stopping.<field>``.

    ``alpha`` (``mission.alpha``, when known) bounds ``level``.
    """
    d = _settings_table(table, StoppingSettings, path)
    level = _real(_take(table, "level", path, d.level), f"{path}.level", nonnegative=True)
    if level >= 1.0 or (alpha is not None and level > alpha):
        raise ConfigError(f"{path}.level", "must be in [0, mission.alpha] (0: mission.alpha)", level)
    return StoppingSettings(
        level=level,
        rule=_choice(_take(table, "rule", path, d.rule), f"{path}.rule", STOP_RULES),
        confirm_steps=_integer(_take(table, "confirm_steps", path, d.confirm_steps), f"{path}.confirm_steps", 1),
        spending_interval=_integer(_take(table, "spending_interval", path, d.spending_interval),
                                   f"{path}.spending_interval", 1),
    )


def _parse_estimator(table: Any, path: str) -> EstimatorSettings:
    _check_keys(table, {"kind", "iterations", *ESTIMATOR_SUBTABLES}, path)
    kind = _take(table, "kind", path, "ekf")
    if kind not in ESTIMATOR_KINDS:
        raise ConfigError(f"{path}.kind", f"must be one of {list(ESTIMATOR_KINDS)}", kind)
    iterations = _integer(_take(table, "iterations", path, 20), f"{path}.iterations", 1)
    return EstimatorSettings(kind=kind, iterations=iterations, gsf=_parse_gsf(table.get("gsf", {}), f"{path}.gsf"),
                             rbpf=_parse_rbpf(table.get("rbpf", {}), f"{path}.rbpf"),
                             smoother=_parse_smoother(table.get("smoother", {}), f"{path}.smoother"))


def _parse_smoother(table: Any, path: str) -> SmootherSettings:
    """``[estimator.smoother]``: :class:`SmootherSettings`, every field checked, errors naming its field."""
    d = _settings_table(table, SmootherSettings, path)
    min_interval = _real(_take(table, "min_interval", path, d.min_interval), f"{path}.min_interval", positive=True)
    interval = _real(_take(table, "interval", path, d.interval), f"{path}.interval", nonnegative=True)
    interval_from = _real(_take(table, "interval_from", path, d.interval_from), f"{path}.interval_from",
                          nonnegative=True)
    for name, value in (("min_interval", min_interval), ("interval", interval), ("interval_from", interval_from)):
        if value > 1e6:
            raise ConfigError(f"{path}.{name}", "at most 1e6 s", value)
    iterations = _integer(_take(table, "max_iterations", path, d.max_iterations), f"{path}.max_iterations", 1)
    if iterations > 1000:
        raise ConfigError(f"{path}.max_iterations", "at most 1000", iterations)
    return SmootherSettings(
        trigger=_choice(_take(table, "trigger", path, d.trigger), f"{path}.trigger", SMOOTHER_TRIGGERS),
        min_interval=min_interval, interval=interval, interval_from=interval_from,
        at_end=_boolean(_take(table, "at_end", path, d.at_end), f"{path}.at_end"),
        max_iterations=iterations,
        tolerance=_real(_take(table, "tolerance", path, d.tolerance), f"{path}.tolerance", positive=True),
        restart=_choice(_take(table, "restart", path, d.restart), f"{path}.restart", SMOOTHER_RESTARTS),
    )


def _parse_rbpf(table: Any, path: str) -> RBPFSettings:
    """``[estimator.rbpf]``: :class:`RBPFSettings`, every field checked, errors naming ``estimator.rbpf.<field>``."""
    d = _settings_table(table, RBPFSettings, path)
    threshold = _real(_take(table, "resample_threshold", path, d.resample_threshold), f"{path}.resample_threshold",
                      positive=True)
    if threshold > 1.0:
        raise ConfigError(f"{path}.resample_threshold", "must be in (0, 1]: a fraction of the particle count",
                          threshold)
    discount = _real(_take(table, "discount", path, d.discount), f"{path}.discount", positive=True)
    if not 0.5 <= discount <= 1.0:
        raise ConfigError(f"{path}.discount", "must be in [0.5, 1] (1: plain resampling, no move)", discount)
    confidence = _real(_take(table, "confidence", path, d.confidence), f"{path}.confidence", positive=True)
    if not 0.5 <= confidence < 1.0:
        raise ConfigError(f"{path}.confidence", "must be in [0.5, 1)", confidence)
    return RBPFSettings(
        particles=_integer(_take(table, "particles", path, d.particles), f"{path}.particles", 10),
        initial_particles=_integer(_take(table, "initial_particles", path, d.initial_particles),
                                   f"{path}.initial_particles", 0),
        resample_threshold=threshold, discount=discount, confidence=confidence,
        move=_choice(_take(table, "move", path, d.move), f"{path}.move", RBPF_MOVES),
        mh_scale=_real(_take(table, "mh_scale", path, d.mh_scale), f"{path}.mh_scale", positive=True),
    )


def _odd_split(value: Any, path: str) -> int:
    n = _integer(value, path, 1)
    if n % 2 == 0 or n > 9:
        raise ConfigError(path, "must be an odd number of components from 1 to 9", value)
    return n


def _parse_gsf(table: Any, path: str) -> GSFSettings:
    """``[estimator.gsf]``: :class:`GSFSettings`, every field checked, errors naming ``estimator.gsf.<field>``."""
    d = _settings_table(table, GSFSettings, path)
    spread = _real(_take(table, "split_spread", path, d.split_spread), f"{path}.split_spread", positive=True)
    if spread >= 1.0:
        raise ConfigError(f"{path}.split_spread", "must be in (0, 1): a fraction of the prior's standard deviation",
                          spread)
    floor = _real(_take(table, "weight_floor", path, d.weight_floor), f"{path}.weight_floor", nonnegative=True)
    if floor >= 1.0:
        raise ConfigError(f"{path}.weight_floor", "must be in [0, 1)", floor)
    iterations = _integer(_take(table, "iterations", path, d.iterations), f"{path}.iterations", 1)
    second_order = _boolean(_take(table, "second_order", path, d.second_order), f"{path}.second_order")
    if second_order and iterations != 1:  # the second-order terms are of the expansion at the prior mean
        raise ConfigError(f"{path}.second_order", "needs estimator.gsf.iterations = 1", second_order)
    return GSFSettings(
        sop_split=_odd_split(_take(table, "sop_split", path, d.sop_split), f"{path}.sop_split"),
        uav_split=_odd_split(_take(table, "uav_split", path, d.uav_split), f"{path}.uav_split"),
        split_spread=spread,
        weight_floor=floor,
        merge_threshold=_real(_take(table, "merge_threshold", path, d.merge_threshold), f"{path}.merge_threshold",
                              nonnegative=True),
        merge_interval=_integer(_take(table, "merge_interval", path, d.merge_interval), f"{path}.merge_interval", 1),
        max_components=_integer(_take(table, "max_components", path, d.max_components), f"{path}.max_components",
                                1),
        jacobians=_choice(_take(table, "jacobians", path, d.jacobians), f"{path}.jacobians", GSF_JACOBIANS),
        collapse_nonlinearity=_real(_take(table, "collapse_nonlinearity", path, d.collapse_nonlinearity),
                                    f"{path}.collapse_nonlinearity", nonnegative=True),
        iterations=iterations,
        second_order=second_order,
        adaptive_split=_boolean(_take(table, "adaptive_split", path, d.adaptive_split), f"{path}.adaptive_split"),
        split_threshold=_split_threshold(_take(table, "split_threshold", path, d.split_threshold),
                                         f"{path}.split_threshold"),
        split_components=_adaptive_split_count(_take(table, "split_components", path, d.split_components),
                                               f"{path}.split_components"),
        max_split_depth=_integer(_take(table, "max_split_depth", path, d.max_split_depth), f"{path}.max_split_depth",
                                 1),
    )


def _split_threshold(value: Any, path: str) -> float:
    """``estimator.gsf.split_threshold``: a positive number of noise standard deviations, or ``inf`` (never split)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(path, "must be a number (inf: never split)", value)
    try:
        x = float(value)
    except OverflowError:  # a TOML integer beyond any float
        raise ConfigError(path, "must be a positive number or inf (this integer is beyond any float)") from None
    if math.isnan(x) or x <= 0.0:  # 0 would split every component at every update, to max_components
        raise ConfigError(path, "must be positive (a nonlinearity in noise standard deviations), or inf to "
                          "never split", value)
    return x


def _adaptive_split_count(value: Any, path: str) -> int:
    n = _integer(value, path, 3)
    if n % 2 == 0 or n > 9:
        raise ConfigError(path, "must be an odd number of children from 3 to 9", value)
    return n


def scenario_from_dict(raw: Mapping[str, Any], source: str = "") -> Scenario:
    """Validate a parsed TOML document and build a :class:`Scenario`.

    Parameters
    ----------
    raw : mapping
        The document, with tables ``scenario``, ``mission``, ``uav``, ``anchor``, ``sop``
        (array of tables) and optionally ``planner`` and ``estimator``.
    source : str
        Where it came from, kept for provenance.

    Raises
    ------
    ConfigError
        On the first problem found, naming the field and the value.
    """
    _check_keys(raw, {"scenario", "mission", "uav", "anchor", "sop", "planner", "estimator", "stopping"}, "")
    sc = _take(raw, "scenario", "")
    _check_keys(sc, {"name", "T", "timeout", "speed_of_light", "pv_noise_model", "description"}, "scenario")
    name = _take(sc, "name", "scenario")
    if not isinstance(name, str) or not name:
        raise ConfigError("scenario.name", "must be a non-empty string", name)
    T = _real(_take(sc, "T", "scenario"), "scenario.T", positive=True)
    timeout = _real(_take(sc, "timeout", "scenario"), "scenario.timeout", positive=True)
    if timeout < T:
        raise ConfigError("scenario.timeout", f"must be at least one step T={T}", timeout)
    c = _real(_take(sc, "speed_of_light", "scenario", SPEED_OF_LIGHT), "scenario.speed_of_light", positive=True)
    pv_model = _take(sc, "pv_noise_model", "scenario", "continuous")
    if pv_model not in PV_NOISE_MODELS:
        raise ConfigError("scenario.pv_noise_model", f"must be one of {list(PV_NOISE_MODELS)}", pv_model)
    if "description" in sc and not isinstance(sc["description"], str):
        raise ConfigError("scenario.description", "must be a string", sc["description"])

    ms = _take(raw, "mission", "")
    _check_keys(ms, {"waypoint", "d", "alpha"}, "mission")
    alpha = _real(_take(ms, "alpha", "mission"), "mission.alpha", positive=True)
    if alpha >= 1:
        raise ConfigError("mission.alpha", "must lie in (0, 1)", alpha)

    uav = _take(raw, "uav", "")
    _check_keys(
        uav,
        {"state", "prior_covariance", "prior_covariance_diag", "clock_h0", "clock_h_minus2",
         "v_max", "a_max", "q_a", "q_theta"},
        "uav",
    )

    sop_tables = _take(raw, "sop", "")
    if not isinstance(sop_tables, list):
        raise ConfigError("sop", "must be an array of tables ([[sop]])", sop_tables)
    if len(sop_tables) < 1:
        raise ConfigError("sop", "at least one unknown SOP is required", sop_tables)
    if len(sop_tables) > MAX_SOPS:
        raise ConfigError("sop", f"{len(sop_tables)} unknown SOPs; at most {MAX_SOPS} (every step updates a "
                          "(6 + 4m)^2 covariance)", len(sop_tables))
    check_mission_memory(T, timeout, len(sop_tables))

    anchor_table = _take(raw, "anchor", "")
    scenario = Scenario(
        name=name,
        T=T,
        timeout=timeout,
        waypoint=_vector(_take(ms, "waypoint", "mission"), "mission.waypoint", 2),
        d=_real(_take(ms, "d", "mission"), "mission.d", positive=True),
        alpha=alpha,
        v_max=_real(_take(uav, "v_max", "uav"), "uav.v_max", positive=True),
        a_max=_real(_take(uav, "a_max", "uav"), "uav.a_max", positive=True),
        q_a=_real(_take(uav, "q_a", "uav"), "uav.q_a", nonnegative=True),
        q_theta=_real(_take(uav, "q_theta", "uav"), "uav.q_theta", nonnegative=True),
        uav_state=_vector(_take(uav, "state", "uav"), "uav.state", 6),
        uav_prior_covariance=_covariance(uav, "uav", 6),
        uav_clock=_clock(uav, "uav"),
        anchor=_parse_sop(anchor_table, "anchor", anchor=True, default_name="anchor"),
        sops=tuple(
            _parse_sop(t, f"sop[{i}]", anchor=False, default_name=f"sop{i + 1}") for i, t in enumerate(sop_tables)
        ),
        speed_of_light=c,
        pv_noise_model=pv_model,
        planner=_parse_planner(raw.get("planner", {}), "planner"),
        estimator=_parse_estimator(raw.get("estimator", {}), "estimator"),
        stopping=_parse_stopping(raw.get("stopping", {}), "stopping", alpha),
        source=source,
    )
    check_particle_memory(scenario.estimator.rbpf, len(scenario.sops))
    return scenario


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario TOML file.

    Parameters
    ----------
    path : str or Path
        A file such as ``configs/paper_sim.toml``.

    Returns
    -------
    Scenario

    Raises
    ------
    ConfigError
        If the file is missing, is not valid TOML, or any field is invalid.
    """
    return scenario_from_dict(load_toml(path), source=str(path))


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file into a dict, with a :class:`ConfigError` if it is missing or malformed."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(FILE_FIELD, "is a directory, not a TOML file", str(p))
    if not p.is_file():
        raise ConfigError(FILE_FIELD, "file not found", str(p))
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(FILE_FIELD, f"cannot be read: {exc.strerror}", str(p)) from exc
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(FILE_FIELD, f"is not UTF-8 text (TOML must be UTF-8; byte {exc.start} is "
                          f"0x{data[exc.start]:02x})", str(p)) from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(FILE_FIELD, f"not valid TOML: {exc}", str(p)) from exc
    except RecursionError:  # tomllib parses nested arrays recursively: a few hundred levels exhaust the stack
        depth, line, key = deepest_nesting(text)
        where = f"line {line}" + (f" ({key})" if key else "")
        raise ConfigError(FILE_FIELD, f"{where}: arrays or inline tables nested {depth:,} levels deep, too deep to "
                          "read (no field nests more than 3)", str(p)) from None


def deepest_nesting(text: str) -> tuple[int, int, str]:
    """Where a TOML document's arrays and inline tables nest deepest, for the error of a document too deep to parse.

    A plain scan of the brackets outside strings and comments (so it never recurses).

    Parameters
    ----------
    text : str
        A TOML document (or a single TOML value).

    Returns
    -------
    depth : int
        The deepest nesting of ``[``/``{`` within one value (a table header counts 1).
    line : int
        The 1-based line where that depth is first reached.
    key : str
        The dotted key of the value there (its ``[table]`` header and key), or ``""`` if none is found.
    """
    depth = best = 0
    line = best_line = 1
    table = key = best_key = ""
    line_start, i, n = 0, 0, len(text)
    while i < n:
        c = text[i]
        if c == "\n":
            line, line_start = line + 1, i + 1
        elif c == "#":
            end = text.find("\n", i)
            i = n if end < 0 else end
            continue
        elif c in "\"'":
            quote = c * 3 if text.startswith(c * 3, i) else c
            j = i + len(quote)
            while j < n and not text.startswith(quote, j):
                j += 2 if c == '"' and text[j] == "\\" else 1
            line += text.count("\n", i, j)
            i = j + len(quote)
            continue
        elif c in "[{":
            if depth == 0 and c == "[" and not text[line_start:i].strip():  # a [table] or [[table]] header
                end = text.find("\n", i)
                table, key = text[i:n if end < 0 else end].split("#")[0].strip().strip("[]").strip(), ""
            depth += 1
            if depth > best:
                best, best_line, best_key = depth, line, key
        elif c in "]}":
            depth = max(depth - 1, 0)
        elif c == "=" and depth == 0:
            key = text[line_start:i].strip()
            key = f"{table}.{key}" if table else key
        i += 1
    return best, best_line, best_key


SCENARIO_TABLES = ("scenario", "mission", "uav", "anchor", "planner", "estimator", "stopping")


def set_field(doc: dict[str, Any], dotted: str, value: Any, where: str | None = None) -> None:
    """Set ``table.field``, ``sop[i].field`` or ``sop.field`` (every SOP) in a scenario document.

    The document is validated afterwards by :func:`scenario_from_dict` like any file, so a wrong
    value is reported with its field path there.

    Parameters
    ----------
    doc : dict
        A parsed scenario TOML document, modified in place.
    dotted : str
        E.g. ``planner.stop_inflation``, ``planner.nlp.max_iter``, ``sop[0].measurement_variance``.
    value : Any
    where : str, optional
        Field path to name in errors (default ``dotted``).
    """
    where = where or dotted
    head, _, key = dotted.partition(".")
    sub, _, leaf = key.partition(".")
    if ((head == "planner" and sub in PLANNER_SUBTABLES) or (head == "estimator" and sub in ESTIMATOR_SUBTABLES)) \
            and leaf and "." not in leaf:  # planner.nlp.max_iter, estimator.gsf.sop_split
        doc.setdefault(head, {}).setdefault(sub, {})[leaf] = value
        return
    if not key or "." in key:
        raise ConfigError(where, "must be <table>.<field>, e.g. planner.stop_inflation")
    if head == "sop" or head.startswith("sop["):
        sops = doc.get("sop", [])
        if not isinstance(sops, list) or not all(isinstance(t, dict) for t in sops):
            raise ConfigError("sop", "must be an array of tables ([[sop]])", type(sops).__name__)
        if head == "sop":
            targets = sops
        else:
            index = head[4:-1].strip()
            # digits only: Python would read sop[-1] as the last SOP, and the index names a position
            if not head.endswith("]") or not (index.isascii() and index.isdigit()) or int(index) >= len(sops):
                valid = f"sop[0] to sop[{len(sops) - 1}]" if sops else "none"
                raise ConfigError(where, f"no such SOP {head}: the scenario has {len(sops)} ({valid})")
            targets = [sops[int(index)]]
        for t in targets:
            t[key] = value
        return
    if head not in SCENARIO_TABLES:
        raise ConfigError(where, f"unknown scenario table (choose from {[*SCENARIO_TABLES, 'sop[i]']})", head)
    doc.setdefault(head, {})[key] = value


def parse_assignment(text: str) -> tuple[str, Any]:
    """``"planner.n_accel=10"`` -> ``("planner.n_accel", 10)``: the value is read as a TOML value.

    A value that is not valid TOML (``estimator.kind=ukf``) is taken as a string, so quoting is
    only needed where a string would otherwise read as a number or boolean.
    """
    dotted, eq, raw = text.partition("=")
    dotted, raw = dotted.strip(), raw.strip()
    if not eq or not dotted or not raw:
        raise ConfigError("--set", "must be <table>.<field>=<value>, e.g. planner.n_accel=10", text)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    except RecursionError:  # see load_toml; the value itself is not shown (it may be megabytes)
        raise ConfigError(f"--set {dotted}", f"the value nests arrays {deepest_nesting(raw)[0]:,} levels deep, too "
                          "deep to read (no field nests more than 3)") from None
    return dotted, value


def load_scenario_with(path: str | Path, assignments: Sequence[str] = ()) -> Scenario:
    """Load a scenario file with ``--set``-style overrides applied before validation.

    Parameters
    ----------
    path : str or Path
    assignments : sequence of str
        ``table.field=value`` strings (:func:`parse_assignment`), applied in order.

    Raises
    ------
    ConfigError
        Naming the file, the override or the field.
    """
    return scenario_from_dict(apply_assignments(load_toml(path), assignments), source=str(path))


def apply_assignments(doc: dict[str, Any], assignments: Sequence[str]) -> dict[str, Any]:
    """``--set``-style ``table.field=value`` strings applied, in order, to a scenario document (in place).

    Raises
    ------
    ConfigError
        Naming the override or the field.
    """
    for text in assignments:
        dotted, value = parse_assignment(text)
        set_field(doc, dotted, value, where=f"--set {dotted}")
    return doc


def scenario_to_dict(scenario: Scenario) -> dict[str, Any]:
    """The TOML document of a scenario: ``scenario_from_dict(scenario_to_dict(s))`` rebuilds ``s``.

    Plain Python types only (lists and floats), so the result can be written as JSON or TOML and
    hashed (:func:`momp_opt.study.spec.config_hash`). Covariances are written in full. The solver
    tables ``planner.nlp`` / ``planner.scp`` hold only the fields that differ from their defaults
    (and are left out when none does), so the document, hence the config hash, of a scenario on the
    default solver settings is the one it had before those tables existed.
    """

    def sop(s: SOPSpec) -> dict[str, Any]:
        out: dict[str, Any] = {"name": s.name, "state": s.state.tolist(), "clock_h0": s.clock.h0,
                               "clock_h_minus2": s.clock.h_minus2, "measurement_variance": s.measurement_variance}
        if s.prior_covariance is not None:
            out["prior_covariance"] = s.prior_covariance.tolist()
        return out

    planner = dataclasses.asdict(scenario.planner)
    planner["speed_cap_strategies"] = list(planner["speed_cap_strategies"])
    for key in PLANNER_SUBTABLES:  # only the fields set away from their defaults (see the docstring)
        planner.pop(key)
        sub = getattr(scenario.planner, key)
        changed = {f.name: list(v) if isinstance(v, tuple) else v
                   for f in dataclasses.fields(sub) if (v := getattr(sub, f.name)) != getattr(type(sub)(), f.name)}
        if changed:
            planner[key] = changed
    estimator = {"kind": scenario.estimator.kind, "iterations": scenario.estimator.iterations}
    for key in ESTIMATOR_SUBTABLES:  # as the planner's sub-tables: only fields away from their defaults
        sub = getattr(scenario.estimator, key)
        changed = {f.name: v for f in dataclasses.fields(sub)
                   if (v := getattr(sub, f.name)) != getattr(type(sub)(), f.name)}
        if changed:
            estimator[key] = changed
    extra: dict[str, Any] = {}
    stopping = {f.name: v for f in dataclasses.fields(StoppingSettings)
                if (v := getattr(scenario.stopping, f.name)) != getattr(StoppingSettings(), f.name)}
    if stopping:  # written only away from the paper's rule, so existing config hashes stand
        extra["stopping"] = stopping
    return {
        "scenario": {"name": scenario.name, "T": scenario.T, "timeout": scenario.timeout,
                     "speed_of_light": scenario.speed_of_light, "pv_noise_model": scenario.pv_noise_model},
        "mission": {"waypoint": scenario.waypoint.tolist(), "d": scenario.d, "alpha": scenario.alpha},
        "uav": {"state": scenario.uav_state.tolist(), "prior_covariance": scenario.uav_prior_covariance.tolist(),
                "clock_h0": scenario.uav_clock.h0, "clock_h_minus2": scenario.uav_clock.h_minus2,
                "v_max": scenario.v_max, "a_max": scenario.a_max, "q_a": scenario.q_a, "q_theta": scenario.q_theta},
        "anchor": sop(scenario.anchor),
        "sop": [sop(s) for s in scenario.sops],
        "planner": planner,
        "estimator": estimator,
        **extra,
    }
