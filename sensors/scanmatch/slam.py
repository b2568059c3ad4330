"""The scan-matching SLAM loop of paper 002 (Fig. 7): predict, prune, match, compose.

For each scan: the odometry increment predicts the pose; the overlap prediction
(section 2.2) prunes the local map and the current scan; the matcher (distance transform
+ simplex, section 2.3, or ICP) registers the current scan against the local map starting
from the prediction; the pose is the matched one, or the prediction when the match was
refused (counted by reason).

The local map holds the last ``local_map.scans`` keyframes, each kept in its own robot
frame with its pose. With one keyframe replaced on every scan, matching is the paper's
scan-to-scan chain and the pose is its product of increments, eq. (4):
``T_{t+n} = T_{t+n-1} T^{t+n-1}_{t+n}``; with more, the current scan meets the union of
recent scans (scan-to-map), which drifts less.

The loop also gathers every scan for the global occupancy grid of the run.
"""

from __future__ import annotations

import logging
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import cast

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import coerce_enum
from cmlkernel.errors import ConfigError, ShapeError
from cmlkernel.types import Odometry
from sensors.laser import Scan
from sensors.scanmatch.dt_simplex import DtSimplexConfig, DtSimplexMatcher
from sensors.scanmatch.grid import OccupancyConfig, OccupancyGrid, scans_bounds
from sensors.scanmatch.icp import IcpConfig, IcpMatcher
from sensors.scanmatch.prediction import (
    PredictionConfig,
    PredictionMode,
    ScannerView,
    predict_overlap,
)
from sensors.scanmatch.result import MatchResult, MatchStatus, voxel_subsample

Array = NDArray[np.float64]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


@unique
class Method(str, Enum):
    """How each scan's pose is obtained."""

    ODOMETRY = "odometry"  #: dead reckoning only (the paper's "odometry only")
    DT_SIMPLEX = "dt-simplex"  #: distance transform + Nelder-Mead (section 2.3)
    ICP = "icp"  #: ICP, variant from :class:`~sensors.scanmatch.icp.IcpConfig`


@dataclass(frozen=True)
class LocalMapConfig:
    """The reference the current scan is matched against.

    Attributes:
        scans: keyframes kept; 1 with zero keyframe thresholds is the paper's
            scan-to-scan chain (eq. 4).
        keyframe_distance: a scan becomes a keyframe when it is this far from the last
            keyframe (m) ...
        keyframe_angle: ... or turned this much from it (rad); both 0 make every scan one.
        map_cell: the union of keyframe points is thinned to one point per square of this
            edge (m) before matching; 0 keeps all.
        crop_margin: reference points further than this outside the bounding box of the
            current scan at its predicted pose are left out of the reference (m); they
            cannot be near a current point unless the match moves it further. None
            keeps the whole local map (and lets an unchanged map be reused).
    """

    scans: int = 5
    keyframe_distance: float = 0.3
    keyframe_angle: float = 0.2
    map_cell: float = 0.03
    crop_margin: float | None = 1.0

    def __post_init__(self) -> None:
        if self.scans < 1:
            raise ConfigError(f"must be >= 1, got {self.scans}", key="local_map.scans")
        if self.keyframe_distance < 0 or self.keyframe_angle < 0:
            raise ConfigError("keyframe thresholds must be >= 0", key="local_map.keyframe_distance")


@dataclass(frozen=True)
class ScanMatchConfig:
    """Root configuration of a scan-matching run.

    Attributes:
        method: odometry, dt-simplex or icp.
        dt_simplex: distance-transform matcher.
        icp: ICP matcher.
        prediction: overlap prediction (mode ``off`` for the paper's "without prediction").
        local_map: keyframes matched against.
        occupancy: global map.
        max_valid_range: returns at or beyond this are dropped (m); None keeps all valid
            ones (CARMEN logs write 81.83 m for "no return").
        view_range: reach of a scan's predicted view (m); None uses its longest return.
    """

    method: Method = Method.DT_SIMPLEX
    dt_simplex: DtSimplexConfig = field(default_factory=DtSimplexConfig)
    icp: IcpConfig = field(default_factory=IcpConfig)
    prediction: PredictionConfig = field(default_factory=PredictionConfig)
    local_map: LocalMapConfig = field(default_factory=LocalMapConfig)
    occupancy: OccupancyConfig = field(default_factory=OccupancyConfig)
    max_valid_range: float | None = None
    view_range: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "method", coerce_enum(Method, self.method, "method"))


