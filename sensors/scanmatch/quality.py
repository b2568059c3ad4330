"""Match quality judged by its own statistics, and a global rotation-translation search.

**Quality** (:func:`match_quality`). A scan match is trusted when the matched points lie
on the reference as closely as the scanner's noise and the reference's point density
allow, and when enough of them find a partner at all:

* each current point ``p_i`` moved by the pose has a nearest reference point ``q_j`` at
  distance ``d_i``; the reference's local spacing ``s_j`` (distance from ``q_j`` to its
  own nearest neighbour, capped at ``max_spacing``) is what a return at that range and
  beam step leaves between points;
* its expected residual variance is ``v_i = 2 sigma_i^2 + surface_sigma^2`` (range noise
  of the two scans at that range, wall roughness) along the wall's normal where the
  reference is line-like there (the point-to-line residual ``n_j . (p_i - q_j)``), plus
  ``s_j^2 / 12`` where it is not (the point-to-point distance to a point of a sampled
  surface, uniform within half a spacing either side);
* a point is *paired* when ``d_i <= gate_sigmas * sqrt(v_i + s_j^2 / 4)`` (the gate widens
  with the spacing: a far wall is sampled coarsely);
* ``overlap`` is the paired share of the current points, ``overlap_visible`` that of the
  points the reference scan could have seen (moved into its field of view and within
  its longest range; all of them when fewer than ``min_visible`` of the points are:
  after a large turn most of a scan lies outside the previous one's view),
  ``normalized_residual`` the
  robust RMS of the paired residuals in units of their expected standard deviations
  (``sqrt(median(z^2) / 0.455)``, 0.455 the median of chi-square with one degree of
  freedom).

A match is accepted when ``overlap >= min_overlap`` and ``normalized_residual <=
max_normalized_residual``; the *relaxed* test (for a match that no odometry can check) takes
``overlap_visible`` instead. A pose that pushes points out of the view raises
``overlap_visible``, so the relaxed test ranks candidates by their paired points. In a large
hall (sparse far returns) the gate and the expected residual grow with the spacing, where a
fixed 5 cm refuses most good matches.

**Global search** (:func:`global_search`): when no trustworthy seed exists (the wheel
increment is missing or disagrees with the scans), a coarse search over rotations (the
whole circle at ``rotation_step``) and translations (a square of ``translation_radius``
around the centre at ``translation_step``) on the distance transform of the reference
(truncated mean distance of a thinned current scan) ranks candidate poses; the best few
that differ by more than ``distinct_rotation`` are returned for a fine match.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError
from sensors.scanmatch.grid import DistanceGrid, GridConfig
from sensors.scanmatch.result import voxel_subsample

Array = NDArray[np.float64]

#: median of chi-square with one degree of freedom
CHI2_1_MEDIAN = 0.4549364231195724


@dataclass(frozen=True)
class QualityConfig:
    """Acceptance of a scan match by its own statistics (module text).

    Attributes:
        surface_sigma: wall roughness added to the range noise (m).
        gate_sigmas: pairing gate in expected standard deviations.
        max_spacing: cap of a reference point's local spacing (m).
        min_overlap: fewest paired share of the current points.
        max_normalized_residual: largest robust RMS of the normalized residuals.
        min_visible: share of the current points that must fall in the reference's
            field of view for the overlap to be taken over them alone.
        fov_margin: the field of view is widened by this on either side (rad).
    """

    surface_sigma: float = 0.02
    gate_sigmas: float = 3.0
    max_spacing: float = 1.0
    min_overlap: float = 0.5
    max_normalized_residual: float = 2.0
    min_visible: float = 0.2
    fov_margin: float = float(np.deg2rad(2.0))

    def __post_init__(self) -> None:
        for key in ("surface_sigma", "gate_sigmas", "max_spacing", "max_normalized_residual"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"must be finite and > 0, got {v}", f"quality.{key}")
        if not 0 < self.min_overlap <= 1:
            raise ConfigError(f"must be in (0, 1], got {self.min_overlap}",
                              "quality.min_overlap")


@dataclass(frozen=True)
class MatchQuality:
    """The statistics of one match (module text).

    Attributes:
        overlap: paired share of the current points.
        normalized_residual: robust RMS of the paired residuals in expected standard
            deviations (``inf`` with fewer than 3 pairs).
        n_points: current points.
        n_paired: of those, paired.
        overlap_visible: paired share of the points in the reference's view.
    """

    overlap: float
    normalized_residual: float
    n_points: int
    n_paired: int
    overlap_visible: float = math.nan

    def accepted(self, cfg: QualityConfig, relaxed: bool = False) -> bool:
        ov = self.overlap_visible if relaxed and self.overlap_visible == self.overlap_visible \
            else self.overlap
        return bool(ov >= cfg.min_overlap
                    and self.normalized_residual <= cfg.max_normalized_residual)

    def as_dict(self) -> dict[str, float]:
        return {"overlap": self.overlap, "overlap_visible": self.overlap_visible,
                "normalized_residual": self.normalized_residual}


@dataclass(frozen=True)
class QualityReference:
    """A reference scan prepared for :func:`match_quality`.

    Attributes:
        points: ``(m, 2)`` (m); tree: k-d tree over them; normals ``(m, 2)`` and
        line_ok ``(m,)`` as for point-to-line ICP; spacing ``(m,)``: distance to the
        nearest other reference point, capped (m); sigma ``(m,)``: range noise (m).
    """

    points: Array
    tree: cKDTree
    normals: Array
    line_ok: NDArray[np.bool_]
    spacing: Array
    sigma: Array
    view: tuple[Array, float, float, float] | None = None


def quality_reference(points: Array, tree: cKDTree, normals: Array,
                      line_ok: NDArray[np.bool_], sigma: Array,
                      cfg: QualityConfig,
                      view: tuple[Array, float, float, float] | None = None
                      ) -> QualityReference:
    """Add the local spacing to a prepared reference (see :class:`QualityReference`).

    ``view``: the reference scanner's pose on the robot ``(3,)``, its first and last beam
    angle (rad) and its longest valid range (m), for the overlap's field of view."""
    if len(points) >= 2:
        d, _ = tree.query(points, k=2)
        spacing = np.minimum(d[:, 1], cfg.max_spacing)
    else:
        spacing = np.full(len(points), cfg.max_spacing)
    return QualityReference(points, tree, normals, line_ok, spacing,
                            np.asarray(sigma, dtype=float), view)


