"""Scenario files: world, trajectory, robot noise, sensors, filter options and seed.

One schema, validated on load (:func:`cmlkernel.config.from_mapping`): an unknown key, a
wrong type or an impossible value fails with one error naming the file and key, before
anything runs. Sensor types register themselves in ``SensorConfig.registry``
(:mod:`sensors.sim.sensors`); later front ends add theirs the same way.

Example::

    seed: 1
    world: {landmarks: [[x, y], ...], walls: [[[x1, y1], [x2, y2]], ...]}
    trajectory: {waypoints: [[x, y], ...], speed: 1.0, loops: 2, dt: 0.1}
    robot: {sigma_v: 0.05, sigma_omega_deg: 1.0}
    sensors: [{type: range_bearing, max_range: 30.0, fov_deg: 180, rate_hz: 5,
               sigma_range: 0.1, sigma_bearing_deg: 1.0, clutter: 0.0}]
    filter: {linearization: standard, association: known}
    regions: {d_th: 0.2, n_l: 5, d_c: 6.0}   # optional: cml regions (needs a laser sensor)
    explore: {markers: {spacing: 1.5}}       # optional: cml explore
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cmlkernel.config import from_mapping, load, require
from cmlkernel.errors import ConfigError
from cmlkernel.pipeline import FilterConfig
from cmlkernel.types import Velocity
from sensors.regions_config import RegionsConfig
from sensors.sim import (
    laser_sensor,  # noqa: F401  (registers sensor type "laser")
    sonar_sensor,  # noqa: F401  (registers sensor type "sonar_ring")
)
from sensors.sim.explore_config import ExploreConfig
from sensors.sim.sensors import SensorConfig
from sensors.sim.trajectory import TrajectoryConfig
from sensors.sim.world import WorldConfig


@dataclass
class RobotConfig:
    """Odometry noise: std of the measured speed ``sigma_v`` (m/s) and turn rate
    ``sigma_omega_deg`` (deg/s); the filter is told the same values unless
    ``filter_noise_scale`` (> 0) scales the stds it assumes."""

    sigma_v: float = 0.05
    sigma_omega_deg: float = 1.0
    filter_noise_scale: float = 1.0

    def __post_init__(self) -> None:
        require(self.sigma_v >= 0, "sigma_v", f"must be >= 0, got {self.sigma_v}")
        require(self.sigma_omega_deg >= 0, "sigma_omega_deg",
                f"must be >= 0, got {self.sigma_omega_deg}")
        require(self.filter_noise_scale > 0, "filter_noise_scale", "must be > 0")

    def odometry(self, v: float, omega: float, dt: float, time: float,
                 rng: np.random.Generator) -> Velocity:
        """The measured controls of one step: the true speed ``v`` (m/s) and turn rate
        ``omega`` (rad/s) plus Gaussian noise of std ``sigma_v`` and ``sigma_omega_deg``
        (two standard normals drawn from ``rng``), with the covariance the filter assumes
        (``filter_noise_scale`` times the stds) over ``dt`` (s), at ``time`` (s)."""
        sig = np.array([self.sigma_v, np.deg2rad(self.sigma_omega_deg)])
        n = rng.standard_normal(2) * sig
        Q = np.diag((sig * self.filter_noise_scale) ** 2)
        return Velocity(v + n[0], omega + n[1], dt, Q, time=time)


@dataclass
class Scenario:
    """A simulated experiment (the whole scenario file)."""

    trajectory: TrajectoryConfig
    seed: int = 1
    name: str = ""
    world: WorldConfig = field(default_factory=WorldConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    sensors: list[SensorConfig] = field(default_factory=list)
    filter: FilterConfig = field(default_factory=FilterConfig)
    #: sensors' measurement noise as the filter assumes it, as a factor of the true std
    measurement_noise_scale: float = 1.0
    #: obstacle-region map of ``cml regions`` (:mod:`sensors.regions_config`); optional
    regions: RegionsConfig | None = None
    #: markers, homing and floor of ``cml explore`` (:mod:`sensors.sim.explore_config`)
    explore: ExploreConfig | None = None

    def __post_init__(self) -> None:
        require(len(self.sensors) > 0, "sensors", "at least one sensor is needed")
        require(self.seed >= 0, "seed", f"must be >= 0, got {self.seed}")
        require(self.measurement_noise_scale > 0, "measurement_noise_scale", "must be > 0")


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario file (YAML or TOML)."""
    return load(Scenario, path)


def scenario_from_mapping(data: Mapping[str, Any], source: str | None = None) -> Scenario:
    """Validate a scenario given as plain data."""
    try:
        return from_mapping(Scenario, data)
    except ConfigError as e:
        raise ConfigError(e.message, e.key, source) from None
