"""The record's per-step certified radius d*(k) is computed where it is read (issue 34, item 2).

The stopping rule needs only (48) and the certificate (42); d*(k) is a diagnostic of the record, so
:func:`momp_opt.mission.record.store_step` defers it and the first read of
``StepRecord.certified_radius`` computes every deferred row (:func:`certified_radii_of`: the mixtures
of one size in one stacked call). These tests hold it to the eager per-step value it replaced — one
call of :func:`momp_opt.criteria.certified_radius` per step, on the belief's position components —
bit for bit: in the record, in ``momp run``'s steps.csv, and through trimming, copying and the
deferred-bytes cap.
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
from conftest import PAPER_SIM, spd_with_eigs

from momp_opt import criteria
from momp_opt.cli import main
from momp_opt.config import load_scenario_with
from momp_opt.estimation.mixture import position_components
from momp_opt.io import write_csv
from momp_opt.mission import loop, record
from momp_opt.mission.record import allocate_record, certified_radii_of, certified_radius_of, trim_record

#: A near waypoint and a wide tolerance on a coarse grid (the near_sc of test_certified_radius_results),
#: as ``--set`` overrides so that ``momp run`` flies the same mission.
NEAR = ["scenario.timeout=12.0", "mission.waypoint=[30.0, 20.0]", "mission.d=100.0", "planner.n_accel=5",
        "planner.n_heading=16"]


def _near(estimator: str, *more: str):
    return load_scenario_with(PAPER_SIM, [*NEAR, f"estimator.kind={estimator}", *more])


def _bits(a) -> tuple:
    a = np.asarray(a, dtype=float)
    return a.shape, a.tobytes()


def _eager(sc, w, r, S) -> float:
    """d* as store_step computed it at every step before it was deferred: one direct call."""
    if criteria.is_particle_set(S):
        return criteria.particle_certified_radius(w, r, sc.waypoint, sc.alpha, sc.estimator.rbpf.confidence,
                                                  sc.planner.stop_inflation)
    return float(criteria.certified_radius(w, r, S, sc.waypoint, sc.alpha, sc.planner.stop_inflation))


def _fly(monkeypatch, sc, strategy, seed, **kw):
    """run_mission, with d* of every row store_step writes computed eagerly on the side (last write wins)."""
    eager: dict[int, float] = {}
    real = loop.store_step

    def spy(rec, k, t, x_true, bel, *args, scenario, **kwargs):
        eager[k] = _eager(scenario, *position_components(bel))
        return real(rec, k, t, x_true, bel, *args, scenario=scenario, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(loop, "store_step", spy)
        res = loop.run_mission(sc, strategy, seed, **kw)
    return res, np.array([eager[k] for k in range(res.record.t.size)])


def _random_mixture(rng, C, zero=0):
    w = rng.uniform(0.05, 1.0, C)
    w[:zero] = 0.0
    r = np.array([30.0, 20.0]) + rng.normal(0.0, 25.0, (C, 2))
    S = np.stack([spd_with_eigs(rng, rng.uniform(0.5, 400.0, 2)) for _ in range(C)])
    return w / w.sum(), r, S


# ------------------------------------------------------------------ the stacked call, synthetic


@pytest.mark.parametrize("alpha, kappa", [(0.05, 1.0), (0.05, 1.3), (1e-5, 1.0)])
def test_certified_radii_of_is_one_call_per_belief_bit_for_bit(alpha, kappa):
    """Mixtures of many sizes (weight-0 and non-finite components among them), Gaussians, a particle set."""
    sc = _near("gsf", f"mission.alpha={alpha}", f"planner.stop_inflation={kappa}")
    rng = np.random.default_rng(34)
    beliefs = [_random_mixture(rng, C, zero=int(rng.integers(0, 2)) * (C > 2))
               for C in (2, 2, 3, 5, 7, 8, 9, 9, 16, 17, 40, 3, 2, 8) for _ in range(2)]
    bad_w, bad_r, bad_S = _random_mixture(rng, 4)
    bad_r[1, 0] = np.nan
    beliefs.append((bad_w, bad_r, bad_S))  # a component in use with a NaN mean: NaN
    zero_w, zero_r, zero_S = _random_mixture(rng, 4, zero=1)
    zero_S[0] = np.nan  # garbage in a weight-0 slot changes nothing
    beliefs.append((zero_w, zero_r, zero_S))
    beliefs += [(np.ones(1), rng.normal(30.0, 30.0, (1, 2)), spd_with_eigs(rng, rng.uniform(1.0, 300.0, 2))[None])
                for _ in range(5)]
    beliefs.append((np.full(50, 0.02), rng.normal(30.0, 40.0, (50, 2)), np.zeros((50, 2, 2))))  # particles
    order = rng.permutation(len(beliefs))
    beliefs = [beliefs[i] for i in order]
    got = certified_radii_of(sc, beliefs)
    assert got.shape == (len(beliefs),)
    assert _bits(got) == _bits([certified_radius_of(sc, *b) for b in beliefs])
    assert _bits(got) == _bits([_eager(sc, *b) for b in beliefs])
    assert np.isnan(got).sum() == 1  # the NaN mean; the particle set's few particles may certify nothing (inf)
    # any subset, any order: a row's d* does not depend on the rows stacked with it
    sub = [beliefs[i] for i in rng.permutation(len(beliefs))[:9]]
    assert _bits(certified_radii_of(sc, sub)) == _bits([certified_radius_of(sc, *b) for b in sub])
    assert certified_radii_of(sc, []).shape == (0,)


# ------------------------------------------------------------------ missions


@pytest.mark.parametrize("estimator, strategy", [("gsf", "adaptive"), ("gsf", "naive"), ("gsf", "momp"),
                                                 ("ekf", "adaptive"), ("ieks", "adaptive"), ("ieks", "momp")])
def test_a_mission_record_d_star_is_the_eager_per_step_d_star(monkeypatch, estimator, strategy):
    sc = _near(estimator)
    res, eager = _fly(monkeypatch, sc, strategy, 1)
    rec = res.record
    assert rec.__dict__["_radius_deferred"], "store_step deferred nothing"
    assert _bits(rec.certified_radius) == _bits(eager)
    assert not rec.__dict__["_radius_deferred"]  # read once: computed and dropped
    assert np.isfinite(rec.certified_radius).all() and res.certified_radius == rec.certified_radius[-1]
    assert _bits(rec.as_columns()["certified_radius"]) == _bits(eager)


def test_the_mission_computes_only_the_result_d_star_until_the_record_is_read(monkeypatch):
    calls = []
    real = criteria.certified_radius

    def counted(*args, **kwargs):
        calls.append(np.shape(args[0]))
        return real(*args, **kwargs)

    monkeypatch.setattr(criteria, "certified_radius", counted)
    sc = _near("gsf")
    res = loop.run_mission(sc, "adaptive", 0)
    assert len(calls) == 1 and res.steps > 10  # the final belief's d*, for the result
    assert res.record.certified_radius.size == res.steps + 1
    stacked, single = [c for c in calls[1:] if len(c) == 2], [c for c in calls[1:] if len(c) == 1]
    assert stacked and len({c[1] for c in stacked}) == len(stacked)  # one stacked call per mixture size
    assert sum(c[0] for c in stacked) + len(single) == res.steps + 1  # every row once
    n = len(calls)
    assert np.isfinite(res.record.certified_radius).all() and len(calls) == n  # a second read computes nothing
    assert loop.run_mission(sc, "adaptive", 0, record=False).certified_radius == res.certified_radius


def test_the_deferred_bytes_cap_computes_early_with_the_same_bits(monkeypatch):
    sc = _near("gsf")
    ref = loop.run_mission(sc, "adaptive", 2).record.certified_radius
    monkeypatch.setattr(record, "DEFERRED_RADIUS_BYTES", 20_000)  # a few steps' mixtures
    res = loop.run_mission(sc, "adaptive", 2)
    assert res.record.__dict__["_radius_deferred_bytes"] <= 20_000
    assert _bits(res.record.certified_radius) == _bits(ref)


def test_momp_run_steps_csv_carries_the_eager_d_star(tmp_path, monkeypatch):
    """steps.csv of ``momp run --out``, byte for byte the file its rows give with the eager d* column."""
    out = tmp_path / "run"
    argv = ["run", str(PAPER_SIM), "--strategy", "adaptive", "--seed", "3", "--estimator", "gsf", "--out", str(out)]
    for a in NEAR:
        argv += ["--set", a]
    assert main(argv) == 0
    res, eager = _fly(monkeypatch, _near("gsf"), "adaptive", 3)
    cols = {**res.record.as_columns(), "certified_radius": eager}
    write_csv(tmp_path / "expected.csv", [{k: float(v[i]) for k, v in cols.items()} for i in range(eager.size)])
    assert (out / "steps.csv").read_bytes() == (tmp_path / "expected.csv").read_bytes()


# ------------------------------------------------------------------ the record's mechanics


def _deferred_record(sc, rows=6, seed=0):
    rng = np.random.default_rng(seed)
    rec = allocate_record(rows, sc.n_sops)
    beliefs = []
    for k in range(rows):
        if k % 3 == 0:  # a Gaussian row: d* of the row's estimate and position_cov
            w, r, S = np.ones(1), rng.normal(30.0, 20.0, (1, 2)), spd_with_eigs(rng, rng.uniform(1.0, 90.0, 2))[None]
            rec.estimate[k, :2], rec.position_cov[k] = r[0], S[0]
            rec.defer_certified_radius(k, sc)
        else:
            w, r, S = _random_mixture(rng, 3 + k % 2)
            rec.defer_certified_radius(k, sc, (w, r, S))
        beliefs.append((w, r, S))
    return rec, np.array([_eager(sc, *b) for b in beliefs]), beliefs


def test_trim_copy_pickle_and_assignment_keep_the_deferred_rows_right():
    sc = _near("gsf")
    rec, eager, beliefs = _deferred_record(sc)
    beliefs[1][1][:] = 0.0  # the caller's arrays change afterwards: the record kept copies
    short = trim_record(rec, 4)
    assert len(short.__dict__["_radius_deferred"]) == 4
    assert _bits(short.certified_radius) == _bits(eager[:4])
    assert _bits(pickle.loads(pickle.dumps(rec)).certified_radius) == _bits(eager)
    assert _bits(copy.deepcopy(rec).certified_radius) == _bits(eager)
    again, _, _ = _deferred_record(sc)
    w, r, S = _random_mixture(np.random.default_rng(5), 6)
    again.defer_certified_radius(2, sc, (w, r, S))  # deferring a row again replaces it
    assert again.certified_radius[2] == _eager(sc, w, r, S) and _bits(again.certified_radius[3:]) == _bits(eager[3:])
    replaced, _, _ = _deferred_record(sc)
    replaced.certified_radius = np.arange(6.0)  # assigning the column drops what was deferred
    assert _bits(replaced.certified_radius) == _bits(np.arange(6.0))


def test_a_record_built_without_the_column_is_nan_filled():
    rec = allocate_record(3, 1)
    built = record.StepRecord(**{n: getattr(rec, n) for n in rec.__dataclass_fields__ if n != "certified_radius"})
    assert built.certified_radius.shape == (3,) and np.isnan(built.certified_radius).all()
