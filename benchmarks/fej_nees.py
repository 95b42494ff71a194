"""Consistency of the EKF and the first-estimates Jacobian EKF (fej-ekf) on one fixed manoeuvre.

Every seed flies the SAME open-loop input sequence on ``configs/paper_sim.toml`` (by default:
heading constant toward the waypoint, a = 2 m/s^2 for 4 s, then a = 0, i.e. hold 8 m/s, for 60 s
in all), so the missions differ only in their random numbers (prior draw, actuation/clock noise,
pseudorange noise: :class:`momp_opt.mission.truth.MissionNoise`). The truth of a seed is simulated
once and every filter processes the same pseudoranges (common random numbers).

Reported per filter, over N seeds and the K + 1 epochs after each update (k = 0 is the initial
update of the prior x(0|-1)):

- the N-run average NEES of the UAV position (2 dof) and of the full joint state (13) (n dof):
  its mean over time, its value at the last epoch, and the share of epochs where it lies inside
  the two-sided 95 % chi-square band of an N-run average (Bar-Shalom et al. 2001, Sec. 5.4;
  :func:`momp_opt.estimation.consistency.average_nees_band`);
- the share of (run, epoch) pairs whose single-run NEES is below the chi-square 95 % quantile
  (0.95 for a consistent filter);
- the position RMSE over runs, averaged over time and at the end.

Filters: ``ekf`` (the paper's), ``fej-ekf`` (first estimates x_s(0|0), the default of
:class:`momp_opt.estimation.fej.FirstEstimatesEKF`), ``fej-ekf/prior`` (first estimates x_s(0|-1)).

Usage::

    .venv/bin/python benchmarks/fej_nees.py [--config configs/paper_sim.toml] [--runs 100] [--seed 0]
        [--duration 60] [--accel 2.0] [--accel-time 4.0] [--turn-rate 0] [--set TABLE.FIELD=VALUE ...]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from scipy import stats

from momp_opt.config import load_scenario_with
from momp_opt.estimation import ExtendedKalmanFilter
from momp_opt.estimation.consistency import average_nees_band, nees
from momp_opt.estimation.fej import FirstEstimatesEKF
from momp_opt.mission.truth import MissionNoise, TruthSimulator, initial_belief
from momp_opt.models import POS, SystemModel


def manoeuvre(
    sc, duration: float, accel: float, accel_time: float, turn_rate: float = 0.0
) -> list[tuple[float, float]]:
    """The fixed input sequence u(k) = (a, theta), k = 0 .. K-1, the same for every seed.

    Accelerate at ``accel`` toward the waypoint for ``accel_time``, then hold the speed reached:
    straight on (``turn_rate = 0``) or on a circle at ``turn_rate`` rad/s (the nominal centripetal
    input a = v omega, theta = velocity heading + pi/2, open loop).
    """
    theta0 = math.atan2(sc.waypoint[1] - sc.uav_state[1], sc.waypoint[0] - sc.uav_state[0])
    steps = int(round(duration / sc.T))
    accel_steps = int(round(accel_time / sc.T))
    speed = accel * accel_steps * sc.T
    out = []
    for k in range(steps):
        if k < accel_steps:
            out.append((accel, theta0))
        elif turn_rate == 0.0:
            out.append((0.0, theta0))
        else:  # heading of the nominal velocity at the middle of the step, plus a quarter turn
            psi = theta0 + turn_rate * (k - accel_steps + 0.5) * sc.T
            out.append((speed * abs(turn_rate), psi + math.copysign(math.pi / 2, turn_rate)))
    return out


def simulate_truth(sc, model, seed: int, inputs):
    """Truth states, anchor states and pseudoranges at k = 0 .. K of one seed (open loop)."""
    noise = MissionNoise.from_seed(seed, sc)
    truth = TruthSimulator(sc, model, noise)
    xs, anchors, zs = [truth.x], [truth.anchor], [truth.measure()]
    for a, th in inputs:
        truth.step(a, th)
        xs.append(truth.x)
        anchors.append(truth.anchor)
        zs.append(truth.measure())
    return initial_belief(sc, noise), np.array(xs), np.array(anchors), np.array(zs)


def run_filter(est, prior, inputs, xs, anchors, zs):
    """Position and full-state NEES and position error norm at k = 0 .. K (NaN after a divergence)."""
    K1 = len(zs)
    n_pos, n_full, err = np.full(K1, np.nan), np.full(K1, np.nan), np.full(K1, np.nan)
    try:
        bel, _ = est.update(prior, zs[0], anchors[0])
        for k in range(K1):
            if k > 0:
                a, th = inputs[k - 1]
                bel, _ = est.update(est.predict(bel, a, th), zs[k], anchors[k])
            e = xs[k] - bel.mean
            if not np.all(np.isfinite(e)):
                break
            n_full[k] = nees(e, bel.cov)
            n_pos[k] = nees(e[POS], bel.cov[POS, POS])
            err[k] = float(np.hypot(*e[POS]))
    except np.linalg.LinAlgError:
        pass
    return n_pos, n_full, err


def summarize(name: str, n_pos: np.ndarray, n_full: np.ndarray, err: np.ndarray, n_dim: int) -> dict:
    """The numbers of the table for one filter; arrays (N, K+1)."""
    N = n_pos.shape[0]
    out = {"filter": name, "diverged": int(np.sum(~np.isfinite(n_pos[:, -1])))}
    for key, series, dof in (("pos", n_pos, 2), ("full", n_full, n_dim)):
        avg = np.nanmean(series, axis=0)
        lo, hi = average_nees_band(np.sum(np.isfinite(series), axis=0), dof)
        out[f"{key}_avg"] = avg
        out[f"{key}_median_t"] = float(np.mean(np.nanmedian(series, axis=0)))
        out[f"{key}_mean_t"] = float(np.nanmean(avg))
        out[f"{key}_end"] = float(avg[-1])
        out[f"{key}_in_band"] = float(np.mean((avg >= lo) & (avg <= hi)))
        out[f"{key}_single_below_q95"] = float(np.nanmean(series <= stats.chi2.ppf(0.95, dof)))
        out[f"{key}_band"] = (float(lo[-1]), float(hi[-1]))
    rmse = np.sqrt(np.nanmean(err**2, axis=0))
    out["rmse_mean_t"] = float(np.mean(rmse))
    out["rmse_end"] = float(rmse[-1])
    out["N"] = N
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/paper_sim.toml")
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--seed", type=int, default=0, help="first seed (seeds seed .. seed + runs - 1)")
    p.add_argument("--duration", type=float, default=60.0, help="manoeuvre length [s]")
    p.add_argument("--accel", type=float, default=2.0, help="acceleration of the first phase [m/s^2]")
    p.add_argument("--accel-time", type=float, default=4.0, help="length of the acceleration phase [s]")
    p.add_argument("--turn-rate", type=float, default=0.0,
                   help="after the acceleration phase, turn at this rate [deg/s] (0: hold the heading)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.FIELD=VALUE",
                   help="override a scenario field, as momp's --set (repeatable)")
    p.add_argument("--profile", default="0,1,5,10,20,30,45,60", help="times [s] of the NEES-over-time profile")
    args = p.parse_args(argv)

    sc = load_scenario_with(args.config, args.overrides)
    model = SystemModel.from_scenario(sc)
    inputs = manoeuvre(sc, args.duration, args.accel, args.accel_time, math.radians(args.turn_rate))
    if len(inputs) > sc.n_steps:
        raise SystemExit(f"--duration {args.duration} exceeds the scenario's timeout {sc.timeout}")
    R = sc.measurement_variances
    filters = {
        "ekf": ExtendedKalmanFilter(model, R),
        "fej-ekf": FirstEstimatesEKF(model, R),
        "fej-ekf/prior": FirstEstimatesEKF(model, R, first_estimate="prior"),
    }
    started = time.perf_counter()
    res = {name: ([], [], []) for name in filters}
    for seed in range(args.seed, args.seed + args.runs):
        prior, xs, anchors, zs = simulate_truth(sc, model, seed, inputs)
        for name, est in filters.items():
            for acc, val in zip(res[name], run_filter(est, prior, inputs, xs, anchors, zs), strict=True):
                acc.append(val)
    rows = [summarize(name, *(np.array(v) for v in res[name]), model.dim) for name in filters]
    wall = time.perf_counter() - started

    theta = inputs[0][1]
    print(f"Fixed manoeuvre on {args.config}: heading {math.degrees(theta):.2f} deg (toward the waypoint), "
          f"a = {args.accel:g} m/s^2 for {args.accel_time:g} s then hold speed"
          + (f" turning at {args.turn_rate:g} deg/s" if args.turn_rate else " and heading") + f", {args.duration:g} s "
          f"({len(inputs) + 1} epochs incl. k = 0); seeds {args.seed}..{args.seed + args.runs - 1} "
          f"(N = {args.runs}); {wall:.1f} s wall"
          + (f"; overrides {args.overrides}" if args.overrides else ""))
    r0 = rows[0]
    print(f"95 % band of the N-run average NEES at the end: position (2 dof) "
          f"[{r0['pos_band'][0]:.3f}, {r0['pos_band'][1]:.3f}], full state ({model.dim} dof) "
          f"[{r0['full_band'][0]:.2f}, {r0['full_band'][1]:.2f}]")
    print()
    print("| filter | pos NEES mean(t) | pos NEES end | pos in band | pos single<=q95 | full NEES mean(t) "
          "| full NEES end | full in band | full single<=q95 | RMSE mean(t) [m] | RMSE end [m] | diverged |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['filter']} | {r['pos_mean_t']:.3f} | {r['pos_end']:.3f} | {100 * r['pos_in_band']:.1f} % "
              f"| {100 * r['pos_single_below_q95']:.1f} % | {r['full_mean_t']:.2f} | {r['full_end']:.2f} "
              f"| {100 * r['full_in_band']:.1f} % | {100 * r['full_single_below_q95']:.1f} % "
              f"| {r['rmse_mean_t']:.2f} | {r['rmse_end']:.2f} | {r['diverged']} |")
    print()
    print("| filter | pos NEES median over runs, mean(t) | full NEES median over runs, mean(t) |")
    print("|---|---|---|")
    for r in rows:
        print(f"| {r['filter']} | {r['pos_median_t']:.3f} | {r['full_median_t']:.2f} |")
    times = [float(t) for t in args.profile.split(",") if t.strip()]
    idx = [int(round(t / sc.T)) for t in times if 0 <= int(round(t / sc.T)) <= len(inputs)]
    print()
    print("N-run average NEES over time, position / full state:")
    print("| filter | " + " | ".join(f"t = {k * sc.T:g} s" for k in idx) + " |")
    print("|---|" + "---|" * len(idx))
    for r in rows:
        print(f"| {r['filter']} | " + " | ".join(f"{r['pos_avg'][k]:.2f} / {r['full_avg'][k]:.1f}" for k in idx) + " |")
    print()
    print(f"Expected for a consistent filter: position NEES 2, full-state NEES {model.dim}, "
          "single-run share below the 95 % quantile 95 %.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
