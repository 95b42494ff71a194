"""Balanced work units: a cost model of lockstep batches, and a split of the missions into units
that W workers finish together (issue 34, item 4).

Cost model
----------
A lockstep batch (:func:`momp_opt.mission.lockstep.run_lockstep`) advances its active missions
together until the last one has ended. Each batch step costs a fixed part — the call overhead of
the stacked EKF, truth and grid search, paid once however many missions are stacked — plus a part
per active mission that depends on its strategy's planning problem. A unit therefore costs

    cost(unit) = A * H + sum_i B[s_i] * N_i        (:func:`unit_cost`, ms)

with ``A`` the fixed cost per batch step (:data:`BATCH_STEP_MS`), ``B[s]`` the cost per
mission-step of strategy ``s`` (:data:`MISSION_STEP_MS`), ``N_i`` the expected steps of mission
``i`` and ``H`` the batch's expected length, that of its longest mission (:func:`batch_length`). A
mission flown alone is the batch of one. Only ratios matter: the costs order and compare units.

Steps, a cheap model per strategy bounded by the timeout ``K = scenario.n_steps``
(:func:`expected_steps` gives ``E``, the steps of a mission that does not time out; a share ``p``
of them does, :data:`TIMEOUT_SHARE`, so ``N = E + p (K - E)``):

- ``momp``: ``K``, the upper bound. Plain MOMP keeps buying information with J2, and on the paper
  scenario 99.4 % of its missions run to the timeout.
- ``naive``: the straight flight to the waypoint at full speed, ``L / v_max + v_max / a_max``
  seconds (accelerate, cruise, brake; ``L`` the distance from the start to the waypoint): 264 steps
  on ``configs/paper_sim.toml`` (measured on seeds 0-19: 244-413, and one of the 20 times out;
  Table II's mean over 500 seeds, timeouts included, is 327; the model's ``N`` is 295).
- ``adaptive``: half-way between ``naive`` and ``K`` (it seeks information with the full J2 until
  (48) holds, then flies as naive): 1132 steps on the paper scenario (seeds 0-19: mean 1153,
  822-1437; Table II's mean over 500 seeds is 1138).
- any other strategy (a plugin): ``K``, at the dearest per-step cost.

A batch of n missions of one kind lasts ``E + (K - E) (1 - (1 - p)^n)``: the more of them, the
likelier one of them runs to the timeout (20 naive missions: 30 %; 100: 84 %).

Per-step costs: fitted as ``cpu = A * batch_steps + B[s] * mission_steps`` on lockstep batches of
1, 5, 20 and 40 missions of one strategy of the paper scenario (process CPU time, the least of 3
runs, 2-core machine shared with other jobs, commit 3794cdb): ``A`` 0.12-0.23 ms for every strategy,
``B`` 0.021 ms (MOMP: J2 pruned by the least-J1 bound), 0.025 ms (naive: J1 alone) and 0.042 ms
(adaptive: the full J2 over ~740 feasible candidates until (48) holds, then J1; an average over its
mission). ``A`` is 4-8 times any ``B``, so stacking missions of different strategies in one batch
pays it once for all: the naive and adaptive missions ride in the batch that MOMP keeps open to the
timeout anyway, and a batch of all 60 missions of ``momp study benchmark-executors --runs 20``
costs 2.7 s of CPU against 3.2 s for three batches of one strategy each.

Split (:func:`balance`)
-----------------------
Missions that can share a lockstep batch (one cell) form a group; a mission that cannot (no
lockstep support, or stored trajectories) is a group of one. A group split into u units (at most
``batch_size`` missions each) is partitioned one of two ways, whichever gives the least predicted
makespan:

- dealt (:func:`partition`, LPT): missions in order of decreasing expected steps (then decreasing
  work ``B N``, then their order in the sweep); the u longest open one unit each, and every later
  one goes to the unit of least load (:func:`deal_load`) with room. Each unit holds a share of
  every strategy, so a mission that runs to the timeout lengthens no batch that MOMP does not keep
  open anyway.
- cut (:func:`chunks`): the same order cut into u consecutive runs of near-equal size, so short
  missions share short batches: fewer batch steps in all, the better split when a group needs
  several full batches anyway. With fewer than two units per worker it must be predicted
  :data:`CUT_MARGIN` faster, as a short batch held open by one mission that runs to the timeout
  then has nothing to absorb it.

Groups start with the fewest units their ``batch_size`` allows. Then, as long as the predicted
makespan — the units handed out longest first to the first free worker, :func:`lpt_makespan` —
is more than :data:`BALANCE_TOLERANCE` above a lower bound (the least total cost over the workers,
or the dearest mission alone), the group holding the costliest unit is split into one more unit,
up to a few units per worker beyond the fewest; the split of least predicted makespan wins, the
fewest units on a tie. Every extra unit adds the fixed cost ``A * H`` of one more batch, so a
small Monte Carlo gets one unit per worker, and a large sweep keeps its full-size batches. The
executors hand units out in this order, longest first: the local pool as workers become free (a
window of one unit per worker), Dask by priority.
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

from momp_opt.config import Scenario

#: ``A``: fixed cost of one lockstep batch step, in ms (the stacked EKF, truth and grid-search calls;
#: fitted as in the module docstring).
BATCH_STEP_MS = 0.16

#: ``B[s]``: cost per active mission per batch step, in ms. Naive plans with J1 alone; MOMP with J2
#: pruned by the least-J1 bound (w1 > 0); adaptive MOMP with the full J2 over ~740 feasible
#: candidates (w1 = 0) until (48) holds, then J1: its figure is the average over its mission. Fitted
#: from the CPU time of batches of one strategy on ``configs/paper_sim.toml`` (module docstring).
MISSION_STEP_MS: dict[str, float] = {"naive": 0.025, "momp": 0.021, "adaptive": 0.042}

#: ``p[s]``: the share of missions of ``s`` that run to the timeout, from Table II (500 seeds of the
#: paper scenario, ``docs/results/table2.md``): naive 1.8 %, adaptive 1.4 %, MOMP 99.4 % (taken as 1).
TIMEOUT_SHARE: dict[str, float] = {"naive": 0.018, "momp": 1.0, "adaptive": 0.014}

#: Stop splitting once the predicted makespan is within this fraction of its lower bound (the least
#: total cost shared out over the workers, or the dearest mission alone).
BALANCE_TOLERANCE = 0.05

#: Batches of like-length missions (:func:`chunks`) replace the dealt ones (:func:`partition`) of a
#: group split into fewer than two units per worker only when predicted this much faster: a dealt
#: unit holds a share of every strategy, so one mission that runs to the timeout lengthens no batch
#: that MOMP does not keep open anyway, whereas a short batch of a cut may be held open by one such
#: mission, and with few units per worker nothing else absorbs it.
CUT_MARGIN = 0.02


@dataclass(frozen=True)
class MissionCost:
    """The cost model's view of one mission.

    Attributes
    ----------
    steps : float
        ``E``: its steps when it does not time out (:func:`expected_steps`).
    per_step : float
        ``B``: its cost per step (ms).
    timeout : float
        ``K``: its timeout step.
    timeout_share : float
        ``p``: the chance that it runs to the timeout.
    """

    steps: float
    per_step: float
    timeout: float = math.inf
    timeout_share: float = 0.0

    @property
    def mean_steps(self) -> float:
        """Its expected steps, timeouts included: ``E + p (K - E)``."""
        return self.steps + self.timeout_share * (self.timeout - self.steps) if self.timeout_share else self.steps

    @property
    def work(self) -> float:
        """``B`` times its expected steps: what it adds to a batch that runs at least as long (ms)."""
        return self.per_step * self.mean_steps


def expected_steps(scenario: Scenario, strategy: str) -> float:
    """Steps of a mission of ``strategy`` that does not time out (the cheap model of the module docstring), <= K."""
    K = float(scenario.n_steps)
    if strategy == "momp":
        return K
    distance = math.dist(scenario.uav_state[:2], scenario.waypoint)
    naive = min(K, max(1.0, (distance / scenario.v_max + scenario.v_max / scenario.a_max) / scenario.T))
    if strategy == "naive":
        return naive
    if strategy == "adaptive":
        return 0.5 * (naive + K)
    return K


def mission_cost(scenario: Scenario, strategy: str) -> MissionCost:
    """:class:`MissionCost` of a mission of ``strategy`` on ``scenario``."""
    per_step = MISSION_STEP_MS.get(strategy, max(MISSION_STEP_MS.values()))
    return MissionCost(expected_steps(scenario, strategy), per_step, float(scenario.n_steps),
                       TIMEOUT_SHARE.get(strategy, 1.0))


def batch_length(costs: Sequence[MissionCost]) -> float:
    """Expected steps of a lockstep batch of ``costs``: the expected longest of its missions.

    Per kind of mission (same ``E``, ``K`` and ``p``; n of them): ``E + (K - E) (1 - (1 - p)^n)``,
    the chance that one of them runs to the timeout; the batch's is the largest over its kinds. A
    single mission's is its :attr:`MissionCost.mean_steps`.
    """
    if len(costs) == 1:
        return costs[0].mean_steps
    kinds = Counter((c.steps, c.timeout, c.timeout_share) for c in costs)
    return max((E + (K - E) * (1.0 - (1.0 - p) ** n) if p else E for (E, K, p), n in kinds.items()), default=0.0)


def unit_cost(costs: Sequence[MissionCost]) -> float:
    """Predicted cost of flying ``costs`` as one lockstep batch: ``A * batch_length + sum of work`` (ms)."""
    if not costs:
        return 0.0
    return BATCH_STEP_MS * batch_length(costs) + sum(c.work for c in costs)


def deal_load(costs: Sequence[MissionCost]) -> float:
    """The load :func:`partition` deals by: ``A`` times the longest expected steps of the unit, plus its work."""
    return BATCH_STEP_MS * max((c.mean_steps for c in costs), default=0.0) + sum(c.work for c in costs)


def lpt_order(costs: Sequence[MissionCost]) -> list[int]:
    """Indices of ``costs`` longest first: decreasing expected steps, then decreasing work, then index."""
    return sorted(range(len(costs)), key=lambda i: (-costs[i].mean_steps, -costs[i].work, i))


def _check_split(n: int, n_units: int, capacity: int) -> int:
    """``n``, once ``n`` missions are known to fit ``n_units`` units of at most ``capacity`` (else ValueError)."""
    if not 1 <= n_units <= max(n, 1):
        raise ValueError(f"n_units: must be in [1, {n}], got {n_units}")
    if n_units * capacity < n:
        raise ValueError(f"{n} missions do not fit in {n_units} units of {capacity}")
    return n


def partition(costs: Sequence[MissionCost], n_units: int, capacity: int) -> list[list[int]]:
    """LPT partition of one group's missions into ``n_units`` units of at most ``capacity`` missions.

    The ``n_units`` longest missions open one unit each; every later mission (no longer than any
    unit's first, so it adds only its work) goes to the unit of least :func:`deal_load` that has
    room, the lowest index on a tie. Returns the units' member indices, each in increasing order.
    """
    _check_split(len(costs), n_units, capacity)
    order = lpt_order(costs)
    members: list[list[int]] = [[i] for i in order[:n_units]]
    heap = [(deal_load([costs[i]]), u) for u, i in enumerate(order[:n_units]) if capacity > 1]
    heapq.heapify(heap)
    for i in order[n_units:]:
        load, u = heapq.heappop(heap)
        members[u].append(i)
        if len(members[u]) < capacity:
            heapq.heappush(heap, (load + costs[i].work, u))
    return [sorted(m) for m in members]


def chunks(costs: Sequence[MissionCost], n_units: int, capacity: int) -> list[list[int]]:
    """The longest-first order of ``costs`` cut into ``n_units`` consecutive units of near-equal size.

    Missions of like length share a batch, so short batches end early: the better split when a
    group needs several full batches anyway (the least total of batch lengths for its unit count).
    Returns the units' member indices, each in increasing order; the first ones are the larger.
    """
    n = _check_split(len(costs), n_units, capacity)
    order = lpt_order(costs)
    size, extra = divmod(n, n_units)
    out, start = [], 0
    for u in range(n_units):
        k = size + (u < extra)
        out.append(sorted(order[start : start + k]))
        start += k
    return out


def lpt_makespan(unit_costs: Sequence[float], workers: int) -> float:
    """Finish time of the last worker when units are handed out longest first to the first free worker."""
    loads = [0.0] * max(1, workers)
    for c in sorted(unit_costs, reverse=True):
        heapq.heapreplace(loads, loads[0] + c)
    return max(loads)


@dataclass(frozen=True)
class Plan:
    """The outcome of :func:`balance`: units as (group, member indices), longest first, and their costs."""

    units: tuple[tuple[int, tuple[int, ...]], ...]
    costs: tuple[float, ...]
    makespan: float
    workers: int

    @property
    def ideal_share(self) -> float:
        """Total predicted cost over the workers: the makespan of a perfect split of these units."""
        return sum(self.costs) / self.workers


def balance(groups: Sequence[Sequence[MissionCost]], workers: int, batch_size: int) -> Plan:
    """Split each group (missions that may share a lockstep batch) into units for ``workers`` workers.

    See the module docstring. A group of one mission stays one unit. Deterministic: the same groups,
    workers and batch size give the same plan.
    """
    if workers < 1 or batch_size < 1:
        raise ValueError(f"workers and batch_size must be positive, got {workers} and {batch_size}")
    groups = [list(g) for g in groups]
    n_units = [max(1, -(-len(g) // batch_size)) for g in groups]
    parts = {g: _costed(groups[g], partition(groups[g], n_units[g], batch_size) if n_units[g] > 1 else
                        [list(range(len(groups[g])))]) for g in range(len(groups)) if groups[g]}

    def makespan_with(g: int | None = None, part: list[tuple[list[int], float]] | None = None) -> float:
        return lpt_makespan([c for h, p in parts.items() for _, c in (part if h == g else p)], workers)

    def split(g: int) -> list[tuple[list[int], float]]:
        """The better (least predicted makespan) of the two partitions of group g into n_units[g] units."""
        dealt = _costed(groups[g], partition(groups[g], n_units[g], batch_size))
        cut = _costed(groups[g], chunks(groups[g], n_units[g], batch_size))
        margin = CUT_MARGIN if n_units[g] < 2 * workers else 1e-9
        return cut if makespan_with(g, cut) < makespan_with(g, dealt) * (1 - margin) else dealt

    # No split ends before the least total cost shared out (that of the fewest batches of like-length
    # missions, close to the least) nor before the dearest mission flown alone.
    fewest = [c for g, p in parts.items()
              for _, c in (p if n_units[g] == 1 else _costed(groups[g], chunks(groups[g], n_units[g], batch_size)))]
    bound = max(sum(fewest) / workers, max((unit_cost([c]) for g in parts for c in groups[g]), default=0.0))
    for g in parts:
        if 1 < n_units[g] < len(groups[g]):  # else both partitions are the same
            parts[g] = split(g)
    best = (makespan_with(), dict(parts))
    limit = sum(n_units) + 4 * workers  # never more than a few units per worker beyond the fewest
    while True:
        unit_costs = [c for p in parts.values() for _, c in p]
        makespan = lpt_makespan(unit_costs, workers)
        if makespan < best[0] * (1 - 1e-9):
            best = (makespan, dict(parts))
        if best[0] <= (1 + BALANCE_TOLERANCE) * bound or len(unit_costs) >= limit:
            break
        splittable = [(c, -g) for g, p in parts.items() for _, c in p if n_units[g] < len(groups[g])]
        if not splittable:
            break
        g = -max(splittable)[1]  # the group of the costliest unit that can still be split (lowest index on a tie)
        n_units[g] += 1
        parts[g] = split(g)
    units = [(g, tuple(m), c) for g, p in best[1].items() for m, c in p]
    units.sort(key=lambda u: (-u[2], u[0], u[1]))
    return Plan(tuple((g, m) for g, m, _ in units), tuple(c for _, _, c in units), best[0], workers)


def _costed(costs: list[MissionCost], members: list[list[int]]) -> list[tuple[list[int], float]]:
    return [(m, unit_cost([costs[i] for i in m])) for m in members]