def _visible(ref: QualityReference, moved: Array, cfg: QualityConfig) -> NDArray[np.bool_]:
    """Which moved points lie in the reference scanner's field of view and range."""
    if ref.view is None:
        return np.ones(len(moved), bool)
    sensor, lo, hi, rmax = ref.view
    rel = geo.transform_point(geo.inverse(sensor), moved)
    b = np.arctan2(rel[:, 1], rel[:, 0])
    mid = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo) + cfg.fov_margin
    inside = np.abs(geo.wrap_angle(b - mid)) <= half if half < np.pi else np.ones(len(b), bool)
    return np.asarray(inside & (np.hypot(rel[:, 0], rel[:, 1]) <= rmax), dtype=bool)


def match_quality(ref: QualityReference, current: Array, sigma: Array, pose: Array,
                  cfg: QualityConfig) -> MatchQuality:
    """The statistics of ``current`` ``(k, 2)`` (own frame; range noise ``sigma`` ``(k,)``)
    moved by ``pose`` ``(3,)`` onto ``ref`` (module text)."""
    k = len(current)
    if k == 0 or len(ref.points) == 0:
        return MatchQuality(0.0, math.inf, k, 0)
    moved = geo.transform_point(np.asarray(pose, dtype=float), current)
    d, j = ref.tree.query(moved, k=1)
    s = ref.spacing[j]
    v = np.square(sigma) + np.square(ref.sigma[j]) + cfg.surface_sigma**2
    gate = cfg.gate_sigmas * np.sqrt(v + 0.25 * s * s)
    paired = d <= gate
    n = int(np.count_nonzero(paired))
    vis = int(np.count_nonzero(_visible(ref, moved, cfg) | paired))
    base = vis if vis >= max(cfg.min_visible * k, 3) else k
    if n < 3:
        return MatchQuality(n / k, math.inf, k, n, n / base)
    jj = j[paired]
    line = ref.line_ok[jj]
    r = np.where(line, np.abs(np.einsum("ij,ij->i", ref.normals[jj],
                                        moved[paired] - ref.points[jj])), d[paired])
    var = v[paired] + np.where(line, 0.0, s[paired] ** 2 / 12.0)
    z2 = r * r / var
    return MatchQuality(n / k, float(math.sqrt(float(np.median(z2)) / CHI2_1_MEDIAN)),
                        k, n, n / base)


