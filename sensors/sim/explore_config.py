"""The scenario's ``explore`` key: markers, homing controller and floor slip of ``cml explore``.

Example::

    explore:
      markers: {spacing: 1.5}
      homing: {speed: 0.4, switch_distance: 0.5, park_tolerance: 0.005}
      floor: {cell: 1.0, mat_fraction: 0.5, tile_slip: 0.01, mat_slip: 0.05, seed: 3}

The exploration path itself is the scenario's ``trajectory`` (its waypoints are the
teleoperated path; ``loops`` below 1 ends it before it closes).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cmlkernel.config import require

Array = NDArray[np.float64]


@dataclass
class MarkerConfig:
    """Free-space markers: one is dropped whenever the robot's estimate is more than
    ``spacing`` (m) from every marker."""

    spacing: float = 1.5

    def __post_init__(self) -> None:
        require(self.spacing > 0, "spacing", f"must be > 0, got {self.spacing}")


@dataclass
class HomingConfig:
    """The return controller, fed the filter's estimate only.

    Attributes:
        speed: cruising speed (m/s).
        turn_gain: heading gain (1/s); turn rate limited to ``max_turn_deg`` (deg/s).
        turn_in_place_deg: heading errors beyond this turn on the spot first.
        switch_distance: an intermediate marker counts as passed within this (m).
        approach_gain: speed gain (1/s) of the final approach, ``v = gain * distance``.
        min_speed: slowest approach speed (m/s).
        park_tolerance: parked when the estimate is within this of the start (m): the
            tightened tolerance of the last marker.
        heading_tolerance_deg: then turned to the start heading within this (deg).
        settle_s: standing still this long (s) before checking the parked pose again.
        retries: re-approaches allowed after a check fails.
        max_time_s: give up homing after this long (s).
    """

    speed: float = 0.4
    turn_gain: float = 1.5
    max_turn_deg: float = 45.0
    turn_in_place_deg: float = 40.0
    switch_distance: float = 0.5
    approach_gain: float = 0.6
    min_speed: float = 0.01
    park_tolerance: float = 0.005
    heading_tolerance_deg: float = 0.5
    settle_s: float = 1.0
    retries: int = 3
    max_time_s: float = 900.0

    def __post_init__(self) -> None:
        for key in ("speed", "turn_gain", "max_turn_deg", "turn_in_place_deg",
                    "switch_distance", "approach_gain", "min_speed", "park_tolerance",
                    "heading_tolerance_deg", "max_time_s"):
            v = getattr(self, key)
            require(v > 0, key, f"must be > 0, got {v}")
        require(self.min_speed <= self.speed, "min_speed", "must be <= speed")
        require(self.park_tolerance < self.switch_distance, "park_tolerance",
                "must be below switch_distance (the tightened tolerance)")
        require(self.settle_s >= 0, "settle_s", "must be >= 0")
        require(self.retries >= 0, "retries", "must be >= 0")


@dataclass
class FloorConfig:
    """Mixed floor: square cells of ``cell`` (m), a ``mat_fraction`` of them carpet mats
    (drawn with ``seed``), the others tiles. Wheel odometry's speed and turn-rate errors
    get a std of ``slip`` times the true value on top of the robot's ``sigma_v`` and
    ``sigma_omega_deg`` (``tile_slip`` / ``mat_slip``); the filter, which does not know the
    floor, assumes ``mat_slip`` everywhere."""

    cell: float = 1.0
    mat_fraction: float = 0.5
    tile_slip: float = 0.01
    mat_slip: float = 0.05
    seed: int = 0

    def __post_init__(self) -> None:
        require(self.cell > 0, "cell", f"must be > 0, got {self.cell}")
        require(0 <= self.mat_fraction <= 1, "mat_fraction", "must be in [0, 1]")
        require(self.tile_slip >= 0, "tile_slip", "must be >= 0")
        require(self.mat_slip >= 0, "mat_slip", "must be >= 0")

    def slip_at(self, xy: Array) -> float:
        """Slip fraction of the cell under ``xy`` (m)."""
        i, j = (int(v) for v in np.floor(np.asarray(xy, dtype=float)[:2] / self.cell))
        u = np.random.default_rng([self.seed & 0xFFFFFFFF, i & 0xFFFFFFFF, j & 0xFFFFFFFF])
        return self.mat_slip if u.random() < self.mat_fraction else self.tile_slip


@dataclass
class ExploreConfig:
    """The scenario's ``explore`` key (see the module docstring)."""

    markers: MarkerConfig = field(default_factory=MarkerConfig)
    homing: HomingConfig = field(default_factory=HomingConfig)
    floor: FloorConfig | None = None
