"""Horizon study v2: the greedy grid, the N-step NLP and the long-horizon planner on identical seeds (issue 12).

The variants are those of :mod:`momp_opt.studies.certificate` (the scenario with fields set, flown
by ``solver=NAME``), so the table has the same columns: both success definitions, declared
precision with its Clopper-Pearson lower bound, mean time and mean declared time, the median
certified radius d*, the long-horizon planner's median re-plan time and predicted reachability,
and exact McNemar tests against the first variant (the paper's greedy grid) on the same seeds,
Holm-adjusted over the variants.

The default variants: the grid, and the long-horizon planner at horizons of 5, 10, 20 and 40 s
with 1 s blocks, and at 20 s with 2 s blocks re-planned every 2 s (the block-length ablation).
The N-step NLP of :mod:`momp_opt.solvers.nlp` is in :mod:`momp_opt.studies.horizon_length` (its
horizon is a step count ``--horizon`` N, which a variant cannot set).

Usage::

    momp study horizon-v2 [--config configs/paper_sim.toml] [--runs 200] [--seed 0]
        [--variant 'LABEL: solver=long-horizon, planner.long_horizon.horizon=20' ...] [--jobs J]
        [--out results/horizon_v2]
"""

from __future__ import annotations

from momp_opt.studies import certificate

DEFAULT_VARIANTS = (
    "grid:",
    "lh-5s: solver=long-horizon, planner.long_horizon.horizon=5",
    "lh-10s: solver=long-horizon, planner.long_horizon.horizon=10",
    "lh-20s: solver=long-horizon, planner.long_horizon.horizon=20",
    "lh-40s: solver=long-horizon, planner.long_horizon.horizon=40",
    "lh-20s-b2: solver=long-horizon, planner.long_horizon.horizon=20, planner.long_horizon.block=2, "
    "planner.long_horizon.replan=2",
)


def main(argv: list[str] | None = None) -> int:
    """``momp study horizon-v2`` (options: ``--help``)."""
    return certificate.main(argv, name="horizon-v2", doc=__doc__, default_variants=DEFAULT_VARIANTS,
                            default_runs=200, default_out="results/horizon_v2")


if __name__ == "__main__":
    raise SystemExit(main())
