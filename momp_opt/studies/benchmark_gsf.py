"""Benchmark of the Gaussian-sum filter: one component's step against one EKF step, and Table II's wall time.

Usage::

    momp study benchmark-gsf [--config configs/paper_sim.toml] [--components 1,27,243] [--missions 1,50]
        [--repeat 30] [--table2-runs 0] [--jobs J] [--variant 'LABEL: table.field=value, ...'] [--json PATH]

(a) Per-step cost. From the beliefs of one adaptive-MOMP mission (seed 0, the paper's EKF, taken
    after 30 s of flight), it times one filter step (prediction (13) + update (14)) of B missions:
    the EKF's stacked kernels (``ekf_predict_stacked`` + ``ekf_update_stacked``, what the lockstep
    engine runs) and the Gaussian-sum filter's (``gsf_predict_stacked`` + ``gsf_update_stacked``) with
    C components per mission, the components being the split of that belief. It reports the
    median time per step and per *component*-step (time / (B C)), and the ratio of one GSF
    component-step to one EKF mission-step at the same B.
(b) With ``--table2-runs N > 0``, it flies Table II (naive, MOMP, adaptive MOMP, N seeds each, the
    grid planner) with the EKF and with the default Gaussian-sum filter (or each ``--variant``, in
    ``--set`` syntax) through :func:`momp_opt.study.run_monte_carlo` and reports the wall time of
    each (N = 500 is the paper's 1,500 missions).

Timings are medians after a warm-up, with the garbage collector disabled; they depend on the
machine and its load (the JSON records the platform).
"""

from __future__ import annotations

import argparse
import functools
import gc
import math
import platform
import sys
import time
from collections.abc import Sequence

import numpy as np

from momp_opt.config import ConfigError, Scenario, load_scenario, load_scenario_with
from momp_opt.estimation.ekf import ekf_predict_stacked, ekf_update_stacked
from momp_opt.estimation.gsf import gsf_predict_stacked, gsf_update_stacked, split_prior
from momp_opt.io import dumps_json
from momp_opt.mission import StepEvent, run_mission
from momp_opt.models import SystemModel
from momp_opt.studies import HelpFormatter, check_output_file, runs_problem, write_output
from momp_opt.studies.certificate import parse_variant


def _splits_for(components: int, n_sops: int) -> tuple[int, int]:
    """(sop_split, uav_split) giving ``components`` = sop_split^m uav_split^2 for odd splits up to 9."""
    for sop in (1, 3, 5, 7, 9):
        for uav in (1, 3, 5, 7, 9):
            if sop**n_sops * uav**2 == components:
                return sop, uav
    raise SystemExit(f"benchmark-gsf: {components} components is not sop_split^{n_sops} x uav_split^2 "
                     "for odd splits up to 9")


def _median_time(fn, repeat: int) -> float:
    fn()  # warm-up
    gc.disable()
    try:
        samples = []
        for _ in range(repeat):
            t = time.perf_counter()
            fn()
            samples.append(time.perf_counter() - t)
    finally:
        gc.enable()
    return float(np.median(samples))


def _ekf_step(model, R, mean, cov, inputs, z, anchor) -> None:
    m, P = ekf_predict_stacked(model, mean, cov, *inputs)
    ekf_update_stacked(model, R, m, P, z, anchor)


def _gsf_step(model, R, mixture, inputs, z, anchor, floor) -> None:
    W, M, P = mixture
    A = np.ones(W.shape, dtype=bool)
    M2, P2 = gsf_predict_stacked(model, M, P, A, *inputs)
    gsf_update_stacked(model, R, W, M2, P2, A, z, anchor, floor)