@dataclass(frozen=True)
class _Keyframe:
    pose: Array  # world pose of the robot (3,)
    points: Array  # valid returns in the robot frame (k, 2)
    view: ScannerView


@dataclass(frozen=True)
class StepResult:
    """What one scan did.

    Attributes:
        time: scan time (s).
        pose: world pose of the robot after the scan ``(3,)``.
        predicted: odometry prediction ``(3,)``.
        match: the matcher's result (None for odometry and the first scan).
        seconds: wall time spent on the scan (prediction, reference, match) (s).
        keyframe: whether the scan joined the local map.
    """

    time: float
    pose: Array
    predicted: Array
    match: MatchResult | None
    seconds: float
    keyframe: bool


class ScanMatchSlam:
    """Incremental scan-matching SLAM.

    Args:
        config: run configuration.
        initial_pose: world pose ``(3,)`` of the first scan (default the origin).
    """

    def __init__(self, config: ScanMatchConfig | None = None, initial_pose: Array | None = None):
        self.config = cfg = config or ScanMatchConfig()
        self.pose = np.zeros(3) if initial_pose is None else np.asarray(initial_pose, float).copy()
        if self.pose.shape != (3,):
            raise ShapeError(f"initial pose must have shape (3,), got {self.pose.shape}")
        self._matcher = (
            DtSimplexMatcher(cfg.dt_simplex)
            if cfg.method is Method.DT_SIMPLEX
            else IcpMatcher(cfg.icp)
            if cfg.method is Method.ICP
            else None
        )
        self._keyframes: deque[_Keyframe] = deque(maxlen=cfg.local_map.scans)
        self._cache: tuple[int, object] | None = None  # (keyframe generation, prepared ref)
        self._generation = 0
        self.times: list[float] = []
        self.poses: list[Array] = []
        self.step_seconds: list[float] = []
        self.status_counts: Counter[str] = Counter()
        self.reasons: list[tuple[float, str, str]] = []  # (time, status, reason)
        self._scans: list[tuple[Array, Array, Array, Array]] = []  # pose, sensor, angles, ranges
        self._started = False

    @property
    def min_points(self) -> int:
        cfg = self.config
        if cfg.method is Method.ICP:
            return cfg.icp.min_points
        return cfg.dt_simplex.min_points

    def _valid(self, scan: Scan) -> NDArray[np.bool_]:
        v = scan.valid.copy()  # type: ignore[union-attr]
        if self.config.max_valid_range is not None:
            v &= scan.ranges < self.config.max_valid_range
        return cast("NDArray[np.bool_]", v)

    def step(self, scan: Scan, odometry: Odometry | Array | None = None) -> StepResult:
        """Process one scan.

        Args:
            scan: the sweep.
            odometry: robot-frame increment since the previous scan (:class:`Odometry`
                or a ``(3,)`` array); None means no motion was measured.

        Returns:
            The step's :class:`StepResult`; the pose is also appended to :attr:`poses`.
        """
        cfg = self.config
        t0 = time.perf_counter()
        raw = np.zeros(3) if odometry is None else getattr(odometry, "delta", odometry)
        u = np.asarray(raw, dtype=float)
        if u.shape != (3,):
            raise ShapeError(f"odometry increment must have shape (3,), got {u.shape}")
        valid = self._valid(scan)
        a, r = scan.angles[valid], scan.ranges[valid]
        pts = geo.transform_point(scan.sensor, np.stack([r * np.cos(a), r * np.sin(a)], -1))
        view = ScannerView.from_beams(scan.angles, r, scan.sensor, cfg.view_range)
        predicted = geo.compose(self.pose, u) if self._started else self.pose.copy()
        result: MatchResult | None = None
        if not self._started or self._matcher is None:
            pose = predicted
            if self._started:
                self.status_counts["odometry"] += 1
        else:
            result = self._match(pts, view, predicted)
            if result.ok:
                pose = result.pose
            else:
                pose = predicted
                self.reasons.append((scan.time, result.status.value, result.reason))
            self.status_counts[result.status.value] += 1
        # every scan's rays go to the global map; keyframes to the local map
        self.pose = np.asarray(pose, float)
        is_key = self._maybe_keyframe(pts, view)
        dt = time.perf_counter() - t0
        self._started = True
        self.times.append(float(scan.time))
        self.poses.append(self.pose.copy())
        self.step_seconds.append(dt)
        self._scans.append((self.pose.copy(), scan.sensor, a, r))
        return StepResult(float(scan.time), self.pose.copy(), predicted, result, dt, is_key)

    def _match(self, pts: Array, view: ScannerView, predicted: Array) -> MatchResult:
        """Prune by prediction, build the reference, and register (section 2.2-2.3)."""
        cfg = self.config
        if len(pts) < self.min_points:
            return MatchResult(
                predicted.copy(),
                MatchStatus.TOO_FEW_POINTS,
                f"{len(pts)} valid returns < min_points {self.min_points}",
                n_points=len(pts),
            )
        kfs = list(self._keyframes)
        predict = cfg.prediction.mode is not PredictionMode.OFF
        if predict:
            keep_cur = np.zeros(len(pts), bool)
            parts = []
            for kf in kfs:
                rel = geo.relative(kf.pose, predicted)
                kp, kc = predict_overlap(kf.points, pts, rel, kf.view, view, cfg.prediction)
                keep_cur |= kc
                parts.append(geo.transform_point(kf.pose, kf.points[kp]))
            ref = self._crop(np.concatenate(parts) if parts else np.zeros((0, 2)), pts, predicted)
            cur = pts[keep_cur]
            if len(cur) < self.min_points or len(ref) < self.min_points:
                self.status_counts["prediction_fallback"] += 1
                predict = False
            else:
                ref = ref[voxel_subsample(ref, cfg.local_map.map_cell)]
                prepared = self._matcher.prepare(ref)  # type: ignore[union-attr]
        if not predict:
            cur = pts
            cacheable = cfg.local_map.crop_margin is None
            if cacheable and self._cache is not None and self._cache[0] == self._generation:
                prepared = self._cache[1]
            else:
                ref = np.concatenate([geo.transform_point(k.pose, k.points) for k in kfs])
                ref = self._crop(ref, pts, predicted)
                if len(ref) < self.min_points:
                    return MatchResult(
                        predicted.copy(),
                        MatchStatus.TOO_FEW_POINTS,
                        f"{len(ref)} local-map points near the scan < min_points {self.min_points}",
                        n_points=len(pts),
                    )
                ref = ref[voxel_subsample(ref, cfg.local_map.map_cell)]
                prepared = self._matcher.prepare(ref)  # type: ignore[union-attr]
                if cacheable:
                    self._cache = (self._generation, prepared)
        return self._matcher.match(prepared, cur, predicted)  # type: ignore[union-attr,arg-type]

    def _crop(self, ref: Array, pts: Array, predicted: Array) -> Array:
        """Reference points ``(m, 2)`` within ``crop_margin`` of the bounding box of the
        current points ``pts`` (robot frame) placed at ``predicted``."""
        margin = self.config.local_map.crop_margin
        if margin is None or len(ref) == 0:
            return ref
        w = geo.transform_point(predicted, pts)
        lo, hi = w.min(0) - margin, w.max(0) + margin
        keep = np.all((ref >= lo) & (ref <= hi), axis=1)
        return ref[keep]

    def _maybe_keyframe(self, pts: Array, view: ScannerView) -> bool:
        lm = self.config.local_map
        if len(pts) < self.min_points:  # too sparse to be matched against
            return False
        if self._keyframes:
            d = geo.relative(self._keyframes[-1].pose, self.pose)
            if np.hypot(d[0], d[1]) < lm.keyframe_distance and abs(d[2]) < lm.keyframe_angle:
                return False
        self._keyframes.append(_Keyframe(self.pose.copy(), pts, view))
        self._generation += 1
        return True

    @property
    def trajectory(self) -> tuple[Array, Array]:
        """``(times (n,), poses (n, 3))`` of every scan processed."""
        return np.asarray(self.times, float), np.asarray(self.poses, float).reshape(-1, 3)

    def occupancy_grid(self) -> OccupancyGrid:
        """The global map: every scan integrated at its estimated pose."""
        if not self._scans:
            raise ShapeError("occupancy_grid: no scan processed yet")
        poses = np.array([s[0] for s in self._scans])
        pts = [
            geo.transform_point(s[1], np.stack([s[3] * np.cos(s[2]), s[3] * np.sin(s[2])], -1))
            for s in self._scans
        ]
        lo, hi = scans_bounds(poses, pts)
        grid = OccupancyGrid(lo, hi, self.config.occupancy)
        for pose, sensor, a, r in self._scans:
            if len(r):
                grid.add_scan(geo.compose(pose, sensor), a, r)
        return grid
