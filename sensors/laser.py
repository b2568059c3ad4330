"""2-D laser scans and scanner models.

A :class:`Scan` holds one sweep: beam angles (rad, anticlockwise in the sensor frame, 0
along the sensor's x axis), ranges (m) and a validity mask, plus the pose of the sensor on
the robot. Invalid returns (below the minimum, above the maximum, error codes, NaN) are
masked and never turned into points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.errors import ShapeError

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Scan:
    """One laser sweep.

    Attributes:
        time: time stamp (s).
        angles: beam angles ``(n,)`` in the sensor frame (rad).
        ranges: ranges ``(n,)`` (m); entries where ``valid`` is False are meaningless.
        valid: mask ``(n,)`` of usable returns.
        sensor: pose of the sensor on the robot ``(3,)``.
        sensor_id: name of the scanner.
    """

    time: float
    angles: Array
    ranges: Array
    valid: NDArray[np.bool_] | None = None
    sensor: Array = field(default_factory=lambda: np.zeros(3))
    sensor_id: str = "laser"

    def __post_init__(self) -> None:
        a = np.asarray(self.angles, dtype=float)
        r = np.asarray(self.ranges, dtype=float)
        if a.ndim != 1 or r.shape != a.shape:
            raise ShapeError(
                f"scan at t={self.time}: angles {a.shape} and ranges {r.shape} must be equal 1-D"
            )
        v = np.isfinite(r) & (r > 0)
        if self.valid is not None:
            vv = np.asarray(self.valid, dtype=bool)
            if vv.shape != r.shape:
                raise ShapeError(f"scan at t={self.time}: valid mask shape {vv.shape} != {r.shape}")
            v &= vv
        object.__setattr__(self, "angles", a)
        object.__setattr__(self, "ranges", r)
        object.__setattr__(self, "valid", v)
        object.__setattr__(self, "sensor", np.asarray(self.sensor, dtype=float))

    def __len__(self) -> int:
        return int(self.ranges.size)

    def points(self, frame: str = "sensor", pose: Array | None = None) -> Array:
        """Valid returns as points ``(k, 2)`` in the ``sensor``, ``robot`` or ``world`` frame
        (``world`` needs the robot ``pose``)."""
        v = self.valid
        assert v is not None
        a, r = self.angles[v], self.ranges[v]
        pts = np.stack([r * np.cos(a), r * np.sin(a)], -1)
        if frame == "sensor":
            return pts
        pts = geo.transform_point(self.sensor, pts)
        if frame == "robot":
            return pts
        if frame == "world":
            if pose is None:
                raise ValueError("frame='world' needs the robot pose")
            return geo.transform_point(np.asarray(pose, dtype=float), pts)
        raise ValueError(f"unknown frame {frame!r} (sensor, robot or world)")
