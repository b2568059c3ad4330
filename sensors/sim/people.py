"""People walking through a simulated world: moving discs seen by, and occluding, the laser.

Scenario key ``world.people``::

    people: {count: 8, speed: [0.5, 1.5], radius: [0.2, 0.3], seed: 7,
             region: [0, 0, 20, 15]}
    people: {paths: [{waypoints: [[1, 1], [6, 1]], speed: 1.0, radius: 0.25}]}

With ``count``, each person walks at its own constant speed (drawn uniformly from ``speed``,
m/s) from one random point of ``region`` (``[xmin, ymin, xmax, ymax]``, m; default: the
walls' bounding box shrunk by ``margin``) to the next, forever; its radius is drawn from
``radius`` (m); walkers go round the pillars (no leg passes within 0.1 m of one). With
``paths``, each person walks its own closed polyline at its speed.
People are not obstacles of the robot and do not avoid each other; they are discs the
laser's rays hit (:meth:`People.circles`), so they show up in scans and hide what is
behind them. Person ``i`` carries the label ``PERSON_LABEL_BASE + i`` (see
:func:`is_person`), so a simulation can tell which measurements and features came from
people.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import cast

import numpy as np
from numpy.typing import NDArray

from cmlkernel.config import require

Array = NDArray[np.float64]

#: labels of people start here (walls at 100 000, landmarks below)
PERSON_LABEL_BASE = 900_000


def is_person(label: int | None) -> bool:
    """Whether an association label denotes a person."""
    return label is not None and int(label) >= PERSON_LABEL_BASE


def _range(value: float | tuple[float, float], key: str, low: float) -> tuple[float, float]:
    lo, hi = (value, value) if isinstance(value, (int, float)) else value
    require(low < lo <= hi, key, f"must be a value or [min, max] with {low} < min <= max, "
                                 f"got {value}")
    return float(lo), float(hi)


@dataclass
class PersonPath:
    """One person's closed path: ``waypoints`` (m), ``speed`` (m/s), ``radius`` (m)."""

    waypoints: list[tuple[float, float]]
    speed: float = 1.0
    radius: float = 0.25

    def __post_init__(self) -> None:
        require(len(self.waypoints) >= 2, "waypoints", "a path needs at least 2 waypoints")
        require(self.speed > 0, "speed", f"must be > 0, got {self.speed}")
        require(self.radius > 0, "radius", f"must be > 0, got {self.radius}")


@dataclass
class PeopleConfig:
    """The world's ``people`` key: ``count`` random walkers and/or explicit ``paths``.

    Attributes:
        count: number of random walkers.
        speed: walking speed (m/s), one value or ``[min, max]`` drawn per person.
        radius: disc radius (m), one value or ``[min, max]``.
        seed: seed of the walkers' draws (independent of the scenario seed, so the same
            crowd walks in every filter run unless changed).
        region: ``[xmin, ymin, xmax, ymax]`` (m) the walkers stay in; default: the walls'
            bounding box shrunk by ``margin``.
        margin: (m), see ``region``.
        paths: people walking given closed paths.
    """

    count: int = 0
    speed: float | tuple[float, float] = (0.5, 1.5)
    radius: float | tuple[float, float] = (0.2, 0.3)
    seed: int = 0
    region: tuple[float, float, float, float] | None = None
    margin: float = 0.5
    paths: list[PersonPath] = field(default_factory=list)

    def __post_init__(self) -> None:
        require(self.count >= 0, "count", f"must be >= 0, got {self.count}")
        _range(self.speed, "speed", 0.0)
        _range(self.radius, "radius", 0.0)
        require(self.margin >= 0, "margin", f"must be >= 0, got {self.margin}")
        if self.region is not None:
            x0, y0, x1, y1 = self.region
            require(x1 > x0 and y1 > y0, "region",
                    "must be [xmin, ymin, xmax, ymax] with max > min")


class _Walker:
    """Piecewise-linear walk through ``points`` at ``speed``; extended on demand."""

    def __init__(self, points: Array, speed: float, radius: float, extend: object = None):
        self.points = points
        self.speed = speed
        self.radius = radius
        self._extend = extend  # callable(n) -> more points, or None for a closed loop
        self._times()

    def _times(self) -> None:
        seg = np.hypot(*np.diff(self.points, axis=0).T)
        self.t = np.concatenate([[0.0], np.cumsum(seg) / self.speed])

    def position(self, time: float) -> Array:
        if self._extend is None:  # closed loop: wrap the time
            time = float(np.mod(time, self.t[-1])) if self.t[-1] > 0 else 0.0
        while time > self.t[-1]:
            more = self._extend(64)  # type: ignore[operator]
            if len(more) == 0:  # nowhere left to go: stand at the last point
                self._extend = None
                self.points = np.vstack([self.points, self.points[-1:]])
                self.t = np.append(self.t[:-1], [self.t[-1], np.inf])[: len(self.points)]
                return cast(Array, self.points[-1].copy())
            self.points = np.vstack([self.points, more])
            self._times()
        i = int(np.clip(np.searchsorted(self.t, time, side="right") - 1, 0, len(self.t) - 2))
        span = self.t[i + 1] - self.t[i]
        a = 0.0 if span <= 0 else (time - self.t[i]) / span
        return cast(Array, self.points[i] + a * (self.points[i + 1] - self.points[i]))


