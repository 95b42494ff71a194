"""Balanced work units (issue 34, item 4): the cost model, the LPT partition and what it must not change.

:func:`momp_opt.study.make_units` splits each cell's missions into lockstep batches of mixed
strategies so that W workers finish together (:mod:`momp_opt.study.balance`). Checked here: the
units cover every pending mission exactly once and respect ``batch_size``; the partition has the
LPT property on the cost model and the units come longest first; the predicted makespan is at the
ideal share and below that of the old split (one batch per strategy per worker); each mission's
result is bit for bit the one it has in a single batch of all missions; and a sweep's stored rows
(read back in the store's order) do not depend on the worker count.
"""

from __future__ import annotations

import math
from collections import Counter

import pytest
from conftest import PAPER_SIM, same_bits

from momp_opt.config import STRATEGY_NAMES, load_scenario, load_scenario_with
from momp_opt.mission.lockstep import run_lockstep
from momp_opt.study import ResultStore, mission_key, run_sweep, single_cell_sweep, sweep_from_dict
from momp_opt.study.balance import (
    BALANCE_TOLERANCE,
    BATCH_STEP_MS,
    MissionCost,
    balance,
    batch_length,
    chunks,
    deal_load,
    expected_steps,
    lpt_makespan,
    lpt_order,
    mission_cost,
    partition,
    unit_cost,
)
from momp_opt.study.units import execute_unit, make_units, plan_units

#: A short, coarse variant of the paper scenario (40 steps): declarations at different steps and
#: timeouts, so missions leave their batch mid-flight.
SHORT = ["scenario.timeout=4", "mission.waypoint=[30.0, 20.0]", "mission.d=100.0", "planner.n_accel=5",
         "planner.n_heading=16"]
#: Fields that measure time rather than compute a result.
TIMING = {"wall_time", "finished_at", "replan_median_ms", "smoother_median_ms", "smoother_max_ms", "code_version"}


