"""Polaroid-style sonar rings: transducer layout, returns, and the geometric constraint of
one return (paper 001 section 3; REFERENCE.md, Polaroid sonar ring).

A return of range ``r`` from a transducer at world pose ``(x_s, y_s, theta_s)`` with beam
width ``beta`` says that *some* surface met a ray of the cone at normal incidence (sonar
returns are mostly specular):

* a line (wall) whose normal angle ``theta`` lies in ``[theta_s - beta/2, theta_s + beta/2]``
  with ``rho = x_s cos(theta) + y_s sin(theta) + r``;
* or a point (corner, edge) at ``(x_s + r cos(theta), y_s + r sin(theta))`` for ``theta`` in
  the same interval.

Every return in the filter is a range-only measurement (``MeasurementKind.RANGE``) carrying
the beam width and transducer axis in its ``attrs``, so features can pre-gate it by the
cone before the Mahalanobis test.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import require
from cmlkernel.errors import ShapeError
from cmlkernel.types import Measurement, MeasurementKind

Array = NDArray[np.float64]


@dataclass(frozen=True)
class SonarRingModel:
    """A ring of ``count`` transducers of radius ``radius`` (m) around the robot centre.

    Transducer ``i`` points at ``first_angle_deg + i * 360 / count`` degrees (anticlockwise
    from the robot's heading, or clockwise when ``clockwise``). Defaults: a B21's 24
    transducers, 30 deg Polaroid beam, 0.15-10.7 m, range noise 1 % of the reading.
    """

    count: int = 24
    radius: float = 0.25
    beam_width_deg: float = 30.0
    min_range: float = 0.15
    max_range: float = 10.7
    sigma_range_frac: float = 0.01
    sigma_range_min: float = 0.005
    first_angle_deg: float = 0.0
    clockwise: bool = False

    def __post_init__(self) -> None:
        require(self.count >= 1, "count", f"must be >= 1, got {self.count}")
        require(self.radius >= 0, "radius", "must be >= 0")
        require(0 < self.beam_width_deg < 180, "beam_width_deg", "must be in (0, 180)")
        require(0 <= self.min_range < self.max_range, "min_range", "must be in [0, max_range)")
        require(self.sigma_range_frac >= 0 and self.sigma_range_min > 0, "sigma_range_frac",
                "range noise must be >= 0 (and its floor > 0)")

    @property
    def beam_width(self) -> float:
        return float(np.deg2rad(self.beam_width_deg))

    def poses(self) -> Array:
        """Transducer poses on the robot ``(count, 3)`` (x m, y m, heading rad)."""
        sign = -1.0 if self.clockwise else 1.0
        a = np.deg2rad(self.first_angle_deg) + sign * np.arange(self.count) * 2 * np.pi / self.count
        return np.column_stack([self.radius * np.cos(a), self.radius * np.sin(a), geo.wrap_angle(a)])

    def sigma(self, ranges: ArrayLike) -> Array:
        """Range std (m) of readings ``ranges`` (m)."""
        return np.maximum(self.sigma_range_frac * np.asarray(ranges, dtype=float),
                          self.sigma_range_min)

    def reading(self, time: float, ranges: ArrayLike, sensor_id: str = "sonar") -> "SonarRing":
        """A :class:`SonarRing` from raw ranges (m), one per transducer; readings outside
        ``[min_range, max_range)`` (maximum readings included) and NaN are no returns."""
        r = np.asarray(ranges, dtype=float).reshape(-1)
        if r.size != self.count:
            raise ShapeError(f"sonar ring at t={time}: {r.size} readings for {self.count} "
                             "transducers")
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(r) & (r >= self.min_range) & (r < self.max_range)
        return SonarRing(time, r, valid, self.poses(), self.beam_width, sensor_id)


@dataclass(frozen=True, eq=False)
class SonarRing:
    """One firing of a ring: ranges ``(n,)`` (m), validity ``(n,)``, transducer poses on the
    robot ``(n, 3)`` and the beam width (rad)."""

    time: float
    ranges: Array
    valid: NDArray[np.bool_]
    sensors: Array
    beam_width: float
    sensor_id: str = "sonar"
    labels: tuple[int | None, ...] | None = field(default=None)

    def __post_init__(self) -> None:
        r = np.asarray(self.ranges, dtype=float)
        v = np.asarray(self.valid, dtype=bool)
        s = np.asarray(self.sensors, dtype=float)
        if r.ndim != 1 or v.shape != r.shape or s.shape != (r.size, 3):
            raise ShapeError(f"sonar ring at t={self.time}: ranges {r.shape}, valid {v.shape} "
                             f"and sensor poses {s.shape} do not match")
        object.__setattr__(self, "ranges", r)
        object.__setattr__(self, "valid", v & np.isfinite(r))
        object.__setattr__(self, "sensors", s)

    def measurements(self, model: SonarRingModel) -> list[Measurement]:
        """The valid returns as range-only measurements (``attrs``: beam width, transducer
        index; ``label``: the simulated origin, when known)."""
        out = []
        idx = np.flatnonzero(self.valid)
        sig = model.sigma(self.ranges[idx])
        for k, i in enumerate(idx):
            lab = None if self.labels is None else self.labels[i]
            out.append(Measurement(MeasurementKind.RANGE, [self.ranges[i]], [[sig[k] ** 2]],
                                   time=self.time, sensor=self.sensors[i], label=lab,
                                   sensor_id=self.sensor_id,
                                   attrs={"beam_width": self.beam_width, "transducer": int(i),
                                          "max_range": model.max_range}))
        return out


def line_constraint(sensor_pose: ArrayLike, r: float, beam_width: float,
                    thetas: ArrayLike | None = None, n: int = 31) -> tuple[Array, Array]:
    """Lines a return can come from: normal angles ``theta`` across the beam and
    ``rho = x_s cos(theta) + y_s sin(theta) + r`` (world frame). Returns ``(theta, rho)``."""
    s = np.asarray(sensor_pose, dtype=float)
    th = (np.linspace(-beam_width / 2, beam_width / 2, n) if thetas is None
          else np.asarray(thetas, dtype=float)) + s[2]
    return geo.wrap_angle(th), s[0] * np.cos(th) + s[1] * np.sin(th) + r


def point_constraint(sensor_pose: ArrayLike, r: float, beam_width: float,
                     n: int = 31) -> Array:
    """Points a return can come from: the arc of radius ``r`` across the beam ``(n, 2)``."""
    s = np.asarray(sensor_pose, dtype=float)
    th = np.linspace(-beam_width / 2, beam_width / 2, n) + s[2]
    return np.column_stack([s[0] + r * np.cos(th), s[1] + r * np.sin(th)])
