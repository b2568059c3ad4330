"""Physics-based sonar ring simulator with a specular reflection model.

For each transducer (paper 001 section 3, Polaroid sonar ring):

* a wall (segment) answers only when some ray inside the beam meets it within
  ``incidence_tol_deg`` of normal incidence, at the range along that ray, if nothing nearer
  blocks it;
* corners and edges -- polygon vertices and wall end points -- answer as points when they lie
  inside the beam and are visible;
* pillars answer along the ray through their centre when it lies inside the beam;
* the first (shortest) echo wins; with none, the ping returns nothing or, with probability
  ``multipath_rate``, a spurious long range (a multipath echo);
* range noise is Gaussian with std ``max(sigma_range_frac * r, sigma_range_min)``.

Every return carries the label of what produced it (wall edge label, vertex label
``VERTEX_LABEL_BASE + i``, pillar label), or None for multipath, for scoring.

:meth:`SonarSimulator.echo` simulates one transducer; :meth:`SonarSimulator.echoes` the
whole ring at once (every candidate ray of every transducer cast together against every
segment and circle, :func:`cast_rays_from`), which :meth:`SonarSimulator.fire` uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import require
from sensors.sim.geometry_world import GeometryWorld
from sensors.sim.raycast import cast_rays
from sensors.sonar import SonarRing, SonarRingModel

Array = NDArray[np.float64]

#: labels of point echoes (corners, edges) start here
VERTEX_LABEL_BASE = 200_000


@dataclass(frozen=True)
class SonarSimConfig:
    """Simulator settings beyond the ring model: incidence tolerance (deg) of a specular
    wall echo, probability of a multipath long echo when nothing answers, whether vertices
    (corners, edges) answer as points, and the smallest angle (deg) between the two edges
    at a vertex for it to count as a corner (collinear joints do not echo)."""

    incidence_tol_deg: float = 5.0
    multipath_rate: float = 0.0
    vertices_answer: bool = True
    corner_min_angle_deg: float = 10.0

    def __post_init__(self) -> None:
        require(0 <= self.incidence_tol_deg < 90, "incidence_tol_deg", "must be in [0, 90)")
        require(0 <= self.multipath_rate <= 1, "multipath_rate", "must be in [0, 1]")


def cast_rays_from(origins: ArrayLike, angles: ArrayLike, segments: ArrayLike,
                   circles: ArrayLike | None = None, max_range: float = np.inf,
                   min_t: float = 1e-9) -> tuple[Array, NDArray[np.intp]]:
    """First hits of rays with their own origins: :func:`sensors.sim.raycast.cast_rays`
    for ``k`` rays from origins ``(k, 2)`` in directions ``(k,)`` (rad), by testing every
    (ray, object) pair at once (for the few dozen rays of a sonar ring).

    Returns:
        ranges ``(k,)`` (m, ``inf`` where nothing is hit within ``max_range``) and what
        was hit ``(k,)``: a segment index, ``m + j`` for circle ``j``, or -1.
    """
    o = np.asarray(origins, dtype=float).reshape(-1, 2)
    a = np.asarray(angles, dtype=float).reshape(-1)
    segs = np.asarray(segments, dtype=float).reshape(-1, 2, 2)
    circ = np.zeros((0, 3)) if circles is None else np.asarray(circles, dtype=float).reshape(-1, 3)
    k, m = a.size, segs.shape[0]
    dx, dy = np.cos(a)[:, None], np.sin(a)[:, None]
    best = np.full(k, np.inf)
    index = np.full(k, -1, dtype=np.intp)
    if m:
        px = segs[None, :, 0, 0] - o[:, 0:1]  # (k, m)
        py = segs[None, :, 0, 1] - o[:, 1:2]
        ex = (segs[:, 1, 0] - segs[:, 0, 0])[None, :]
        ey = (segs[:, 1, 1] - segs[:, 0, 1])[None, :]
        den = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (px * ey - py * ex) / den
            u = (px * dy - py * dx) / den
        t = np.where((u >= 0.0) & (u <= 1.0) & (t > min_t), t, np.inf)
        j = np.argmin(t, axis=1)
        best = t[np.arange(k), j]
        index = np.where(np.isfinite(best), j, -1)
    if circ.shape[0]:
        fx = circ[None, :, 0] - o[:, 0:1]
        fy = circ[None, :, 1] - o[:, 1:2]
        ff = fx * fx + fy * fy
        r2 = (circ[:, 2] ** 2)[None, :]
        b = dx * fx + dy * fy
        disc = b * b - (ff - r2)
        with np.errstate(invalid="ignore"):
            t = b - np.sqrt(disc)
        t = np.where((disc >= 0.0) & (t > min_t) & (ff > r2), t, np.inf)
        j = np.argmin(t, axis=1)
        tc = t[np.arange(k), j]
        win = tc < best
        best = np.where(win, tc, best)
        index = np.where(win, m + j, index)
    out = best > max_range
    best[out] = np.inf
    index[out] = -1
    return best, index


def world_vertices(segments: Array, min_angle_deg: float = 10.0) -> Array:
    """Distinct end points of the segments ``(m, 2, 2)`` that are corners or free ends:
    points shared by two nearly collinear edges are dropped. Returns ``(v, 2)``."""
    if segments.shape[0] == 0:
        return np.zeros((0, 2))
    pts = segments.reshape(-1, 2)
    key = np.round(pts, 6)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    dirs = (segments[:, 1] - segments[:, 0])
    keep = []
    cos_min = np.cos(np.deg2rad(min_angle_deg))
    for v in range(uniq.shape[0]):
        owners = np.flatnonzero(inv == v) // 2
        if owners.size == 2:
            a, b = dirs[owners[0]], dirs[owners[1]]
            c = abs(a @ b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12)
            if c > cos_min:  # collinear joint: no echo
                continue
        keep.append(v)
    return uniq[keep].astype(float)


class SonarSimulator:
    """Simulates :class:`~sensors.sonar.SonarRing` firings in a
    :class:`~sensors.sim.geometry_world.GeometryWorld`."""

    def __init__(self, model: SonarRingModel, config: SonarSimConfig | None = None):
        self.model = model
        self.config = config or SonarSimConfig()
        self._vertex_cache: tuple[int, Array] | None = None

    def vertices(self, world: GeometryWorld) -> Array:
        if self._vertex_cache is None or self._vertex_cache[0] != world.version:
            self._vertex_cache = (world.version, world_vertices(
                world.segments, self.config.corner_min_angle_deg))
        return self._vertex_cache[1]

    def echo(self, world: GeometryWorld, sensor_pose: ArrayLike) -> tuple[float, int | None]:
        """Noise-free first echo ``(range, label)`` of one transducer at world pose
        ``sensor_pose``; ``(inf, None)`` when nothing answers."""
        m, c = self.model, self.config
        s = np.asarray(sensor_pose, dtype=float)
        half = m.beam_width / 2
        tol = np.deg2rad(c.incidence_tol_deg)
        segs = world.segments
        circ = world.circles
        rays: list[float] = []
        want: list[tuple[str, int, float]] = []  # (kind, index, expected distance or nan)
        if segs.shape[0]:
            p, q = segs[:, 0], segs[:, 1]
            e = q - p
            nrm = np.column_stack([-e[:, 1], e[:, 0]])
            nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
            dist = np.einsum("ij,ij->i", p - s[:2], nrm)
            nrm[dist < 0] *= -1  # normal pointing away from the sensor
            phi = np.arctan2(nrm[:, 1], nrm[:, 0])  # direction of the perpendicular
            off = geo.wrap_angle(phi - s[2])
            alpha = np.clip(off, -half, half)  # the ray of the beam nearest to normal
            ok = (np.abs(off - alpha) <= tol) & (np.abs(dist) > 1e-9)
            for j in np.flatnonzero(ok):
                rays.append(float(s[2] + alpha[j]))
                want.append(("seg", int(j), np.nan))
        if c.vertices_answer:
            verts = self.vertices(world)
            if verts.shape[0]:
                d = verts - s[:2]
                r = np.hypot(d[:, 0], d[:, 1])
                b = geo.wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - s[2])
                for j in np.flatnonzero((np.abs(b) <= half) & (r <= m.max_range)):
                    rays.append(float(s[2] + b[j]))
                    want.append(("vertex", int(j), float(r[j])))
        if circ.shape[0]:
            d = circ[:, :2] - s[:2]
            b = geo.wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - s[2])
            for j in np.flatnonzero(np.abs(b) <= half):
                rays.append(float(s[2] + b[j]))
                want.append(("circle", int(j), np.nan))
        if not rays:
            return np.inf, None
        hits = cast_rays(s[:2], np.array(rays), segs, circ, max_range=m.max_range)
        best, label = np.inf, None
        n_seg = segs.shape[0]
        for k, (kind, obj, expect) in enumerate(want):
            t, idx = hits.ranges[k], int(hits.index[k])
            if not np.isfinite(t):
                continue
            if kind == "seg" and idx == obj:
                lab = int(world.segment_labels[obj])
            elif kind == "circle" and idx == n_seg + obj:
                lab = int(world.circle_labels[obj])
            elif kind == "vertex" and abs(t - expect) < 1e-6 * max(1.0, expect) + 1e-6:
                lab = VERTEX_LABEL_BASE + obj
            else:
                continue  # occluded, or the ray met something else first
            if t < best:
                best, label = float(t), lab
        return best, label

    def echoes(self, world: GeometryWorld, sensor_poses: ArrayLike
               ) -> tuple[Array, list[int | None]]:
        """Noise-free first echoes of transducers at world poses ``(n, 3)``: ranges ``(n,)``
        (``inf`` where nothing answers) and labels; the same as :meth:`echo` for each, with
        the candidate rays of all transducers cast at once."""
        m, c = self.model, self.config
        S = np.asarray(sensor_poses, dtype=float).reshape(-1, 3)
        n = S.shape[0]
        half = m.beam_width / 2
        tol = np.deg2rad(c.incidence_tol_deg)
        segs = world.segments
        circ = world.circles
        n_seg = segs.shape[0]
        # candidate rays: transducer, world angle, kind (0 segment, 1 vertex, 2 circle),
        # object index, expected distance (nan unless a vertex)
        owner: list[NDArray[np.intp]] = []
        ang: list[Array] = []
        kind: list[Array] = []
        obj: list[NDArray[np.intp]] = []
        expect: list[Array] = []
        if n_seg:
            p, q = segs[:, 0], segs[:, 1]
            e = q - p
            nrm = np.column_stack([-e[:, 1], e[:, 0]])
            nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
            dist = (p[None, :, 0] - S[:, None, 0]) * nrm[None, :, 0] \
                + (p[None, :, 1] - S[:, None, 1]) * nrm[None, :, 1]  # (n, m)
            flip = np.where(dist < 0, -1.0, 1.0)
            phi = np.arctan2(nrm[None, :, 1] * flip, nrm[None, :, 0] * flip)
            off = geo.wrap_angle(phi - S[:, 2:3])
            alpha = np.clip(off, -half, half)
            i, j = np.nonzero((np.abs(off - alpha) <= tol) & (np.abs(dist) > 1e-9))
            owner.append(i)
            ang.append(S[i, 2] + alpha[i, j])
            kind.append(np.zeros(i.size))
            obj.append(j)
            expect.append(np.full(i.size, np.nan))
        if c.vertices_answer:
            verts = self.vertices(world)
            if verts.shape[0]:
                dx = verts[None, :, 0] - S[:, None, 0]
                dy = verts[None, :, 1] - S[:, None, 1]
                r = np.hypot(dx, dy)
                b = geo.wrap_angle(np.arctan2(dy, dx) - S[:, 2:3])
                i, j = np.nonzero((np.abs(b) <= half) & (r <= m.max_range))
                owner.append(i)
                ang.append(S[i, 2] + b[i, j])
                kind.append(np.ones(i.size))
                obj.append(j)
                expect.append(r[i, j])
        if circ.shape[0]:
            dx = circ[None, :, 0] - S[:, None, 0]
            dy = circ[None, :, 1] - S[:, None, 1]
            b = geo.wrap_angle(np.arctan2(dy, dx) - S[:, 2:3])
            i, j = np.nonzero(np.abs(b) <= half)
            owner.append(i)
            ang.append(S[i, 2] + b[i, j])
            kind.append(np.full(i.size, 2.0))
            obj.append(j)
            expect.append(np.full(i.size, np.nan))
        ranges = np.full(n, np.inf)
        labels: list[int | None] = [None] * n
        if not owner:
            return ranges, labels
        own = np.concatenate(owner)
        if own.size == 0:
            return ranges, labels
        a = np.concatenate(ang)
        kd = np.concatenate(kind)
        ob = np.concatenate(obj).astype(np.intp)
        ex = np.concatenate(expect)
        t, idx = cast_rays_from(S[own, :2], a, segs, circ, m.max_range)
        ok = np.isfinite(t) & (
            ((kd == 0) & (idx == ob))
            | ((kd == 2) & (idx == n_seg + ob))
            | ((kd == 1) & (np.abs(t - ex) < 1e-6 * np.maximum(1.0, ex) + 1e-6)))
        seg_lab, circ_lab = world.segment_labels, world.circle_labels
        for k in np.flatnonzero(ok)[np.argsort(-t[ok], kind="stable")]:  # nearest last
            tr = int(own[k])
            if t[k] <= ranges[tr]:
                ranges[tr] = float(t[k])
                oj = int(ob[k])
                labels[tr] = (int(seg_lab[oj]) if kd[k] == 0 else VERTEX_LABEL_BASE + oj
                              if kd[k] == 1 else int(circ_lab[oj]))
        return ranges, labels

    def fire(self, world: GeometryWorld, pose: ArrayLike, time: float,
             rng: np.random.Generator, sensor_id: str = "sonar") -> SonarRing:
        """One firing of the whole ring from robot pose ``pose``."""
        m = self.model
        mounts = m.poses()
        world_poses = geo.compose(np.asarray(pose, dtype=float), mounts)
        ranges = np.full(m.count, np.inf)
        labels: list[int | None] = [None] * m.count
        noise = rng.standard_normal(m.count)  # drawn for every transducer: stable streams
        multipath = rng.random(m.count)
        far = rng.uniform(0.5, 1.0, m.count) * m.max_range
        echo_r, echo_lab = self.echoes(world, world_poses)
        for i in range(m.count):
            r, lab = echo_r[i], echo_lab[i]
            if np.isfinite(r):
                ranges[i] = r + noise[i] * float(m.sigma(r))
                labels[i] = lab
            elif multipath[i] < self.config.multipath_rate:
                ranges[i] = far[i]
        ring = m.reading(time, ranges, sensor_id)
        return SonarRing(ring.time, ring.ranges, ring.valid, ring.sensors, ring.beam_width,
                         sensor_id, tuple(labels))
