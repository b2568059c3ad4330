"""Trees and pillars from a laser scan: small isolated clusters -> point measurements.

A trunk or a pillar shows up as a short cluster of successive returns (paper 000, section
2.1 clustering) standing in front of its surroundings: the beams on either side return
nothing or something farther away; and, when it has enough points, a circle explains
them at least as well as a straight line (a box face is not a trunk). Such a cluster
becomes a ``RANGE_BEARING`` measurement of the circle's centre with
``attrs={"diameter": d}`` (the Victoria Park landmarks).

The centre and diameter come from the cluster's angular width: beams that hit a circle
of radius ``R`` at centre distance ``D`` span ``2 a = 2 asin(R / D)`` (the hits miss up to
one spacing of it, so the span is widened by one spacing), which fixes the circle's shape
up to scale; ``D`` is then the least-squares scale of all the ranges (see
:meth:`TreeExtractor._angular`). When enough of the arc is seen, a geometric circle fit
(Gauss-Newton on ``|p_i - c| - R``) replaces it, with the covariance of the fit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel.errors import ConfigError
from cmlkernel.linalg import symmetrized
from cmlkernel.types import Measurement, MeasurementKind
from sensors.extract.clustering import breakpoint_clusters
from sensors.extract.segments import breakpoint_thresholds, scan_resolution
from sensors.laser import RangeNoise, Scan

Array = NDArray[np.float64]


@dataclass(frozen=True)
class TreeExtractorConfig:
    """Parameters of the tree/pillar detector.

    Attributes:
        breakpoint_distance: ``D_th`` (m) of the clustering.
        breakpoint_incidence_deg, breakpoint_sigmas: the adaptive gap threshold
            (:func:`sensors.extract.segments.breakpoint_thresholds`).
        min_points: fewest returns on a trunk.
        min_diameter: smallest accepted diameter (m).
        max_diameter: largest accepted diameter (m); also bounds the cluster's chord.
        isolation_margin: each neighbouring beam must return nothing or at least this much
            (m) beyond the cluster's nearest return, so a partly hidden object (whose width
            would be underestimated) is not taken.
        flat_test_points: clusters with this many points are refused when a straight
            line explains them better than the circle (a box face, not a trunk) ...
        flat_margin: ... that is, when the line's residual (chi-square, 2 parameters)
            plus this margin is below the circle's (1 parameter, the scale); 2 is the
            Akaike penalty of the extra parameter.
        circle_fit_points: with this many points the geometric circle fit is tried.
        fit_iterations: Gauss-Newton iterations of the circle fit.
        max_fit_rms: largest RMS of the fit's standardized residuals to accept it.
        max_radius_rel_std: the fit is kept only when its radius std is below this fraction
            of the radius (enough of the arc is seen); otherwise the angular estimate.
        sigma_bearing: angular noise of the beams (rad), added to the bearing variance.
        noise: range noise used when a scan carries none.
    """

    breakpoint_distance: float = 0.2
    breakpoint_incidence_deg: float = 15.0
    breakpoint_sigmas: float = 3.0
    min_points: int = 2
    min_diameter: float = 0.05
    max_diameter: float = 1.5
    isolation_margin: float = 0.3
    flat_test_points: int = 4
    flat_margin: float = 2.0
    circle_fit_points: int = 6
    fit_iterations: int = 8
    max_fit_rms: float = 2.5
    max_radius_rel_std: float = 0.1
    sigma_bearing: float = 0.0
    noise: RangeNoise = field(default_factory=RangeNoise)

    def __post_init__(self) -> None:
        checks = {
            "breakpoint_distance": self.breakpoint_distance > 0,
            "breakpoint_incidence_deg": 0 <= self.breakpoint_incidence_deg < 90,
            "breakpoint_sigmas": self.breakpoint_sigmas >= 0,
            "min_points": self.min_points >= 1,
            "min_diameter": self.min_diameter >= 0,
            "max_diameter": self.max_diameter > self.min_diameter,
            "isolation_margin": self.isolation_margin >= 0,
            "flat_test_points": self.flat_test_points >= 3,
            "flat_margin": self.flat_margin >= 0,
            "circle_fit_points": self.circle_fit_points >= 3,
            "fit_iterations": self.fit_iterations >= 1,
            "max_fit_rms": self.max_fit_rms > 0,
            "max_radius_rel_std": self.max_radius_rel_std > 0,
            "sigma_bearing": self.sigma_bearing >= 0,
        }
        for key, ok in checks.items():
            if not ok:
                raise ConfigError(f"invalid value {getattr(self, key)!r}", key=key)


@dataclass(frozen=True, eq=False)
class Trunk:
    """One detected circle in the sensor frame.

    Attributes:
        range: distance (m) from the sensor to the centre.
        bearing: direction (rad) of the centre.
        diameter: estimated diameter (m).
        cov: ``(2, 2)`` covariance of ``(range, bearing)``.
        n_points: returns on it.
        beams: ``(first, last)`` beam indices.
        fitted: True when the circle fit was used, False for the angular estimate.
        label: majority truth label of its beams (simulation), or None.
    """

    range: float
    bearing: float
    diameter: float
    cov: Array
    n_points: int
    beams: tuple[int, int]
    fitted: bool
    label: int | None = None

    def to_measurement(self, scan: Scan,
                       extra: Mapping[str, Any] | None = None) -> Measurement:
        """The RANGE_BEARING measurement of the centre, stamped with the scan's time and
        sensor."""
        return Measurement(MeasurementKind.RANGE_BEARING, np.array([self.range, self.bearing]),
                           self.cov, time=scan.time, sensor=scan.sensor,
                           sensor_id=scan.sensor_id, label=self.label,
                           attrs={"diameter": self.diameter, "n_points": self.n_points,
                                  "beams": self.beams, **(extra or {})})


class TreeExtractor:
    """Detects trunks and pillars in scans.

    Args:
        config: :class:`TreeExtractorConfig`.
    """

    def __init__(self, config: TreeExtractorConfig | None = None):
        self.config = config or TreeExtractorConfig()

    def extract(self, scan: Scan, labels: NDArray[np.int64] | None = None) -> list[Measurement]:
        """RANGE_BEARING measurements of the trunks of ``scan`` (see :meth:`trunks`)."""
        return [t.to_measurement(scan) for t in self.trunks(scan, labels)]

    def trunks(self, scan: Scan, labels: NDArray[np.int64] | None = None) -> list[Trunk]:
        """Trunks of one scan, in scan order. ``labels`` are optional per-beam truth labels
        ``(n,)`` (-1 for none). A scan with no valid return gives none."""
        c = self.config
        idx = scan.valid_indices()
        if idx.size < c.min_points:
            return []
        r = scan.ranges[idx]
        phi = scan.angles[idx]
        pts = np.stack([r * np.cos(phi), r * np.sin(phi)], -1)
        sig = (scan.noise or c.noise).std(r)
        spacing = float(np.median(np.diff(scan.angles))) if len(scan) > 1 else 0.0
        out: list[Trunk] = []
        gaps = breakpoint_thresholds(r, sig, scan_resolution(scan), c.breakpoint_distance,
                                     c.breakpoint_incidence_deg, c.breakpoint_sigmas)
        for k in breakpoint_clusters(pts, gaps, c.min_points):  # type: ignore[arg-type]
            s, e = int(k[0]), int(k[-1]) + 1
            if math.hypot(*(pts[e - 1] - pts[s])) > c.max_diameter:
                continue
            b0, b1 = int(idx[s]), int(idx[e - 1])
            if b1 - b0 != e - 1 - s:
                continue  # an invalid beam inside the cluster: width unknown
            if not self._isolated(scan, b0, b1, float(np.min(r[s:e]))):
                continue
            ang = self._angular(r[s:e], sig[s:e], phi[s:e], spacing)
            if ang is None:
                continue
            est, circle_chi2 = ang
            if (e - s >= c.flat_test_points
                    and self._line_chi2(pts[s:e], sig[s:e]) + c.flat_margin < circle_chi2):
                continue  # a straight face (a box, a door frame) explains it better
            fitted = False
            if e - s >= c.circle_fit_points:
                fit = self._circle_fit(pts[s:e], sig[s:e], est)
                if fit is not None:
                    est, fitted = fit, True
            rng, brg, diam, cov = est
            if not c.min_diameter <= diam <= c.max_diameter:
                continue
            label = None
            if labels is not None:
                vals, counts = np.unique(np.asarray(labels)[idx[s:e]], return_counts=True)
                top = int(np.argmax(counts))
                if vals[top] >= 0 and counts[top] >= 0.5 * (e - s):
                    label = int(vals[top])
            out.append(Trunk(rng, brg, diam, cov, e - s, (b0, b1), fitted, label))
        return out

    @staticmethod
    def _line_chi2(pts: Array, sig: Array) -> float:
        """Weighted residual (chi-square) of the points about their total-least-squares
        line (range noise taken as isotropic)."""
        w = 1.0 / sig**2
        W = float(w.sum())
        c = (w[:, None] * pts).sum(axis=0) / W
        d = pts - c
        sxx, syy = float((w * d[:, 0] ** 2).sum()), float((w * d[:, 1] ** 2).sum())
        sxy = float((w * d[:, 0] * d[:, 1]).sum())
        return max(0.5 * (sxx + syy) - math.hypot(0.5 * (sxx - syy), sxy), 0.0)

    def _isolated(self, scan: Scan, b0: int, b1: int, r_near: float) -> bool:
        """Both neighbouring beams return nothing or something clearly farther."""
        assert scan.valid is not None
        for nb in (b0 - 1, b1 + 1):
            if not 0 <= nb < len(scan):
                return False  # at the edge of the field of view: maybe cut
            if scan.valid[nb] and scan.ranges[nb] < r_near + self.config.isolation_margin:
                return False
        return True

    def _angular(self, r: Array, sig: Array, phi: Array, spacing: float
                 ) -> tuple[tuple[float, float, float, Array], float] | None:
        """Centre and diameter from the angular width, with covariance, and the residual
        (chi-square) of the ranges about that circle.

        The half width ``a`` (the span of the hits widened by one beam spacing) and the
        bearing ``b`` (the middle of the span) fix the shape up to scale: a beam at
        ``psi = phi - b`` meets a circle of centre distance ``D`` and radius ``D sin a`` at
        ``D k(psi)``, ``k = cos psi - sqrt(sin^2 a - sin^2 psi)``. So ``D`` is the weighted
        least-squares scale of the ranges, ``sum w k r / sum w k^2``, and its variance adds
        the range noise ``1 / sum w k^2`` and the width's discretization (each end lies
        uniformly within one spacing: ``var(a) = var(b) = spacing^2 / 24``).
        """
        half = 0.5 * (float(phi[-1] - phi[0]) + spacing)
        if not 0 < half < 0.9:
            return None
        bearing = 0.5 * float(phi[0] + phi[-1])
        psi = phi - bearing
        w = 1.0 / sig**2

        def scale(h: float) -> tuple[float, float]:
            k = np.cos(psi) - np.sqrt(np.maximum(np.sin(h) ** 2 - np.sin(psi) ** 2, 0.0))
            swk2 = float(np.sum(w * k * k))
            return float(np.sum(w * k * r)) / swk2, 1.0 / swk2

        D, var_noise = scale(half)
        k = np.cos(psi) - np.sqrt(np.maximum(np.sin(half) ** 2 - np.sin(psi) ** 2, 0.0))
        circle_chi2 = float(np.sum(w * (r - D * k) ** 2))
        eps = 1e-4
        dD_dh = (scale(half + eps)[0] - scale(half - eps)[0]) / (2 * eps)
        var_half = spacing**2 / 24.0
        var_D = var_noise + dD_dh**2 * var_half
        var_b = var_half + self.config.sigma_bearing**2
        return (D, bearing, 2.0 * D * math.sin(half), np.diag([var_D, var_b])), circle_chi2

    def _circle_fit(self, pts: Array, sig: Array, init: tuple[float, float, float, Array]
                    ) -> tuple[float, float, float, Array] | None:
        """Gauss-Newton fit of ``(cx, cy, R)``; None when it fails its checks."""
        c = self.config
        D, b, d, _ = init
        p = np.array([D * math.cos(b), D * math.sin(b), 0.5 * d])
        w = 1.0 / sig**2
        for _ in range(c.fit_iterations):
            dv = pts - p[:2]
            dist = np.hypot(dv[:, 0], dv[:, 1])
            if np.any(dist <= 0):
                return None
            res = dist - p[2]
            J = np.column_stack([-dv[:, 0] / dist, -dv[:, 1] / dist, -np.ones(len(dist))])
            A = J.T @ (J * w[:, None])
            try:
                L = np.linalg.cholesky(A)
            except np.linalg.LinAlgError:
                return None
            step = np.linalg.solve(L.T, np.linalg.solve(L, -(J.T @ (w * res))))
            p = p + step
            if np.linalg.norm(step) < 1e-6:
                break
        dv = pts - p[:2]
        dist = np.hypot(dv[:, 0], dv[:, 1])
        res = dist - p[2]
        rms = float(np.sqrt(np.mean(res**2 * w)))
        Dn = float(np.hypot(p[0], p[1]))
        if not (p[2] > 0 and rms <= c.max_fit_rms and Dn > float(np.min(np.hypot(*pts.T)))):
            return None
        J = np.column_stack([-dv[:, 0] / dist, -dv[:, 1] / dist, -np.ones(len(dist))])
        A = J.T @ (J * w[:, None])
        try:
            L = np.linalg.cholesky(A)
        except np.linalg.LinAlgError:
            return None
        C3 = np.linalg.solve(L.T, np.linalg.solve(L, np.eye(3)))
        if C3[2, 2] > (c.max_radius_rel_std * p[2]) ** 2:
            return None  # too little of the arc is seen: the angular estimate is better
        C = C3[:2, :2]
        # (cx, cy) -> (range, bearing)
        G = np.array([[p[0] / Dn, p[1] / Dn], [-p[1] / Dn**2, p[0] / Dn**2]])
        cov = G @ C @ G.T
        cov = symmetrized(cov)
        cov[1, 1] += c.sigma_bearing**2
        return Dn, math.atan2(p[1], p[0]), 2.0 * float(p[2]), cov


def extract_trees(scan: Scan, config: TreeExtractorConfig | None = None,
                  labels: NDArray[np.int64] | None = None) -> list[Measurement]:
    """RANGE_BEARING measurements of the trunks of ``scan``."""
    return TreeExtractor(config).extract(scan, labels)