@dataclass(frozen=True)
class GlobalSearchConfig:
    """Coarse rotation-translation search on the distance transform (module text).

    Attributes:
        rotation_step: rotation grid step (rad); the whole circle is searched.
        translation_radius: half edge of the translation square around the centre (m).
        translation_step: translation grid step (m).
        cell_size: distance-transform cell (m).
        truncation: distance at which a point's cost saturates (m).
        max_points: current points kept (thinned evenly after a voxel filter).
        candidates: candidate poses returned.
        distinct_rotation: candidates closer in rotation than this are one (rad).
    """

    rotation_step: float = float(np.deg2rad(2.0))
    translation_radius: float = 1.5
    translation_step: float = 0.15
    cell_size: float = 0.05
    truncation: float = 0.3
    max_points: int = 90
    candidates: int = 4
    distinct_rotation: float = float(np.deg2rad(6.0))

    def __post_init__(self) -> None:
        for key in ("rotation_step", "translation_step", "cell_size", "truncation",
                    "distinct_rotation"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"must be finite and > 0, got {v}", f"global_search.{key}")
        if not self.translation_radius >= 0:
            raise ConfigError("must be >= 0", "global_search.translation_radius")
        if self.max_points < 10 or self.candidates < 1:
            raise ConfigError("max_points >= 10 and candidates >= 1 required",
                              "global_search.max_points")


def global_search(reference: Array | DistanceGrid, current: Array, center: Array,
                  cfg: GlobalSearchConfig) -> list[tuple[Array, float]]:
    """Candidate poses of ``current`` ``(k, 2)`` on ``reference`` (points ``(m, 2)`` or
    their distance grid): ``(pose (3,), mean truncated distance m)``, best first.

    Rotations cover the whole circle (from ``center[2]``), translations the square of
    ``translation_radius`` around ``center[:2]``.
    """
    grid = (reference if isinstance(reference, DistanceGrid)
            else DistanceGrid(reference, GridConfig(cfg.cell_size, cfg.truncation + 0.1)))
    cur = np.asarray(current, dtype=float)
    cur = cur[voxel_subsample(cur, 2 * cfg.translation_step / 3)]
    if len(cur) > cfg.max_points:
        cur = cur[np.linspace(0, len(cur) - 1, cfg.max_points).astype(np.intp)]
    if len(cur) == 0:
        return []
    c = np.asarray(center, dtype=float)
    n_rot = max(1, int(round(2 * np.pi / cfg.rotation_step)))
    thetas = c[2] + 2 * np.pi * np.arange(n_rot) / n_rot
    steps = np.arange(-cfg.translation_radius, cfg.translation_radius + 1e-9,
                      cfg.translation_step)
    tx, ty = np.meshgrid(c[0] + steps, c[1] + steps, indexing="ij")
    trans = np.stack([tx.ravel(), ty.ravel()], -1)  # (m, 2)
    h = grid.cell_size
    best_cost = np.empty(n_rot)
    best_t = np.empty((n_rot, 2))
    for i, th in enumerate(thetas):
        rp = cur @ geo.rotation(th).T  # (k, 2)
        q = (rp[None, :, :] + trans[:, None, :] - grid.origin) / h  # (m, k, 2)
        flat = q.reshape(-1, 2).T.copy()
        d = grid.lookup_cells(flat, extrapolate=False).reshape(len(trans), len(cur))
        cost = np.minimum(d, cfg.truncation).mean(1)
        a = int(np.argmin(cost))
        best_cost[i] = cost[a]
        best_t[i] = trans[a]
    order = np.argsort(best_cost)
    out: list[tuple[Array, float]] = []
    for i in order:
        th = float(geo.wrap_angle(thetas[i]))
        if any(abs(float(geo.wrap_angle(th - p[2]))) < cfg.distinct_rotation for p, _ in out):
            continue
        out.append((np.array([best_t[i, 0], best_t[i, 1], th]), float(best_cost[i])))
        if len(out) >= cfg.candidates:
            break
    return out
