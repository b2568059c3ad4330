"""The ``regions`` key of a scenario: parameters of the stochastic obstacle-region map
(paper 000) and of ``cml regions``.

The key is optional and belongs to the one scenario schema
(:class:`sensors.sim.scenario.Scenario`); ``cml regions`` reads it together with the
scenario's first ``{type: laser, ...}`` sensor, the world (walls, pillars, polygons,
quasi-static ``changes``), the trajectory and the robot's odometry noise::

    sensors:
      - {type: laser, model: ladar, rate_hz: 5, sigma_range: 0.02, max_range: 8.0}
    regions:
      d_th: 0.20              # RegionMapConfig: D_th (m), n_l, d_c (m), gate, deletion, ...
      n_l: 5
      d_c: 6.0
      gate: {lambda_th: 0.06}
      noise: {shape_fraction: 0.1}                  # covariance of region measurements (CML)
      landmarks: {max_lambda1: 0.25, min_points: 5}  # which regions become EKF landmarks
      draw: {circle_below: 0.20, length_scale: 1.0}  # how regions are drawn
      mode: map                                      # or cml

Validation errors name the key path (``regions.d_c: must be > 0, got -1.0``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import Enum, unique

from cmlkernel.config import require
from cmlkernel.pipeline import FilterConfig
from cmlkernel.types import Measurement
from features.region import RegionDrawConfig
from sensors.extract.regions import RegionNoiseConfig
from sensors.regionmap import RegionMapConfig


@unique
class RegionMode(str, Enum):
    """Which poses ``cml regions`` builds the region map from."""

    MAP = "map"  #: the true trajectory (map building alone, as in the paper)
    CML = "cml"  #: the CML estimate with region features in the EKF


@dataclass(frozen=True)
class LandmarkConfig:
    """Which clustered regions become EKF measurements in ``cml`` mode.

    The mean of a compact obstacle (a box, a chair, a table leg) stays put as the robot
    moves; the mean of a long wall follows the part of it in view, so walls make poor
    point landmarks and are left to the region map.

    Attributes:
        max_lambda1: largest major principal deviation (m) of a landmark region.
        min_points: fewest points of a landmark region.
    """

    max_lambda1: float = 0.25
    min_points: int = 5

    def __post_init__(self) -> None:
        require(self.max_lambda1 > 0, "max_lambda1", f"must be > 0, got {self.max_lambda1}")
        require(self.min_points >= 1, "min_points", f"must be >= 1, got {self.min_points}")

    def select(self, measurements: list[Measurement]) -> list[Measurement]:
        """The region measurements of ``measurements`` that qualify as landmarks (their
        ``attrs`` carry ``lam`` ``(2,)`` (m) and ``n``)."""
        return [m for m in measurements if float(m.attrs["lam"][0]) <= self.max_lambda1
                and int(m.attrs["n"]) >= self.min_points]


@dataclass(frozen=True)
class RegionsConfig(RegionMapConfig):
    """The scenario's ``regions`` key: the map builder's parameters
    (:class:`~sensors.regionmap.RegionMapConfig`, at the top level of the key) and what
    ``cml regions`` adds to them.

    Attributes:
        noise: covariance of the region measurements given to the EKF (``cml`` mode).
        landmarks: which clustered regions become EKF measurements (``cml`` mode).
        draw: how regions are drawn in ``regions.png`` and ``regions.json``.
        mode: the default of ``cml regions --mode``.
    """

    noise: RegionNoiseConfig = field(default_factory=RegionNoiseConfig)
    landmarks: LandmarkConfig = field(default_factory=LandmarkConfig)
    draw: RegionDrawConfig = field(default_factory=RegionDrawConfig)
    mode: RegionMode = RegionMode.MAP

    def filter_config(self, base: FilterConfig) -> FilterConfig:
        """``base`` with the region feature type gating, merging and drawing as this key
        says (``gate``, ``weighting``, ``draw``): the EKF's region features of ``cml``
        mode use the thresholds of the region map. Options the filter names itself
        (``filter.feature_types.region``) take precedence."""
        region = {"gate": self.gate, "weighting": self.weighting, "draw": self.draw,
                  **(base.feature_types.get("region") or {})}
        return dataclasses.replace(base, feature_types={**base.feature_types, "region": region})


__all__ = ["LandmarkConfig", "RegionMode", "RegionsConfig"]