def _old_split(spec, workers: int) -> list[list[tuple[str, int]]]:
    """The split before issue 34: per strategy, a multiple of ``workers`` batches of equal size."""
    by_strategy: dict[str, list[tuple[str, int]]] = {}
    for _, s, seed in spec.tasks():
        by_strategy.setdefault(s, []).append((s, seed))
    units = []
    for tasks in by_strategy.values():
        n_units = workers * -(-len(tasks) // (workers * spec.batch_size))
        size = max(1, -(-len(tasks) // n_units))
        units += [tasks[i : i + size] for i in range(0, len(tasks), size)]
    return units


def _untimed(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in TIMING}


def _predicted(scenario, missions) -> float:
    return unit_cost([mission_cost(scenario, s) for s, _ in missions])


# ------------------------------------------------------------------ the cost model


def test_expected_steps_follow_the_strategies():
    sc = load_scenario(PAPER_SIM)
    K = sc.n_steps
    naive, momp, adaptive = (expected_steps(sc, s) for s in ("naive", "momp", "adaptive"))
    assert momp == K  # the timeout: every MOMP mission of the paper scenario runs to it
    assert naive == pytest.approx((math.hypot(400, 200) / 20 + 20 / 5) / 0.1)  # the straight flight
    assert naive < adaptive < momp and adaptive == pytest.approx((naive + K) / 2)
    assert expected_steps(sc, "some-plugin") == K  # unknown strategies: the upper bound
    short = load_scenario_with(PAPER_SIM, SHORT)
    assert all(expected_steps(short, s) <= short.n_steps for s in STRATEGY_NAMES)
    # J2 over every feasible candidate (adaptive) costs more per step than J1 (naive) or pruned J2 (momp)
    costs = {s: mission_cost(sc, s) for s in STRATEGY_NAMES}
    assert costs["adaptive"].per_step > max(costs["naive"].per_step, costs["momp"].per_step)
    assert mission_cost(sc, "some-plugin").per_step == max(c.per_step for c in costs.values())


def test_unit_cost_pays_the_fixed_part_once_per_batch():
    a, b = MissionCost(2000, 0.02), MissionCost(300, 0.03)
    assert unit_cost([]) == 0.0
    assert unit_cost([a]) == pytest.approx(BATCH_STEP_MS * 2000 + 40)
    assert unit_cost([a, b]) == pytest.approx(BATCH_STEP_MS * 2000 + 40 + 9)  # b rides in a's batch
    assert unit_cost([a, b]) < unit_cost([a]) + unit_cost([b])


def test_a_batch_lasts_until_its_longest_mission():
    """The more missions that may time out, the likelier the batch runs to the timeout."""
    sc = load_scenario(PAPER_SIM)
    naive, momp = mission_cost(sc, "naive"), mission_cost(sc, "momp")
    assert batch_length([momp]) == sc.n_steps == batch_length([naive, momp])
    assert batch_length([naive]) == pytest.approx(naive.steps + 0.018 * (sc.n_steps - naive.steps))
    lengths = [batch_length([naive] * n) for n in (1, 20, 100, 1000)]
    assert lengths == sorted(lengths) and lengths[-1] == pytest.approx(sc.n_steps)
    assert naive.mean_steps == pytest.approx(batch_length([naive]))
    assert naive.work == pytest.approx(naive.per_step * naive.mean_steps)


# ------------------------------------------------------------------ the partition


def _check_partition(costs: list[MissionCost], members: list[list[int]], capacity: int) -> str:
    """Which of the two partitions of :mod:`momp_opt.study.balance` ``members`` is, with its property.

    ``"dealt"`` (LPT): every unit opened by one of the longest missions, and each later mission
    went to a least-loaded unit. Then a unit's load (:func:`deal_load`) less the work of its last
    mission was at most the least load at that time, hence at most the least final load; its last
    mission's work is at most the largest of its later missions'. ``"cut"``: consecutive runs of the
    longest-first order, of sizes differing by at most one.
    """
    n_units = len(members)
    as_sets = sorted(map(sorted, members))
    if as_sets == sorted(partition(costs, n_units, capacity)):
        seeds = set(lpt_order(costs)[:n_units])
        assert all(len(seeds & set(m)) == 1 for m in members)
        loads = [deal_load([costs[i] for i in m]) for m in members]
        for m, load in zip(members, loads, strict=True):
            later = [costs[i].work for i in m if i not in seeds]
            if later:
                assert load - max(later) <= min(loads) * (1 + 1e-12)
        return "dealt"
    assert as_sets == sorted(chunks(costs, n_units, capacity))
    rank = {i: r for r, i in enumerate(lpt_order(costs))}
    runs = sorted(sorted(rank[i] for i in m) for m in members)
    assert all(r[-1] - r[0] == len(r) - 1 for r in runs) and max(map(len, runs)) - min(map(len, runs)) <= 1
    return "cut"


@pytest.mark.parametrize("runs", [1, 5, 20, 250])
@pytest.mark.parametrize("workers", [1, 2, 3, 8])
def test_units_cover_every_mission_once_with_the_lpt_property(runs, workers):
    sc = load_scenario(PAPER_SIM)
    spec = single_cell_sweep(sc, ["naive", "momp", "adaptive"], range(runs), batch_size=60)
    planned = plan_units(spec, spec.tasks(), workers=workers)
    units = [u for u, _ in planned]
    keys = [k for u in units for k, _, _ in u.missions]
    assert Counter(keys) == Counter(mission_key(c.config_hash, s, seed) for c, s, seed in spec.tasks())
    assert all(u.lockstep and 1 <= len(u.missions) <= 60 for u in units)
    task_index = {mission_key(c.config_hash, s, seed): i for i, (c, s, seed) in enumerate(spec.tasks())}
    for u in units:  # a unit's missions keep their order in the sweep
        assert [task_index[k] for k, _, _ in u.missions] == sorted(task_index[k] for k, _, _ in u.missions)
    predicted = [c for _, c in planned]
    assert predicted == sorted(predicted, reverse=True)  # handed out longest first (LPT)
    for u, c in planned:
        assert c == pytest.approx(_predicted(sc, [(s, seed) for _, s, seed in u.missions]))
    costs = [mission_cost(sc, s) for _, s, _ in spec.tasks()]
    _check_partition(costs, [[task_index[k] for k, _, _ in u.missions] for u in units], 60)
    makespan = lpt_makespan(predicted, workers)
    n_min = -(-spec.n_missions // 60)
    assert n_min <= len(units) <= n_min + 4 * workers + 1  # never tiny batches: at most a few units per worker
    # within BALANCE_TOLERANCE of the best split into n_min .. n_min + 4 W units of either kind
    alternatives = [lpt_makespan([unit_cost([costs[i] for i in m]) for m in split(costs, u, 60)], workers)
                    for u in range(n_min, min(spec.n_missions, n_min + 4 * workers) + 1)
                    for split in (partition, chunks)]
    assert makespan <= (1 + BALANCE_TOLERANCE) * min(alternatives)
    if spec.n_missions >= 20 * workers:  # enough missions per worker: they finish together
        assert makespan <= (1 + 2 * BALANCE_TOLERANCE) * sum(predicted) / workers
    old = [_predicted(sc, m) for m in _old_split(spec, workers)]
    assert makespan <= lpt_makespan(old, workers) * 1.01  # not worse than one batch per strategy and worker

def test_benchmark_split_one_unit_per_worker_and_better_than_before():
    """The 60 missions of ``momp study benchmark-executors --runs 20``: one mixed batch per worker."""
    sc = load_scenario(PAPER_SIM)
    spec = single_cell_sweep(sc, ["naive", "momp", "adaptive"], range(20))
    one = make_units(spec, spec.tasks(), workers=1)
    assert len(one) == 1 and len(one[0].missions) == 60
    two = make_units(spec, spec.tasks(), workers=2)
    assert [Counter(s for _, s, _ in u.missions) for u in two] == [Counter(momp=10, adaptive=10, naive=10)] * 2
    new = [_predicted(sc, [(s, seed) for _, s, seed in u.missions]) for u in two]
    old = [_predicted(sc, m) for m in _old_split(spec, 2)]
    assert lpt_makespan(new, 2) < 0.85 * lpt_makespan(old, 2)


def test_partition_and_balance_edge_cases():
    costs = [MissionCost(10, 1.0)] * 5
    assert partition(costs, 5, 1) == [[0], [1], [2], [3], [4]]
    with pytest.raises(ValueError):
        partition(costs, 2, 2)  # 5 missions do not fit in 2 units of 2
    with pytest.raises(ValueError):
        partition(costs, 6, 5)
    plan = balance([], 2, 100)
    assert plan.units == () and plan.makespan == 0.0
    plan = balance([[MissionCost(5, 1.0)], [MissionCost(50, 1.0)], []], 4, 100)  # groups of one stay one unit
    assert [g for g, _ in plan.units] == [1, 0] and plan.costs[0] > plan.costs[1]
    assert balance([costs], 3, 100) == balance([costs], 3, 100)  # deterministic


def test_several_cells_and_cells_without_lockstep():
    """Lockstep cells split into mixed-strategy units; a cell without lockstep support flies one mission per unit."""
    doc = {"sweep": {"name": "t", "scenario": str(PAPER_SIM), "strategies": ["naive", "momp", "adaptive"],
                     "estimators": ["ekf", "ukf"], "seeds": {"start": 0, "count": 7},
                     "vary": {"scenario": {"timeout": [4.0, 20.0]}}}}
    spec = sweep_from_dict(doc)
    assert len(spec.cells) == 4
    for workers in (1, 2, 5):
        planned = plan_units(spec, spec.tasks(), workers=workers)
        units = [u for u, _ in planned]
        keys = [k for u in units for k, _, _ in u.missions]
        assert Counter(keys) == Counter(mission_key(c.config_hash, s, seed) for c, s, seed in spec.tasks())
        assert [c for _, c in planned] == sorted((c for _, c in planned), reverse=True)
        for u in units:
            assert len({k.split(":")[0] for k, _, _ in u.missions}) == 1  # never two cells in one batch
            if u.scenario.estimator.kind == "ukf":
                assert not u.lockstep and len(u.missions) == 1
            else:
                assert u.lockstep
        ekf_units = [u for u in units if u.scenario.estimator.kind == "ekf"]
        assert any(len({s for _, s, _ in u.missions}) == 3 for u in ekf_units)  # strategies share batches


# ------------------------------------------------------------------ results do not change


@pytest.mark.parametrize("estimator", ["ekf", "gsf"])
def test_split_units_fly_every_mission_as_one_batch_does(estimator):
    sc = load_scenario_with(PAPER_SIM, [f"estimator.kind={estimator}", *SHORT])
    spec = single_cell_sweep(sc, STRATEGY_NAMES, range(12 if estimator == "ekf" else 5))
    missions = [(s, seed) for _, s, seed in spec.tasks()]
    reference = dict(zip(missions, run_lockstep(sc, missions), strict=True))
    assert len({r.status for r in reference.values()}) > 1 and len({r.steps for r in reference.values()}) > 1
    fields = [f for f in next(iter(reference.values())).__dataclass_fields__ if f not in TIMING]
    (whole,) = make_units(spec, spec.tasks(), workers=1)
    rows = dict(zip(missions, execute_unit(whole), strict=True))
    for workers in (2, 3) if estimator == "ekf" else (2,):
        units = make_units(spec, spec.tasks(), workers=workers)
        assert len(units) > 1 and any(len({s for _, s, _ in u.missions}) > 1 for u in units)
        flown = []
        for u in units:
            batch = [(s, seed) for _, s, seed in u.missions]
            for m, res in zip(batch, run_lockstep(sc, batch), strict=True):
                differ = [f for f in fields if not same_bits(getattr(res, f), getattr(reference[m], f))]
                assert not differ, f"{m} in a unit of {len(batch)} ({workers} workers): {differ}"
            for (_, s, seed), out in zip(u.missions, execute_unit(u), strict=True):  # the engine's path
                ref = rows[(s, seed)]
                assert out.key == ref.key and same_bits(_untimed(out.row), _untimed(ref.row)), out.key
                assert same_bits(out.series, ref.series), out.key
            flown += batch
        assert sorted(flown) == sorted(missions)


def test_stored_rows_do_not_depend_on_the_worker_count(tmp_path):
    """What the store holds, read back in its order (cell, seed, strategy), is the same for 1 and 2 workers."""
    sc = load_scenario_with(PAPER_SIM, SHORT)
    spec = single_cell_sweep(sc, STRATEGY_NAMES, range(8), name="t")
    stored = {}
    for jobs in (1, 2):
        db = tmp_path / f"j{jobs}.sqlite"
        out = run_sweep(spec, store=db, jobs=jobs, progress=False)
        assert out.ran == spec.n_missions and out.errors == 0
        with ResultStore(db, create=False) as st:
            stored[jobs] = [_untimed(r) for r in st.missions(series=True)]
    assert [r["key"] for r in stored[1]] == [r["key"] for r in stored[2]]
    assert [(r["seed"], r["strategy"]) for r in stored[1]] == sorted((r["seed"], r["strategy"]) for r in stored[1])
    for a, b in zip(stored[1], stored[2], strict=True):
        assert same_bits(a, b), a["key"]
