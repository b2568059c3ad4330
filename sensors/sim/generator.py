"""World and trajectory families of the scenario schema: worlds drawn from a seed.

A scenario names a *family* (clustered landmarks along the path, uniform landmarks at a
density, rooms of walls with pillars; rectangles, lawnmowers, figure eights, circles) and
its seed draws one member, together with the noise (the world stream of
:func:`sensors.sim.run.simulate`). Every parameter is validated on load with the key path
(``world.landmarks.clusters.spacing``).

World keys::

    landmarks: {clusters: {count: 24, size: [2, 3], spacing: [0.5, 0.8],
                           offset: [3.0, 5.0], separation: 2.0}}     # along the path
    landmarks: {clusters: {count: 24, size: [2, 3], spacing: [0.5, 0.8],
                           region: [x0, y0, x1, y1]}}               # in a region
    landmarks: {random: {density: 0.025, region: [x0, y0, x1, y1]}}  # 1 per 40 m^2
    rooms: {grid: [3, 2], size: [8.0, 6.0], origin: [0, 0], door_width: 1.2,
            pillars: {count: 4, radius: [0.1, 0.3]}}

Trajectory keys (besides ``waypoints`` and ``circle``)::

    rectangle: {size: [30.0, 20.0], origin: [0, 0], start: 0.5}  # mid first side
    lawnmower: {region: [x0, y0, x1, y1], spacing: 20.0}
    figure_eight: {radius: 8.0, center: [0, 0]}
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import NDArray

from cmlkernel.config import require
from cmlkernel.errors import ConfigError

Array = NDArray[np.float64]
Region = tuple[float, float, float, float]

#: tries to place one cluster or pillar before the generator gives up
PLACEMENT_TRIES = 200


def _check_region(region: Region, key: str = "region") -> None:
    x0, y0, x1, y1 = region
    require(x1 > x0 and y1 > y0, key, "must be [xmin, ymin, xmax, ymax] with max > min")


def _check_range(lo_hi: tuple[float, float], key: str, low: float, strict: bool = True) -> None:
    lo, hi = lo_hi
    ok = (lo > low if strict else lo >= low) and hi >= lo
    require(ok, key, f"must be [min, max] with {'' if strict else '0 <= '}min"
            f"{' > ' + str(low) if strict else ''} and max >= min, got [{lo}, {hi}]")


# ---- landmarks -------------------------------------------------------------------------
@dataclass
class RandomLandmarks:
    """Landmarks uniform in ``region = [xmin, ymin, xmax, ymax]`` (m): ``count`` of them,
    or ``density`` per m^2 (the count is ``round(density * area)``)."""

    region: Region
    count: int | None = None
    density: float | None = None

    def __post_init__(self) -> None:
        require((self.count is None) != (self.density is None), "count",
                "give exactly one of count or density")
        if self.count is not None:
            require(self.count >= 0, "count", f"must be >= 0, got {self.count}")
        if self.density is not None:
            require(self.density > 0, "density", f"must be > 0 (per m^2), got {self.density}")
        _check_region(self.region)

    @property
    def n(self) -> int:
        if self.count is not None:
            return self.count
        x0, y0, x1, y1 = self.region
        return int(round(float(self.density or 0.0) * (x1 - x0) * (y1 - y0)))

    def draw(self, rng: np.random.Generator) -> Array:
        """``(n, 2)`` positions."""
        x0, y0, x1, y1 = self.region
        n = self.n
        return np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)])


@dataclass
class ClusterLandmarks:
    """``count`` clusters of ``size = [min, max]`` landmarks (a size drawn uniformly per
    cluster), mates ``spacing = [min, max]`` m apart: a cluster of ``s`` landmarks is a
    regular ``s``-gon of side ``spacing`` at a random orientation (a pair at a random
    orientation, a triple equilateral).

    Placement: in ``region`` uniformly or, without a region, along the robot's path (its
    first lap) at even arc-length steps, alternately left and right of it at a lateral
    ``offset = [min, max]`` m from the path (where a slot collides, e.g. inside a corner,
    anywhere within the slot, then on the other side). Landmarks of different clusters stay at least
    ``separation`` m apart and every landmark at least ``offset[0]`` from the path
    (rejection sampling; a layout that cannot be drawn is refused).
    """

    count: int
    size: tuple[int, int] = (2, 3)
    spacing: tuple[float, float] = (0.5, 0.8)
    region: Region | None = None
    offset: tuple[float, float] = (3.0, 5.0)
    separation: float = 2.0

    def __post_init__(self) -> None:
        require(self.count >= 1, "count", f"must be >= 1, got {self.count}")
        require(1 <= self.size[0] <= self.size[1], "size",
                f"must be [min, max] with 1 <= min <= max, got {list(self.size)}")
        _check_range(self.spacing, "spacing", 0.0)
        _check_range(self.offset, "offset", 0.0, strict=False)
        require(self.separation > 0, "separation", f"must be > 0, got {self.separation}")
        if self.region is not None:
            _check_region(self.region)

    def draw(self, rng: np.random.Generator, path: Array | None) -> Array:
        """``(n, 2)`` positions; ``path`` ``(P, 2)`` is the first lap (needed without a
        ``region``)."""
        if self.region is None and (path is None or len(path) < 2):
            raise ConfigError("clusters without a region are placed along the trajectory, "
                              "which is not available here", "clusters.region")
        placed: list[Array] = []
        seg = None if path is None else _PathGeometry(np.asarray(path, dtype=float)[:, :2])
        for i in range(self.count):
            s = int(rng.integers(self.size[0], self.size[1] + 1))
            side = float(rng.uniform(*self.spacing))
            rot = rng.uniform(0, 2 * np.pi)
            ang = rot + 2 * np.pi * np.arange(s) / s
            radius = 0.0 if s == 1 else side / (2 * math.sin(math.pi / s))
            shape = radius * np.column_stack([np.cos(ang), np.sin(ang)])
            for attempt in range(PLACEMENT_TRIES):
                if self.region is not None:
                    x0, y0, x1, y1 = self.region
                    c = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
                else:
                    assert seg is not None
                    # the even arc-length slot first; where that collides (the inside of a
                    # corner), anywhere within the slot, then on the other side as well
                    jitter = rng.uniform(-0.5, 0.5) if attempt else 0.0
                    p, normal = seg.at((i + 0.5 + jitter) / self.count)
                    sign = 1.0 if i % 2 == 0 else -1.0
                    if attempt >= PLACEMENT_TRIES // 2:
                        sign = -sign
                    c = p + sign * normal * (rng.uniform(*self.offset) + radius)
                pts = c + shape
                if self._fits(pts, placed, seg):
                    placed.append(pts)
                    break
            else:
                raise ConfigError(
                    f"cannot place cluster {i + 1} of {self.count} at least "
                    f"{self.separation} m from the others; give fewer clusters, a smaller "
                    "separation or a larger region", "clusters")
        return np.vstack(placed) if placed else np.zeros((0, 2))

    def _fits(self, pts: Array, placed: list[Array], seg: _PathGeometry | None) -> bool:
        if placed:
            other = np.vstack(placed)
            d = np.hypot(*(pts[:, None, :] - other[None, :, :]).transpose(2, 0, 1))
            if d.min() < self.separation:
                return False
        if seg is not None and self.offset[0] > 0:
            if seg.distance(pts).min() < self.offset[0]:
                return False
        return True


class _PathGeometry:
    """Arc-length parametrization of a polyline ``(P, 2)`` and distances to it."""

    def __init__(self, xy: Array):
        d = np.diff(xy, axis=0)
        keep = np.hypot(d[:, 0], d[:, 1]) > 1e-9
        self.a = xy[:-1][keep]
        self.d = d[keep]
        self.len = np.hypot(self.d[:, 0], self.d[:, 1])
        self.cum = np.concatenate([[0.0], np.cumsum(self.len)])

    def at(self, fraction: float) -> tuple[Array, Array]:
        """The point at ``fraction`` of the arc length and the unit left normal there."""
        s = fraction * self.cum[-1]
        j = int(np.clip(np.searchsorted(self.cum, s) - 1, 0, self.len.size - 1))
        t = (s - self.cum[j]) / self.len[j]
        u = self.d[j] / self.len[j]
        return self.a[j] + t * self.d[j], np.array([-u[1], u[0]])

    def distance(self, pts: Array) -> Array:
        """Distance of each point ``(n, 2)`` to the polyline."""
        rel = pts[:, None, :] - self.a[None, :, :]  # (n, S, 2)
        t = np.clip(np.einsum("nsk,sk->ns", rel, self.d) / self.len**2, 0.0, 1.0)
        foot = self.a[None] + t[..., None] * self.d[None]
        return cast(Array, np.min(np.hypot(*(pts[:, None, :] - foot).transpose(2, 0, 1)), axis=1))


@dataclass
class LandmarkGenerator:
    """The ``landmarks: {random: {...}, clusters: {...}}`` form (either or both; the
    random landmarks come first)."""

    random: RandomLandmarks | None = None
    clusters: ClusterLandmarks | None = None

    def __post_init__(self) -> None:
        require(self.random is not None or self.clusters is not None, "random",
                "give random, clusters or both")

    def draw(self, rng: np.random.Generator, path: Array | None = None) -> Array:
        """``(n, 2)`` landmark positions of one draw."""
        parts = [np.zeros((0, 2))]
        if self.random is not None:
            parts.append(self.random.draw(rng))
        if self.clusters is not None:
            parts.append(self.clusters.draw(rng, path))
        return np.vstack(parts)


# ---- rooms of walls with pillars -------------------------------------------------------------
@dataclass
class PillarsConfig:
    """``count`` round pillars per room, radius uniform in ``radius = [min, max]`` (m),
    at least ``clearance`` m from the room's walls and from each other."""

    count: int = 0
    radius: tuple[float, float] = (0.1, 0.3)
    clearance: float = 1.0

    def __post_init__(self) -> None:
        require(self.count >= 0, "count", f"must be >= 0, got {self.count}")
        _check_range(self.radius, "radius", 0.0)
        require(self.clearance >= 0, "clearance", "must be >= 0")


