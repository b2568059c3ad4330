"""Line feature: an infinite line ``(rho, theta)`` in the world frame, with segment endpoints
kept outside the filter (SPMap, paper 001 section 2; Castellanos & Tardos).

The line is the set of points ``p`` with ``p . (cos theta, sin theta) = rho``: ``theta`` is
the direction of its normal (rad) and ``rho`` (m) its signed distance from the origin.
A sensor at world pose ``(x, y, phi)`` measures the same line in its own frame as

    theta_r = theta - phi,    rho_r = rho - x cos theta - y sin theta,

and reports it with ``rho_r >= 0``: when ``rho_r < 0`` the prediction flips to
``(-rho_r, theta_r + pi)`` and the ``rho`` row of the Jacobians changes sign. The
innovation puts an observed line in the same branch as its prediction (a line passing
near the sensor may be reported with either normal).

Only the line is estimated; where along it the wall is seen is not observable from its
parameters, so the *extent* -- the two world endpoints of the mapped segment -- lives
outside the filter and grows by projecting each newly observed endpoint on the current
line estimate. Pairing a segment with a mapped line also requires the two to overlap
along the line, or the gap between them to be unseen (:meth:`LineFeature.pregate`); the
extent (:class:`LineExtent`) remembers which of its ends a scan showed to be real ends
of the surface, and no segment beyond such an end is paired with the line.

Sonar (paper 001 section 3, Polaroid sonar ring): a wall answers a
transducer specularly, so a line also explains a range-only return
(``MeasurementKind.RANGE``) as the perpendicular distance from the transducer,

    r = |rho - x cos theta - y sin theta|,

when the direction of the line's normal from the transducer lies within the beam (its
``attrs["beam_width"]``) plus a margin (:meth:`LineFeature.pregate`). The foot of that
perpendicular is the point of the wall that answered; it extends the mapped extent.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, cast

import numpy as np

from cmlkernel import geometry as geo
from cmlkernel.config import from_mapping
from cmlkernel.errors import ConfigError, ShapeError
from cmlkernel.feature import Array, FeatureType, Initialization, Prediction, register_feature
from cmlkernel.types import Measurement, MeasurementKind

_LINE = MeasurementKind.LINE
_RANGE = MeasurementKind.RANGE


@dataclass(frozen=True)
class LineFeatureConfig:
    """Settings of the line feature type.

    Attributes:
        overlap_tolerance: an observed segment may miss the mapped extent by this much
            along the line (m) and still be paired with it.
        init_max_curvature: a segment starts a new line only when the ``(rho, theta)``
            Gaussian it gives would stay honest seen from anywhere within the scanner's
            range (its ``attrs["max_range"]``, at least its own ``rho``): half that range
            times its direction variance, the bend of ``rho`` at one std of direction, at
            most this fraction of the std of its offset at the centroid. The EKF's
            Jacobians at a line whose direction is poorly known are wrong by the
            direction error times the lever arm to the sensor, and with a handful of such
            lines in the map (door jambs and pilaster faces, 0.3 m, from a few metres:
            direction std 0.02-0.05 rad) the robot's estimate becomes overconfident
            within one pass. Poorer segments still update lines already mapped. ``inf``
            lets any segment start a line.
        half_length: half length (m) of the drawn geometry of a line that has no extent.
        beam_margin_deg: a sonar return (RANGE with ``beam_width`` in its attrs) may come
            from the line when the line's normal from the transducer lies within half the
            beam plus this margin (deg), unless the measurement's ``attrs["beam_margin"]``
            (rad) says otherwise.
        one_sided: a mapped line is a surface seen from one side (the side of the
            sensor that mapped it, :attr:`LineExtent.facing`): a segment seen from the
            other side -- the back of a wall, or a parallel wall across the robot
            explained through the innovation's opposite-normal branch -- is not paired
            with it (:meth:`LineFeature.pregate`). A laser cannot see through a wall, so
            both sides of one line are two surfaces.
        side_sigmas: the side test applies only to segments whose sensor-frame ``rho``
            exceeds this many of its stds (nearer, the reported normal is ambiguous).
        max_unseen_gap: an observed segment further than this (plus ``overlap_tolerance``)
            from the mapped extent along the line updates the line but does not extend
            the extent (m; :meth:`LineFeature.update_extent`).
    """

    overlap_tolerance: float = 0.5
    init_max_curvature: float = 0.3
    half_length: float = 5.0
    beam_margin_deg: float = 5.0
    one_sided: bool = True
    side_sigmas: float = 3.0
    max_unseen_gap: float = 3.0

    def __post_init__(self) -> None:
        if not self.max_unseen_gap >= 0:
            raise ConfigError(f"must be >= 0, got {self.max_unseen_gap}", key="max_unseen_gap")
        if not self.overlap_tolerance >= 0:
            raise ConfigError(f"must be >= 0, got {self.overlap_tolerance}",
                              key="overlap_tolerance")
        if not self.init_max_curvature > 0:
            raise ConfigError(f"must be > 0, got {self.init_max_curvature}",
                              key="init_max_curvature")
        if not self.half_length > 0:
            raise ConfigError(f"must be > 0, got {self.half_length}", key="half_length")
        if not 0 <= self.beam_margin_deg < 90:
            raise ConfigError(f"must be in [0, 90), got {self.beam_margin_deg}",
                              key="beam_margin_deg")
        if not self.side_sigmas >= 0:
            raise ConfigError(f"must be >= 0, got {self.side_sigmas}", key="side_sigmas")


def _normal(theta: Array) -> Array:
    return np.stack([np.cos(theta), np.sin(theta)], -1)


def _direction(theta: Array) -> Array:
    """Unit direction along the line ``(-sin theta, cos theta)``."""
    return np.stack([-np.sin(theta), np.cos(theta)], -1)


def project(x: Array, points: Array) -> Array:
    """Feet ``(..., 2)`` of world points ``(..., 2)`` on the line ``x = (rho, theta)``."""
    n = _normal(np.asarray(x[1], dtype=float))
    p = np.asarray(points, dtype=float)
    return cast("Array", p - (p @ n - x[0])[..., None] * n)


def along(x: Array, points: Array) -> Array:
    """Coordinates ``(...)`` (m) of points along the line ``x``, in its direction
    ``(-sin theta, cos theta)``."""
    return np.asarray(points, dtype=float) @ _direction(np.asarray(x[1], dtype=float))


class LineExtent(np.ndarray):
    """The mapped extent of a line: its two world endpoints ``(2, 2)`` (m), ordered along
    the line when made, with ``closed`` ``(2,)``: whether a scan once showed the surface
    really ending at that endpoint (the beam past it hit something farther, see
    :attr:`sensors.extract.segments.LineSegment.open_ends`) rather than running on out of
    sight (beyond range, occluded, grazing), and ``facing``: the world direction (rad)
    from the surface towards the laser that mapped it (its front), or None when unknown
    (a sonar-made line, a plain array). A plain ``(2, 2)`` array reads as two open ends;
    ``np.asarray`` gives the endpoints alone."""

    closed: tuple[bool, bool]
    facing: float | None

    def __new__(cls, points: Array, closed: tuple[bool, bool] = (False, False),
                facing: float | None = None) -> LineExtent:
        obj = np.array(points, dtype=float).view(cls)
        obj.closed = (bool(closed[0]), bool(closed[1]))
        obj.facing = None if facing is None else float(facing)
        return obj

    def __array_finalize__(self, obj: Any) -> None:
        self.closed = getattr(obj, "closed", (False, False))
        self.facing = getattr(obj, "facing", None)

    def __reduce__(self) -> Any:
        return (LineExtent, (np.asarray(self), self.closed, self.facing))


def extent_closed(extent: Any) -> tuple[bool, bool]:
    """The ``closed`` flags of an extent (:class:`LineExtent`); two open ends otherwise."""
    return getattr(extent, "closed", (False, False))


def _closed_ends(measurement: Measurement) -> tuple[bool, bool]:
    """Which endpoints of a LINE measurement's segment are real ends of the surface (the
    negation of its ``attrs["open_ends"]``; none without them, or for a sonar return)."""
    if measurement.kind != _LINE:
        return (False, False)
    open_ends = (measurement.attrs or {}).get("open_ends")
    if open_ends is None:
        return (False, False)
    return (not bool(open_ends[0]), not bool(open_ends[1]))


def observed_facing(measurement: Measurement, sensor_pose: Array) -> float | None:
    """World direction (rad) from a LINE measurement's line towards the sensor at world
    pose ``sensor_pose`` ``(3,)``: ``theta_r + phi + pi`` (the sensor-frame normal points
    from the sensor to the line, ``rho_r >= 0``); None for other kinds."""
    if measurement.kind != _LINE:
        return None
    return float(geo.wrap_angle(float(measurement.z[1]) + float(sensor_pose[2]) + np.pi))


def observed_endpoints(measurement: Measurement, sensor_pose: Array) -> Array | None:
    """World endpoints ``(2, 2)`` of a LINE measurement's segment, or None without any."""
    e = (measurement.attrs or {}).get("endpoints")
    if e is None:
        return None
    e = np.asarray(e, dtype=float)
    if e.shape != (2, 2):
        raise ShapeError(f"measurement endpoints must have shape (2, 2), got {e.shape}")
    return geo.transform_point(np.asarray(sensor_pose, dtype=float), e)


