"""Physics-based sonar ring simulator with a specular reflection model.

For each transducer (paper 001 section 3; REFERENCE.md, Polaroid sonar ring):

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
        for k, (kind, j, expect) in enumerate(want):
            t, idx = hits.ranges[k], int(hits.index[k])
            if not np.isfinite(t):
                continue
            if kind == "seg" and idx == j:
                lab = int(world.segment_labels[j])
            elif kind == "circle" and idx == n_seg + j:
                lab = int(world.circle_labels[j])
            elif kind == "vertex" and abs(t - expect) < 1e-6 * max(1.0, expect) + 1e-6:
                lab = VERTEX_LABEL_BASE + j
            else:
                continue  # occluded, or the ray met something else first
            if t < best:
                best, label = float(t), lab
        return best, label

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
        for i in range(m.count):
            r, lab = self.echo(world, world_poses[i])
            if np.isfinite(r):
                ranges[i] = r + noise[i] * float(m.sigma(r))
                labels[i] = lab
            elif multipath[i] < self.config.multipath_rate:
                ranges[i] = far[i]
        ring = m.reading(time, ranges, sensor_id)
        return SonarRing(ring.time, ring.ranges, ring.valid, ring.sensors, ring.beam_width,
                         sensor_id, tuple(labels))
