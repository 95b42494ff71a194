"""Shared fixtures: the shipped scenarios, short/coarse variants and small random-matrix helpers.

Hypothesis profiles (loaded here, before the test modules are imported, so that every test's
``@settings`` inherits from the loaded profile):

- ``ci``, loaded when the environment variable ``CI`` is set (to anything but ``""``, ``0``,
  ``false`` or ``no``): derandomized (examples drawn from a seed derived from each test, so every
  run tests the same examples), no example database, a fixed ``max_examples`` of
  :data:`CI_MAX_EXAMPLES` for tests that do not set their own, and the reproduction blob printed
  on failure;
- ``dev`` otherwise: random examples (``--hypothesis-seed=N`` makes a run reproducible), the local
  example database replaying earlier failures, blob printed.

``--hypothesis-profile=NAME`` overrides either. Neither has a deadline or the too_slow health
check: the planner tests solve NLPs whose time depends on the machine's load, and a timing is no
property of the planner. Both are registered from hypothesis' ``default`` profile (hypothesis
itself loads a built-in ``ci`` profile when ``CI`` is set, which the one here replaces). The
broader property runs (the same properties with many more examples) are the tests marked
``slow``, run with ``-m slow``.
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import math
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

from momp_opt.config import load_scenario, scenario_from_dict
from momp_opt.models import SystemModel

#: max_examples of the ci profile (hypothesis' default) for tests without their own setting.
CI_MAX_EXAMPLES = 100


def ci_requested(environ=os.environ) -> bool:
    """Whether the environment asks for the deterministic ``ci`` profile (``CI`` set, not 0/false)."""
    return environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


# both from hypothesis' own defaults: with CI set hypothesis has already loaded its built-in "ci"
# profile (which this one replaces), and a profile inherits from the loaded one unless told otherwise
# HealthCheck.too_slow (data generation timed against the wall clock) is suppressed as hypothesis'
# own ci profile does: like the deadline, it would make a run's outcome depend on the machine's load
_BASE = settings.get_profile("default")
_UNTIMED = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow]}
settings.register_profile("ci", _BASE, derandomize=True, database=None, max_examples=CI_MAX_EXAMPLES,
                          print_blob=True, **_UNTIMED)
settings.register_profile("dev", _BASE, print_blob=True, **_UNTIMED)
settings.load_profile("ci" if ci_requested() else "dev")

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
PAPER_SIM = CONFIGS / "paper_sim.toml"
PAPER_EXPERIMENT = CONFIGS / "paper_experiment.toml"


def load_raw(path: Path = PAPER_SIM) -> dict:
    """The parsed TOML document of a shipped config (a fresh, mutable copy)."""
    return tomllib.loads(path.read_text())


def planning_problem(sc, pos, vel, shrink, weights, capped, anchor_shift=(0.0, 0.0)):
    """A PlanningProblem of scenario ``sc`` at UAV position/velocity ``pos``/``vel`` with the prior
    covariance scaled by ``shrink``, weights (w1, w2) and the speed cap (41) if ``capped``."""
    from momp_opt import criteria
    from momp_opt.mission import initial_truth, prior_covariance
    from momp_opt.models import POS
    from momp_opt.solvers.base import PlanningProblem

    mean = initial_truth(sc).astype(float)
    mean[0:2], mean[2:4] = pos, vel
    cov = shrink * prior_covariance(sc)
    v_limit = criteria.speed_cap(mean[POS], sc.waypoint, sc.a_max, sc.v_max) if capped else sc.v_max
    anchor = sc.anchor.state.copy()
    anchor[:2] += anchor_shift
    return PlanningProblem(mean, cov, anchor, weights[0], weights[1], v_limit)


def load_benchmark(name: str):
    """The module ``benchmarks/<name>.py`` (a script, not a package), loaded from its file."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def same_bits(a, b) -> bool:
    """Exact equality: arrays by shape, dtype and bits (NaN equal to NaN), dicts key by key."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_bits(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def random_spd(rng: np.random.Generator, n: int, scale: float = 1.0, floor: float = 1e-2) -> np.ndarray:
    """A well-conditioned random symmetric positive definite matrix."""
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T / n + floor * np.eye(n))


def spd_with_eigs(rng: np.random.Generator, eigs: np.ndarray) -> np.ndarray:
    """U diag(eigs) U^T with a random rotation U."""
    Q, _ = np.linalg.qr(rng.standard_normal((len(eigs), len(eigs))))
    return (Q * np.asarray(eigs)) @ Q.T


def _fly_to_compile(kinds: tuple[str, ...]) -> None:
    """Short missions of each strategy, alone and in a lockstep batch, with each estimator of ``kinds``: every
    compiled kernel (numba, ``cache=True``) they call is compiled and cached, or loaded from the cache."""
    from momp_opt.mission import run_mission
    from momp_opt.mission.lockstep import run_lockstep, supports

    base = load_scenario(PAPER_SIM).replace(timeout=2.0, waypoint=np.array([30.0, 20.0]), d=100.0)
    for kind in kinds:
        sc = base.with_planner(n_accel=5, n_heading=16).with_estimator(kind=kind)
        for seed, strategy in enumerate(("naive", "momp", "adaptive")):
            run_mission(sc, strategy, seed, record=True)
        if supports(sc):
            run_lockstep(sc, [("naive", 0), ("momp", 1), ("adaptive", 2)])


#: What most tests compile on first use, in groups of about equal compile time (the EKF's grid, truth and
#: record kernels; the Gaussian-sum and smoother kernels).
_COMPILE_GROUPS = (("ekf",), ("gsf", "ieks"))


@pytest.fixture(scope="session", autouse=True)
def _kernels_compiled_once(tmp_path_factory):
    """Under pytest-xdist, compile the common kernels once per run rather than once per worker.

    On a fresh clone no kernel is cached yet, and every worker would compile the same ones at the same time
    (its first tests all fly missions). Instead each group of :data:`_COMPILE_GROUPS` is flown by the first
    worker to take its lock, the others wait for it and then load the kernels from numba's cache: before its
    first test every worker has all groups compiled, by itself or another. With the kernels cached this costs
    a few short missions. In one process (``-n 0``) nothing is done here: each kernel compiles where first used.
    """
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker is None:
        return
    shared = tmp_path_factory.getbasetemp().parent  # this run's directory, common to its workers
    first = int(worker.removeprefix("gw") or 0) % len(_COMPILE_GROUPS)
    for i in (*range(first, len(_COMPILE_GROUPS)), *range(first)):
        with open(shared / f"kernels-{i}.lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released on close
            done = shared / f"kernels-{i}.done"
            if not done.exists():
                with contextlib.suppress(Exception):  # a failure here is for the tests to report
                    _fly_to_compile(_COMPILE_GROUPS[i])
                done.touch()


@pytest.fixture(scope="session")
def paper_raw() -> dict:
    """Parsed paper_sim.toml; tests must deep-copy before mutating (use the ``raw`` fixture)."""
    return load_raw(PAPER_SIM)


@pytest.fixture
def raw(paper_raw) -> dict:
    """A fresh mutable copy of paper_sim.toml's document."""
    return copy.deepcopy(paper_raw)


