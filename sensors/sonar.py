"""Polaroid-style sonar rings: transducer layout, returns, and the geometric constraint of
one return (paper 001 section 3, Polaroid sonar ring).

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
        return np.column_stack([self.radius * np.cos(a), self.radius * np.sin(a),
                                geo.wrap_angle(a)])

    def sigma(self, ranges: ArrayLike) -> Array:
        """Range std (m) of readings ``ranges`` (m)."""
        return np.maximum(self.sigma_range_frac * np.asarray(ranges, dtype=float),
                          self.sigma_range_min)

    def reading(self, time: float, ranges: ArrayLike, sensor_id: str = "sonar") -> SonarRing:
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
    """One firing of a ring (or set) of sonar transducers: the one sonar event type of the
    simulator and the log readers.

    Attributes:
        time: time stamp (s).
        ranges: ranges ``(n,)`` (m); entries where ``valid`` is False are meaningless.
        valid: usable returns ``(n,)`` (no-echo, maximum and out-of-range readings are not).
        sensors: transducer poses on the robot ``(n, 3)`` (x m, y m, heading rad), or None
            when a log does not give them (the ring model's layout is used then).
        beam_width: full opening angle of a transducer (rad), ``nan`` when unknown (the
            ring model's is used then).
        sensor_id: name of the ring.
        labels: the simulated origin of each return (world label) or None.
    """

    time: float
    ranges: Array
    valid: NDArray[np.bool_]
    sensors: Array | None = None
    beam_width: float = float("nan")
    sensor_id: str = "sonar"
    labels: tuple[int | None, ...] | None = field(default=None)

    def __post_init__(self) -> None:
        r = np.asarray(self.ranges, dtype=float)
        v = np.asarray(self.valid, dtype=bool)
        if r.ndim != 1 or v.shape != r.shape:
            raise ShapeError(f"sonar ring at t={self.time}: ranges {r.shape} and valid "
                             f"{v.shape} must be equal 1-D shapes")
        if self.sensors is not None:
            s = np.asarray(self.sensors, dtype=float)
            if s.shape != (r.size, 3):
                raise ShapeError(f"sonar ring at t={self.time}: ranges {r.shape}, valid "
                                 f"{v.shape} and sensor poses {s.shape} do not match")
            object.__setattr__(self, "sensors", s)
        if self.labels is not None and len(self.labels) != r.size:
            raise ShapeError(f"sonar ring at t={self.time}: {len(self.labels)} labels for "
                             f"{r.size} readings")
        object.__setattr__(self, "ranges", r)
        with np.errstate(invalid="ignore"):
            object.__setattr__(self, "valid", v & np.isfinite(r) & (r > 0))

    def __len__(self) -> int:
        return int(self.ranges.size)

    def measurements(self, model: SonarRingModel, beam_margin: float = 0.0) -> list[Measurement]:
        """The valid returns as range-only measurements.

        Args:
            model: the ring (range noise; transducer poses and beam width when the ring
                carries none; returns at or beyond its ``max_range`` or below its
                ``min_range`` are no returns).
            beam_margin: margin (rad) each side of the beam within which a feature may
                have answered (the features' beam pre-gates read it).

        Returns:
            One ``MeasurementKind.RANGE`` measurement per valid return, sensor pose = the
            transducer's pose on the robot; ``attrs``: ``beam_width`` (rad), ``beam_margin``
            (rad), ``fov`` (beam plus margins, for the association's view pre-filter),
            ``transducer`` index and ``max_range`` (m); ``label``: the simulated origin,
            when known.
        """
        poses = model.poses() if self.sensors is None else self.sensors
        if poses.shape[0] != self.ranges.size:
            raise ShapeError(f"sonar ring at t={self.time}: {self.ranges.size} readings for "
                             f"{poses.shape[0]} transducers")
        width = model.beam_width if not np.isfinite(self.beam_width) else float(self.beam_width)
        with np.errstate(invalid="ignore"):
            ok = self.valid & (self.ranges >= model.min_range) & (self.ranges < model.max_range)
        idx = np.flatnonzero(ok)
        sig = model.sigma(self.ranges[idx])
        attrs = {"beam_width": width, "beam_margin": float(beam_margin),
                 "fov": width + 2.0 * float(beam_margin), "max_range": model.max_range}
        out = []
        for k, i in enumerate(idx):
            lab = None if self.labels is None else self.labels[i]
            out.append(Measurement(MeasurementKind.RANGE, np.array([self.ranges[i]], dtype=float),
                                   np.array([[sig[k] ** 2]], dtype=float),
                                   time=self.time, sensor=poses[i], label=lab,
                                   sensor_id=self.sensor_id,
                                   attrs={**attrs, "transducer": int(i)}))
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
