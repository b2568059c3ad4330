"""Line segments from a laser scan: breakpoint clusters, split-and-merge, robust fit.

Paper 001 (section 2) extracts line segments from laser data "using robust statistics";
Nguyen et al. (2007) found split-and-merge the fast and correct choice among six line
extractors. The steps, all in the sensor frame:

1. **Clusters** of successive returns closer than ``D_th`` (paper 000, section 2.1),
   :func:`sensors.extract.clustering.breakpoint_clusters`, after dropping spikes (a
   return nearer or farther than both neighbours by many stds).
2. **Split**: a piece is cut at the point farthest from the chord between its ends while
   that distance exceeds ``max(split_distance, split_sigmas * sigma_r)``. All pieces are
   split at once, round after round (vectorized over the pieces). The cut point, the
   corner, goes to neither piece.
3. **Merge**: adjacent pieces of one cluster are joined while one line explains both: the
   increase of the weighted residual from two lines to one (chi-square, 2 dof, when they
   are collinear) is below ``merge_chi2``. Pieces too short to be a segment (a noise spike
   split off) are absorbed when their neighbours merge, dropped otherwise.
4. **Robust fit**: weighted total least squares of ``rho = x cos theta + y sin theta``,
   iteratively reweighted with Tukey's biweight on residuals standardized by each point's
   noise along the line normal, ``sigma_perp^2 = sigma_r^2 cos^2(phi - theta) +
   r^2 sigma_phi^2 sin^2(phi - theta)``, so outliers (mixed pixels, clutter) get weight 0.
5. **Covariance** of (rho, theta) from the point noise: the sandwich
   ``A^-1 B A^-1`` with ``A = sum w_i/s_i^2 g_i g_i^T``, ``B = sum w_i^2/s_i^2 g_i g_i^T``
   and ``g_i = (-1, t_i)`` the derivative of point ``i``'s residual (``t_i`` its position
   along the line); with unit weights it is the Cramer-Rao bound ``A^-1``.
6. **Endpoints**: each segment first grows over the unassigned points next to it that lie
   on its line (a corner's last points, a dropped short piece) but not also on the line of
   the piece they belong to; at a corner between two segments, the end points that lie
   on both lines are left out of both (a corner return fitted with a short face seen
   end-on tilts it by several stds). The first and last inlier beams are then
   intersected with the fitted line and moved half a beam outwards (half way to the
   other segment's first beam at a corner).
7. **Support gaps**: no segment bridges a gap in its supporting points: where two
   successive inliers (in order along the line) lie further apart than ``max_gap_spacings``
   times the spacing the scanner leaves between neighbouring beams there (``r * resolution /
   |cos(incidence)|``, the smaller of the two) plus three stds of their range noise along
   the line, the segment is cut and both sides are fitted again (a wall seen through a
   doorway, two collinear walls either side of a room, points a robust fit gave no weight
   to).
8. **Gates**: too few inliers, a direction std above ``max_sigma_theta``, or a
   ``(rho, theta)`` Gaussian too curved to be honest (``max_curvature``: a short face
   far away, whose direction error moves ``rho`` by ``rho d^2 / 2`` beyond the linear
   model) drop a segment.

Each segment becomes a ``Measurement(kind=LINE, z=(rho, theta), R, attrs={"endpoints":
(2, 2) sensor-frame array, "n_points": k})`` with ``rho >= 0``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError
from cmlkernel.types import Measurement, MeasurementKind
from sensors.extract.clustering import breakpoint_clusters
from sensors.laser import RangeNoise, Scan

Array = NDArray[np.float64]
IntArray = NDArray[np.intp]


@dataclass(frozen=True)
class SegmentExtractorConfig:
    """Parameters of the segment extractor.

    Attributes:
        breakpoint_distance: ``D_th`` (m): successive points farther apart start a new
            cluster (paper 000 uses 0.2 m).
        breakpoint_incidence_deg: surfaces seen at least this far from grazing (deg) stay
            one cluster: the gap threshold grows with range as the adaptive breakpoint
            of Borges and Aldon (:func:`breakpoint_thresholds`; 0 keeps ``D_th`` fixed).
        breakpoint_sigmas: range stds added to the adaptive gap threshold.
        min_cluster_points: ``n_l``: smaller clusters are ignored.
        spike_sigmas: a return nearer (or farther) than both its neighbours by more than
            this many stds of their difference is a spike (a mixed pixel, dust) and is
            dropped before clustering; ``inf`` keeps every return.
        split_distance: smallest distance (m) of a point from its piece's line that splits
            the piece.
        split_sigmas: ... and that distance in normal stds of the point.
        merge_chi2: gate on the increase of the residual (chi-square, 2 dof) when two
            adjacent pieces are fitted by one line. The split puts its cut where the data
            deviate most, so the gate sits above the 99 % point (9.21): 13.82 is 99.9 %.
        split_residual_p: chi-square quantile (``n - 2`` dof) that a piece's residual
            about its own line must stay below, or it is split (a weak corner).
        min_points: fewest inlier points of a segment.
        extend_sigmas: a segment grows over neighbouring unassigned points of its cluster
            lying within this many normal stds of its line.
        corner_sigmas: at a corner between two segments next to each other in the scan
            (at most ``corner_gap`` beams apart), an end point of either that lies within
            this many normal stds of the *other* segment's line is ambiguous and left out
            of both (:meth:`SegmentExtractor._trim_corners`); 0 keeps them.
        corner_gap: beams between the facing ends of two segments that still make a
            corner (the split's corner point lies between them).
        corner_max_trim: most points left out at one end.
        min_length: shortest segment (m), endpoint to endpoint.
        max_sigma_theta: segments whose direction std (rad) is larger are dropped.
        max_curvature: segments whose ``(rho, theta)`` Gaussian is too curved to be
            honest are dropped: a direction error ``d`` moves the line about the centroid
            of its points, which changes ``rho`` by ``t d - rho d^2 / 2``; the second
            term, at ``d = sigma_theta``, must stay below this fraction of the std of the
            offset at the centroid (``sqrt(det C / C_theta_theta)``). Short segments
            seen from afar (a door jamb at 5 m: ``sigma_theta`` 0.04 rad, offset std
            5 mm) exceed it many times; their innovations then lie well off the linear
            model. ``inf`` keeps them.
        tukey_c: Tukey biweight constant (in standardized residuals); 4.685 gives 95 %
            efficiency for Gaussian noise.
        robust_iterations: reweighting iterations of the final fit.
        inlier_weight: robust weight above which a point counts as an inlier (for the
            endpoints and ``n_points``).
        min_inlier_fraction: a segment whose final fit leaves more of its points out is
            dropped: its points bend (a piece straddling a corner) and no single line
            describes them.
        sigma_bearing: angular noise of the beams (rad), added to the point noise.
        sigma_floor: smallest noise along a line normal (m), for beams grazing a wall.
        noise: range noise used when a scan carries none.
        grazing_cos: below this ``|cos(phi - theta)|`` an endpoint is projected on the line
            instead of intersecting its beam with it.
        half_beam: move each endpoint half a beam outwards (the true end lies between the
            last beam on the segment and the next one).
        max_gap_spacings: a segment is cut where two successive inliers lie further apart
            than this many beam spacings at that range and incidence (``inf`` never).
    """

    breakpoint_distance: float = 0.2
    breakpoint_incidence_deg: float = 15.0
    breakpoint_sigmas: float = 3.0
    min_cluster_points: int = 5
    spike_sigmas: float = 4.0
    split_distance: float = 0.03
    split_sigmas: float = 4.0
    merge_chi2: float = 13.82
    split_residual_p: float = 0.99
    min_points: int = 5
    extend_sigmas: float = 3.0
    corner_sigmas: float = 3.0
    corner_gap: int = 2
    corner_max_trim: int = 2
    min_length: float = 0.2
    max_sigma_theta: float = 0.05
    max_curvature: float = 0.3
    max_gap_spacings: float = 4.0
    tukey_c: float = 4.685
    robust_iterations: int = 3
    inlier_weight: float = 0.5
    min_inlier_fraction: float = 0.8
    sigma_bearing: float = 0.0
    sigma_floor: float = 0.002
    noise: RangeNoise = field(default_factory=RangeNoise)
    grazing_cos: float = 0.3
    half_beam: bool = True

    def __post_init__(self) -> None:
        checks = {
            "breakpoint_distance": self.breakpoint_distance > 0,
            "breakpoint_incidence_deg": 0 <= self.breakpoint_incidence_deg < 90,
            "breakpoint_sigmas": self.breakpoint_sigmas >= 0,
            "min_cluster_points": self.min_cluster_points >= 2,
            "spike_sigmas": self.spike_sigmas > 0,
            "split_distance": self.split_distance > 0,
            "split_sigmas": self.split_sigmas > 0,
            "merge_chi2": self.merge_chi2 > 0,
            "split_residual_p": 0 < self.split_residual_p < 1,
            "min_points": self.min_points >= 2,
            "extend_sigmas": self.extend_sigmas >= 0,
            "corner_sigmas": self.corner_sigmas >= 0,
            "corner_gap": self.corner_gap >= 0,
            "corner_max_trim": self.corner_max_trim >= 0,
            "min_length": self.min_length >= 0,
            "max_sigma_theta": self.max_sigma_theta > 0,
            "max_curvature": self.max_curvature > 0,
            "max_gap_spacings": self.max_gap_spacings > 1,
            "tukey_c": self.tukey_c > 0,
            "robust_iterations": self.robust_iterations >= 1,
            "inlier_weight": 0 <= self.inlier_weight < 1,
            "min_inlier_fraction": 0 <= self.min_inlier_fraction <= 1,
            "sigma_bearing": self.sigma_bearing >= 0,
            "sigma_floor": self.sigma_floor > 0,
            "grazing_cos": 0 < self.grazing_cos < 1,
        }
        for key, ok in checks.items():
            if not ok:
                raise ConfigError(f"invalid value {getattr(self, key)!r}", key=key)


@dataclass(frozen=True, eq=False)
class LineSegment:
    """One extracted segment in the sensor frame.

    Attributes:
        rho: distance (m) from the sensor to the line, ``>= 0``.
        theta: direction (rad) of the line's normal, wrapped.
        cov: ``(2, 2)`` covariance of ``(rho, theta)``.
        endpoints: ``(2, 2)`` first and last inlier points projected on the line (m).
        n_points: inlier points.
        beams: ``(first, last)`` beam indices of the segment in the scan.
        label: majority truth label of its beams (simulation), or None.
        open_ends: for each endpoint, whether the scan leaves open that the surface goes
            on beyond it: the next beam outwards returned nothing, something nearer
            (an occlusion) or grazes the line. False means that beam passed where the line
            would be and hit something farther: the surface really ends there.
    """

    rho: float
    theta: float
    cov: Array
    endpoints: Array
    n_points: int
    beams: tuple[int, int]
    label: int | None = None
    open_ends: tuple[bool, bool] = (True, True)

    @property
    def length(self) -> float:
        return float(np.hypot(*(self.endpoints[1] - self.endpoints[0])))

    def to_measurement(self, scan: Scan,
                       extra: Mapping[str, Any] | None = None) -> Measurement:
        """The LINE measurement of this segment, stamped with the scan's time and sensor."""
        return Measurement(MeasurementKind.LINE, np.array([self.rho, self.theta]), self.cov,
                           time=scan.time, sensor=scan.sensor, sensor_id=scan.sensor_id,
                           label=self.label,
                           attrs={"endpoints": self.endpoints, "n_points": self.n_points,
                                  "beams": self.beams, "open_ends": self.open_ends,
                                  **(extra or {})})


def breakpoint_thresholds(r: Array, sig_r: Array, resolution: float, distance: float,
                          incidence_deg: float, sigmas: float) -> Array:
    """Gap thresholds ``(k - 1,)`` (m) between successive returns ``r`` ``(k,)`` with range
    stds ``sig_r``: the fixed ``D_th`` of paper 000 or, when larger, the adaptive
    breakpoint of Borges and Aldon (2004): the spacing of two beams ``resolution`` (rad,
    the scan's nominal step) apart on a surface seen at ``incidence_deg`` from grazing,
    ``r resolution / sin(incidence)``, plus ``sigmas`` stds of the difference of two
    ranges. Beams without a return between two returns do not widen it: a gap of missing
    returns stays a break."""
    if r.size < 2:
        return np.zeros(0)
    if incidence_deg <= 0:
        return np.full(r.size - 1, distance)
    near = np.minimum(r[:-1], r[1:])
    noise = sigmas * np.hypot(sig_r[:-1], sig_r[1:])
    return np.maximum(distance, near * resolution / math.sin(math.radians(incidence_deg))
                      + noise)


def scan_resolution(scan: Scan) -> float:
    """Nominal angular step (rad) of a scan's beams."""
    return float(np.median(np.abs(np.diff(scan.angles)))) if len(scan) > 1 else 0.0


# ---- closed-form weighted total least squares from moments ------------------------------

def _moments(x: Array, y: Array, w: Array) -> Array:
    """Per-point weighted moments ``(k, 6)``: w, wx, wy, wxx, wxy, wyy."""
    out = np.empty((w.size, 6))
    out[:, 0] = w
    np.multiply(w, x, out=out[:, 1])
    np.multiply(w, y, out=out[:, 2])
    np.multiply(out[:, 1], x, out=out[:, 3])
    np.multiply(out[:, 1], y, out=out[:, 4])
    np.multiply(out[:, 2], y, out=out[:, 5])
    return out


def _tls(m: Array) -> tuple[Array, Array]:
    """Line ``(rho >= 0, theta)`` minimizing the weighted squared normal distances, from
    moments ``(..., 6)``."""
    W = m[..., 0]
    cx, cy = m[..., 1] / W, m[..., 2] / W
    sxx = m[..., 3] - W * cx * cx
    sxy = m[..., 4] - W * cx * cy
    syy = m[..., 5] - W * cy * cy
    theta = 0.5 * np.arctan2(-2.0 * sxy, syy - sxx)
    rho = cx * np.cos(theta) + cy * np.sin(theta)
    flip = rho < 0
    rho = np.where(flip, -rho, rho)
    theta = geo.wrap_angle(np.where(flip, theta + np.pi, theta))
    return rho, theta


def _scatter1(m: Array) -> tuple[float, float, float]:
    """Weighted scatter ``(sxx, sxy, syy)`` about the centroid of one set of moments."""
    w, sx, sy, sxx, sxy, syy = m.tolist()
    return sxx - sx * sx / w, sxy - sx * sy / w, syy - sy * sy / w


def _normal_angle1(m: Array) -> float:
    """Scalar :func:`_tls` normal angle (unwrapped, sign of rho not fixed): for the
    weighting of a merge test only."""
    sxx, sxy, syy = _scatter1(m)
    return 0.5 * math.atan2(-2.0 * sxy, syy - sxx)


def _residual1(m: Array) -> float:
    """Scalar :func:`_residual_chi2`."""
    sxx, sxy, syy = _scatter1(m)
    return max(0.5 * (sxx + syy) - math.hypot(0.5 * (sxx - syy), sxy), 0.0)


def _information(m: Array, theta: Array) -> Array:
    """``A = sum w g g^T`` ``(..., 2, 2)`` of a line at normal angle ``theta`` from moments,
    with ``g = (-1, t)`` and ``t = -x sin theta + y cos theta``."""
    c, s = np.cos(theta), np.sin(theta)
    sw = m[..., 0]
    swt = -s * m[..., 1] + c * m[..., 2]
    swtt = s * s * m[..., 3] - 2 * s * c * m[..., 4] + c * c * m[..., 5]
    return np.stack([np.stack([sw, -swt], -1), np.stack([-swt, swtt], -1)], -2)


def _residual_chi2(m: Array) -> Array:
    """Smallest weighted sum of squared normal distances of the points of moments
    ``(..., 6)`` (the residual of their total-least-squares line): the small eigenvalue of
    their weighted scatter."""
    W = m[..., 0]
    cx, cy = m[..., 1] / W, m[..., 2] / W
    sxx = m[..., 3] - W * cx * cx
    sxy = m[..., 4] - W * cx * cy
    syy = m[..., 5] - W * cy * cy
    return np.maximum(0.5 * (sxx + syy) - np.hypot(0.5 * (sxx - syy), sxy), 0.0)


def _sym2_inverse(a: Array, b: Array, d: Array) -> tuple[Array, Array, Array, Array]:
    """Closed-form solve ``[[a, b], [b, d]] X = I`` of symmetric 2x2 matrices (any shape):
    returns the entries ``(X11, X12, X22)`` and the determinant (the caller refuses
    ``det <= 0``)."""
    det = a * d - b * b
    safe = np.where(det > 0, det, 1.0)
    return d / safe, -b / safe, a / safe, det


@functools.lru_cache(maxsize=8)
def _chi2_table(p: float, size: int) -> Array:
    """Chi-square ``p`` quantiles for ``0..size-1`` degrees of freedom (0 read as 1),
    shared by extractors of the same ``p`` (read-only)."""
    t = chi2.ppf(p, np.maximum(np.arange(size), 1))
    t.setflags(write=False)
    return cast("Array", t)


# ---- the extractor ----------------------------------------------------------------------


class SegmentExtractor:
    """Split-and-merge segment extraction with a robust final fit.

    Args:
        config: :class:`SegmentExtractorConfig`.
    """

    def __init__(self, config: SegmentExtractorConfig | None = None):
        self.config = config or SegmentExtractorConfig()
        self._chi2_table = np.zeros(0)

    def extract(self, scan: Scan, labels: NDArray[np.int64] | None = None,
                exclude: NDArray[np.bool_] | None = None) -> list[Measurement]:
        """LINE measurements of the segments of ``scan`` (see :meth:`segments`)."""
        return [s.to_measurement(scan) for s in self.segments(scan, labels, exclude)]

    def segments(self, scan: Scan, labels: NDArray[np.int64] | None = None,
                 exclude: NDArray[np.bool_] | None = None) -> list[LineSegment]:
        """Segments of one scan.

        Args:
            scan: the sweep; masked beams are never used. A scan with no valid return gives
                no segment.
            labels: optional ``(n,)`` truth label of each beam (simulation; -1 for none);
                a segment takes the label of most of its beams.
            exclude: optional ``(n,)`` mask of beams already explained (pillars).

        Returns:
            Segments in scan order.
        """
        c = self.config
        idx = scan.valid_indices()
        if exclude is not None:
            idx = idx[~np.asarray(exclude, bool)[idx]]
        if idx.size < c.min_points:
            return []
        r = scan.ranges[idx]
        sig_r = (scan.noise or c.noise).std(r)
        if math.isfinite(c.spike_sigmas) and idx.size >= 3:
            # a return nearer (or farther) than both neighbours by many stds is a spike
            d1 = r[1:-1] - r[:-2]
            d2 = r[1:-1] - r[2:]
            lim = c.spike_sigmas * math.sqrt(2.0) * sig_r[1:-1]
            spike = (d1 * d2 > 0) & (np.abs(d1) > lim) & (np.abs(d2) > lim)
            if spike.any():
                keep = np.ones(idx.size, dtype=bool)
                keep[1:-1] = ~spike
                idx, r, sig_r = idx[keep], r[keep], sig_r[keep]
        phi = scan.angles[idx]
        x, y = r * np.cos(phi), r * np.sin(phi)
        pts = np.stack([x, y], -1)
        gaps = breakpoint_thresholds(r, sig_r, scan_resolution(scan), c.breakpoint_distance,
                                     c.breakpoint_incidence_deg, c.breakpoint_sigmas)
        clusters = breakpoint_clusters(pts, gaps, c.min_cluster_points)  # type: ignore[arg-type]
        if not clusters:
            return []
        pieces = self._split(pts, phi, sig_r, [(int(k[0]), int(k[-1]) + 1) for k in clusters])
        spans3, inits = self._merge(pieces, x, y, phi, sig_r)
        if not spans3:
            return []
        # a span whose direction is too uncertain would only block its neighbours' growth;
        # isotropic weights here: a short piece's own direction is too noisy to weight with
        iso = np.vstack([np.zeros(6), np.cumsum(_moments(x, y, 1.0 / sig_r**2), axis=0)])
        M = np.stack([iso[e] - iso[a] for a, e, _ in spans3])
        A = _information(M, _tls(M)[1])
        det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] ** 2
        good = (det > 0) & (A[:, 0, 0] <= c.max_sigma_theta**2 * np.where(det > 0, det, 1.0))
        spans3 = [sp for sp, g in zip(spans3, good, strict=True) if g]
        inits = [m for m, g in zip(inits, good, strict=True) if g]
        if not spans3:
            return []
        bounds = [(int(k[0]), int(k[-1]) + 1) for k in clusters]
        spans = self._extend(spans3, inits, bounds, pieces, x, y, r, sig_r)
        spans, targets = self._trim_corners(spans, inits, idx, x, y, r, sig_r)
        kept = [j for j, (a, b) in enumerate(spans) if b - a >= c.min_points]
        if not kept:
            return []
        spans = [spans[j] for j in kept]
        inits = [inits[j] for j in kept]
        targets = [targets[j] for j in kept]
        return self._fit(scan, idx, r, phi, x, y, sig_r, spans, inits, labels, targets)

    # ---- 2. split ----------------------------------------------------------------------
    def _split(self, pts: Array, phi: Array, sig_r: Array,
               clusters: list[tuple[int, int]]) -> list[tuple[int, int, int, Array | None]]:
        """Recursive split, all pieces at once per round.

        A piece is tested against its own weighted total-least-squares line (weights from
        the noise along the line's normal): it is split when two neighbouring points lie
        beyond ``split_sigmas`` normal stds (and ``split_distance``) of the line, or when
        the residual exceeds the ``split_residual_p`` chi-square quantile (a weak corner
        that no single point reveals still shows in the sum). A lone outlying point is a
        spike (a mixed pixel): it neither splits nor counts in the residual, and is left to
        the robust fit. The cut goes at the point farthest from the chord between the
        piece's ends (the corner). Testing against the fitted line rather than the chord
        keeps a noisy end point from splitting a straight wall.

        Returns ``(start, stop, cluster, moments)`` in order: ranges of the point arrays
        and, for pieces long enough to fit, the weighted moments ``(6,)`` of their points
        but the two end ones (weights from the noise along the piece's normal; the ends
        are left out of the merge test because a cut falls on a corner or a spike).
        """
        c = self.config
        sr2 = sig_r**2
        floor2 = c.sigma_floor**2
        w_iso = 1.0 / (sr2 + floor2)
        x, y = pts[:, 0], pts[:, 1]
        inv_r = 1.0 / np.hypot(x, y)
        k2 = c.split_sigmas**2
        min_len = max(3, c.min_points)
        done: list[tuple[int, int, int, Array | None]] = []
        todo = [(s, e, k) for k, (s, e) in enumerate(clusters)]
        while todo:
            active = [p for p in todo if p[1] - p[0] >= min_len]
            done.extend((*p, None) for p in todo if p[1] - p[0] < min_len)
            if not active:
                break
            st = np.array([p[0] for p in active])
            en = np.array([p[1] for p in active])
            cnt = en - st
            n = int(cnt.sum())
            seg_of = np.repeat(np.arange(len(active)), cnt)
            offs = np.zeros(len(active), dtype=np.intp)
            np.cumsum(cnt[:-1], out=offs[1:])
            ii = np.arange(n) + np.repeat(st - offs, cnt)
            X, Y = x[ii], y[ii]
            # distance of each point from its piece's chord
            ux, uy = x[en - 1] - x[st], y[en - 1] - y[st]
            L = np.hypot(ux, uy)
            L[L == 0] = 1.0
            ux, uy = (ux / L)[seg_of], (uy / L)[seg_of]
            dist = np.abs((X - x[st][seg_of]) * uy - (Y - y[st][seg_of]) * ux)
            # the piece's line: isotropic fit, then weights from the noise along its normal
            _, th0 = _tls(np.add.reduceat(_moments(X, Y, w_iso[ii]), offs, axis=0))
            cos2 = ((X * np.cos(th0)[seg_of] + Y * np.sin(th0)[seg_of]) * inv_r[ii]) ** 2
            var = sr2[ii] * cos2 + floor2
            pm = _moments(X, Y, 1.0 / var)
            m = np.add.reduceat(pm, offs, axis=0)
            # for the merge test: without the end points (a corner, a spike at the cut)
            m_trim = m - pm[offs] - pm[offs + cnt - 1]
            rho1, th1 = _tls(m)
            res = X * np.cos(th1)[seg_of] + Y * np.sin(th1)[seg_of] - rho1[seg_of]
            z2 = res * res / var
            out = (z2 > k2) & (np.abs(res) > c.split_distance)
            # an outlier with no outlying neighbour is a spike (a mixed pixel), not a corner
            near = np.zeros(n, dtype=bool)
            near[1:] = out[:-1]
            near[:-1] |= out[1:]
            near[offs] = out[offs + 1]  # a piece's first point has no left neighbour
            near[offs + cnt - 1] = out[offs + cnt - 2]  # nor its last a right one
            spike = out & ~near
            split = np.logical_or.reduceat(out & near, offs)
            n_spike = np.add.reduceat(spike, offs, dtype=np.intp)
            z2[spike] = 0.0
            split |= np.add.reduceat(z2, offs) > self._chi2_quantile(
                np.maximum(cnt - 2 - n_spike, 1))
            if not split.any():
                done.extend((*p, m_trim[j]) for j, p in enumerate(active))
                break
            # cut at the point farthest from the chord, spikes aside
            dist[spike] = 0.0
            far = np.maximum.reduceat(dist, offs)
            where = np.minimum.reduceat(
                np.where(dist >= np.repeat(far, cnt), np.arange(n), n), offs)
            todo = []
            for j, p in enumerate(active):
                if not split[j]:
                    done.append((*p, m_trim[j]))
                    continue
                cut = int(ii[where[j]])
                # the farthest point is the corner: it lies within the noise of both
                # walls, so it goes to neither piece (a merge or the growth over a
                # collinear neighbour takes it back); keep both pieces non-empty
                cut = min(max(cut, p[0] + 1), p[1] - 2)
                todo.append((p[0], cut, p[2]))
                todo.append((cut + 1, p[1], p[2]))
        done.sort(key=lambda p: p[0])
        return done

    def _chi2_quantile(self, dof: NDArray[np.intp]) -> Array:
        """``split_residual_p`` quantiles of chi-square with ``dof`` (>= 1) degrees of
        freedom, from a table grown on demand."""
        need = int(np.max(dof, initial=1)) + 1
        if self._chi2_table.size < need:
            size = 1024
            while size < need:
                size *= 2
            self._chi2_table = _chi2_table(self.config.split_residual_p, size)
        return self._chi2_table[np.maximum(dof, 1)]

    # ---- 3. merge ----------------------------------------------------------------------
    def _merge(self, pieces: list[tuple[int, int, int, Array | None]], x: Array, y: Array,
               phi: Array, sig_r: Array
               ) -> tuple[list[tuple[int, int, int]], list[Array]]:
        """Join adjacent pieces of one cluster while one line explains both: the increase
        of the residual when fitting one line instead of two, a generalized likelihood
        ratio that is chi-square with 2 dof for collinear pieces, is below ``merge_chi2``.

        The test leaves out each piece's end points. The points of the smaller side are
        weighted with the noise along the normal of the larger side's line (a short
        piece's own direction is too noisy to weight with). Pieces shorter than
        ``min_length`` (chord) are absorbed when their neighbours merge, dropped otherwise.

        Returns the spans ``(start, stop, cluster)`` to fit and the moments of the points
        that take part in the initial fit of each span."""
        c = self.config
        floor2 = c.sigma_floor**2

        def reweighted(parts: list[tuple[int, int]], theta: float) -> Array:
            ii = np.concatenate([np.arange(a + 1, b - 1) for a, b in parts])
            cos2 = np.cos(phi[ii] - theta) ** 2
            w = 1.0 / (sig_r[ii] ** 2 * cos2 + floor2)
            return cast("Array", _moments(x[ii], y[ii], w).sum(axis=0))

        spans: list[tuple[int, int, int]] = []
        inits: list[Array] = []
        # current span: start, stop, cluster, moments, member ranges, number of points
        cur: list[Any] | None = None
        for s, e, k, m in pieces:
            if (m is None or e - s < c.min_points
                    or math.hypot(x[e - 1] - x[s], y[e - 1] - y[s]) < c.min_length):
                continue
            if cur is not None and cur[2] == k:
                if cur[5] >= e - s:  # weight the new piece with the current line's normal
                    ma, mb = cur[3], reweighted([(s, e)], _normal_angle1(cur[3]))
                else:  # weight the current span with the new piece's normal
                    ma, mb = reweighted(cur[4], _normal_angle1(m)), m
                joined = ma + mb
                gain = _residual1(joined) - _residual1(ma) - _residual1(mb)
                if gain < c.merge_chi2:
                    cur[1], cur[3] = e, joined
                    cur[4].append((s, e))
                    cur[5] += e - s
                    continue
            if cur is not None:
                spans.append((cur[0], cur[1], cur[2]))
                inits.append(cur[3])
            cur = [s, e, k, m, [(s, e)], e - s]
        if cur is not None:
            spans.append((cur[0], cur[1], cur[2]))
            inits.append(cur[3])
        return spans, inits

    def _extend(self, spans: list[tuple[int, int, int]], inits: list[Array],
                bounds: list[tuple[int, int]],
                pieces: list[tuple[int, int, int, Array | None]], x: Array, y: Array,
                r: Array, sig_r: Array) -> list[tuple[int, int]]:
        """Grow each span over the unassigned neighbouring points of its cluster (a
        short piece split off by noise, a corner's last points, a spike) while they lie
        within ``extend_sigmas`` normal stds of the span's line.

        A point that lies as well within the noise of another line -- the line of the
        dropped piece it belongs to or, for the corner point the split left between two
        pieces (:meth:`_split`), of the piece beyond it -- is where two walls meet, and the
        growth stops before it: near a corner a few returns of the other wall lie within
        the noise of this one, and on a short segment seen end-on one such point tilts the
        fitted line by far more than its covariance allows. A piece collinear with the
        span (its direction within the noise of both) is the same wall and does not stop
        it."""
        c = self.config
        k_sig2 = c.extend_sigmas**2
        floor2 = c.sigma_floor**2
        rho, theta = _tls(np.stack(inits))
        n = x.size
        # the line of every piece: its span's, or its own fit when dropped (3+ points)
        owner = np.full(n, -1, dtype=np.intp)  # piece of each point, -1 for cut points
        for j, (a, b, _, _) in enumerate(pieces):
            owner[a:b] = j
        iso = np.vstack([np.zeros(6), np.cumsum(_moments(x, y, 1.0 / sig_r**2), axis=0)])
        lines: list[tuple[float, float, float] | None] = []
        for a, b, _, _ in pieces:
            if b - a < 3:
                lines.append(None)
                continue
            m = iso[b] - iso[a]
            rp, tp = _tls(m)
            Ap = _information(m, tp)
            dp = float(Ap[0, 0] * Ap[1, 1] - Ap[0, 1] ** 2)
            lines.append((float(rp), float(tp), float(Ap[0, 0]) / dp if dp > 0 else math.inf))
        A = _information(np.stack(inits), theta)
        det = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] ** 2
        var_th = np.where(det > 0, A[..., 0, 0] / np.where(det > 0, det, 1.0), np.inf)
        for j, (s, e, _) in enumerate(spans):
            line = (float(rho[j]), float(theta[j]), float(var_th[j]))
            for pc in np.unique(owner[s:e]):
                if pc >= 0:
                    lines[pc] = line

        def within(i: int, line: tuple[float, float, float]) -> bool:
            ct, st = math.cos(line[1]), math.sin(line[1])
            proj = float(x[i]) * ct + float(y[i]) * st
            cos2 = (proj / float(r[i])) ** 2
            var = float(sig_r[i]) ** 2 * cos2 + floor2
            return (proj - line[0]) ** 2 <= k_sig2 * var

        def other(i: int, step: int) -> tuple[float, float, float] | None:
            """The other line point ``i`` may belong to (growing by ``step``)."""
            pc = owner[i]
            if pc < 0 and 0 <= i + step < n:
                pc = owner[i + step]
            return None if pc < 0 else lines[pc]

        def collinear(u: tuple[float, float, float], v: tuple[float, float, float]) -> bool:
            d = abs(float(geo.wrap_angle(u[1] - v[1])))
            d = min(d, math.pi - d)
            return d * d <= k_sig2 * (u[2] + v[2])

        out = [[s, e] for s, e, _ in spans]
        for j, (s, e, k) in enumerate(spans):
            own = (float(rho[j]), float(theta[j]), float(var_th[j]))
            lo = bounds[k][0] if j == 0 or spans[j - 1][2] != k else out[j - 1][1]
            hi = bounds[k][1] if j + 1 == len(spans) or spans[j + 1][2] != k else spans[j + 1][0]

            def takes(i: int, step: int, own: tuple[float, float, float] = own) -> bool:
                if not within(i, own):
                    return False
                o = other(i, step)
                return o is None or o is own or collinear(o, own) or not within(i, o)

            # grow while the next point is taken, stepping over one outlier between
            # taken points (the robust fit gives it no weight)
            a = s
            while a > lo:
                if takes(a - 1, -1):
                    a -= 1
                elif a - 1 > lo and takes(a - 2, -1) and not within(a - 1, own):
                    a -= 2
                else:
                    break
            b = e
            while b < hi:
                if takes(b, 1):
                    b += 1
                elif b + 1 < hi and takes(b + 1, 1) and not within(b, own):
                    b += 2
                else:
                    break
            out[j] = [a, b]
        return [(a, b) for a, b in out]

    def _trim_corners(self, spans: list[tuple[int, int]], inits: list[Array],
                      idx: IntArray, x: Array, y: Array, r: Array,
                      sig_r: Array) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
        """Leave out the end points that two neighbouring segments could share.

        Near the corner where two walls meet (or where one wall ends in front of
        another), a return of either wall lies within the noise of both lines: the split
        cannot tell which wall it came from, and on a short segment (a door jamb or a
        pilaster face seen end-on, a handful of points) one such point at the end, where
        it weighs most on the direction, tilts the fit by several of its stds. For two
        segments whose facing end beams are at most ``corner_gap`` beams apart and whose
        lines are not parallel, up to ``corner_max_trim`` end points of each that lie
        within ``corner_sigmas`` normal stds of the other's line are left out of both (a
        segment left with too few points is then dropped by the fit). Collinear
        neighbours (one wall seen either side of an occlusion) are left alone.

        Args:
            spans: ``[start, stop)`` ranges of the point arrays, in scan order.
            inits: moments of each span's initial line (:meth:`_merge`).
            idx: scan beam index of each point.
            x, y, r, sig_r: sensor-frame points, ranges and range stds.

        Returns:
            The trimmed spans (possibly empty ranges) and, for each, the scan beams that its
            start and its end move towards (:meth:`_endpoints`; -1 for the next beam out):
            at a corner, the first beam kept by the other segment, since the corner lies
            somewhere between the two.
        """
        c = self.config
        targets = [(-1, -1)] * len(spans)
        if c.corner_sigmas <= 0 or len(spans) < 2:
            return spans, targets
        rho, theta = _tls(np.stack(inits))
        k2 = c.corner_sigmas**2
        floor2 = c.sigma_floor**2
        # lines that differ by less than the noise of their directions count as one wall
        A = _information(np.stack(inits), theta)
        det = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] ** 2
        var_th = np.where(det > 0, A[..., 0, 0] / np.where(det > 0, det, 1.0), np.inf)

        def shared(i: int, j: int) -> bool:
            """Point ``i`` lies within the noise of span ``j``'s line."""
            ct, st = math.cos(float(theta[j])), math.sin(float(theta[j]))
            proj = float(x[i]) * ct + float(y[i]) * st
            cos2 = (proj / float(r[i])) ** 2
            var = float(sig_r[i]) ** 2 * cos2 + floor2
            return (proj - float(rho[j])) ** 2 <= k2 * var

        out = [list(sp) for sp in spans]
        tgt = [[-1, -1] for _ in spans]
        for j in range(len(spans) - 1):
            a0, b0 = spans[j]
            a1, b1 = spans[j + 1]
            if b0 <= a0 or b1 <= a1 or int(idx[a1]) - int(idx[b0 - 1]) - 1 > c.corner_gap:
                continue
            dth = abs(float(geo.wrap_angle(theta[j] - theta[j + 1])))
            dth = min(dth, math.pi - dth)  # the normals may point either way
            if dth**2 <= k2 * float(var_th[j] + var_th[j + 1]):
                continue
            n0 = 0  # points left out at the end of span j ...
            while (n0 < c.corner_max_trim and b0 - n0 - 1 >= out[j][0]
                   and shared(b0 - n0 - 1, j + 1)):
                n0 += 1
            n1 = 0  # ... and at the start of span j + 1
            while (n1 < c.corner_max_trim and a1 + n1 < b1 and shared(a1 + n1, j)):
                n1 += 1
            out[j][1] = b0 - n0
            out[j + 1][0] = a1 + n1
            if a1 + n1 < b1:
                tgt[j][1] = int(idx[a1 + n1])
            if b0 - n0 > out[j][0]:
                tgt[j + 1][0] = int(idx[b0 - n0 - 1])
        return [(a, max(a, b)) for a, b in out], [(u, v) for u, v in tgt]

    # ---- 4-6. robust fit, covariance, endpoints ----------------------------------------
    def _fit(self, scan: Scan, idx: IntArray, r: Array, phi: Array, x: Array, y: Array,
             sig_r: Array, spans: list[tuple[int, int]], inits: list[Array],
             labels: NDArray[np.int64] | None,
             targets: list[tuple[int, int]] | None = None) -> list[LineSegment]:
        """Robust fit, covariance, gates and endpoints of ``spans``; ``targets`` are the
        beams each end moves towards at a corner (:meth:`_trim_corners`, -1: the next
        beam out)."""
        c = self.config
        st = np.array([s for s, _ in spans])
        en = np.array([e for _, e in spans])
        cnt = en - st
        offs = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        seg_of = np.repeat(np.arange(len(spans)), cnt)
        ii = np.arange(int(cnt.sum())) - np.repeat(offs, cnt) + np.repeat(st, cnt)
        X, Y, R, P, S = x[ii], y[ii], r[ii], phi[ii], sig_r[ii]
        rho, theta = _tls(np.stack(inits))
        sr2 = S * S
        rs2 = (R * c.sigma_bearing) ** 2 if c.sigma_bearing > 0 else None
        floor2 = c.sigma_floor**2
        inv_R = 1.0 / R
        inv_c2 = 1.0 / c.tukey_c**2

        def weights(rho: Array, theta: Array) -> tuple[Array, Array]:
            """Tukey weights ``wr`` and the normal noise variances of every point."""
            proj = X * np.cos(theta)[seg_of] + Y * np.sin(theta)[seg_of]
            cos2 = (proj * inv_R) ** 2  # cos^2 of the beam's incidence on the line
            var = sr2 * cos2 + floor2
            if rs2 is not None:
                var += rs2 * (1.0 - cos2)
            res = proj - rho[seg_of]
            wr = np.maximum(1.0 - res * res / var * inv_c2, 0.0)
            return wr * wr, var

        for _ in range(c.robust_iterations):
            wr, var = weights(rho, theta)
            m = np.add.reduceat(_moments(X, Y, wr / var), offs, axis=0)
            ok = m[:, 0] > 0
            new_rho, new_theta = _tls(np.where(ok[:, None], m, 1.0))
            rho = np.where(ok, new_rho, rho)
            theta = np.where(ok, new_theta, theta)
        # weights at the final line, then the sandwich covariance A^-1 B A^-1 with
        # A = sum w g g^T, B = sum w^2 s^2 g g^T / s^4, g = (-1, t)
        wr, var = weights(rho, theta)
        t = -X * np.sin(theta)[seg_of] + Y * np.cos(theta)[seg_of]
        wa = wr / var
        wb = wa * wr
        sums = np.add.reduceat(np.stack([wa, wa * t, wa * t * t, wb, wb * t, wb * t * t], -1),
                               offs, axis=0)
        i11, i12, i22, det = _sym2_inverse(sums[:, 0], -sums[:, 1], sums[:, 2])
        Ainv = np.stack([np.stack([i11, i12], -1), np.stack([i12, i22], -1)], -2)
        B = np.stack([np.stack([sums[:, 3], -sums[:, 4]], -1),
                      np.stack([-sums[:, 4], sums[:, 5]], -1)], -2)
        covs = Ainv @ B @ Ainv
        covs = 0.5 * (covs + np.swapaxes(covs, -1, -2))
        c11, c12, c22 = covs[:, 0, 0], covs[:, 0, 1], covs[:, 1, 1]
        inl = wr > c.inlier_weight
        n_in = np.add.reduceat(inl, offs, dtype=np.intp)
        good = (det > 0) & (c11 > 0) & (c11 * c22 - c12 * c12 > 0)
        good &= (c22 <= c.max_sigma_theta**2) & (n_in >= c.min_points)
        if math.isfinite(c.max_curvature):
            # (rho c22 / 2)^2 <= k^2 det / c22: the bend of the line about its centroid at
            # one std of direction, against the std of its offset there
            good &= (0.5 * rho * c22) ** 2 * c22 <= c.max_curvature**2 * (c11 * c22 - c12 * c12)
        good &= n_in >= c.min_inlier_fraction * cnt  # a bend (two walls) leaves many out
        # first and last inlier of each segment, and its endpoints
        pos = np.arange(ii.size)
        first = np.minimum.reduceat(np.where(inl, pos, ii.size), offs)
        last = np.maximum.reduceat(np.where(inl, pos, -1), offs)
        sel = np.flatnonzero(good)
        if sel.size == 0:
            return []
        res = scan_resolution(scan)
        if math.isfinite(c.max_gap_spacings) and res > 0:
            cut = self._support_gaps(sel, offs, cnt, inl, t, R, X, Y, S, theta, res)
            if cut:
                return self._refit(scan, idx, r, phi, x, y, sig_r, spans, inits, labels,
                                   targets, cut)
        first, last = first[sel], last[sel]
        b0, b1 = idx[ii[first]], idx[ii[last]]
        # the beams the ends move towards: the next one out, or the one beyond the corner
        # points left out (the corner lies anywhere up to it, as far as the scan tells)
        nb0, nb1 = b0 - 1, b1 + 1
        if targets is not None:
            t0 = np.array([targets[j][0] for j in sel], dtype=np.intp)
            t1 = np.array([targets[j][1] for j in sel], dtype=np.intp)
            nb0 = np.where(t0 >= 0, np.minimum(nb0, t0), nb0)
            nb1 = np.where(t1 >= 0, np.maximum(nb1, t1), nb1)
        ends = self._endpoints(rho[sel], theta[sel], P[first], P[last], X[first], Y[first],
                               X[last], Y[last], scan.angles, nb0, nb1)
        length = np.hypot(ends[:, 1, 0] - ends[:, 0, 0], ends[:, 1, 1] - ends[:, 0, 1])
        open0 = self._open_end(scan, rho[sel], theta[sel], b0 - 1)
        open1 = self._open_end(scan, rho[sel], theta[sel], b1 + 1)
        out: list[LineSegment] = []
        lab_all = None if labels is None else np.asarray(labels)
        for k, j in enumerate(sel):
            if length[k] < c.min_length:
                continue
            label = None
            if lab_all is not None:
                span = slice(offs[j], offs[j] + cnt[j])
                lab = lab_all[idx[ii[span][inl[span]]]]
                vals, counts = np.unique(lab, return_counts=True)
                top = int(np.argmax(counts))
                if vals[top] >= 0 and counts[top] >= 0.5 * lab.size:
                    label = int(vals[top])
            out.append(LineSegment(float(rho[j]), float(theta[j]), covs[j], ends[k],
                                   int(n_in[j]), (int(b0[k]), int(b1[k])), label,
                                   (bool(open0[k]), bool(open1[k]))))
        return out

    def _support_gaps(self, sel: IntArray, offs: IntArray, cnt: IntArray,
                      inl: NDArray[np.bool_], t: Array, R: Array, X: Array, Y: Array,
                      S: Array, theta: Array, res: float) -> dict[int, list[int]]:
        """For each segment (index into the spans) whose inliers leave a gap wider than
        ``max_gap_spacings`` beam spacings (module text), the positions within its span
        after which it is cut."""
        c = self.config
        out: dict[int, list[int]] = {}
        for j in sel:
            lo = int(offs[j])
            pos = np.flatnonzero(inl[lo:lo + int(cnt[j])])
            if pos.size < 2:
                continue
            # positions along the line, in order: near grazing incidence the range noise
            # moves neighbouring returns along the line past each other
            order = np.argsort(t[lo + pos], kind="stable")
            p_s = pos[order]
            tt = t[lo + p_s]
            rr = R[lo + p_s]
            proj = (X[lo + p_s] * math.cos(float(theta[j]))
                    + Y[lo + p_s] * math.sin(float(theta[j])))
            cos_inc = np.clip(np.abs(proj) / rr, 0.05, 1.0)  # incidence on the line
            spacing = rr * res / cos_inc
            along = S[lo + p_s] * np.sqrt(1.0 - cos_inc**2)  # range noise along the line
            near = np.minimum(spacing[:-1], spacing[1:])
            noise = 3.0 * np.hypot(along[:-1], along[1:])
            gap = np.diff(tt) > c.max_gap_spacings * near + noise
            if gap.any():
                # cut between the beams either side of each gap (scan order)
                cuts = {int(max(p_s[k], p_s[k + 1])) for k in np.flatnonzero(gap)}
                out[int(j)] = sorted(cuts)
        return out

    def _refit(self, scan: Scan, idx: IntArray, r: Array, phi: Array, x: Array, y: Array,
               sig_r: Array, spans: list[tuple[int, int]], inits: list[Array],
               labels: NDArray[np.int64] | None, targets: list[tuple[int, int]] | None,
               cut: dict[int, list[int]]) -> list[LineSegment]:
        """:meth:`_fit` again with the spans in ``cut`` split at the given positions (the
        inner ends of the pieces move to the next beam out)."""
        c = self.config
        new_spans: list[tuple[int, int]] = []
        new_inits: list[Array] = []
        new_targets: list[tuple[int, int]] = []
        for j, (a, b) in enumerate(spans):
            tg = targets[j] if targets is not None else (-1, -1)
            if j not in cut:
                new_spans.append((a, b))
                new_inits.append(inits[j])
                new_targets.append(tg)
                continue
            edges = [a] + [a + k for k in cut[j]] + [b]
            for k in range(len(edges) - 1):
                s0, s1 = edges[k], edges[k + 1]
                if s1 - s0 < c.min_points:
                    continue
                w = 1.0 / sig_r[s0:s1] ** 2
                new_spans.append((s0, s1))
                new_inits.append(_moments(x[s0:s1], y[s0:s1], w).sum(axis=0))
                new_targets.append((tg[0] if k == 0 else -1,
                                    tg[1] if k == len(edges) - 2 else -1))
        if not new_spans:
            return []
        return self._fit(scan, idx, r, phi, x, y, sig_r, new_spans, new_inits, labels,
                         new_targets)

    def _open_end(self, scan: Scan, rho: Array, theta: Array, nb: IntArray) -> NDArray[np.bool_]:
        """Whether each segment's end next to beam ``nb`` ``(k,)`` is open (see
        :attr:`LineSegment.open_ends`): the beam is outside the scan, grazes or misses the
        line, has no return, or returns nearer than the line (occlusion). It is closed
        only when the beam's return lies beyond the line by more than three range stds."""
        n = len(scan)
        inside = (nb >= 0) & (nb < n)
        k = np.clip(nb, 0, n - 1)
        cos_n = np.cos(scan.angles[k] - theta)
        meets = inside & (cos_n > self.config.grazing_cos)
        t = rho / np.where(meets, cos_n, 1.0)
        assert scan.valid is not None
        r = scan.ranges[k]
        sig = (scan.noise or self.config.noise).std(t)
        beyond = meets & scan.valid[k] & (r > t + 3.0 * sig)
        return ~beyond

    def _endpoints(self, rho: Array, theta: Array, phi0: Array, phi1: Array, x0: Array,
                   y0: Array, x1: Array, y1: Array, angles: Array, nb0: IntArray,
                   nb1: IntArray) -> Array:
        """Endpoints ``(k, 2, 2)`` of ``k`` segments whose first and last inlier beams are at
        ``phi0, phi1`` ``(k,)`` with points ``(x0, y0)``, ``(x1, y1)``; ``nb0, nb1`` are the
        scan indices of the beams outwards of each end that the end moves towards.

        Each end beam is intersected with the line, or its point projected on the line when
        the beam grazes it. With ``half_beam`` the end then moves half way towards where
        the beam outwards (``angles[nb0]``, ``angles[nb1]``: the next beam, which missed the
        segment, or the one beyond corner points left out) would have met the line: the
        true end lies anywhere between the two beams, so the midpoint is unbiased."""
        g = self.config.grazing_cos
        cn, sn = np.cos(theta), np.sin(theta)
        out = np.empty((rho.size, 2, 2))
        for k, (phi, x, y, nb) in enumerate(((phi0, x0, y0, nb0), (phi1, x1, y1, nb1))):
            cos_i = np.cos(phi - theta)
            beam = cos_i > g
            t = rho / np.where(beam, cos_i, 1.0)
            e = x * cn + y * sn - rho
            ex = np.where(beam, t * np.cos(phi), x - e * cn)
            ey = np.where(beam, t * np.sin(phi), y - e * sn)
            if self.config.half_beam:
                inside = (nb >= 0) & (nb < angles.size)
                pn = angles[np.clip(nb, 0, angles.size - 1)]
                cos_n = np.cos(pn - theta)
                move = beam & inside & (cos_n > g)
                tn = rho / np.where(move, cos_n, 1.0)
                ex = np.where(move, 0.5 * (ex + tn * np.cos(pn)), ex)
                ey = np.where(move, 0.5 * (ey + tn * np.sin(pn)), ey)
            out[:, k, 0] = ex
            out[:, k, 1] = ey
        return out


def extract_segments(scan: Scan, config: SegmentExtractorConfig | None = None,
                     labels: NDArray[np.int64] | None = None) -> list[Measurement]:
    """LINE measurements of ``scan`` with a :class:`SegmentExtractor` of ``config``."""
    return SegmentExtractor(config).extract(scan, labels)
