"""The study engine: sweep specifications, work units, executors, the engine, the results store,
metrics, results and tables (Section V-B).

Layers, each importing only those before it: ``families``, ``store`` and ``balance`` (the cost
model of work units; no study imports) -> ``spec`` -> ``units`` -> ``executors`` -> ``engine``;
``metrics`` -> ``results`` -> ``tables`` -> ``compare``; ``montecarlo`` (a one-cell sweep) on top.
The names below are re-exported.
"""

from momp_opt.study.compare import COMPARE_AXES, CompareError, check_axis, compare_missions, format_comparison
from momp_opt.study.engine import SweepInterrupted, SweepOutcome, code_version, run_sweep
from momp_opt.study.executors import EXECUTORS, SCHEDULER_TIMEOUT_S, SchedulerUnreachable
from momp_opt.study.families import FamilySpec, family_from_dict
from momp_opt.study.metrics import (
    LOST_DISTANCE_M,
    certified_radius_coverage,
    clopper_pearson_lower,
    consistency_series,
    holm_adjust,
    mcnemar_exact,
    scenario_sha256,
    series_matrix,
    strategy_metrics,
    summarize,
    wilson_interval,
)
from momp_opt.study.montecarlo import run_monte_carlo
from momp_opt.study.results import (
    RUN_COLUMNS,
    CellResult,
    MonteCarloResult,
    ResultsError,
    cell_summaries,
    export_cells,
    read_summary,
)
from momp_opt.study.spec import (
    DEFAULT_BATCH_SIZE,
    MAX_SEEDS_PER_SWEEP,
    SERIES_KEYS,
    SERIES_STRIDE,
    Cell,
    SweepSpec,
    cell_label,
    config_hash,
    load_sweep,
    mission_key,
    safe_name,
    single_cell_sweep,
    sweep_from_dict,
)
from momp_opt.study.store import MISSION_COLUMNS, ResultStore, StoreError
from momp_opt.study.tables import LABELS, PAPER_TABLE_II, format_table
from momp_opt.study.units import MissionOutput, WorkUnit, execute_unit, make_units

__all__ = [
    "COMPARE_AXES", "CompareError", "check_axis", "compare_missions", "format_comparison",
    "DEFAULT_BATCH_SIZE", "EXECUTORS", "LABELS", "LOST_DISTANCE_M", "MAX_SEEDS_PER_SWEEP", "MISSION_COLUMNS",
    "PAPER_TABLE_II", "RUN_COLUMNS", "SCHEDULER_TIMEOUT_S", "SERIES_KEYS", "SERIES_STRIDE", "Cell", "CellResult",
    "FamilySpec", "MissionOutput", "MonteCarloResult", "ResultStore", "ResultsError", "SchedulerUnreachable",
    "StoreError", "SweepInterrupted", "SweepOutcome", "SweepSpec", "WorkUnit", "cell_label", "cell_summaries",
    "certified_radius_coverage",
    "clopper_pearson_lower", "code_version", "config_hash", "consistency_series", "execute_unit", "export_cells",
    "family_from_dict", "format_table", "holm_adjust", "load_sweep", "make_units", "mcnemar_exact", "mission_key",
    "read_summary",
    "run_monte_carlo", "run_sweep", "safe_name", "scenario_sha256", "series_matrix", "single_cell_sweep",
    "strategy_metrics", "summarize", "sweep_from_dict", "wilson_interval",
]
