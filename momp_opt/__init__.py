"""momp-opt: multiobjective motion planning for UAV waypoint navigation with signals of opportunity."""

from momp_opt.config import ConfigError, Scenario, load_scenario
from momp_opt.simulation import MissionResult, run_mission

__all__ = ["ConfigError", "MissionResult", "Scenario", "load_scenario", "run_mission"]
__version__ = "0.1.0"
