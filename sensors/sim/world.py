"""The simulated planar world: point landmarks and, for range sensors, walls, pillars and
polygons as shapely geometry. Landmark ``i`` carries label ``i``; wall ``j`` label
``WALL_LABEL_BASE + j`` so simulated measurements can be scored against the truth.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cmlkernel.config import require
from sensors.sim.generator import (  # noqa: F401  (RandomLandmarks: part of the schema)
    ClusterLandmarks,
    LandmarkGenerator,
    RandomLandmarks,
    RoomsConfig,
)
from sensors.sim.limits import check_changes
from sensors.sim.people import PeopleConfig

Array = NDArray[np.float64]

#: labels of walls start here, so they never collide with landmark labels
WALL_LABEL_BASE = 100_000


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
    """The scenario's ``world`` key: ``landmarks`` (a list, or drawn from the seed,
    :class:`LandmarkGenerator`), ``walls``, ``pillars``, ``polygons``, ``changes``, and
    ``rooms`` (walls and pillars drawn from the seed, :class:`RoomsConfig`, added to the
    listed ones)."""

    landmarks: list[tuple[float, float]] | LandmarkGenerator = field(default_factory=list)
    walls: list[tuple[tuple[float, float], tuple[float, float]]] = field(default_factory=list)
    pillars: list[tuple[float, float, float]] = field(default_factory=list)
    polygons: list[PolygonConfig] = field(default_factory=list)
    changes: list[ChangeConfig] = field(default_factory=list)
    rooms: RoomsConfig | None = None
    #: people walking through the world (:mod:`sensors.sim.people`)
    people: PeopleConfig | None = None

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
    def build(cls, config: WorldConfig, rng: np.random.Generator,
              path: Array | None = None) -> World:
        """Draw the world of ``config`` from ``rng``. ``path`` ``(P, 2)`` is the robot's
        first lap, along which ``clusters`` without a region are placed. The returned
        world's ``config`` lists the drawn walls and pillars (``rooms`` resolved), so
        sensors that read the configuration see them."""
        lm = config.landmarks
        if isinstance(lm, LandmarkGenerator):
            pts = lm.draw(rng, path)
        else:
            pts = np.asarray(lm, dtype=float).reshape(-1, 2)
        if config.rooms is not None:
            walls_r, pillars_r = config.rooms.draw(rng)
            config = dataclasses.replace(
                config, rooms=None,
                walls=list(config.walls)
                + [((a[0], a[1]), (b[0], b[1])) for a, b in walls_r],
                pillars=list(config.pillars) + [(p[0], p[1], p[2]) for p in pillars_r])
        walls = np.asarray(config.walls, dtype=float).reshape(-1, 2, 2)
        return cls(pts, walls, config)

    def landmark_labels(self) -> NDArray[np.int64]:
        return np.arange(self.landmarks.shape[0])
