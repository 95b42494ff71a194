"""Scenario families: random environments, each reproducible from (family seed, index).

A study over one scenario's seeds says how a planner does in *that* geometry; a family of
environments says how it does in general. :class:`FamilySpec` draws, for environment ``i``,

- the number m of unknown SOPs (uniform integer in ``n_sops``) and their positions (uniform in the
  ``sop_region`` box); clock states, clock coefficients and prior covariance shapes are taken from
  the base scenario's SOPs in turn (SOP j takes base SOP j mod m_base);
- the waypoint at a distance uniform in ``waypoint_distance`` from the UAV's true start, at a
  uniform bearing;
- prior scales: the UAV's and the SOPs' prior covariances (Sigma_r(0|-1), Sigma_s(0|-1)) are the
  base ones times a factor log-uniform in ``uav_prior_scale`` / ``sop_prior_scale``;
- pseudorange noise: every variance of R (eq. 12) log-uniform in ``measurement_variance`` (m^2),
  or the base values when that range is not given.

Everything else (T, timeout, limits (7), actuation noise (5), the anchor, planner and estimator
settings) is the base scenario's. Every drawn environment passes the same validation as a
scenario file (it is built through :func:`momp_opt.config.scenario_from_dict`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from momp_opt.config import MAX_SOPS, ConfigError, Scenario, scenario_from_dict, scenario_to_dict

# Environments of one family: each is a scenario validated (and, in a sweep, a cell hashed) up front,
# about 1 ms apiece, so 10,000 is 10 s of validation and 500 times the families studied (20).
MAX_ENVIRONMENTS = 10_000

_RANGE_FIELDS = ("waypoint_distance", "uav_prior_scale", "sop_prior_scale", "measurement_variance")


@dataclass(frozen=True)
class FamilySpec:
    """A distribution over environments around a base scenario (module docstring).

    Attributes
    ----------
    environments : int
        Number of environments in the family (indices 0 .. environments - 1).
    seed : int
        Family seed; environment ``i`` is drawn from ``numpy.random.default_rng([seed, i])``.
    n_sops : (int, int)
        Inclusive range of the number of unknown SOPs.
    sop_region : ((float, float), (float, float))
        x range and y range (m) of the SOP positions.
    waypoint_distance : (float, float)
        Range of the waypoint's distance from the UAV start (m).
    uav_prior_scale, sop_prior_scale : (float, float)
        Ranges of the prior covariance scale factors (log-uniform).
    measurement_variance : (float, float) or None
        Range of the pseudorange noise variances (m^2, log-uniform); None keeps the base values.
    """

    environments: int
    seed: int
    n_sops: tuple[int, int]
    sop_region: tuple[tuple[float, float], tuple[float, float]]
    waypoint_distance: tuple[float, float]
    uav_prior_scale: tuple[float, float] = (1.0, 1.0)
    sop_prior_scale: tuple[float, float] = (1.0, 1.0)
    measurement_variance: tuple[float, float] | None = None

    def draw(self, base: Scenario, index: int) -> Scenario:
        """Environment ``index`` of this family around ``base`` (deterministic)."""
        if not 0 <= index < self.environments:
            raise ValueError(f"index: must be in [0, {self.environments}), got {index!r}")
        return scenario_from_dict(self.draw_dict(base, index), source=f"{base.source}#env{index}")

    def draw_dict(self, base: Scenario, index: int) -> dict[str, Any]:
        """The TOML document of environment ``index`` (see :meth:`draw`)."""
        rng = np.random.default_rng([self.seed, index])
        raw = scenario_to_dict(base)
        m = int(rng.integers(self.n_sops[0], self.n_sops[1] + 1))
        (x0, x1), (y0, y1) = self.sop_region
        positions = np.column_stack([rng.uniform(x0, x1, m), rng.uniform(y0, y1, m)])
        distance = rng.uniform(*self.waypoint_distance)
        bearing = rng.uniform(-math.pi, math.pi)
        uav_scale = _log_uniform(rng, self.uav_prior_scale)
        sop_scales = [_log_uniform(rng, self.sop_prior_scale) for _ in range(m)]
        variances = (None if self.measurement_variance is None
                     else [_log_uniform(rng, self.measurement_variance) for _ in range(m + 1)])

        base_sops = raw["sop"]
        sops = []
        for j in range(m):
            s = dict(base_sops[j % len(base_sops)])
            s["name"] = f"sop{j + 1}"
            s["state"] = [float(positions[j, 0]), float(positions[j, 1]), *s["state"][2:]]
            s["prior_covariance"] = (np.asarray(s["prior_covariance"]) * sop_scales[j]).tolist()
            if variances is not None:
                s["measurement_variance"] = variances[j + 1]
            sops.append(s)
        raw["sop"] = sops
        if variances is not None:
            raw["anchor"]["measurement_variance"] = variances[0]
        start = np.asarray(raw["uav"]["state"][:2])
        raw["mission"]["waypoint"] = (start + distance * np.array([math.cos(bearing), math.sin(bearing)])).tolist()
        raw["uav"]["prior_covariance"] = (np.asarray(raw["uav"]["prior_covariance"]) * uav_scale).tolist()
        raw["scenario"]["name"] = f"{base.name}-env{index:03d}"
        return raw


def _log_uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    lo, hi = bounds
    return float(lo if lo == hi else math.exp(rng.uniform(math.log(lo), math.log(hi))))


def family_from_dict(table: Mapping[str, Any], path: str = "family") -> FamilySpec:
    """Validate a ``[family]`` table of a sweep file.

    Raises
    ------
    ConfigError
        Naming the field (e.g. ``family.n_sops``) and the value.
    """
    allowed = {"environments", "seed", "n_sops", "sop_region", "waypoint_distance", *_RANGE_FIELDS}
    if not isinstance(table, Mapping):
        raise ConfigError(path, "must be a table", table)
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{path}.{unknown[0]}", f"unknown key (allowed: {sorted(allowed)})")
    for key in ("environments", "n_sops", "sop_region", "waypoint_distance"):
        if key not in table:
            raise ConfigError(f"{path}.{key}", "is required")
    environments = table["environments"]
    if not isinstance(environments, int) or isinstance(environments, bool) or not 1 <= environments <= MAX_ENVIRONMENTS:
        raise ConfigError(f"{path}.environments", f"must be an integer in [1, {MAX_ENVIRONMENTS:,}]", environments)
    seed = table.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"{path}.seed", "must be a non-negative integer", seed)
    n_sops = table["n_sops"]
    if (not isinstance(n_sops, list) or len(n_sops) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in n_sops)
            or not 1 <= n_sops[0] <= n_sops[1] <= MAX_SOPS):
        # the scenario's own bound on its [[sop]] array: every drawn environment must pass it too
        raise ConfigError(f"{path}.n_sops", f"must be [min, max] integers with 1 <= min <= max <= {MAX_SOPS} (the "
                          "most unknown SOPs a scenario may have)", n_sops)
    region = table["sop_region"]
    if not isinstance(region, Mapping) or set(region) != {"x", "y"}:
        raise ConfigError(f"{path}.sop_region", "must be a table {x = [min, max], y = [min, max]}", region)
    xr = _range(region["x"], f"{path}.sop_region.x", positive=False)
    yr = _range(region["y"], f"{path}.sop_region.y", positive=False)
    ranges = {key: _range(table[key], f"{path}.{key}", positive=True) for key in _RANGE_FIELDS if key in table}
    return FamilySpec(environments=environments, seed=seed, n_sops=(n_sops[0], n_sops[1]), sop_region=(xr, yr),
                      **ranges)


def _range(value: Any, path: str, positive: bool) -> tuple[float, float]:
    if (not isinstance(value, list) or len(value) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        raise ConfigError(path, "must be [min, max] of finite numbers", value)
    lo, hi = float(value[0]), float(value[1])
    if lo > hi:
        raise ConfigError(path, "min must not exceed max", value)
    if positive and lo <= 0:
        raise ConfigError(path, "must be positive", value)
    return lo, hi