class People:
    """The people of a world, as discs at any time.

    Args:
        config: :class:`PeopleConfig`.
        bounds: ``[xmin, ymin, xmax, ymax]`` (m) of the world, for the default region.
    """

    def __init__(self, config: PeopleConfig, bounds: tuple[float, float, float, float],
                 obstacles: Array | None = None):
        self.config = config
        obs = np.zeros((0, 3)) if obstacles is None else np.asarray(obstacles,
                                                                      float).reshape(-1, 3)
        rng = np.random.default_rng(config.seed)
        if config.region is not None:
            x0, y0, x1, y1 = config.region
        else:
            m = config.margin
            x0, y0, x1, y1 = bounds[0] + m, bounds[1] + m, bounds[2] - m, bounds[3] - m
            if x1 <= x0 or y1 <= y0:
                x0, y0, x1, y1 = bounds
        lo_v, hi_v = _range(config.speed, "speed", 0.0)
        lo_r, hi_r = _range(config.radius, "radius", 0.0)
        self.walkers: list[_Walker] = []
        for _ in range(config.count):
            walker_rng = np.random.default_rng(rng.integers(2**63))

            radius = float(rng.uniform(lo_r, hi_r))
            speed = float(rng.uniform(lo_v, hi_v))
            state = {"last": None}

            def draw(n: int, g: np.random.Generator = walker_rng, r: float = radius,
                     st: dict = state) -> Array:  # type: ignore[type-arg]
                out: list[Array] = []
                for _ in range(1000 * n):
                    p = np.array([g.uniform(x0, x1), g.uniform(y0, y1)])
                    start = p if st["last"] is None else st["last"]
                    if _clear(start, p, obs, r + 0.1):
                        out.append(p)
                        st["last"] = p
                        if len(out) == n:
                            break
                return np.array(out).reshape(-1, 2)

            self.walkers.append(_Walker(draw(64), speed, radius, draw))
        for p in config.paths:
            pts = np.asarray(p.waypoints, dtype=float).reshape(-1, 2)
            self.walkers.append(_Walker(np.vstack([pts, pts[:1]]), p.speed, p.radius))
        self.labels = PERSON_LABEL_BASE + np.arange(len(self.walkers), dtype=np.int64)

    def __len__(self) -> int:
        return len(self.walkers)

    def circles(self, time: float) -> Array:
        """The people at ``time`` (s) as discs ``(n, 3)``: ``(x, y, radius)`` (m)."""
        if not self.walkers:
            return np.zeros((0, 3))
        return np.array([[*w.position(time), w.radius] for w in self.walkers])


def _clear(p: Array, q: Array, circles: Array, margin: float) -> bool:
    """Whether the segment ``p``-``q`` keeps ``margin`` (m) off every circle ``(c, 3)``."""
    if circles.shape[0] == 0:
        return True
    d = q - p
    dd = float(d @ d)
    s = (np.clip(((circles[:, :2] - p) @ d) / dd, 0.0, 1.0) if dd > 0
         else np.zeros(circles.shape[0]))
    near = p + s[:, None] * d
    return bool(np.all(np.hypot(*(circles[:, :2] - near).T) > circles[:, 2] + margin))


def people_of(world: object) -> People | None:
    """The people of a scenario world (its config's ``people``), or None when it has none."""
    cfg = getattr(world, "config", world)
    pc: PeopleConfig | None = getattr(cfg, "people", None)
    if pc is None or (pc.count == 0 and not pc.paths):
        return None
    pts = [np.asarray(getattr(cfg, "walls", ()), dtype=float).reshape(-1, 2)]
    pillars = np.asarray(getattr(cfg, "pillars", ()), dtype=float).reshape(-1, 3)
    pts.append(pillars[:, :2])
    allp = np.vstack(pts)
    if allp.shape[0] == 0:
        bounds = (-10.0, -10.0, 10.0, 10.0)
    else:
        bounds = (float(allp[:, 0].min()), float(allp[:, 1].min()),
                  float(allp[:, 0].max()), float(allp[:, 1].max()))
    return People(pc, bounds, pillars)