def _observed_points(x: Array, measurement: Measurement, sensor_pose: Array) -> Array | None:
    """World points ``(k, 2)`` of the line a measurement saw: a segment's endpoints, or the
    foot of the perpendicular from the transducer for a sonar range; None without any."""
    if measurement.kind == _RANGE:
        return project(x, np.asarray(sensor_pose, dtype=float)[None, :2])
    return observed_endpoints(measurement, sensor_pose)


@register_feature
class LineFeature(FeatureType):
    """Infinite line ``(rho m, theta rad)`` in the world frame; extent: world endpoints
    ``(2, 2)`` ordered along ``(-sin theta, cos theta)``.

    Explains LINE measurements (a segment in the sensor frame) and sonar RANGE returns
    (perpendicular distance); new features of RANGE measurements are points by default
    (:attr:`new_feature_kinds`), a sonar front end creates lines explicitly.

    Args:
        config: :class:`LineFeatureConfig`.
    """

    name: ClassVar[str] = "line"
    dim: ClassVar[int] = 2
    measurement_kinds: ClassVar[frozenset[Hashable]] = frozenset({_LINE, _RANGE})
    new_feature_kinds: ClassVar[frozenset[Hashable] | None] = frozenset({_LINE})
    state_angles: ClassVar[tuple[int, ...]] = (1,)

    def __init__(self, config: LineFeatureConfig | None = None):
        self.config = config or LineFeatureConfig()

    @classmethod
    def from_options(cls, options: Mapping[str, object]) -> LineFeature:
        """A line type configured by :class:`LineFeatureConfig` keys
        (``filter.feature_types.line``)."""
        return cls(from_mapping(LineFeatureConfig, options))

    def __repr__(self) -> str:
        return f"LineFeature({self.config})"

    # ---- measurement model -------------------------------------------------------------
    def measure(self, sensor_pose: Array, x: Array, kind: Hashable) -> Prediction:
        """Sensor-frame line ``(rho_r >= 0, theta_r)`` seen from world pose ``sensor_pose``
        ``(..., 3)``; Jacobians w.r.t. the sensor pose ``(..., 2, 3)`` and the line
        ``(..., 2, 2)`` (with the rho < 0 flip: rho, theta -> -rho, theta + pi and the rho row
        negated).

        For ``kind`` RANGE (a sonar return): ``z = |rho_r|`` ``(..., 1)``, the perpendicular
        distance, with the rho rows of the same Jacobians ``(..., 1, 3)`` and ``(..., 1, 2)``.
        """
        if kind == _RANGE:
            return self._measure_range(sensor_pose, x)
        if kind != _LINE:
            raise ValueError(f"line feature cannot explain measurements of kind {kind!r}")
        s = np.asarray(sensor_pose, dtype=float)
        x = np.asarray(x, dtype=float)
        shape = np.broadcast_shapes(s.shape[:-1], x.shape[:-1])
        rho_w, th_w = x[..., 0], x[..., 1]
        c, sn = np.cos(th_w), np.sin(th_w)
        rho_r = rho_w - s[..., 0] * c - s[..., 1] * sn
        th_r = th_w - s[..., 2]
        sign = np.where(rho_r < 0, -1.0, 1.0)
        z = np.stack(np.broadcast_arrays(sign * rho_r,
                                         geo.wrap_angle(th_r + np.where(sign < 0, np.pi, 0.0))),
                     -1)
        H_pose = np.zeros(shape + (2, 3))
        H_pose[..., 0, 0] = -sign * c
        H_pose[..., 0, 1] = -sign * sn
        H_pose[..., 1, 2] = -1.0
        H_feat = np.zeros(shape + (2, 2))
        H_feat[..., 0, 0] = sign
        H_feat[..., 0, 1] = sign * (s[..., 0] * sn - s[..., 1] * c)
        H_feat[..., 1, 1] = 1.0
        return Prediction(z, H_pose, H_feat)

    @staticmethod
    def _measure_range(sensor_pose: Array, x: Array) -> Prediction:
        """Perpendicular distance ``(..., 1)`` (m) from world pose ``sensor_pose``
        ``(..., 3)`` to lines ``x`` ``(..., 2)``, with its Jacobians."""
        s = np.asarray(sensor_pose, dtype=float)
        x = np.asarray(x, dtype=float)
        shape = np.broadcast_shapes(s.shape[:-1], x.shape[:-1])
        c, sn = np.cos(x[..., 1]), np.sin(x[..., 1])
        rho_r = x[..., 0] - s[..., 0] * c - s[..., 1] * sn
        sign = np.where(rho_r < 0, -1.0, 1.0)
        z = np.broadcast_to(np.abs(rho_r), shape)[..., None].copy()
        H_pose = np.zeros(shape + (1, 3))
        H_pose[..., 0, 0] = -sign * c
        H_pose[..., 0, 1] = -sign * sn
        H_feat = np.zeros(shape + (1, 2))
        H_feat[..., 0, 0] = sign
        H_feat[..., 0, 1] = sign * (s[..., 0] * sn - s[..., 1] * c)
        return Prediction(z, H_pose, H_feat)

    def measurement_angles(self, kind: Hashable) -> tuple[int, ...]:
        return () if kind == _RANGE else (1,)

    def innovation(self, z: Array, z_hat: Array, kind: Hashable) -> Array:
        """``z - z_hat`` ``(..., 2)`` with the angle wrapped, after putting ``z`` in the
        branch of ``z_hat``: when their normals differ by more than 90 deg, ``z`` is used
        as ``(-rho, theta + pi)`` (the same line with the opposite normal). A RANGE
        innovation is the plain difference ``(..., 1)``."""
        z = np.asarray(z, dtype=float)
        z_hat = np.asarray(z_hat, dtype=float)
        if kind == _RANGE:
            return z - z_hat
        d_th = geo.wrap_angle(z[..., 1] - z_hat[..., 1])
        alt = np.abs(d_th) > np.pi / 2
        nu_rho = np.where(alt, -z[..., 0] - z_hat[..., 0], z[..., 0] - z_hat[..., 0])
        nu_th = np.where(alt, geo.wrap_angle(d_th + np.pi), d_th)
        return np.stack(np.broadcast_arrays(nu_rho, nu_th), -1)

    # ---- inverse model -----------------------------------------------------------------
    def invert(self, sensor_pose: Array, measurement: Measurement) -> Initialization | None:
        """World line from one sensor-frame line: ``theta = theta_r + phi``,
        ``rho = rho_r + x cos theta + y sin theta`` (flipped to ``rho >= 0``); None for a
        segment whose direction is too uncertain to start a line
        (:attr:`LineFeatureConfig.init_max_curvature`)."""
        if measurement.kind != _LINE or not self.can_start_line(measurement):
            return None
        s = np.asarray(sensor_pose, dtype=float)
        rho_r, th_r = (float(v) for v in measurement.z)
        th = th_r + s[2]
        c, sn = np.cos(th), np.sin(th)
        rho = rho_r + s[0] * c + s[1] * sn
        t = -s[0] * sn + s[1] * c  # d rho / d theta
        G_s = np.array([[c, sn, t], [0.0, 0.0, 1.0]])
        G_z = np.array([[1.0, t], [0.0, 1.0]])
        if rho < 0:
            rho, th = -rho, th + np.pi
            G_s[0] *= -1.0
            G_z[0] *= -1.0
        return Initialization(np.array([rho, float(geo.wrap_angle(th))]), (G_s,), (G_z,))

    def can_start_line(self, measurement: Measurement) -> bool:
        """Whether a LINE measurement's direction is determined well enough to start a
        line (:attr:`LineFeatureConfig.init_max_curvature`): ``(R_ref R_tt / 2)^2 <=
        k^2 det(R) / R_tt`` with ``R_ref`` the larger of its ``rho`` and its
        ``attrs["max_range"]`` (when finite)."""
        k = self.config.init_max_curvature
        if not np.isfinite(k):
            return True
        R = np.asarray(measurement.R, dtype=float)
        rtt = float(R[1, 1])
        det = float(R[0, 0] * R[1, 1] - R[0, 1] ** 2)
        ref = abs(float(measurement.z[0]))
        far = float((measurement.attrs or {}).get("max_range", np.inf))
        if np.isfinite(far):
            ref = max(ref, far)
        return (0.5 * ref * rtt) ** 2 * rtt <= k * k * det

    # ---- frames (map joining) ----------------------------------------------------------
    def to_parent(self, pose: Array, x: Array) -> tuple[Array, Array, Array]:
        """Lines ``(k, 2)`` given in the frame ``pose`` ``(3,)``, in its parent frame:
        ``theta' = theta + phi``, ``rho' = rho + px cos theta' + py sin theta'``, the sign
        flipped (``theta' + pi``) when ``rho'`` comes out negative."""
        x = np.asarray(x, dtype=float).reshape(-1, 2)
        px, py, phi = (float(v) for v in pose)
        th = x[:, 1] + phi
        c, s = np.cos(th), np.sin(th)
        rho = x[:, 0] + px * c + py * s
        d_th = -px * s + py * c
        k = x.shape[0]
        Jp = np.zeros((k, 2, 3))
        Jp[:, 0, 0], Jp[:, 0, 1], Jp[:, 0, 2] = c, s, d_th
        Jp[:, 1, 2] = 1.0
        Jx = np.zeros((k, 2, 2))
        Jx[:, 0, 0], Jx[:, 0, 1] = 1.0, d_th
        Jx[:, 1, 1] = 1.0
        neg = rho < 0
        rho[neg] *= -1.0
        th[neg] += np.pi
        Jp[neg, 0] *= -1.0
        Jx[neg, 0] *= -1.0
        return np.column_stack([rho, geo.wrap_angle(th)]), Jp, Jx

    def extent_to_parent(self, pose: Array, extent: Any) -> Any:
        """The endpoints mapped by ``pose`` ``(3,)``; ``facing`` turned by its heading."""
        if extent is None:
            return None
        ends = geo.transform_point(pose, np.asarray(extent, dtype=float))
        facing = getattr(extent, "facing", None)
        return LineExtent(ends, extent_closed(extent),
                          None if facing is None else float(geo.wrap_angle(facing + pose[2])))

    # ---- extent (SPMap) ----------------------------------------------------------------
    def new_extent(self, x: Array, measurement: Measurement, sensor_pose: Array) -> Any:
        """World endpoints of the observed segment projected on the line ``x``, ordered
        along the line (both at the foot of the perpendicular for a sonar range), as a
        :class:`LineExtent` whose ends are closed where the segment's are; None when the
        measurement carries no endpoints."""
        e = _observed_points(x, measurement, sensor_pose)
        if e is None:
            return None
        closed = np.array(_closed_ends(measurement)[:e.shape[0]], dtype=bool)
        return self._span(x, project(x, e), closed,
                          observed_facing(measurement, np.asarray(sensor_pose, dtype=float)))

    def update_extent(self, extent: Any, x: Array, measurement: Measurement,
                      sensor_pose: Array) -> Any:
        """The union, along the current line ``x``, of the mapped extent and the newly
        observed endpoints (or sonar foot point), all projected on ``x`` (SPMap). An end
        is closed when a closed endpoint (mapped or observed) lies within
        ``overlap_tolerance`` of it: a surface seen ending stays ended, and an endpoint
        seen again a few centimetres further out does not reopen it.

        The extent grows only with paired support: an observed segment that lies apart
        from the mapped extent along the line by more than ``overlap_tolerance`` plus
        ``max_unseen_gap`` (a pairing across a long gap the scan did not see, see
        :meth:`pregate`) updates the line but leaves the extent as it was; nothing is
        known of the wall between the two, and a union would bridge open space and
        rooms with one line. (Sonar foot points are sparse by nature, a specular echo
        per firing, and extend it as before.)"""
        old = None if extent is None else np.asarray(extent, dtype=float)
        old_closed = np.array(extent_closed(extent), dtype=bool)
        facing = getattr(extent, "facing", None)
        if facing is None:
            facing = observed_facing(measurement, np.asarray(sensor_pose, dtype=float))
        e = _observed_points(x, measurement, sensor_pose)
        if e is None:
            return None if old is None else self._span(x, project(x, old), old_closed, facing)
        new_closed = np.array(_closed_ends(measurement)[:e.shape[0]], dtype=bool)
        if old is None:
            return self._span(x, project(x, e), new_closed, facing)
        a, b = along(x, project(x, e)), along(x, project(x, old))
        gap = max(float(a.min() - b.max()), float(b.min() - a.max()))
        if measurement.kind == _LINE and gap > self.config.overlap_tolerance + \
                self.config.max_unseen_gap:
            return self._span(x, project(x, old), old_closed, facing)
        return self._span(x, project(x, np.vstack([old, e])),
                          np.concatenate([old_closed, new_closed]), facing)

    def _span(self, x: Array, pts: Array, closed: Array,
              facing: float | None = None) -> LineExtent:
        """The two extreme points of ``pts`` ``(k, 2)`` (on the line) along its direction;
        each end is closed when one of the points within ``overlap_tolerance`` of it is
        (``closed`` ``(k,)``); ``facing`` is kept."""
        a = along(x, pts)
        lo, hi = int(np.argmin(a)), int(np.argmax(a))
        tol = self.config.overlap_tolerance
        return LineExtent(np.stack([pts[lo], pts[hi]]),
                          (bool(np.any(closed & (a <= a[lo] + tol))),
                           bool(np.any(closed & (a >= a[hi] - tol)))), facing)

    def pregate(self, x: Array, extent: Any, measurement: Measurement, sensor_pose: Array) -> bool:
        """Whether the observed segment may be the mapped one (before the Mahalanobis gate).

        True when, projected on the mapped line, the segment overlaps the mapped extent
        within ``overlap_tolerance``. When they are apart, the segment's end facing the
        extent decides: if the scan showed the surface really ending there (the
        measurement's ``attrs["open_ends"]``, see
        :attr:`sensors.extract.segments.LineSegment.open_ends`), the two are different
        segments of one line (a door between collinear walls); if that end is open
        (beyond range, occluded), the gap was simply not seen and the pairing is allowed
        -- unless the mapped extent's end facing the segment is closed
        (:class:`LineExtent`): the surface was once seen ending there, so what lies
        beyond is another surface (a pilaster face 30 cm long and the wall 10 cm behind
        it, a wall and the next one past a door recess), however well the lines agree.
        Always True without an extent or endpoints.

        With :attr:`LineFeatureConfig.one_sided`, a segment seen from the back of the
        mapped surface (its direction towards the sensor, :func:`observed_facing`, more
        than 90 deg from the extent's ``facing``) is refused first, unless its ``rho`` is
        within ``side_sigmas`` stds of zero. This uses the robot's heading only, not its
        position.

        A sonar return (RANGE with ``attrs["beam_width"]``) passes when the direction of the
        line's normal from the transducer lies within half the beam plus the margin (a wall
        answers only near normal incidence); the extent is not tested (a wall is seen again
        past a door). A RANGE measurement without a beam width passes.
        """
        if measurement.kind == _RANGE:
            return self._in_beam(x, measurement, sensor_pose)
        if extent is None:
            return True
        if self.config.one_sided and not self._same_side(extent, measurement, sensor_pose):
            return False
        e = observed_endpoints(measurement, sensor_pose)
        if e is None:
            return True
        a = along(x, e)
        b = along(x, np.asarray(extent, dtype=float))
        tol = self.config.overlap_tolerance
        if a.min() <= b.max() + tol and a.max() >= b.min() - tol:
            return True
        open_ends = (measurement.attrs or {}).get("open_ends")
        beyond_max = a.min() > b.max()  # the segment lies past the extent's far end
        end = int(np.argmax(b)) if beyond_max else int(np.argmin(b))
        if extent_closed(extent)[end]:
            return False  # the mapped surface was seen to end there
        if open_ends is None:
            return False
        facing = int(np.argmin(a)) if beyond_max else int(np.argmax(a))
        return bool(open_ends[facing])

    def _same_side(self, extent: Any, measurement: Measurement, sensor_pose: Array) -> bool:
        """Whether a LINE measurement sees the front of the extent's surface (see
        :meth:`pregate`); True when either side is unknown or the segment's ``rho`` is
        within ``side_sigmas`` stds of zero."""
        facing = getattr(extent, "facing", None)
        seen = observed_facing(measurement, np.asarray(sensor_pose, dtype=float))
        if facing is None or seen is None:
            return True
        rho = float(measurement.z[0])
        if rho <= self.config.side_sigmas * float(np.sqrt(measurement.R[0, 0])):
            return True
        return bool(np.cos(seen - facing) >= 0.0)

    def _in_beam(self, x: Array, measurement: Measurement, sensor_pose: Array) -> bool:
        attrs = measurement.attrs or {}
        width = attrs.get("beam_width")
        if width is None:
            return True
        margin = float(attrs.get("beam_margin", np.deg2rad(self.config.beam_margin_deg)))
        s = np.asarray(sensor_pose, dtype=float)
        rho_r = x[0] - s[0] * np.cos(x[1]) - s[1] * np.sin(x[1])
        normal = x[1] + (np.pi if rho_r < 0 else 0.0)  # direction from the sensor to the foot
        return bool(abs(geo.wrap_angle(normal - s[2])) <= 0.5 * float(width) + margin)

    def conditioning_frame(self, x: Array, sensor_xy: Array) -> Array:
        """``(rho, theta)`` measures ``rho`` at the map origin, so the conditioning of a
        line seen far from it grows with that distance alone; this frame measures the
        offset at the centroid ``c`` of the views instead: ``rho_c = rho - c . n(theta)``,
        ``d rho_c = d rho - (c . n'(theta)) d theta``, ``T = [[1, -c . n'], [0, 1]]``."""
        c = np.asarray(sensor_xy, dtype=float).reshape(-1, 2).mean(axis=0)
        th = float(np.asarray(x, dtype=float)[1])
        return np.array([[1.0, -(-c[0] * np.sin(th) + c[1] * np.cos(th))], [0.0, 1.0]])

    def in_view(self, sensor_pose: Array, x: Array, max_range: float, fov: float,
                margin: float = 0.0) -> np.ndarray:
        """Lines ``(f, 2)`` that cross the sensor's view sector (radius ``max_range``,
        ``fov`` centred on its axis): the line must pass within range, and the part of it
        within range must reach into the field of view."""
        x = np.asarray(x, dtype=float).reshape(-1, 2)
        s = np.asarray(sensor_pose, dtype=float)
        rho_r = x[:, 0] - s[0] * np.cos(x[:, 1]) - s[1] * np.sin(x[:, 1])
        d = np.abs(rho_r)
        R = max_range + margin
        ok = d <= R
        if fov >= 2 * np.pi or not np.isfinite(R):
            return cast("np.ndarray", ok)
        # the foot of the perpendicular is at bearing theta_r; the chord within range spans
        # +- atan(half chord / distance) around it
        foot = geo.wrap_angle(x[:, 1] - s[2] + np.where(rho_r < 0, np.pi, 0.0))
        half = np.arctan2(np.sqrt(np.maximum(R * R - d * d, 0.0)), d)
        return cast("np.ndarray", ok & (np.abs(foot) <= fov / 2 + half))

    # ---- drawing -----------------------------------------------------------------------
    def geometry(self, x: Array, extent: Any = None) -> Any:
        """A shapely LineString: the extent, or ``half_length`` either side of the foot of
        the perpendicular from the origin."""
        from shapely.geometry import LineString

        if extent is not None:
            e = np.asarray(extent, dtype=float)
        else:
            foot = x[0] * _normal(np.asarray(x[1]))
            d = _direction(np.asarray(x[1])) * self.config.half_length
            e = np.stack([foot - d, foot + d])
        return LineString([tuple(e[0]), tuple(e[1])])

    def position(self, x: Array, extent: Any = None) -> Array:
        """Middle of the extent, or the foot of the perpendicular from the origin (m)."""
        if extent is not None:
            return cast("Array", np.asarray(extent, dtype=float).mean(axis=0))
        return float(x[0]) * _normal(np.asarray(float(x[1])))

    def sample(self, rng: np.random.Generator, size: int | None = None) -> Array:
        """Random lines: ``rho`` in [1, 5] m, ``theta`` uniform."""
        shape = () if size is None else (size,)
        return np.stack([rng.uniform(1.0, 5.0, shape), rng.uniform(-np.pi, np.pi, shape)], -1)
