"""Obstacle grids, their exact Euclidean distance transform, and occupancy maps.

A :class:`DistanceGrid` rasterizes the points of a reference map into an obstacle grid
(paper 002, section 2.1, Figs. 1-2), runs the exact Euclidean distance transform
(``scipy.ndimage.distance_transform_edt``) and answers "how far is the nearest obstacle"
at arbitrary points by bilinear interpolation of the cell-centre distances (the DT map of
Fig. 3 that the simplex cost of section 2.3 reads).

An :class:`OccupancyGrid` accumulates whole scans (hits at the returns, misses along the
beams) into log-odds and renders the global map of a scan-matching run as an image.

Coordinates are metres in whatever frame the points are given in; cell ``(row, col)``
has its centre at ``origin + (col, row) * cell_size``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError, ShapeError

Array = NDArray[np.float64]


def _points(p: Array, name: str) -> Array:
    a = np.asarray(p, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ShapeError(f"{name}: expected points of shape (k, 2), got {a.shape}")
    return a


@dataclass(frozen=True)
class GridConfig:
    """Raster of the distance-transform map.

    Attributes:
        cell_size: edge of one square cell (m). The paper uses an occupancy grid to bound
            the work (section 1); 5 cm keeps a 682-beam URG scan's grid near 200 x 200.
        margin: free border added around the reference points (m); points further out
            read the border value plus their distance to the grid.
    """

    cell_size: float = 0.05
    margin: float = 1.0

    def __post_init__(self) -> None:
        if not self.cell_size > 0:
            raise ConfigError(f"must be > 0, got {self.cell_size}", key="grid.cell_size")
        if not self.margin >= 0:
            raise ConfigError(f"must be >= 0, got {self.margin}", key="grid.margin")


class DistanceGrid:
    """Distance-transform map of a set of obstacle points (paper 002, section 2.1).

    Args:
        points: obstacle points ``(m, 2)`` (m), at least one.
        config: raster parameters.

    Attributes:
        origin: centre of cell ``(0, 0)`` ``(2,)`` (m).
        cell_size: cell edge (m).
        occupied: obstacle mask ``(rows, cols)``.
        distance: distance of each cell centre to the nearest obstacle cell centre
            ``(rows, cols)`` (m); zero on obstacles.
    """

    def __init__(self, points: Array, config: GridConfig | None = None):
        cfg = config or GridConfig()
        pts = _points(points, "DistanceGrid points")
        if pts.shape[0] == 0:
            raise ShapeError("DistanceGrid: needs at least one obstacle point")
        h = cfg.cell_size
        # cell centres on the lattice h * Z^2 of the frame, so that grids of overlapping
        # point sets share their raster (and their quantization)
        lo = np.floor((pts.min(0) - cfg.margin) / h) * h
        hi = pts.max(0) + cfg.margin
        shape = np.floor((hi - lo) / h).astype(int) + 2  # at least 2 x 2 for bilinear
        occupied = np.zeros((shape[1], shape[0]), dtype=bool)
        ij = np.rint((pts - lo) / h).astype(np.intp)
        occupied[ij[:, 1], ij[:, 0]] = True
        self._setup(occupied, lo, h)

    @classmethod
    def from_occupancy(
        cls,
        occupied: NDArray[np.bool_],
        origin: tuple[float, float] | Array = (0.0, 0.0),
        cell_size: float = 1.0,
    ) -> DistanceGrid:
        """Build from an explicit obstacle mask ``(rows, cols)`` (the paper's Fig. 1(a)).

        Args:
            occupied: True on obstacle cells, at least 2 x 2 and one obstacle.
            origin: centre of cell ``(0, 0)`` (m).
            cell_size: cell edge (m).
        """
        occ = np.asarray(occupied, dtype=bool)
        if occ.ndim != 2 or min(occ.shape) < 2:
            raise ShapeError(f"occupancy mask must be 2-D and at least 2 x 2, got {occ.shape}")
        if not occ.any():
            raise ShapeError("occupancy mask holds no obstacle")
        if not cell_size > 0:
            raise ConfigError(f"must be > 0, got {cell_size}", key="cell_size")
        self = cls.__new__(cls)
        self._setup(occ, np.asarray(origin, dtype=float), float(cell_size))
        return self

    def _setup(self, occupied: NDArray[np.bool_], origin: Array, h: float) -> None:
        self.origin = np.asarray(origin, dtype=float)
        self.cell_size = h
        self.occupied = occupied
        # Fig. 1: obstacles 0, everything else "infinity", then the exact Euclidean DT.
        self.distance = ndimage.distance_transform_edt(~occupied) * h
        rows, cols = occupied.shape
        self._cols = cols
        self._rows = rows
        self._hi = np.array([cols - 1, rows - 1], dtype=float)
        # clip just below the last centre so that the lower-left corner index stays valid
        self._hi_col = (self._hi * (1.0 - 1e-12))[:, None]
        # Bilinear patch per cell (lower-left corner d00): d = a + b u + c v + e u v with
        # a = d00, b = d10 - d00, c = d01 - d00, e = d11 - d10 - d01 + d00.
        d = self.distance
        coef = np.empty((rows, cols, 4))
        coef[..., 0] = d
        np.subtract(d[:, 1:], d[:, :-1], out=coef[:, :-1, 1])
        coef[:, -1, 1] = 0.0
        np.subtract(d[1:], d[:-1], out=coef[:-1, :, 2])
        coef[-1, :, 2] = 0.0
        np.subtract(coef[1:, :, 1], coef[:-1, :, 1], out=coef[:-1, :, 3])
        coef[-1, :, 3] = 0.0
        self._coef = coef.reshape(-1, 4)

    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape ``(rows, cols)``."""
        rows, cols = self.occupied.shape
        return int(rows), int(cols)

    def lookup(self, points: Array) -> Array:
        """Distance (m) to the nearest obstacle at arbitrary points, bilinear in the cells.

        Args:
            points: query points ``(k, 2)`` (m), in the grid's frame.

        Returns:
            ``(k,)`` distances. Points outside the grid read the distance at the nearest
            border point plus their distance to it, so the field keeps growing outwards.
        """
        p = _points(points, "lookup points")
        return self.lookup_cells(((p - self.origin) / self.cell_size).T)

    def to_cells(self, points: Array) -> Array:
        """Continuous cell coordinates ``(2, k)`` (column, row) of points ``(k, 2)`` (m)."""
        p = _points(points, "points")
        return cast("Array", ((p - self.origin) / self.cell_size).T)

    def lookup_cells(self, q: Array, extrapolate: bool = True) -> Array:
        """:meth:`lookup` at continuous cell coordinates ``q`` ``(2, k)`` (column, row).

        The hot path of the simplex cost: ``q`` is modified in place (clipped to the grid).
        With ``extrapolate`` False, points outside read the border value only (exact for a
        cost truncated below the grid margin, and cheaper).
        """
        outside = extrapolate and bool(q.min() < 0.0 or (q - self._hi[:, None]).max() > 0.0)
        if outside:
            raw = q.copy()
        np.maximum(q, 0.0, out=q)
        np.minimum(q, self._hi_col, out=q)
        i = q.astype(np.intp)
        f = q - i
        c = np.take(self._coef, i[1] * self._cols + i[0], axis=0)
        fu, fv = f[0], f[1]
        d = c[:, 0] + fu * (c[:, 1] + c[:, 3] * fv) + c[:, 2] * fv
        if outside:
            raw -= q
            raw *= raw
            d += np.sqrt(raw[0] + raw[1]) * self.cell_size
        return cast("Array", d)


@dataclass(frozen=True)
class OccupancyConfig:
    """Global occupancy map of a run.

    Attributes:
        cell_size: cell edge (m).
        margin: border around the observed area (m).
        log_odds_hit: log-odds added to the cell of a return.
        log_odds_miss: log-odds added (negative) to each cell a beam crosses before its return.
        log_odds_clamp: symmetric clamp of the accumulated log-odds.
        max_free_range: beams longer than this only clear space up to it (m).
    """

    cell_size: float = 0.05
    margin: float = 1.0
    log_odds_hit: float = 0.9
    log_odds_miss: float = -0.4
    log_odds_clamp: float = 10.0
    max_free_range: float = 15.0

    def __post_init__(self) -> None:
        if not self.cell_size > 0:
            raise ConfigError(f"must be > 0, got {self.cell_size}", key="occupancy.cell_size")
        if not (self.log_odds_hit > 0 and self.log_odds_miss < 0):
            raise ConfigError(
                "log_odds_hit must be > 0 and log_odds_miss < 0", key="occupancy.log_odds_hit"
            )


class OccupancyGrid:
    """Log-odds occupancy grid accumulated from scans at known poses.

    Args:
        lo: lower-left corner of the mapped area ``(2,)`` (m, world frame).
        hi: upper-right corner ``(2,)`` (m).
        config: map parameters.
    """

    def __init__(self, lo: Array, hi: Array, config: OccupancyConfig | None = None):
        self.config = cfg = config or OccupancyConfig()
        self.origin = np.asarray(lo, dtype=float) - cfg.margin
        top = np.asarray(hi, dtype=float) + cfg.margin
        cols, rows = (np.floor((top - self.origin) / cfg.cell_size).astype(int) + 1).tolist()
        self.log_odds = np.zeros((rows, cols))

    def _cells(self, pts: Array) -> NDArray[np.intp]:
        ij = np.rint((pts - self.origin) / self.config.cell_size).astype(np.intp)
        rows, cols = self.log_odds.shape
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < cols) & (ij[:, 1] >= 0) & (ij[:, 1] < rows)
        ij = ij[ok]
        return cast("NDArray[np.intp]", ij[:, 1] * cols + ij[:, 0])

    def add_scan(self, sensor_pose: Array, angles: Array, ranges: Array) -> None:
        """Integrate one sweep of valid returns.

        Args:
            sensor_pose: world pose of the sensor ``(3,)``.
            angles: beam angles ``(n,)`` in the sensor frame (rad).
            ranges: ranges ``(n,)`` (m) of valid returns only.
        """
        cfg = self.config
        h = cfg.cell_size
        sp = np.asarray(sensor_pose, dtype=float)
        a = np.asarray(angles, dtype=float) + sp[2]
        r = np.asarray(ranges, dtype=float)
        hits = sp[:2] + np.stack([r * np.cos(a), r * np.sin(a)], -1)
        hit_idx = np.unique(self._cells(hits))
        # misses: one sample per cell along each beam, stopping one cell before the return
        free_r = np.minimum(r - h, cfg.max_free_range)
        n_steps = int(np.ceil(max(float(free_r.max(initial=0.0)), 0.0) / h))
        if n_steps > 0:
            t = np.arange(n_steps) * h
            keep = t[None, :] < free_r[:, None]
            rr = np.broadcast_to(t[None, :], keep.shape)[keep]
            aa = np.broadcast_to(a[:, None], keep.shape)[keep]
            pts = sp[:2] + np.stack([rr * np.cos(aa), rr * np.sin(aa)], -1)
            # a cell this scan hits is not also cleared by it
            miss_idx = np.setdiff1d(self._cells(pts), hit_idx)
            self.log_odds.flat[miss_idx] += cfg.log_odds_miss
        self.log_odds.flat[hit_idx] += cfg.log_odds_hit
        np.clip(self.log_odds, -cfg.log_odds_clamp, cfg.log_odds_clamp, out=self.log_odds)

    def probability(self) -> Array:
        """Occupancy probability per cell ``(rows, cols)``, 0.5 where unknown."""
        return 1.0 / (1.0 + np.exp(-self.log_odds))

    def occupied_fraction(self, threshold: float = 0.65) -> float:
        """Share of observed cells whose probability exceeds ``threshold`` (a map-sharpness
        figure: blurred maps from drifting poses occupy more cells)."""
        p = self.probability()
        seen = self.log_odds != 0
        n_seen = int(np.count_nonzero(seen))
        return int(np.count_nonzero(p[seen] > threshold)) / max(1, n_seen)

    def save_png(self, path: str) -> None:
        """Write the map as a grey image (black occupied, white free, grey unknown), north up,
        one pixel per cell."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.image as mimage

        img = 1.0 - self.probability()
        mimage.imsave(str(path), img[::-1], cmap="gray", vmin=0.0, vmax=1.0)

    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` of the grid (m) for plotting."""
        h = self.config.cell_size
        rows, cols = self.log_odds.shape
        x0, y0 = self.origin - h / 2
        return (x0, x0 + cols * h, y0, y0 + rows * h)


def scans_bounds(poses: Array, points_robot: list[Array]) -> tuple[Array, Array]:
    """Bounding box ``(lo, hi)`` of robot-frame point sets seen from world ``poses`` ``(n, 3)``."""
    lo = np.full(2, np.inf)
    hi = np.full(2, -np.inf)
    for pose, pts in zip(poses, points_robot, strict=True):
        w = geo.transform_point(pose, pts) if len(pts) else pose[None, :2]
        lo = np.minimum(lo, w.min(0))
        hi = np.maximum(hi, w.max(0))
        lo = np.minimum(lo, pose[:2])
        hi = np.maximum(hi, pose[:2])
    return lo, hi
