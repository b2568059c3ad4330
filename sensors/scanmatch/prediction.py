"""Overlap prediction between two scans (paper 002, section 2.2, Figs. 4-5).

Before matching ``P(t+1)`` against ``P(t)``, the odometry estimate of the motion predicts
which returns of ``P(t)`` leave the scanner's view and which returns of ``P(t+1)`` are
new; both are dropped so that only the overlap is registered.

Two predictors are offered (:class:`PredictionMode`):

- ``forward-rotation``: the paper's pseudo code. A forward motion (``T_x > 0`` here, the
  paper's ``T(y) > 0`` with its y axis ahead) cuts both scans along the robot's heading;
  any other motion is a rotation and cuts them by bearing. The second forward test is
  written as the geometrically consistent ``x > max(P(t).x) - T_x`` (the printed
  ``y + max`` compares coordinates of two different frames), and the rotation mode is
  mirrored for clockwise turns, which the paper does not list.
- ``field-of-view``: the generalization to any motion: each point is expressed in the
  other scan's predicted sensor frame and kept when it falls inside that scan's field of
  view (bearing inside its angular span, range up to its reach).

Neither reasons about occlusion. Points are robot-frame ``(k, 2)`` arrays (m); a motion
``T`` is the pose ``(3,)`` of the robot at ``t+1`` in the robot frame at ``t``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum, unique

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import coerce_enum
from cmlkernel.errors import ShapeError
from sensors.laser import Scan

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]


@unique
class PredictionMode(str, Enum):
    """Which overlap predictor to run."""

    OFF = "off"  #: keep every point (the paper's "without prediction")
    FORWARD_ROTATION = "forward-rotation"  #: the paper's two-mode pseudo code
    FIELD_OF_VIEW = "field-of-view"  #: each point against the other scan's predicted view


@dataclass(frozen=True)
class PredictionConfig:
    """Overlap prediction parameters.

    Attributes:
        mode: predictor (default the field-of-view generalization).
        angle_margin: widens (> 0) or narrows the predicted angular span on each side (rad).
        range_margin: added to the predicted reach (m).
        forward_threshold: ``forward-rotation`` mode only: a motion counts as forward when
            its robot-frame ``x`` exceeds this (m); the paper uses 0.
    """

    mode: PredictionMode = PredictionMode.FIELD_OF_VIEW
    angle_margin: float = 0.0
    range_margin: float = 0.0
    forward_threshold: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", coerce_enum(PredictionMode, self.mode,
                                                     "prediction.mode"))


@dataclass(frozen=True)
class ScannerView:
    """Field of view of one scan.

    Attributes:
        angle_min: first beam angle in the sensor frame (rad).
        angle_max: last beam angle (rad), ``angle_max > angle_min``.
        max_range: reach of the view (m).
        sensor: pose of the sensor on the robot ``(3,)``.
    """

    angle_min: float
    angle_max: float
    max_range: float
    sensor: Array = field(default_factory=lambda: np.zeros(3))

    @classmethod
    def from_scan(cls, scan: Scan, max_range: float | None = None) -> ScannerView:
        """The view of ``scan``: its beam span, and as reach ``max_range`` or, when None,
        its longest valid return (the paper's data-driven bound)."""
        valid = scan.valid
        assert valid is not None
        return cls.from_beams(scan.angles, scan.ranges[valid], scan.sensor, max_range)

    @classmethod
    def from_beams(
        cls,
        angles: Array,
        valid_ranges: Array,
        sensor: Array,
        max_range: float | None = None,
    ) -> ScannerView:
        """The view of a sweep with beam ``angles`` ``(n,)`` (rad) and the ranges of its
        valid returns (m); reach ``max_range`` or, when None, the longest valid return."""
        if max_range is None:
            max_range = float(np.max(valid_ranges)) if len(valid_ranges) else 0.0
        a = np.asarray(angles, dtype=float)
        return cls(float(a.min()), float(a.max()), float(max_range), np.asarray(sensor, float))


def in_view(
    points: Array, view: ScannerView, viewer: Array, config: PredictionConfig | None = None
) -> Mask:
    """Which points a scanner at robot pose ``viewer`` would see (no occlusion).

    Args:
        points: points ``(k, 2)`` in some frame F (m).
        view: the scanner's field of view.
        viewer: robot pose ``(3,)`` of the viewing scan in F.
        config: margins.

    Returns:
        ``(k,)`` mask of points inside the angular span and reach.
    """
    cfg = config or PredictionConfig()
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ShapeError(f"in_view: points must be (k, 2), got {p.shape}")
    sensor_pose = geo.compose(np.asarray(viewer, dtype=float), view.sensor)
    q = geo.inverse_transform_point(sensor_pose, p)
    bearing = np.arctan2(q[:, 1], q[:, 0])
    rng = np.hypot(q[:, 0], q[:, 1])
    return (
        (bearing >= view.angle_min - cfg.angle_margin)
        & (bearing <= view.angle_max + cfg.angle_margin)
        & (rng <= view.max_range + cfg.range_margin)
    )


def in_any_view(
    points: Array,
    views: list[ScannerView],
    viewers: Array,
    config: PredictionConfig | None = None,
) -> Mask:
    """Points seen by at least one of several scans (the scan-to-map generalization).

    Args:
        points: points ``(k, 2)`` in frame F (m).
        views: one field of view per scan.
        viewers: robot poses ``(n, 3)`` of those scans in F.
        config: margins.
    """
    keep = np.zeros(len(points), dtype=bool)
    for view, pose in zip(views, np.asarray(viewers, dtype=float).reshape(-1, 3), strict=True):
        keep |= in_view(points, view, pose, config)
    return keep


def predict_overlap(
    previous: Array,
    current: Array,
    motion: Array,
    previous_view: ScannerView,
    current_view: ScannerView,
    config: PredictionConfig | None = None,
) -> tuple[Mask, Mask]:
    """The paper's map prediction: masks of the points of ``P(t)`` and ``P(t+1)`` to keep.

    Args:
        previous: ``P(t)`` ``(n, 2)`` in the robot frame at ``t`` (m).
        current: ``P(t+1)`` ``(m, 2)`` in the robot frame at ``t+1`` (m).
        motion: odometry estimate ``T`` ``(3,)``: the robot at ``t+1`` in the frame at ``t``.
        previous_view: field of view of the scan at ``t``.
        current_view: field of view of the scan at ``t+1``.
        config: mode and margins.

    Returns:
        ``(keep_previous (n,), keep_current (m,))``.
    """
    cfg = config or PredictionConfig()
    prev = np.asarray(previous, dtype=float).reshape(-1, 2)
    cur = np.asarray(current, dtype=float).reshape(-1, 2)
    T = np.asarray(motion, dtype=float)
    if T.shape != (3,):
        raise ShapeError(f"predict_overlap: motion must have shape (3,), got {T.shape}")
    if cfg.mode is PredictionMode.OFF:
        return np.ones(len(prev), bool), np.ones(len(cur), bool)
    if cfg.mode is PredictionMode.FIELD_OF_VIEW:
        keep_prev = in_view(prev, current_view, T, cfg)
        keep_cur = in_view(cur, previous_view, geo.inverse(T), cfg)
        return keep_prev, keep_cur
    return _forward_rotation(prev, cur, T, previous_view, current_view, cfg)


def _forward_rotation(
    prev: Array,
    cur: Array,
    T: Array,
    previous_view: ScannerView,
    current_view: ScannerView,
    cfg: PredictionConfig,
) -> tuple[Mask, Mask]:
    """The two-mode pseudo code of paper 002, section 2.2 (robot frame, x ahead)."""
    if len(prev) == 0 or len(cur) == 0:
        return np.ones(len(prev), bool), np.ones(len(cur), bool)
    if T[0] > cfg.forward_threshold:  # forward mode
        keep_prev = prev[:, 0] >= T[0] + cur[:, 0].min()
        keep_cur = cur[:, 0] <= prev[:, 0].max() - T[0]
        return keep_prev, keep_cur
    # rotation mode: bearings in each scan's own sensor frame
    bp = _bearings(prev, previous_view.sensor)
    bc = _bearings(cur, current_view.sensor)
    th = float(T[2])
    m = cfg.angle_margin
    if th >= 0:  # anticlockwise: the right edge of P(t) leaves, the left edge of P(t+1) is new
        keep_prev = bp >= previous_view.angle_min + th - m
        keep_cur = bc <= current_view.angle_max - th + m
    else:
        keep_prev = bp <= previous_view.angle_max + th + m
        keep_cur = bc >= current_view.angle_min - th - m
    return keep_prev, keep_cur


def _bearings(points: Array, sensor: Array) -> Array:
    q = geo.inverse_transform_point(sensor, points)
    return np.arctan2(q[:, 1], q[:, 0])