@dataclass
class RoomsConfig:
    """A ``grid = [nx, ny]`` of rooms of ``size = [w, h]`` m from ``origin`` (the lower
    left corner), outer walls closed, every interior wall between two rooms with one door
    of ``door_width`` m at a random position along it, and ``pillars`` in each room.
    ``corridor`` (m, 0: none) adds a corridor of that width along the south side of the
    grid, every room of the bottom row opening onto it through a door."""

    grid: tuple[int, int] = (2, 2)
    size: tuple[float, float] = (8.0, 6.0)
    origin: tuple[float, float] = (0.0, 0.0)
    door_width: float = 1.2
    corridor: float = 0.0
    pillars: PillarsConfig | None = None

    def __post_init__(self) -> None:
        require(self.grid[0] >= 1 and self.grid[1] >= 1, "grid", "must be [nx, ny] >= 1")
        require(self.size[0] > 0 and self.size[1] > 0, "size", "must be [w, h] > 0")
        require(0 < self.door_width < 0.8 * min(self.size), "door_width",
                f"must be > 0 and below 0.8 of the smaller room side, got {self.door_width}")
        require(self.corridor >= 0, "corridor", "must be >= 0 (0: no corridor)")
        if self.pillars is not None:
            p = self.pillars
            require(2 * (p.clearance + p.radius[1]) < min(self.size), "pillars.clearance",
                    "pillars with this clearance do not fit in a room")

    def draw(self, rng: np.random.Generator) -> tuple[list[list[list[float]]], list[list[float]]]:
        """``(walls, pillars)``: segments ``[[x1, y1], [x2, y2]]`` and ``[x, y, r]``."""
        nx, ny = self.grid
        w, h = self.size
        ox, oy = self.origin
        walls: list[list[list[float]]] = []
        dw = self.door_width

        def wall(a: tuple[float, float], b: tuple[float, float], door: bool) -> None:
            if not door:
                walls.append([list(a), list(b)])
                return
            length = math.hypot(b[0] - a[0], b[1] - a[1])
            t0 = float(rng.uniform(0.2 * length, 0.8 * length - dw)) / length
            t1 = t0 + dw / length
            p0 = (a[0] + t0 * (b[0] - a[0]), a[1] + t0 * (b[1] - a[1]))
            p1 = (a[0] + t1 * (b[0] - a[0]), a[1] + t1 * (b[1] - a[1]))
            walls.append([list(a), list(p0)])
            walls.append([list(p1), list(b)])

        c = self.corridor
        for j in range(ny + 1):  # horizontal walls
            y = oy + j * h
            for i in range(nx):
                a, b = (ox + i * w, y), (ox + (i + 1) * w, y)
                inner = 0 < j < ny or (j == 0 and c > 0)
                wall(a, b, inner)
        for i in range(nx + 1):  # vertical walls
            x = ox + i * w
            for j in range(ny):
                wall((x, oy + j * h), (x, oy + (j + 1) * h), 0 < i < nx)
        if c > 0:
            x0, x1, yc = ox, ox + nx * w, oy - c
            walls.append([[x0, yc], [x1, yc]])
            walls.append([[x0, yc], [x0, oy]])
            walls.append([[x1, yc], [x1, oy]])
        pillars: list[list[float]] = []
        p = self.pillars
        if p is not None and p.count > 0:
            for i in range(nx):
                for j in range(ny):
                    room = (ox + i * w, oy + j * h, ox + (i + 1) * w, oy + (j + 1) * h)
                    pillars.extend(_draw_pillars(p, room, rng))
        return walls, pillars