def step_costs(config: str, components: list[int], missions: list[int], repeat: int) -> list[dict]:
    """Part (a): per-step and per-component-step times, EKF and GSF, at each batch size."""
    sc = load_scenario(config)
    model = SystemModel.from_scenario(sc)
    R = np.diag(sc.measurement_variances)
    events: list[StepEvent] = []
    run_mission(sc.replace(timeout=31.0), "adaptive", 0, record=False, on_step=events.append)
    ev = events[300]
    a, th = ev.plan.a, ev.plan.theta
    rows = []
    for B in missions:
        mean = np.repeat(ev.belief.mean[None], B, 0)
        cov = np.repeat(ev.belief.cov[None], B, 0)
        z = np.repeat(ev.next_measurement[None], B, 0)
        anchor = np.repeat(ev.next_anchor[None], B, 0)
        inputs = (np.full(B, a), np.full(B, math.cos(th)), np.full(B, math.sin(th)))
        t_ekf = _median_time(functools.partial(_ekf_step, model, R, mean, cov, inputs, z, anchor), repeat)
        for C in components:
            sop, uav = _splits_for(C, sc.n_sops)
            g = split_prior(ev.belief, sc.n_sops, sop, uav, sc.estimator.gsf.split_spread)
            mixture = (np.repeat(g.weights[None], B, 0), np.repeat(g.means[None], B, 0),
                       np.repeat(g.covs[None], B, 0))
            gsf_step = functools.partial(_gsf_step, model, R, mixture, inputs, z, anchor, sc.estimator.gsf.weight_floor)
            t_gsf = _median_time(gsf_step, max(3, repeat // max(1, C // 27)))
            rows.append({"missions": B, "components": C, "ekf_step_us": 1e6 * t_ekf,
                         "ekf_per_mission_us": 1e6 * t_ekf / B, "gsf_step_us": 1e6 * t_gsf,
                         "gsf_per_component_us": 1e6 * t_gsf / (B * C),
                         "component_over_ekf": (t_gsf / (B * C)) / (t_ekf / B)})
    return rows


#: Part (b)'s default variants: the paper's EKF and the default Gaussian-sum filter.
TABLE2_VARIANTS = ("ekf:", "gsf: estimator.kind=gsf")


def table2_scenarios(config: str, variants: Sequence[str] = TABLE2_VARIANTS) -> list[tuple[str, Scenario]]:
    """Part (b)'s variants (``LABEL: --set ...``) as (label, scenario), all validated before any work.

    Raises
    ------
    ConfigError
        For a malformed variant or a bad setting, naming it.
    """
    out = []
    for text in variants:
        label, assignments = parse_variant(text)
        out.append((label, load_scenario_with(config, assignments)))
    return out


def table2_times(scenarios: Sequence[tuple[str, Scenario]], runs: int, jobs: int | None) -> list[dict]:
    """Part (b): wall time of Table II's 3 x ``runs`` missions for each (label, scenario)."""
    from momp_opt.study import run_monte_carlo

    out = []
    for label, sc in scenarios:
        t = time.perf_counter()
        cpu = time.process_time()
        res = run_monte_carlo(sc, runs=runs, jobs=jobs, progress=False)
        out.append({"estimator": label, "missions": len(res.rows), "wall_s": time.perf_counter() - t,
                    "parent_cpu_s": time.process_time() - cpu,
                    "adaptive_success": res.summary["strategies"]["adaptive"]["success_rate"]})
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--config", default="configs/paper_sim.toml", help="scenario TOML (default: %(default)s)")
    p.add_argument("--components", default="1,27,243", help="components per mission (default: %(default)s)")
    p.add_argument("--missions", default="1,50", help="missions per batch (default: %(default)s)")
    p.add_argument("--repeat", type=int, default=30, help="timed repetitions (default: %(default)s)")
    p.add_argument("--table2-runs", type=int, default=0, help="also time Table II with N seeds (default: off)")
    p.add_argument("--jobs", type=int, default=None, help="workers for --table2-runs (default: all cores)")
    p.add_argument("--variant", action="append", default=None,
                   help="a --table2-runs variant 'LABEL: table.field=value, ...' (repeatable; default: "
                        + " and ".join(repr(v) for v in TABLE2_VARIANTS) + ")")
    p.add_argument("--json", default=None, help="also write the numbers to this file")
    args = p.parse_args(argv)
    try:
        scenarios = table2_scenarios(args.config, args.variant or TABLE2_VARIANTS)
        problem = (runs_problem(args.table2_runs, "--table2-runs", minimum=0)
                   or (None if args.json is None else check_output_file(args.json, "--json")))
        if problem:  # before any timing runs, not when the numbers are written
            raise ValueError(problem)
    except (ConfigError, ValueError) as exc:
        print(f"momp study benchmark-gsf: error: {exc}", file=sys.stderr)
        return 2
    comps = [int(c) for c in args.components.split(",") if c.strip()]
    missions = [int(b) for b in args.missions.split(",") if b.strip()]
    rows = step_costs(args.config, comps, missions, args.repeat)
    print("| missions B | components C | EKF step [us] | GSF step [us] | per GSF component [us] | "
          "component / EKF mission-step |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['missions']} | {r['components']} | {r['ekf_step_us']:.0f} | {r['gsf_step_us']:.0f} | "
              f"{r['gsf_per_component_us']:.1f} | {r['component_over_ekf']:.2f} |")
    result = {"step_costs": rows, "platform": platform.platform(), "python": sys.version.split()[0]}
    if args.table2_runs > 0:
        result["table2"] = table2_times(scenarios, args.table2_runs, args.jobs)
        for r in result["table2"]:
            print(f"Table II with {r['estimator']}: {r['missions']} missions in {r['wall_s']:.0f} s wall")
    if args.json is not None:
        problem = write_output(args.json, dumps_json(result), "--json")
        if problem:
            print(f"momp study benchmark-gsf: error: {problem}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
