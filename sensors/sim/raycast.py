"""Vectorized 2-D ray casting and a simulated laser scanner.

:func:`cast_rays` intersects ``n`` rays from one origin with ``m`` segments and ``c``
circles without a Python loop: each object is reduced to the angular interval it covers
from the origin (objects wholly beyond the maximum range are dropped), the candidate
(ray, object) pairs are tested at once, and each ray keeps its nearest hit.
:class:`LaserSimulator` uses it to produce the :class:`~sensors.laser.Scan` that a
:class:`~sensors.laser.ScannerModel` would return in a
:class:`~sensors.sim.geometry_world.GeometryWorld`: the model's beams and range limits,
Gaussian range noise from the model's noise (``max(sigma, relative * r)``), random
dropouts, no return beyond the maximum range.

Ray ``o + t d`` meets segment ``p + u e`` (``e = q - p``) at
``t = (w x e) / (d x e)``, ``u = (w x d) / (d x e)`` with ``w = p - o``; a hit needs
``t > 0`` and ``0 <= u <= 1``. It meets circle ``(c, r)`` at
``t = d . f - sqrt((d . f)^2 - |f|^2 + r^2)`` with ``f = c - o``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError, ShapeError
from sensors.laser import Scan, ScannerModel
from sensors.sim.geometry_world import GeometryWorld

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RayHits:
    """Result of :func:`cast_rays`.

    Attributes:
        ranges: ``(n,)`` distance (m) to the first hit, ``inf`` where nothing is hit within
            the maximum range.
        index: ``(n,)`` what was hit: ``0..m-1`` a segment, ``m..m+c-1`` a circle, ``-1``
            nothing.
    """

    ranges: Array
    index: NDArray[np.intp]


def _interval_pairs(rel: Array, lo: Array, span: Array) -> tuple[NDArray[np.intp],
                                                                  NDArray[np.intp]]:
    """Candidate (ray, object) pairs: rays whose angle lies in an object's angular interval.

    ``rel`` are sorted ray angles ``(n,)`` in ``[0, 2 pi)``; object ``j`` covers
    ``[lo_j, lo_j + span_j]`` (``lo`` in ``[0, 2 pi)``, ``span <= 2 pi``), wrapping at
    ``2 pi``. Returns ray indices and object indices ``(K,)``.
    """
    two_pi = 2.0 * np.pi
    hi = lo + span
    wrap = hi >= two_pi
    # [lo, min(hi, 2 pi)) and, for wrapping intervals, [0, hi - 2 pi]
    starts = np.concatenate([lo, np.zeros(int(wrap.sum()))])
    stops = np.concatenate([np.minimum(hi, two_pi), hi[wrap] - two_pi])
    owner = np.concatenate([np.arange(lo.size), np.flatnonzero(wrap)])
    i0 = np.searchsorted(rel, starts, side="left")
    i1 = np.searchsorted(rel, stops, side="right")
    counts = np.maximum(i1 - i0, 0)
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    obj = np.repeat(owner, counts)
    first = np.repeat(i0 - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    ray = np.arange(total) + first
    return ray, obj


def cast_rays(origin: ArrayLike, angles: ArrayLike, segments: ArrayLike,
              circles: ArrayLike | None = None, max_range: float = np.inf,
              min_t: float = 1e-9) -> RayHits:
    """First intersections of rays from ``origin`` with segments and circles.

    Each object is first reduced to the angular interval it covers as seen from the origin
    (objects wholly beyond ``max_range`` are dropped), so only (ray, object) pairs that can
    meet are tested; the tests and the per-ray minimum are vectorized over those pairs.

    Args:
        origin: ``(2,)`` ray origin (world frame, m).
        angles: ``(n,)`` world-frame ray directions (rad), any order.
        segments: ``(m, 2, 2)`` segment endpoints (m).
        circles: ``(c, 3)`` circles ``(x, y, radius)`` (m), or None.
        max_range: hits farther than this are ignored (m).
        min_t: smallest accepted distance (m), to skip the origin's own surface.

    Returns:
        :class:`RayHits`.
    """
    o = np.asarray(origin, dtype=float)
    a = np.asarray(angles, dtype=float)
    segs = np.asarray(segments, dtype=float).reshape(-1, 2, 2)
    circ = np.zeros((0, 3)) if circles is None else np.asarray(circles, dtype=float).reshape(-1, 3)
    if o.shape != (2,) or a.ndim != 1:
        raise ShapeError(f"cast_rays: origin must be (2,) and angles (n,), got {o.shape}, "
                         f"{a.shape}")
    n, m = a.size, segs.shape[0]
    two_pi = 2.0 * np.pi
    rel = np.mod(a, two_pi)
    order = np.argsort(rel, kind="stable")
    rel_sorted = rel[order]
    dx, dy = np.cos(a), np.sin(a)
    best = np.full(n, np.inf)
    index = np.full(n, -1, dtype=np.intp)
    eps = 1e-9  # widening of the angular intervals; the exact tests decide

    if m:
        p = segs[:, 0] - o
        e = segs[:, 1] - segs[:, 0]
        keep = np.arange(m)
        if np.isfinite(max_range):
            # distance from the origin to each segment: drop those wholly out of range
            ee = np.einsum("ij,ij->i", e, e)
            s = np.clip(-np.einsum("ij,ij->i", p, e) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
            near = p + s[:, None] * e
            keep = np.flatnonzero(np.einsum("ij,ij->i", near, near) <= max_range * max_range)
            p, e = p[keep], e[keep]
        if keep.size:
            q = p + e
            phi1 = np.arctan2(p[:, 1], p[:, 0])
            delta = geo.wrap_angle(np.arctan2(q[:, 1], q[:, 0]) - phi1)
            lo = np.mod(np.where(delta >= 0, phi1, phi1 + delta) - eps, two_pi)
            ri, sj = _interval_pairs(rel_sorted, lo, np.abs(delta) + 2 * eps)
            ri = order[ri]
            pdx, pdy = dx[ri], dy[ri]
            ex, ey, px, py = e[sj, 0], e[sj, 1], p[sj, 0], p[sj, 1]
            den = pdx * ey - pdy * ex
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (px * ey - py * ex) / den
                u = (px * pdy - py * pdx) / den
            ok = (u >= 0.0) & (u <= 1.0) & (t > min_t)
            ri, t, sj = ri[ok], t[ok], sj[ok]
            np.minimum.at(best, ri, t)
            win = t <= best[ri]
            index[ri[win]] = keep[sj[win]]

    if circ.shape[0]:
        f = circ[:, :2] - o
        ff = np.einsum("ij,ij->i", f, f)
        r2 = circ[:, 2] ** 2
        d = np.sqrt(ff)
        cand = np.flatnonzero((d - circ[:, 2] <= max_range) & (ff > r2))  # origin outside
        if cand.size:
            half = np.arcsin(np.clip(circ[cand, 2] / d[cand], 0.0, 1.0)) + eps
            lo = np.mod(np.arctan2(f[cand, 1], f[cand, 0]) - half, two_pi)
            ri, cj = _interval_pairs(rel_sorted, lo, 2 * half)
            ri = order[ri]
            cj = cand[cj]
            b = dx[ri] * f[cj, 0] + dy[ri] * f[cj, 1]
            disc = b * b - (ff[cj] - r2[cj])
            with np.errstate(invalid="ignore"):
                t = b - np.sqrt(disc)
            ok = (disc >= 0.0) & (t > min_t)
            ri, t, cj = ri[ok], t[ok], cj[ok]
            prev = best.copy()
            np.minimum.at(best, ri, t)
            win = (t <= best[ri]) & (t < prev[ri])
            index[ri[win]] = m + cj[win]

    out = best > max_range
    best[out] = np.inf
    index[out] = -1
    return RayHits(best, index)


@dataclass(frozen=True)
class LaserSimConfig:
    """Simulated laser settings beyond the scanner model.

    Attributes:
        dropout: probability that a beam returns nothing (independent per beam).
        noise_scale: factor on the model's range noise (0 gives exact ranges).
    """

    dropout: float = 0.0
    noise_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"must be in [0, 1), got {self.dropout}", key="dropout")
        if not self.noise_scale >= 0.0:
            raise ConfigError(f"must be >= 0, got {self.noise_scale}", key="noise_scale")


@dataclass(frozen=True, eq=False)
class SimulatedScan:
    """A simulated sweep with its truth.

    Attributes:
        scan: what the scanner reports.
        labels: ``(n,)`` label of the world edge or pillar each beam hit (-1: nothing).
        true_ranges: ``(n,)`` noise-free ranges (m; inf where nothing was hit).
    """

    scan: Scan
    labels: NDArray[np.int64]
    true_ranges: Array


class LaserSimulator:
    """A :class:`~sensors.laser.ScannerModel` in a
    :class:`~sensors.sim.geometry_world.GeometryWorld`.

    Args:
        model: the scanner (beams, limits, noise, mounting on the robot).
        config: :class:`LaserSimConfig`.
    """

    def __init__(self, model: ScannerModel, config: LaserSimConfig | None = None):
        self.model = model
        self.config = config or LaserSimConfig()

    def simulate(self, world: GeometryWorld, pose: ArrayLike, time: float,
                 rng: np.random.Generator, moving: Array | None = None,
                 moving_labels: NDArray[np.int64] | None = None) -> SimulatedScan:
        """One sweep from robot pose ``pose`` ``(3,)`` (world frame) at ``time`` (s).

        ``moving`` are discs ``(k, 3)`` ``(x, y, radius)`` (m) present at this time only
        (people), hit and occluding like pillars, labelled ``moving_labels`` ``(k,)``.
        Random draws (noise and dropouts) are made for every beam, so they do not depend on
        what is visible.
        """
        m, c = self.model, self.config
        sp = geo.compose(np.asarray(pose, dtype=float), m.sensor)
        circles, circle_labels = world.circles, world.circle_labels
        if moving is not None and len(moving):
            circles = np.vstack([circles, np.asarray(moving, dtype=float).reshape(-1, 3)])
            extra = (np.full(len(moving), -1, np.int64) if moving_labels is None
                     else np.asarray(moving_labels, dtype=np.int64))
            circle_labels = np.concatenate([circle_labels, extra])
        hits = cast_rays(sp[:2], sp[2] + m.angles, world.segments, circles, m.max_range)
        true = hits.ranges
        noise = rng.standard_normal(m.n_beams)
        drop = rng.random(m.n_beams) < c.dropout if c.dropout > 0 else None
        finite = np.isfinite(true)
        r = np.full(m.n_beams, np.nan)
        sigma = m.noise.std(np.where(finite, true, 0.0)) * c.noise_scale
        r[finite] = true[finite] + sigma[finite] * noise[finite]
        if drop is not None:
            r[drop] = np.nan
        all_labels = np.concatenate([world.segment_labels, circle_labels])
        labels = np.where(hits.index >= 0, all_labels[np.maximum(hits.index, 0)], -1) \
            if all_labels.size else np.full(m.n_beams, -1, dtype=np.int64)
        return SimulatedScan(m.scan(r, time), labels.astype(np.int64), true)