@pytest.fixture(scope="session")
def paper_sc():
    return load_scenario(PAPER_SIM)


@pytest.fixture(scope="session")
def short_sc(paper_sc):
    """Paper scenario cut to 5 s on a coarse grid (fast closed-loop runs)."""
    return paper_sc.replace(timeout=5.0).with_planner(n_accel=5, n_heading=12)


@pytest.fixture(scope="session")
def model(paper_sc) -> SystemModel:
    return SystemModel.from_scenario(paper_sc)


@pytest.fixture(scope="session")
def one_sop_sc(paper_raw):
    """A variant with a single unknown SOP (measurement dimension 2)."""
    d = copy.deepcopy(paper_raw)
    d["sop"] = d["sop"][:1]
    return scenario_from_dict(d)


def assert_plan_satisfies_eq8(sc, planner, problem, res, tol: float | None = None) -> None:
    """The whole open-loop plan an N-step planner stored satisfies (8) at every horizon step.

    ``planner._prev`` (block inputs) expanded over the horizon, each input converted to the (a, theta)
    the UAV applies and back through g_r of (1), rolled out along the open-loop velocity of (3):
    |u_j| <= a_max and ||v_j + T u_j|| <= v_limit for every j, to ``tol`` (default the planner's
    guarantee ``EQ8_TOL``). The plan must be constant over each block of ``move_block`` steps and
    start with the returned input. Without a stored plan (braking) only the returned input is checked;
    an infeasible result must be one where no input can satisfy (8).
    """
    from momp_opt.models import VEL, accel_vector
    from momp_opt.solvers.nlp import EQ8_TOL

    tol = EQ8_TOL if tol is None else tol
    v = np.asarray(problem.mean[VEL], dtype=float).copy()
    if not res.feasible:
        assert np.linalg.norm(v) - sc.T * sc.a_max > problem.v_limit
        return
    assert res.a <= sc.a_max + tol
    if planner._prev is None:
        assert np.linalg.norm(v + sc.T * accel_vector(res.a, res.theta)) <= problem.v_limit + tol
        return
    U = planner._expand(planner._prev)
    K = planner.move_block
    assert U.shape == (2, planner.horizon)
    assert np.allclose(U[:, 0], accel_vector(res.a, res.theta), rtol=0, atol=1e-12)
    for j in range(planner.horizon):
        assert np.array_equal(U[:, j], U[:, (j // K) * K])  # constant over each block
        u = accel_vector(float(np.hypot(U[0, j], U[1, j])), float(np.arctan2(U[1, j], U[0, j])))
        assert np.linalg.norm(u) <= sc.a_max + tol, (j, np.linalg.norm(u))
        v = v + sc.T * u
        assert np.linalg.norm(v) <= problem.v_limit + tol, (j, np.linalg.norm(v), problem.v_limit)
