"""The simulated planar world: point landmarks and, for range sensors, walls, pillars and
polygons as shapely geometry. Landmark ``i`` carries label ``i``; wall ``j`` label
``WALL_LABEL_BASE + j`` so simulated measurements can be scored against the truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cmlkernel.config import require
from sensors.sim.limits import check_changes

Array = NDArray[np.float64]

#: labels of walls start here, so they never collide with landmark labels
WALL_LABEL_BASE = 100_000


@dataclass
class RandomLandmarks:
    """``count`` landmarks uniform in ``region = [xmin, ymin, xmax, ymax]`` (m)."""

    count: int
    region: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        require(self.count >= 0, "count", f"must be >= 0, got {self.count}")
        x0, y0, x1, y1 = self.region
        require(x1 > x0 and y1 > y0, "region", "must be [xmin, ymin, xmax, ymax] with max > min")


@dataclass
class LandmarkGenerator:
    """The ``landmarks: {random: {...}}`` form."""

    random: RandomLandmarks


@dataclass
class PolygonConfig:
    id: str
    points: list[tuple[float, float]]

    def __post_init__(self) -> None:
        require(len(self.points) >= 3, "points", "a polygon needs at least 3 points")


@dataclass
class ChangeConfig:
    """A quasi-static change of the world at ``step``: ``move`` object ``id`` ``by`` (dx, dy),
    ``remove`` it, or ``add`` a new ``polygon``."""

    step: int
    action: str
    id: str | None = None
    by: tuple[float, float] | None = None
    polygon: PolygonConfig | None = None

    def __post_init__(self) -> None:
        require(self.step >= 0, "step", "must be >= 0")
        require(self.action in ("move", "remove", "add"), "action",
                f"must be move, remove or add; got {self.action!r}")
        if self.action == "move":
            require(self.id is not None and self.by is not None, "by", "move needs id and by")
        if self.action == "remove":
            require(self.id is not None, "id", "remove needs id")
        if self.action == "add":
            require(self.polygon is not None, "polygon", "add needs a polygon")


@dataclass
class WorldConfig:
    """The scenario's ``world`` key."""

    landmarks: list[tuple[float, float]] | LandmarkGenerator = field(default_factory=list)
    walls: list[tuple[tuple[float, float], tuple[float, float]]] = field(default_factory=list)
    pillars: list[tuple[float, float, float]] = field(default_factory=list)
    polygons: list[PolygonConfig] = field(default_factory=list)
    changes: list[ChangeConfig] = field(default_factory=list)

    def __post_init__(self) -> None:
        for i, p in enumerate(self.pillars):
            require(p[2] > 0, f"pillars[{i}]", f"radius must be > 0, got {p[2]}")
        ids = [p.id for p in self.polygons]
        require(len(ids) == len(set(ids)), "polygons", "polygon ids must be unique")
        check_changes(ids, self.changes)


@dataclass
class World:
    """A realized world: landmark array ``(N, 2)`` and wall segments ``(W, 2, 2)``."""

    landmarks: Array
    walls: Array
    config: WorldConfig

    @classmethod
    def build(cls, config: WorldConfig, rng: np.random.Generator) -> World:
        lm = config.landmarks
        if isinstance(lm, LandmarkGenerator):
            x0, y0, x1, y1 = lm.random.region
            pts = np.column_stack([rng.uniform(x0, x1, lm.random.count),
                                   rng.uniform(y0, y1, lm.random.count)])
        else:
            pts = np.asarray(lm, dtype=float).reshape(-1, 2)
        walls = np.asarray(config.walls, dtype=float).reshape(-1, 2, 2)
        return cls(pts, walls, config)

    def landmark_labels(self) -> NDArray[np.int64]:
        return np.arange(self.landmarks.shape[0])
