"""Scan-matched odometry: the motion between two laser scans measured by ICP.

Wheel odometry between scans a few seconds apart (the Intel CARMEN log: 910 scans over
2651 s) drifts by centimetres and degrees per step, more than a line map can absorb. A
laser SLAM user then feeds the filter with scan-matched increments instead: each scan is
registered against the previous one with the point-to-line ICP of
:mod:`sensors.scanmatch.icp` (paper 002's comparison method), seeded by the wheel
increment, and the registration becomes the :class:`~cmlkernel.types.Odometry` of the
EKF prediction (the scan-to-scan chain of paper 002, eq. 4, used as a motion sensor).

Covariance of a matched increment ``u`` (robot frame of the previous scan):

- the Gauss-Newton covariance of the point-to-line fit, ``s2 H^-1`` with ``H = J^T J`` at
  the converged pose and ``s2`` the residual variance (floored at ``residual_floor``),
  times ``hessian_scale`` (the residuals of neighbouring returns on one wall are
  correlated, so the plain Hessian is optimistic), plus
- a fixed random-walk model scaled by the increment (``trans_per_m``, ``rot_per_rad``)
  and floors (``trans_floor``, ``rot_floor``); then
- fused with the wheel increment in information form when the match leaves some direction
  unconstrained (:func:`degenerate`; or always, ``fuse_wheel``): where the scans
  constrain little (a corridor's axis) the Hessian is nearly singular, and the fused
  increment leans on the wheels in that direction.

Choice per increment, on the match quality (:mod:`sensors.scanmatch.quality`: the
residuals against the noise expected at that range and point spacing, and the overlap):

1. ICP seeded by the wheel increment: taken (``source:icp``) when its quality is accepted
   and it stays within ``max_deviation_trans`` / ``max_deviation_rot`` of the seed;
2. otherwise (the wheel increment is missing, or the match is refused or moves far from
   it: the wheels disagree with the scans), with ``global_search``: a coarse rotation
   (whole circle) and translation search on the distance transform of the previous scan,
   then for each of the best candidates the distance-transform simplex fine match and ICP
   from it (both answers where they differ, as along a corridor); the accepted
   candidate with the most paired points (the one nearest the wheel increment among
   near ties) is taken (``source:global_icp`` or ``source:dt_simplex``). Without a wheel
   increment the relaxed quality test applies (the overlap within the previous scan's
   view: after a large turn most of the scan lies outside it); with one, a candidate
   passing only the relaxed test is taken when it pairs at least twice the points the
   wheel increment pairs (the wheels disagree with the scans);
3. otherwise the wheel increment unchanged (``source:wheel``, with the reason counted as
   ``fallback:<reason>``), or no increment at all when there is none (``source:none``).

``max_residual`` (off by default) adds an absolute cap on the RMS inlier residual.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from cmlkernel import geometry as geo
from cmlkernel.config import coerce_enum
from cmlkernel.ekf import motion_increment
from cmlkernel.errors import ConfigError
from cmlkernel.linalg import symmetrized
from cmlkernel.types import GroundTruth, Odometry, Velocity
from sensors.laser import Scan
from sensors.scanmatch.dt_simplex import DtSimplexConfig, DtSimplexMatcher
from sensors.scanmatch.grid import DistanceGrid, GridConfig
from sensors.scanmatch.icp import IcpConfig, IcpMatcher, IcpReference, IcpVariant
from sensors.scanmatch.quality import (
    GlobalSearchConfig,
    MatchQuality,
    QualityConfig,
    QualityReference,
    global_search,
    match_quality,
    quality_reference,
)

Array = NDArray[np.float64]
#: the type of a reader's events (passed through unchanged)
EventT = TypeVar("EventT")


@unique
class OdometrySource(str, Enum):
    """Motion input of the EKF between two scans."""

    WHEEL = "wheel"  #: the log's wheel odometry
    ICP = "icp"  #: scan-to-scan point-to-line ICP seeded by the wheel odometry


@dataclass(frozen=True)
class ScanOdometryConfig:
    """Motion input of laser-log runs (``odometry:`` section of ``cml run`` configs).

    Attributes:
        source: wheel odometry or scan-matched (ICP) odometry.
        icp: the ICP matcher (point-to-line needed for the Hessian covariance).
        max_valid_range: returns at or beyond this range are not matched (m); None keeps
            every valid return.
        hessian_scale: variance inflation of the Gauss-Newton covariance ``s2 H^-1``.
        residual_floor: ``s2`` is never taken below this squared (m): the scanner's range
            noise, so that a near-perfect fit (or simulated data) keeps an honest Hessian
            covariance, huge along directions the scans leave free.
        trans_per_m: translation noise density added per increment (m per sqrt(m)).
        rot_per_rad: heading noise density added per increment (rad per sqrt(rad)).
        trans_floor: translation standard deviation added to every increment (m).
        rot_floor: heading standard deviation added to every increment (rad).
        fuse_wheel: always fuse the matched increment with the wheel increment
            (information form). When False (the default: on the Intel log the wheel
            covariance model is optimistic and fusing pulls the heading towards the wheels'
            errors, and its 1 mm floor on a standing robot is far tighter than the
            reference itself) they are fused only when the match is degenerate.
        degenerate_ratio: a match whose weaker translation information (eigenvalue) is
            below this fraction of the stronger is degenerate ...
        degenerate_sigma_trans: ... as is one whose largest translation standard deviation
            exceeds this is degenerate (m) ...
        degenerate_sigma_rot: ... or whose heading standard deviation exceeds this (rad).
        max_residual: RMS inlier residual above which a match is refused (m); None: no
            absolute cap (the quality test judges).
        max_deviation_trans: a wheel-seeded match moving the seed further (m) ...
        max_deviation_rot: ... or turning it more than this (rad) disagrees with the
            wheels (global search, or refused without it).
        quality: acceptance of a match by its own statistics.
        global_search: search rotation and translation globally when the wheel increment
            is missing or disagrees with the scans.
        search: the coarse search.
        dt_simplex: the distance-transform simplex fine match after the coarse search.
    """

    source: OdometrySource = OdometrySource.WHEEL
    icp: IcpConfig = field(default_factory=IcpConfig)
    max_valid_range: float | None = None
    hessian_scale: float = 10.0
    residual_floor: float = 0.01
    trans_per_m: float = 0.02
    rot_per_rad: float = 0.01
    trans_floor: float = 0.02
    rot_floor: float = float(np.deg2rad(0.3))
    fuse_wheel: bool = False
    degenerate_ratio: float = 0.02
    degenerate_sigma_trans: float = 0.1
    degenerate_sigma_rot: float = float(np.deg2rad(3.0))
    max_residual: float | None = None
    max_deviation_trans: float = 0.5
    max_deviation_rot: float = float(np.deg2rad(20.0))
    quality: QualityConfig = field(default_factory=QualityConfig)
    global_search: bool = True
    search: GlobalSearchConfig = field(default_factory=GlobalSearchConfig)
    dt_simplex: DtSimplexConfig = field(default_factory=lambda: DtSimplexConfig(
        grid=GridConfig(cell_size=0.05, margin=0.5), subsample_cell=0.1, max_iterations=400))

    def __post_init__(self) -> None:
        object.__setattr__(self, "source", coerce_enum(OdometrySource, self.source, "source",
                                                       "odometry source"))
        if self.icp.variant is not IcpVariant.POINT_TO_LINE:
            raise ConfigError(
                "scan odometry needs the point-to-line variant (its covariance comes from the "
                "point-to-line Hessian)",
                key="icp.variant",
            )
        for key in (
            "hessian_scale",
            "residual_floor",
            "degenerate_ratio",
            "degenerate_sigma_trans",
            "degenerate_sigma_rot",
            "max_deviation_trans",
            "max_deviation_rot",
        ):
            v = getattr(self, key)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"must be finite and > 0, got {v}", key=key)
        for key in ("trans_per_m", "rot_per_rad", "trans_floor", "rot_floor"):
            v = getattr(self, key)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"must be finite and >= 0, got {v}", key=key)
        if self.trans_floor == 0 or self.rot_floor == 0:
            raise ConfigError("floors must be > 0 (the covariance must stay PD)", key="trans_floor")
        if self.max_residual is not None and not (np.isfinite(self.max_residual)
                                                  and self.max_residual > 0):
            raise ConfigError(f"must be finite and > 0, got {self.max_residual}",
                              key="max_residual")
        if self.max_valid_range is not None and not self.max_valid_range > 0:
            raise ConfigError(f"must be > 0, got {self.max_valid_range}", key="max_valid_range")


def point_to_line_hessian(
    ref: IcpReference, current: Array, pose: Array, gate: float
) -> tuple[Array, float, int]:
    """Gauss-Newton information of the point-to-line cost at ``pose``.

    Residuals ``r_i = n_i . (pose (+) p_i - q_i)`` of the current points ``p_i`` paired
    with their nearest line-like reference point ``q_i`` (normal ``n_i``) within ``gate``.

    Args:
        ref: prepared reference (points, k-d tree, normals; frame of the previous scan).
        current: current points ``(k, 2)`` in their own frame (m).
        pose: the converged pose ``(3,)`` of the current frame in the reference frame.
        gate: largest pair distance (m).

    Returns:
        ``(H (3, 3), s2, n)``: ``J^T J`` over the pairs, the residual variance
        ``sum r^2 / (n - 3)`` (m^2) and the number of pairs ``n``.
    """
    moved = geo.transform_point(pose, current)
    dist, j = ref.tree.query(moved, k=1, distance_upper_bound=gate)
    ok = np.isfinite(dist)
    ok[ok] &= ref.line_ok[j[ok]]
    jj = j[ok]
    m, q, nrm = moved[ok], ref.points[jj], ref.normals[jj]
    n = int(m.shape[0])
    if n <= 3:
        return np.zeros((3, 3)), float("nan"), n
    r = np.einsum("ij,ij->i", nrm, m - q)
    rp = m - pose[:2]  # R(theta) p
    J = np.column_stack([nrm[:, 0], nrm[:, 1], nrm[:, 1] * rp[:, 0] - nrm[:, 0] * rp[:, 1]])
    return J.T @ J, float(r @ r) / (n - 3), n


def _spd_inverse(A: Array) -> Array:
    """``A^-1`` of a symmetric positive definite ``(3, 3)`` by Cholesky."""
    c = cho_factor(symmetrized(A))
    out = cho_solve(c, np.eye(A.shape[0]))
    return symmetrized(out)


def degenerate(H: Array, cov: Array, cfg: ScanOdometryConfig) -> bool:
    """Whether a match leaves some direction (nearly) unconstrained, as a corridor does
    along its axis: the smaller eigenvalue of the translation block of the point-to-line
    information ``H`` ``(3, 3)`` is below ``degenerate_ratio`` times the larger, or the
    matched covariance ``cov`` ``(3, 3)`` has a translation standard deviation above
    ``degenerate_sigma_trans`` (m) or a heading one above ``degenerate_sigma_rot`` (rad)."""
    lo, hi = np.linalg.eigvalsh(H[:2, :2])
    return bool(
        lo < cfg.degenerate_ratio * hi
        or np.linalg.eigvalsh(cov[:2, :2])[-1] > cfg.degenerate_sigma_trans**2
        or cov[2, 2] > cfg.degenerate_sigma_rot**2
    )


@dataclass(frozen=True)
class _Reference:
    """The previous scan, prepared for matching it."""

    points: Array
    icp: IcpReference
    quality: QualityReference
    grid: list[DistanceGrid]  # built on first use (global search)


class ScanOdometry:
    """Scan-to-scan increments between successive scans of a log (module text).

    Args:
        config: the matchers, covariance model and choice rules.

    Attributes:
        counts: how each scan's increment was obtained: ``source:<wheel|icp|global_icp|
            dt_simplex|none>``, ``icp`` (wheel-seeded ICP taken), ``wheel_first_scan``,
            ``fallback:<reason>`` (the wheel increment used: ``no_reference``, the ICP
            status, ``quality``, ``residual``, ``deviation``, ``degenerate``),
            ``global_search`` (searches run) and ``icp_fused_with_wheel``.
        last_quality: the quality of the last taken match (None for wheel increments).
    """

    def __init__(self, config: ScanOdometryConfig | None = None):
        self.config = config or ScanOdometryConfig()
        self.matcher = IcpMatcher(self.config.icp)
        self.dt = DtSimplexMatcher(self.config.dt_simplex)
        self.counts: Counter[str] = Counter()
        self.last_quality: MatchQuality | None = None
        self._ref: _Reference | None = None
        self._started = False

    def _view(self, scan: Scan, pts: Array) -> tuple[Array, float, float, float]:
        """The scanner's pose, first and last beam angle and longest used range."""
        a = np.asarray(scan.angles, dtype=float)
        rmax = float(np.max(np.hypot(*(pts - scan.sensor[:2]).T))) if len(pts) else 0.0
        return (np.asarray(scan.sensor, dtype=float), float(a.min()), float(a.max()), rmax)

    def _points(self, scan: Scan) -> tuple[Array, Array]:
        """The scan's matchable returns in the robot frame ``(k, 2)`` and their range
        standard deviations ``(k,)``."""
        v = scan.valid.copy()  # type: ignore[union-attr]
        if self.config.max_valid_range is not None:
            v &= scan.ranges < self.config.max_valid_range
        a, r = scan.angles[v], scan.ranges[v]
        pts = geo.transform_point(scan.sensor, np.stack([r * np.cos(a), r * np.sin(a)], -1))
        sigma = scan.range_std()[v] if scan.noise is not None else np.full(r.shape, 0.01)
        return pts, np.asarray(sigma, dtype=float)

    def _prepare(self, pts: Array, sigma: Array,
                 view: tuple[Array, float, float, float] | None = None) -> _Reference | None:
        if len(pts) < self.config.icp.min_points:
            return None
        icp = self.matcher.prepare(pts)
        q = quality_reference(pts, icp.tree, icp.normals, icp.line_ok, sigma,
                              self.config.quality, view)
        return _Reference(pts, icp, q, [])

    def _grid(self, ref: _Reference) -> DistanceGrid:
        if not ref.grid:
            ref.grid.append(DistanceGrid(ref.points, self.config.dt_simplex.grid))
        return ref.grid[0]

    def increment(self, scan: Scan, wheel: Odometry | None) -> Odometry | None:
        """The increment from the previous scan to ``scan``, and remember ``scan``.

        Args:
            scan: the new scan.
            wheel: the wheel increment since the previous scan (robot frame of the
                previous scan, with its covariance), None when none was measured.

        Returns:
            The matched :class:`Odometry` (time of ``scan``), or ``wheel`` (retimed to the
            scan) when this is the first scan or no match is accepted; None when there is
            neither.
        """
        cfg = self.config
        pts, sigma = self._points(scan)
        prev, self._ref = self._ref, self._prepare(pts, sigma, self._view(scan, pts))
        self.last_quality = None
        fallback = None if wheel is None else Odometry(wheel.delta, wheel.cov, float(scan.time))
        if prev is None:
            self.counts["fallback:no_reference" if self._started else "wheel_first_scan"] += 1
            self.counts["source:wheel" if wheel is not None else "source:none"] += 1
            self._started = True
            return fallback
        seed = None if wheel is None else np.asarray(wheel.delta, float)
        reason = "no_wheel"
        if seed is not None:
            res = self.matcher.match(prev.icp, pts, seed)
            if not res.ok:
                reason = res.status.value
            elif cfg.max_residual is not None and not res.residual <= cfg.max_residual:
                reason = "residual"
            else:
                q = match_quality(prev.quality, pts, sigma, res.pose, cfg.quality)
                if not q.accepted(cfg.quality):
                    reason = "quality"
                elif not self._near(res.pose, seed):
                    reason = "deviation"
                else:
                    out = self._take(prev, pts, res.pose, wheel, "icp", q, scan)
                    if out is not None:
                        self.counts["icp"] += 1
                        return out
                    reason = "degenerate"
        if cfg.global_search and len(pts) >= cfg.icp.min_points:
            found = self._search(prev, pts, sigma, seed, wheel)
            if found is not None:
                pose, source, q = found
                out = self._take(prev, pts, pose, wheel, source, q, scan)
                if out is not None:
                    return out
                reason = "degenerate"
            elif reason == "no_wheel":
                reason = "search_refused"
        if wheel is not None:
            self.counts[f"fallback:{reason}"] += 1
            self.counts["source:wheel"] += 1
        else:
            self.counts["source:none"] += 1
        return fallback

    def _near(self, pose: Array, seed: Array) -> bool:
        dev = geo.pose_difference(pose, seed)
        return bool(np.hypot(dev[0], dev[1]) <= self.config.max_deviation_trans
                    and abs(dev[2]) <= self.config.max_deviation_rot)

    def _search(self, prev: _Reference, pts: Array, sigma: Array, seed: Array | None,
                wheel: Odometry | None) -> tuple[Array, str, MatchQuality] | None:
        """The global search (module text): the chosen pose, its source and quality."""
        cfg = self.config
        self.counts["global_search"] += 1
        grid = self._grid(prev)
        center = np.zeros(3) if seed is None else np.array([seed[0], seed[1], seed[2]])
        strict: list[tuple[Array, str, MatchQuality]] = []
        relaxed: list[tuple[Array, str, MatchQuality]] = []
        for pose0, _ in global_search(grid, pts, center, cfg.search):
            dt = self.dt.match(grid, pts, pose0)
            start = dt.pose if dt.ok else pose0
            # the ICP refinement and the simplex's own answer; the simplex's only where it
            # differs (a slide along a corridor), the choice below decides between them
            icp_pose = self._icp_from(prev, pts, start)
            for src, pose in (("global_icp", icp_pose), ("dt_simplex", dt.pose if dt.ok else None)):
                if pose is None:
                    continue
                if src == "dt_simplex" and icp_pose is not None:
                    e = geo.pose_difference(pose, icp_pose)
                    if np.hypot(e[0], e[1]) < 0.05 and abs(e[2]) < np.deg2rad(1.0):
                        continue
                q = match_quality(prev.quality, pts, sigma, pose, cfg.quality)
                if q.accepted(cfg.quality, relaxed=True):
                    (strict if q.accepted(cfg.quality) else relaxed).append((pose, src, q))
        accepted = strict
        if not accepted and seed is None:
            accepted = relaxed  # nothing else to check a match against
        elif not accepted and relaxed and seed is not None:
            # the scans disagree with the wheels only when a candidate pairs far more
            # points than the wheel increment does
            qw = match_quality(prev.quality, pts, sigma, seed, cfg.quality)
            accepted = [a for a in relaxed if a[2].n_paired >= 2 * qw.n_paired]
        if not accepted:
            return None
        # the most points paired wins; near ties go to the one nearest the wheel increment
        best = max(a[2].n_paired for a in accepted)
        near = [a for a in accepted if a[2].n_paired >= 0.94 * best]
        if wheel is not None:
            try:
                info = _spd_inverse(np.asarray(wheel.cov, float))
            except LinAlgError:
                info = np.eye(3)

            def to_wheel(a: tuple[Array, str, MatchQuality]) -> float:
                e = geo.pose_difference(a[0], np.asarray(wheel.delta, float))
                return float(e @ info @ e)

            return min(near, key=to_wheel)
        return min(near, key=lambda a: a[2].normalized_residual)

    def _icp_from(self, prev: _Reference, pts: Array, start: Array) -> Array | None:
        res = self.matcher.match(prev.icp, pts, start)
        if not res.ok:
            return None
        if self.config.max_residual is not None and not res.residual <= self.config.max_residual:
            return None
        return res.pose

    def _take(self, prev: _Reference, pts: Array, pose: Array, wheel: Odometry | None,
              source: str, q: MatchQuality, scan: Scan) -> Odometry | None:
        """The matched increment at ``pose`` with its covariance (fused with the wheels
        when degenerate); None when the covariance is undefined."""
        cfg = self.config
        got = self.covariance(prev.icp, pts, pose)
        if got is None:
            return None
        cov, weak = got
        mean = np.asarray(pose, dtype=float).copy()
        seed = None if wheel is None else np.asarray(wheel.delta, float)
        # fused in information form: along a direction the scans leave free (a corridor's
        # axis) the wheels decide, wherever the match slid to
        if seed is not None and (cfg.fuse_wheel or weak):
            try:
                info_w = _spd_inverse(np.asarray(wheel.cov, float))  # type: ignore[union-attr]
                info_i = _spd_inverse(cov)
            except LinAlgError:
                info_w = None
            if info_w is not None:
                self.counts["icp_fused_with_wheel"] += 1
                cov = _spd_inverse(info_i + info_w)
                mean = mean + cov @ info_w @ geo.pose_difference(seed, mean)
                mean[2] = float(geo.wrap_angle(mean[2]))
        self.counts[f"source:{source}"] += 1
        self.last_quality = q
        return Odometry(delta=mean, cov=symmetrized(cov), time=float(scan.time))

    def covariance(self, ref: IcpReference, pts: Array, pose: Array) -> tuple[Array, bool] | None:
        """Covariance ``(3, 3)`` of a matched increment ``pose`` (see the module text) and
        whether the match is degenerate (:func:`degenerate`); None when there are too few
        pairs or the point-to-line information is not positive definite."""
        cfg = self.config
        H, s2, n = point_to_line_hessian(ref, pts, pose, cfg.icp.inlier_distance)
        if n < cfg.icp.min_correspondences or not np.isfinite(s2):
            return None
        # the damping of the ICP step: keeps a corridor's free axis finite (and huge)
        H = H + (1e-9 * np.trace(H) + 1e-12) * np.eye(3)
        try:
            cov = cfg.hessian_scale * max(s2, cfg.residual_floor**2) * _spd_inverse(H)
        except LinAlgError:
            return None
        d = float(np.hypot(pose[0], pose[1]))
        vt = cfg.trans_per_m**2 * d + cfg.trans_floor**2
        vr = cfg.rot_per_rad**2 * abs(float(pose[2])) + cfg.rot_floor**2
        cov = cov + np.diag([vt, vt, vr])
        return cov, degenerate(H, cov, cfg)

    def events(self, events: Iterator[EventT]) -> Iterator[EventT | Odometry]:
        """A reader's event stream with the wheel motion between scans replaced by one
        matched increment per scan.

        Wheel increments are compounded until the next scan; reference poses
        (:class:`~cmlkernel.types.GroundTruth`) are held back and passed on after that
        scan's increment (in CARMEN logs they carry the scan's own time stamp), then the
        scan; any other event passes through unchanged. Motion after the last scan is
        passed on as compounded wheel motion.
        """
        delta, cov, count = np.zeros(3), np.zeros((3, 3)), 0
        held: list[EventT] = []

        def take(time: float) -> Odometry | None:
            nonlocal delta, cov, count
            if count == 0:
                return None
            out = Odometry(delta=delta, cov=symmetrized(cov), time=time)
            delta, cov, count = np.zeros(3), np.zeros((3, 3)), 0
            return out

        last_time = 0.0
        for ev in events:
            if isinstance(ev, (Odometry, Velocity)):
                u, Q = motion_increment(ev)
                delta, J1, J2 = geo.compose(delta, u, jacobians=True)
                cov = J1 @ cov @ J1.T + J2 @ Q @ J2.T
                count += 1
                last_time = float(ev.time)
            elif isinstance(ev, GroundTruth):
                held.append(ev)
            elif isinstance(ev, Scan):
                odo = self.increment(ev, take(float(ev.time)))
                if odo is not None:
                    yield odo
                yield from held
                held.clear()
                yield ev
            else:
                yield ev
        tail = take(last_time)
        if tail is not None:
            yield tail
        yield from held


def with_odometry(
    events: Iterator[EventT], config: ScanOdometryConfig
) -> tuple[Iterator[EventT | Odometry], ScanOdometry | None]:
    """``events`` with the configured motion input: unchanged for wheel odometry, through a
    :class:`ScanOdometry` (returned, for its counts) for ICP."""
    if config.source is OdometrySource.WHEEL:
        return events, None
    so = ScanOdometry(config)
    return so.events(events), so
