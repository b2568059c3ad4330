"""Point feature: a landmark ``(x, y)`` in the world frame (metres).

Measured by range-bearing, range-only and bearing-only sensors. Range ``r`` is in metres,
bearing ``b`` in radians anticlockwise from the sensor's x axis:
``r = |p - s|``, ``b = atan2(p_y - s_y, p_x - s_x) - s_theta``.

A sonar return is a range measurement whose ``attrs`` carry the transducer's
``beam_width`` (rad): a point (a corner, an edge) can only have answered from inside the
beam, so :meth:`PointFeature.pregate` refuses points outside it (paper 001 section 3).
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from typing import Any, ClassVar

import numpy as np

from cmlkernel import geometry as geo
from cmlkernel.feature import Array, FeatureType, Initialization, Prediction, register_feature
from cmlkernel.multiview import Solutions, two_circle_intersection, two_ray_intersection
from cmlkernel.types import Measurement, MeasurementKind

_RB = MeasurementKind.RANGE_BEARING
_R = MeasurementKind.RANGE
_B = MeasurementKind.BEARING


@register_feature
class PointFeature(FeatureType):
    name: ClassVar[str] = "point"
    dim: ClassVar[int] = 2
    measurement_kinds: ClassVar[frozenset[Hashable]] = frozenset({_RB, _R, _B})
    new_feature_kinds: ClassVar[frozenset[Hashable] | None] = frozenset({_RB, _R, _B})

    def measure(self, sensor_pose: Array, x: Array, kind: Hashable) -> Prediction:
        s = np.asarray(sensor_pose, dtype=float)
        x = np.asarray(x, dtype=float)
        shape = np.broadcast_shapes(s.shape[:-1], x.shape[:-1])
        dx = x[..., 0] - s[..., 0]
        dy = x[..., 1] - s[..., 1]
        q = np.maximum(dx * dx + dy * dy, 1e-18)
        r = np.sqrt(q)
        if kind == _RB:
            rows, rr, rb = 2, 0, 1
        elif kind == _R:
            rows, rr, rb = 1, 0, -1
        elif kind == _B:
            rows, rr, rb = 1, -1, 0
        else:
            raise ValueError(f"point feature cannot explain measurements of kind {kind!r}")
        z = np.empty(shape + (rows,))
        Hs = np.zeros(shape + (rows, 3))
        Hf = np.empty(shape + (rows, 2))
        if rr >= 0:  # range row: d r / d(sensor x, y, theta), d r / d(point x, y)
            z[..., rr] = r
            Hs[..., rr, 0] = -dx / r
            Hs[..., rr, 1] = -dy / r
            Hf[..., rr, 0] = dx / r
            Hf[..., rr, 1] = dy / r
        if rb >= 0:  # bearing row
            z[..., rb] = geo.wrap_angle(np.arctan2(dy, dx) - s[..., 2])
            Hs[..., rb, 0] = dy / q
            Hs[..., rb, 1] = -dx / q
            Hs[..., rb, 2] = -1.0
            Hf[..., rb, 0] = -dy / q
            Hf[..., rb, 1] = dx / q
        return Prediction(z, Hs, Hf)

    def measurement_angles(self, kind: Hashable) -> tuple[int, ...]:
        if kind == _RB:
            return (1,)
        if kind == _B:
            return (0,)
        return ()

    def invert(self, sensor_pose: Array, measurement: Measurement) -> Initialization | None:
        if measurement.kind != _RB:
            return None
        r, b = measurement.z
        a = sensor_pose[2] + b
        c, s = np.cos(a), np.sin(a)
        x = np.array([sensor_pose[0] + r * c, sensor_pose[1] + r * s])
        G_s = np.array([[1.0, 0.0, -r * s], [0.0, 1.0, r * c]])
        G_z = np.array([[c, -r * s], [s, r * c]])
        return Initialization(x, (G_s,), (G_z,))

    def invert_multi_solutions(
        self, sensor_poses: Array, measurements: Sequence[Measurement]
    ) -> Sequence[Initialization]:
        """Two range-only returns: both circle intersections; two bearings: the ray
        intersection (paper 001, section 4, equation 11). Other combinations have no closed
        form here and defer to least squares (empty list)."""
        kinds = {m.kind for m in measurements}
        if len(measurements) == 2 and kinds == {_R}:
            return two_circle_intersection(sensor_poses, [m.z[0] for m in measurements])
        if len(measurements) == 2 and kinds == {_B}:
            return two_ray_intersection(sensor_poses, [m.z[0] for m in measurements])
        return Solutions()

    def invert_multi(
        self, sensor_poses: Array, measurements: Sequence[Measurement]
    ) -> Initialization | None:
        """The multi-view solution when it is unique (two rays), else ``None``."""
        sols = self.invert_multi_solutions(sensor_poses, measurements)
        return sols[0] if len(sols) == 1 else None

    def pregate(self, x: Array, extent: Any, measurement: Measurement, sensor_pose: Array) -> bool:
        """For a sonar return (RANGE with ``attrs["beam_width"]``): whether the point's
        bearing from the transducer at world pose ``sensor_pose`` lies within half the beam
        plus ``attrs.get("beam_margin", 0)`` (rad). Every other measurement passes."""
        attrs = measurement.attrs
        if measurement.kind != _R or not attrs or "beam_width" not in attrs:
            return True
        half = 0.5 * float(attrs["beam_width"]) + float(attrs.get("beam_margin", 0.0))
        b = np.arctan2(x[1] - sensor_pose[1], x[0] - sensor_pose[0]) - sensor_pose[2]
        return bool(abs(geo.wrap_angle(b)) <= half)

    def pregates(self, measurement: Measurement) -> bool:
        """Only sonar returns (RANGE with a beam width) are pre-gated."""
        return measurement.kind == _R and "beam_width" in (measurement.attrs or {})

    def in_view(
        self, sensor_pose: Array, x: Array, max_range: float, fov: float, margin: float = 0.0
    ) -> np.ndarray:
        x = np.asarray(x, dtype=float).reshape(-1, 2)
        d = x - sensor_pose[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        ok = r <= max_range + margin
        if fov < 2 * np.pi:
            b = geo.wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - sensor_pose[2])
            ang_margin = np.arctan2(margin, np.maximum(r, 1e-9))
            ok &= np.abs(b) <= fov / 2 + ang_margin
        return ok

    def to_parent(self, pose: Array, x: Array) -> tuple[Array, Array, Array]:
        """``pose (+) x`` for points ``(k, 2)`` in the frame ``pose`` ``(3,)``."""
        return geo.transform_point(pose, np.asarray(x, dtype=float).reshape(-1, 2),
                                   jacobians=True)

    def geometry(self, x: Array, extent: Any = None) -> Any:
        from shapely.geometry import Point

        return Point(float(x[0]), float(x[1]))
