"""Clustered regions R_i of a laser scan (paper 000, section 2).

A scan's valid returns are split by breakpoint clustering (:func:`breakpoint_clusters`,
threshold ``D_th`` and minimum size ``n_l``, section 2.1); each cluster becomes a clustered
region ``R_i = {m_i, C_i, lambda_i, theta_i}`` (section 2.2): the mean of its points, their
covariance (divided by ``n_i``, as the paper does), the principal standard deviations
``lambda_i = (lambda_1i, lambda_2i)`` (square roots of the eigenvalues of ``C_i``, larger
first; see :mod:`features.region`) and the major-axis angle ``theta_i``.

The moments of every cluster of a scan are computed at once from cumulative sums over the
scan points (no loop over points), relative to each cluster's first point so that points
far from the origin lose no precision.

:func:`region_measurements` turns the clusters of a scan into
:attr:`~cmlkernel.types.MeasurementKind.REGION` measurements for the EKF: the cluster mean
in the sensor frame with the covariance of that mean.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError, ShapeError
from cmlkernel.types import Measurement, MeasurementKind
from features.region import axis_angle, principal_axes
from sensors.extract.clustering import breakpoint_clusters
from sensors.laser import Scan

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RegionExtractionConfig:
    """Clustering parameters of section 2.1.

    Attributes:
        d_th: D_th (m): successive points closer than this belong to one region (the
            paper's value, 20 cm, set from the robot's size).
        n_l: n_l: clusters with fewer points are negligible and dropped (the paper gives
            no number).
    """

    d_th: float = 0.20
    n_l: int = 5

    def __post_init__(self) -> None:
        if not self.d_th > 0:
            raise ConfigError(f"must be > 0, got {self.d_th}", "d_th")
        if self.n_l < 1:
            raise ConfigError(f"must be >= 1, got {self.n_l}", "n_l")


@dataclass(frozen=True)
class RegionNoiseConfig:
    """Covariance of a region measurement (the mean of a cluster, sensor frame).

    ``R = (1 / n^2) sum_j Sigma_j + shape_fraction^2 C + min_sigma^2 I``: the first term
    propagates the range/bearing noise of the ``n`` points to their mean; the second
    accounts for the mean shifting with the part of the obstacle that is seen and with the
    sampling of the beams (a fraction of the region's own spread ``C``); the floor keeps
    ``R`` positive definite for single points.

    Attributes:
        sigma_range: range noise of one return (m), used when the scan does not carry its
            scanner's noise model (:attr:`sensors.laser.Scan.noise`).
        sigma_bearing: bearing noise of one return (rad).
        shape_fraction: fraction of the region's spread taken as uncertainty of its mean.
        min_sigma: floor (m) on the standard deviation of the mean.
    """

    sigma_range: float = 0.01
    sigma_bearing: float = float(np.deg2rad(0.1))
    shape_fraction: float = 0.1
    min_sigma: float = 0.005

    def __post_init__(self) -> None:
        for key in ("sigma_range", "sigma_bearing", "shape_fraction"):
            if not getattr(self, key) >= 0:
                raise ConfigError(f"must be >= 0, got {getattr(self, key)}", key)
        if not self.min_sigma > 0:
            raise ConfigError(f"must be > 0, got {self.min_sigma}", "min_sigma")


@dataclass(frozen=True, eq=False)
class ClusteredRegions:
    """The clustered regions of one scan, as arrays over the ``N`` regions.

    All positions are in one frame (the frame of the points they came from; see
    :meth:`transformed`).

    Attributes:
        mean: ``(N, 2)`` means ``m_i`` (m).
        cov: ``(N, 2, 2)`` point covariances ``C_i`` (m^2, divided by ``n_i``).
        lam: ``(N, 2)`` principal deviations ``(lambda_1i, lambda_2i)`` (m).
        theta: ``(N,)`` major-axis angles ``theta_i`` (rad, ``[-pi/2, pi/2)``).
        n: ``(N,)`` point counts ``n_i``.
        start: ``(N,)`` index of each region's first point (into the points given, or
            into the scan's valid points for :func:`scan_regions`).
        stop: ``(N,)`` one past each region's last point.
    """

    mean: Array
    cov: Array
    lam: Array
    theta: Array
    n: NDArray[np.intp]
    start: NDArray[np.intp]
    stop: NDArray[np.intp]

    def __len__(self) -> int:
        return int(self.n.size)

    @classmethod
    def empty(cls) -> ClusteredRegions:
        z = np.zeros(0, dtype=np.intp)
        return cls(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2)), np.zeros(0), z, z, z)

    def transformed(self, pose: ArrayLike) -> ClusteredRegions:
        """The same regions expressed in the parent frame of ``pose`` ``(3,)`` (the points
        were in frame ``pose``): means moved, covariances rotated, angles turned."""
        pose = np.asarray(pose, dtype=float)
        rot = geo.rotation(pose[2])
        cov = rot @ self.cov @ rot.T
        return ClusteredRegions(geo.transform_point(pose, self.mean), cov, self.lam.copy(),
                                axis_angle(self.theta + pose[2]), self.n, self.start, self.stop)

    def subset(self, idx: ArrayLike) -> ClusteredRegions:
        """The regions selected by ``idx`` (indices or a boolean mask)."""
        i = np.asarray(idx)
        return ClusteredRegions(self.mean[i], self.cov[i], self.lam[i], self.theta[i],
                                self.n[i], self.start[i], self.stop[i])

    def union(self, idx: ArrayLike) -> tuple[Array, Array, Array, float, int]:
        """Moments of the union of the point sets of regions ``idx`` (exact: weighted by
        the point counts): ``(mean (2,), cov (2, 2), lam (2,), theta, n)``.

        Used when noise split one obstacle into several clustered regions that are
        associated with the same obstacle region (section 2.1).
        """
        i = np.atleast_1d(np.asarray(idx))
        n = self.n[i].astype(float)
        total = float(n.sum())
        mean = (n[:, None] * self.mean[i]).sum(0) / total
        d = self.mean[i] - mean
        cov = (n[:, None, None] * (self.cov[i] + d[:, :, None] * d[:, None, :])).sum(0) / total
        lam, theta = principal_axes(cov)
        return mean, cov, lam, float(theta), int(total)


def _point_indices(starts: NDArray[np.intp], counts: NDArray[np.intp]) -> NDArray[np.intp]:
    """Concatenated ``arange(start, start + count)`` of every cluster, without a loop."""
    offs = np.cumsum(counts) - counts
    return np.arange(int(counts.sum())) - np.repeat(offs, counts) + np.repeat(starts, counts)


def regions_of_clusters(points: ArrayLike, starts: ArrayLike, stops: ArrayLike
                        ) -> ClusteredRegions:
    """Region parameters (section 2.2) of the contiguous clusters ``points[start:stop]``.

    ``m = (sum x / n, sum y / n)``, ``sigma_x^2 = sum x^2 / n - m_x^2``, ``sigma_xy = sum
    x y / n - m_x m_y`` (computed relative to each cluster's first point), then
    ``lambda`` and ``theta`` by :func:`features.region.principal_axes`.

    Args:
        points: ``(k, 2)`` ordered points (m).
        starts, stops: ``(N,)`` cluster bounds, ``stops > starts``, non-overlapping.

    Returns:
        :class:`ClusteredRegions` in the frame of ``points``.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ShapeError(f"points must have shape (k, 2), got {pts.shape}")
    s = np.asarray(starts, dtype=np.intp)
    e = np.asarray(stops, dtype=np.intp)
    if s.size == 0:
        return ClusteredRegions.empty()
    counts = e - s
    if np.any(counts < 1):
        raise ShapeError("every cluster needs at least one point")
    label = np.repeat(np.arange(s.size), counts)
    idx = _point_indices(s, counts)
    ref = pts[s]
    d = pts[idx] - ref[label]
    offs = np.cumsum(counts) - counts
    cols = np.stack([d[:, 0], d[:, 1], d[:, 0] * d[:, 0], d[:, 1] * d[:, 1],
                     d[:, 0] * d[:, 1]], -1)
    sums = np.add.reduceat(cols, offs, axis=0) / counts[:, None]
    mx, my = sums[:, 0], sums[:, 1]
    sxx = np.maximum(sums[:, 2] - mx * mx, 0.0)
    syy = np.maximum(sums[:, 3] - my * my, 0.0)
    sxy = sums[:, 4] - mx * my
    cov = np.stack([np.stack([sxx, sxy], -1), np.stack([sxy, syy], -1)], -2)
    lam, theta = principal_axes(cov)
    mean = ref + np.stack([mx, my], -1)
    return ClusteredRegions(mean, cov, lam, theta, counts.astype(np.intp), s, e)


def clustered_regions(points: ArrayLike, d_th: float, n_l: int) -> ClusteredRegions:
    """Cluster ordered points ``(k, 2)`` (section 2.1) and compute the parameters of each
    clustered region (section 2.2), in the frame of the points.

    Args:
        points: ``(k, 2)`` points in scan order (m).
        d_th: D_th (m).
        n_l: minimum number of points of a region.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    clusters = breakpoint_clusters(pts, d_th, n_l)
    if not clusters:
        return ClusteredRegions.empty()
    starts = np.fromiter((c[0] for c in clusters), dtype=np.intp, count=len(clusters))
    stops = np.fromiter((c[-1] + 1 for c in clusters), dtype=np.intp, count=len(clusters))
    return regions_of_clusters(pts, starts, stops)


@dataclass(frozen=True, eq=False)
class ScanRegions:
    """The clustered regions of a scan with the per-beam bookkeeping the map builder needs.

    Attributes:
        regions: the regions in the sensor frame (``start``/``stop`` index the valid points).
        beam_region: ``(n_beams,)`` index of the region each beam's return belongs to, -1
            for beams with no return or a return in no region.
        beam_of_point: ``(k,)`` beam index of each valid point.
    """

    regions: ClusteredRegions
    beam_region: NDArray[np.intp]
    beam_of_point: NDArray[np.intp]


def within_range(scan: Scan, max_range: float) -> Scan:
    """``scan`` with its maximum range lowered to ``max_range`` (m), so returns beyond it
    are masked: the detection limit of the active circle (paper 000, sections 3.2-3.3)."""
    if max_range >= scan.max_range:
        return scan
    return replace(scan, max_range=float(max_range))  # Scan masks returns beyond it


def scan_regions(scan: Scan, config: RegionExtractionConfig) -> ScanRegions:
    """Clustered regions of ``scan`` in the sensor frame (paper 000, sections 2.1-2.2)."""
    pts = scan.points("sensor")
    assert scan.valid is not None  # set by Scan.__post_init__
    beams = np.flatnonzero(scan.valid)
    regions = clustered_regions(pts, config.d_th, config.n_l)
    beam_region = np.full(len(scan), -1, dtype=np.intp)
    if len(regions):
        counts = regions.stop - regions.start
        pidx = _point_indices(regions.start, counts)
        beam_region[beams[pidx]] = np.repeat(np.arange(len(regions)), counts)
    return ScanRegions(regions, beam_region, beams)


def mean_covariances(scan: Scan, sr: ScanRegions, noise: RegionNoiseConfig) -> Array:
    """Covariances ``(N, 2, 2)`` (m^2, sensor frame) of the region means of ``sr``
    (see :class:`RegionNoiseConfig`)."""
    reg = sr.regions
    if not len(reg):
        return np.zeros((0, 2, 2))
    beams = sr.beam_of_point
    a = scan.angles[beams]
    r = scan.ranges[beams]
    c, s = np.cos(a), np.sin(a)
    # the scan's own range noise when it carries one, else the configured sigma
    vr = (scan.noise.std(r) ** 2) if scan.noise is not None else noise.sigma_range**2
    vb = (r * noise.sigma_bearing) ** 2
    # point covariance: vr u u^T + vb u_perp u_perp^T, u = (c, s)
    cols = np.stack([vr * c * c + vb * s * s, vr * s * s + vb * c * c, (vr - vb) * c * s], -1)
    csum = np.concatenate([np.zeros((1, 3)), np.cumsum(cols, 0)])
    sums = (csum[reg.stop] - csum[reg.start]) / (reg.n.astype(float) ** 2)[:, None]
    cov = np.stack([np.stack([sums[:, 0], sums[:, 2]], -1),
                    np.stack([sums[:, 2], sums[:, 1]], -1)], -2)
    cov = cov + noise.shape_fraction**2 * reg.cov + noise.min_sigma**2 * np.eye(2)
    return 0.5 * (cov + np.swapaxes(cov, -1, -2))


def region_measurements(
    scan: Scan,
    config: RegionExtractionConfig,
    noise: RegionNoiseConfig,
    sr: ScanRegions | None = None,
) -> list[Measurement]:
    """:attr:`~cmlkernel.types.MeasurementKind.REGION` measurements of the clustered
    regions of ``scan``: ``z`` the mean in the sensor frame (m), ``R`` its covariance
    (:func:`mean_covariances`), ``attrs`` the shape in the sensor frame (``lam`` (2,) m,
    ``theta`` rad, ``n``, ``cov`` (2, 2) m^2) and the scanner's view (``max_range`` m,
    ``fov`` rad) for the association's view pre-filter.

    Args:
        scan: the sweep.
        config: clustering parameters.
        noise: point noise and mean-uncertainty model.
        sr: the scan's regions when already computed.
    """
    sr = sr if sr is not None else scan_regions(scan, config)
    reg = sr.regions
    covs = mean_covariances(scan, sr, noise)
    max_range = float(scan.max_range) if np.isfinite(scan.max_range) else math.inf
    fov = float(scan.angles.max() - scan.angles.min()) if len(scan) > 1 else 0.0
    out = []
    for i in range(len(reg)):
        out.append(Measurement(
            MeasurementKind.REGION, reg.mean[i], covs[i], time=scan.time, sensor=scan.sensor,
            attrs={"lam": reg.lam[i].copy(), "theta": float(reg.theta[i]), "n": int(reg.n[i]),
                   "cov": reg.cov[i].copy(), "max_range": max_range, "fov": fov},
            sensor_id=scan.sensor_id))
    return out
