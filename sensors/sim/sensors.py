"""Simulated sensors of point landmarks: range-bearing, range-only and bearing-only.

Each sensor sees the landmarks within ``max_range`` and its field of view, adds Gaussian
noise, and adds clutter: a Poisson number (mean ``clutter``) of spurious detections per scan,
uniform over the area of the field of view, with no label.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import Registry, require
from cmlkernel.types import Measurement, MeasurementKind
from sensors.sim.world import World

if TYPE_CHECKING:
    from cmlkernel.stages import FrontEnd

Array = NDArray[np.float64]


@dataclass
class SensorConfig:
    """Base of the scenario's ``sensors`` entries; ``type`` selects the subclass."""

    registry = Registry("sensor")

    rate_hz: float = 5.0
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = ""

    def __post_init__(self) -> None:
        require(self.rate_hz > 0, "rate_hz", f"must be > 0, got {self.rate_hz}")

    def make(self, world: object) -> SimulatedSensor:  # pragma: no cover - abstract
        raise NotImplementedError


class SimulatedSensor:
    """A sensor instance in a world: ``observe(pose, time, rng) -> measurements``."""

    config: SensorConfig

    def stage(self) -> FrontEnd | None:
        """The sensor's part in the pipeline's step, given to ``Cml`` at construction
        (a sonar ring's grouping), or None."""
        return None

    def observe(self, pose: Array, time: float, rng: np.random.Generator,
                step: int = 0) -> list[Measurement]:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass
class _PointSensorConfig(SensorConfig):
    max_range: float = 30.0
    min_range: float = 0.0
    fov_deg: float = 360.0
    clutter: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self.max_range > 0, "max_range", f"must be > 0, got {self.max_range}")
        require(0 <= self.min_range < self.max_range, "min_range", "must be in [0, max_range)")
        require(0 < self.fov_deg <= 360, "fov_deg", f"must be in (0, 360], got {self.fov_deg}")
        require(self.clutter >= 0, "clutter", f"must be >= 0, got {self.clutter}")

    kind: ClassVar[MeasurementKind] = MeasurementKind.RANGE_BEARING

    def sigmas(self) -> Array:  # pragma: no cover - abstract
        raise NotImplementedError

    def make(self, world: object) -> PointSensor:
        if not isinstance(world, World):
            raise TypeError(f"a point sensor observes a World's landmarks, "
                            f"got {type(world).__name__}")
        return PointSensor(self, np.asarray(world.landmarks, dtype=np.float64))


@SensorConfig.registry.register("range_bearing")
@dataclass
class RangeBearingConfig(_PointSensorConfig):
    """``{type: range_bearing, max_range, fov_deg, rate_hz, sigma_range, sigma_bearing_deg,
    clutter}``: range (m) and bearing (rad) of point landmarks."""

    sigma_range: float = 0.1
    sigma_bearing_deg: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self.sigma_range > 0, "sigma_range", f"must be > 0, got {self.sigma_range}")
        require(self.sigma_bearing_deg > 0, "sigma_bearing_deg",
                f"must be > 0, got {self.sigma_bearing_deg}")

    def sigmas(self) -> Array:
        return np.array([self.sigma_range, np.deg2rad(self.sigma_bearing_deg)])


@SensorConfig.registry.register("range_only")
@dataclass
class RangeOnlyConfig(_PointSensorConfig):
    """``{type: range_only, max_range, fov_deg, rate_hz, sigma_range, clutter}``."""

    sigma_range: float = 0.1
    kind: ClassVar[MeasurementKind] = MeasurementKind.RANGE

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self.sigma_range > 0, "sigma_range", f"must be > 0, got {self.sigma_range}")

    def sigmas(self) -> Array:
        return np.array([self.sigma_range])


@SensorConfig.registry.register("bearing_only")
@dataclass
class BearingOnlyConfig(_PointSensorConfig):
    """``{type: bearing_only, max_range, fov_deg, rate_hz, sigma_bearing_deg, clutter}``."""

    sigma_bearing_deg: float = 1.0
    kind: ClassVar[MeasurementKind] = MeasurementKind.BEARING

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self.sigma_bearing_deg > 0, "sigma_bearing_deg",
                f"must be > 0, got {self.sigma_bearing_deg}")

    def sigmas(self) -> Array:
        return np.array([np.deg2rad(self.sigma_bearing_deg)])


class PointSensor(SimulatedSensor):
    """Range/bearing observations of point landmarks ``(N, 2)`` (labels = indices)."""

    config: _PointSensorConfig

    def __init__(self, config: _PointSensorConfig, landmarks: Array):
        self.config = config
        self.landmarks = landmarks.reshape(-1, 2)
        self.mount = np.asarray(config.mount, dtype=float)
        sig = config.sigmas()
        self.R = np.diag(sig**2)
        self._sig = sig
        self.fov = np.deg2rad(config.fov_deg)
        self.sensor_id = config.name or config.type_name  # type: ignore[attr-defined]

    def observe(self, pose: Array, time: float, rng: np.random.Generator,
                step: int = 0) -> list[Measurement]:
        c = self.config
        sp = geo.compose(pose, self.mount)
        d = self.landmarks - sp[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        b = geo.wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - sp[2])
        seen = (r <= c.max_range) & (r >= c.min_range)
        if c.fov_deg < 360:
            seen &= np.abs(b) <= self.fov / 2
        idx = np.flatnonzero(seen)
        rb = np.column_stack([r[idx], b[idx]])
        # noise is drawn for every landmark so draws do not depend on what is visible
        noise = rng.standard_normal((self.landmarks.shape[0], 2))[idx] * self._full_sig()
        rb = rb + noise
        n_clutter = rng.poisson(c.clutter) if c.clutter > 0 else 0
        if n_clutter:
            rr = np.sqrt(rng.uniform(c.min_range**2, c.max_range**2, n_clutter))
            bb = rng.uniform(-self.fov / 2, self.fov / 2, n_clutter) if c.fov_deg < 360 \
                else rng.uniform(-np.pi, np.pi, n_clutter)
            rb = np.vstack([rb, np.column_stack([rr, bb])])
        labels = list(idx) + [None] * n_clutter
        cols = {MeasurementKind.RANGE_BEARING: [0, 1], MeasurementKind.RANGE: [0],
                MeasurementKind.BEARING: [1]}[c.kind]
        out = []
        for k in range(rb.shape[0]):
            z = rb[k, cols].copy()
            if c.kind is not MeasurementKind.RANGE:
                z[-1] = geo.wrap_angle(z[-1])
            lab = labels[k]
            out.append(Measurement(c.kind, z, self.R, time=time, sensor=self.mount,
                                   label=None if lab is None else int(lab),
                                   sensor_id=self.sensor_id,
                                   attrs={"max_range": c.max_range, "fov": self.fov}))
        return out

    def _full_sig(self) -> Array:
        """Per-component std of (range, bearing) noise; unused components get zero."""
        c = self.config
        if c.kind is MeasurementKind.RANGE_BEARING:
            return self._sig
        if c.kind is MeasurementKind.RANGE:
            return np.array([self._sig[0], 0.0])
        return np.array([0.0, self._sig[0]])


def front_ends_of(sensors: Sequence[SimulatedSensor]) -> list[FrontEnd]:
    """The front ends of ``sensors`` that take part in the pipeline, in sensor order."""
    return [fe for fe in (s.stage() for s in sensors) if fe is not None]
