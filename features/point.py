"""Point feature: a landmark ``(x, y)`` in the world frame (metres).

Measured by range-bearing, range-only and bearing-only sensors. Range ``r`` is in metres,
bearing ``b`` in radians anticlockwise from the sensor's x axis:
``r = |p - s|``, ``b = atan2(p_y - s_y, p_x - s_x) - s_theta``.
"""

from __future__ import annotations

from typing import Any, ClassVar, Hashable

import numpy as np

from cmlkernel import geometry as geo
from cmlkernel.feature import Array, FeatureType, Initialization, Prediction, register_feature
from cmlkernel.types import Measurement, MeasurementKind

_RB = MeasurementKind.RANGE_BEARING
_R = MeasurementKind.RANGE
_B = MeasurementKind.BEARING


@register_feature
class PointFeature(FeatureType):
    name: ClassVar[str] = "point"
    dim: ClassVar[int] = 2
    measurement_kinds: ClassVar[frozenset[Hashable]] = frozenset({_RB, _R, _B})

    def measure(self, sensor_pose: Array, x: Array, kind: Hashable) -> Prediction:
        s = np.asarray(sensor_pose, dtype=float)
        x = np.asarray(x, dtype=float)
        dx = x[..., 0] - s[..., 0]
        dy = x[..., 1] - s[..., 1]
        q = np.maximum(dx * dx + dy * dy, 1e-18)
        r = np.sqrt(q)
        b = geo.wrap_angle(np.arctan2(dy, dx) - s[..., 2])
        shape = np.broadcast_shapes(s.shape[:-1], x.shape[:-1])
        zero = np.zeros(shape)
        # rows: d range, d bearing; w.r.t. sensor (x, y, theta) and point (x, y)
        Hr_s = np.stack(np.broadcast_arrays(-dx / r, -dy / r, zero), -1)
        Hb_s = np.stack(np.broadcast_arrays(dy / q, -dx / q, zero - 1.0), -1)
        Hr_f = np.stack(np.broadcast_arrays(dx / r, dy / r), -1)
        Hb_f = np.stack(np.broadcast_arrays(-dy / q, dx / q), -1)
        if kind == _RB:
            z = np.stack(np.broadcast_arrays(r, b), -1)
            return Prediction(z, np.stack([Hr_s, Hb_s], -2), np.stack([Hr_f, Hb_f], -2))
        if kind == _R:
            return Prediction(np.broadcast_to(r, shape)[..., None], Hr_s[..., None, :],
                              Hr_f[..., None, :])
        if kind == _B:
            return Prediction(np.broadcast_to(b, shape)[..., None], Hb_s[..., None, :],
                              Hb_f[..., None, :])
        raise ValueError(f"point feature cannot explain measurements of kind {kind!r}")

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

    def geometry(self, x: Array, extent: Any = None) -> Any:
        from shapely.geometry import Point

        return Point(float(x[0]), float(x[1]))