def _draw_pillars(p: PillarsConfig, room: Region, rng: np.random.Generator) -> list[list[float]]:
    out: list[list[float]] = []
    x0, y0, x1, y1 = room
    for _ in range(p.count):
        r = float(rng.uniform(*p.radius))
        m = p.clearance + r
        for _ in range(PLACEMENT_TRIES):
            q = [float(rng.uniform(x0 + m, x1 - m)), float(rng.uniform(y0 + m, y1 - m))]
            if all(math.hypot(q[0] - o[0], q[1] - o[1]) >= o[2] + r + p.clearance for o in out):
                out.append([q[0], q[1], r])
                break
        else:
            raise ConfigError(f"cannot place {p.count} pillars {p.clearance} m apart in a "
                              "room; give fewer or a smaller clearance", "rooms.pillars")
    return out


# ---- trajectory families -------------------------------------------------------------------
@dataclass
class RectangleConfig:
    """A rectangular loop of ``size = [a, b]`` m (the first side, along +x, is ``a``)
    from corner ``origin``, counter-clockwise, the robot starting at fraction ``start``
    (in [0, 1)) along the first side, heading along it."""

    size: tuple[float, float]
    origin: tuple[float, float] = (0.0, 0.0)
    start: float = 0.0

    def __post_init__(self) -> None:
        require(self.size[0] > 0 and self.size[1] > 0, "size", "must be [a, b] > 0")
        require(0 <= self.start < 1, "start", f"must be in [0, 1), got {self.start}")

    def waypoints(self) -> list[tuple[float, float]]:
        (a, b), (x, y) = self.size, self.origin
        corners = [(x + a, y), (x + a, y + b), (x, y + b), (x, y)]
        if self.start == 0:
            return [(x, y)] + corners[:3]
        return [(x + self.start * a, y)] + corners


