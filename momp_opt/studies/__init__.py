"""The studies behind the README's tables and figures, as ``momp study NAME``.

Each module has ``main(argv) -> int`` with its own options (``momp study NAME --help``); the
scripts in the repository's ``studies/`` folder forward to them.
"""

STUDIES: dict[str, str] = {
    "estimator-consistency": "momp_opt.studies.estimator_consistency",
    "certificate": "momp_opt.studies.certificate",
    "solver-comparison": "momp_opt.studies.solver_comparison",
    "horizon-length": "momp_opt.studies.horizon_length",
    "horizon-v2": "momp_opt.studies.horizon_v2",
    "benchmark-mc": "momp_opt.studies.benchmark_mc",
    "benchmark-executors": "momp_opt.studies.benchmark_executors",
    "nlp-timing": "momp_opt.studies.nlp_timing",
    "benchmark-step": "momp_opt.studies.benchmark_step",
    "benchmark-gsf": "momp_opt.studies.benchmark_gsf",
    "benchmark-long-horizon": "momp_opt.studies.benchmark_long_horizon",
    "reachability": "momp_opt.studies.reachability",
}
"""``momp study`` names -> modules."""