@dataclass
class LawnmowerConfig:
    """Back-and-forth legs along +x over ``region = [x0, y0, x1, y1]``, ``spacing`` m
    apart from ``y0`` up to ``y1``, then back to the start along the region's west edge
    (a closed loop)."""

    region: Region
    spacing: float

    def __post_init__(self) -> None:
        _check_region(self.region)
        require(self.spacing > 0, "spacing", f"must be > 0, got {self.spacing}")
        require(self.spacing <= self.region[3] - self.region[1], "spacing",
                "must not exceed the region's height")

    def waypoints(self) -> list[tuple[float, float]]:
        x0, y0, x1, y1 = self.region
        legs = int(math.floor((y1 - y0) / self.spacing + 1e-9)) + 1
        out: list[tuple[float, float]] = []
        for k in range(legs):
            y = y0 + k * self.spacing
            xs = (x0, x1) if k % 2 == 0 else (x1, x0)
            out.extend([(xs[0], y), (xs[1], y)])
        if legs % 2 == 1:  # ends on the east edge: come back along the top to the west
            out.append((x0, out[-1][1]))
        return out


@dataclass
class FigureEightConfig:
    """Two tangent circles of ``radius`` m meeting at ``center``: counter-clockwise
    around ``center + (0, r)``, then clockwise around ``center - (0, r)``; the robot
    starts at ``center`` heading +x. ``loops`` counts whole figure eights."""

    radius: float
    center: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        require(self.radius > 0, "radius", f"must be > 0, got {self.radius}")

    def controls(self, speed: float, loops: float, dt: float) -> Array:
        """``(K, 2)`` constant-speed arc controls (v m/s, omega rad/s)."""
        per_circle = 2 * np.pi * self.radius / (speed * dt)
        k = np.arange(int(round(2 * loops * per_circle)))
        sign = np.where((k // per_circle).astype(int) % 2 == 0, 1.0, -1.0)
        return np.column_stack([np.full(k.size, speed), sign * speed / self.radius])
