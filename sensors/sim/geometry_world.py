"""A planar world of walls, polygons and pillars for ray casting, with quasi-static changes.

Objects are kept by id: a wall is one segment, a polygon (a box, a chair) its closed ring of
edges, a pillar a circle. The world keeps every edge in one ``(m, 2, 2)`` segment array and
every pillar in one ``(c, 3)`` circle array, rebuilt lazily after a change, which is what
:mod:`sensors.sim.raycast` consumes. Objects can be moved, removed and added at given
steps (a door closes, a chair moves: the quasi-static environment of paper 000, section 4).

Every edge and every pillar carries a stable integer *label* (``label_base`` + a counter)
that survives moves, so simulated measurements can be scored against the truth.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel.errors import ConfigError, ShapeError, UnknownEntityError

Array = NDArray[np.float64]


@unique
class ObjectKind(str, Enum):
    """What a world object is."""

    WALL = "wall"  #: one or more free segments (a wall, a polyline)
    POLYGON = "polygon"  #: a closed ring of edges (a box, a chair, a room)
    PILLAR = "pillar"  #: a circle (a pillar, a tree trunk)


@unique
class ChangeAction(str, Enum):
    """Quasi-static changes of the world."""

    MOVE = "move"
    REMOVE = "remove"
    ADD = "add"


@dataclass
class WorldObject:
    """One object: its segments ``(k, 2, 2)`` (m) or circle ``(3,)`` ``(x, y, radius)``, and
    the labels of its edges ``(k,)`` (one label for a pillar)."""

    id: str
    kind: ObjectKind
    segments: Array
    circle: Array | None
    labels: NDArray[np.int64]


@dataclass(frozen=True)
class WorldChange:
    """A change applied at ``step``: ``move`` object ``id`` ``by`` ``(dx, dy)`` (m),
    ``remove`` it, or ``add`` ``geometry`` (polygon points ``(k, 2)``, a segment ``(2, 2)``,
    a circle ``(3,)`` or a shapely geometry) under ``id``."""

    step: int
    action: ChangeAction
    id: str
    by: tuple[float, float] | None = None
    geometry: Any = None


def _segments_of_ring(points: Array) -> Array:
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 3:
        raise ShapeError(f"a polygon needs (k >= 3, 2) points, got shape {pts.shape}")
    if np.allclose(pts[0], pts[-1]):
        pts = pts[:-1]
    return np.stack([pts, np.roll(pts, -1, axis=0)], axis=1)


def _from_shapely(geom: Any) -> tuple[ObjectKind, Array, Array | None]:
    gt = geom.geom_type
    if gt == "LineString":
        c = np.asarray(geom.coords, dtype=float)[:, :2]
        return ObjectKind.WALL, np.stack([c[:-1], c[1:]], axis=1), None
    if gt == "LinearRing":
        return ObjectKind.POLYGON, _segments_of_ring(np.asarray(geom.coords)[:, :2]), None
    if gt == "Polygon":
        rings = [geom.exterior, *geom.interiors]
        segs = np.concatenate([_segments_of_ring(np.asarray(r.coords)[:, :2]) for r in rings])
        return ObjectKind.POLYGON, segs, None
    if gt in ("MultiPolygon", "MultiLineString", "GeometryCollection"):
        parts = [_from_shapely(g) for g in geom.geoms]
        if any(p[0] is ObjectKind.PILLAR for p in parts):
            raise ShapeError("a collection of circles is several objects: add each by its id")
        kind = ObjectKind.POLYGON if all(p[0] is ObjectKind.POLYGON for p in parts) \
            else ObjectKind.WALL
        return kind, np.concatenate([p[1] for p in parts]), None
    raise ShapeError(f"cannot ray-cast a shapely {gt}; use LineString, Polygon or a circle "
                     "(x, y, radius)")


def _parse_geometry(geometry: Any, kind: ObjectKind | None) -> tuple[ObjectKind, Array,
                                                                      Array | None]:
    if hasattr(geometry, "geom_type"):
        return _from_shapely(geometry)
    a = np.asarray(geometry, dtype=float)
    if kind is ObjectKind.PILLAR or (kind is None and a.shape == (3,)):
        if a.shape != (3,) or not a[2] > 0:
            raise ShapeError(f"a pillar is (x, y, radius > 0), got {geometry!r}")
        return ObjectKind.PILLAR, np.zeros((0, 2, 2)), a.copy()
    if a.ndim == 3:
        if a.shape[1:] != (2, 2):
            raise ShapeError(f"segments must have shape (k, 2, 2), got {a.shape}")
        return ObjectKind.WALL, a, None
    if kind is ObjectKind.WALL or (kind is None and a.shape == (2, 2)):
        if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 2:
            raise ShapeError(f"a wall is a polyline of (k >= 2, 2) points, got {a.shape}")
        return ObjectKind.WALL, np.stack([a[:-1], a[1:]], axis=1), None
    return ObjectKind.POLYGON, _segments_of_ring(a), None


class GeometryWorld:
    """Walls, polygons and pillars keyed by id, flattened into arrays for ray casting.

    Args:
        label_base: first label given to an edge or pillar.
    """

    def __init__(self, label_base: int = 0):
        self._objects: dict[str, WorldObject] = {}
        self._next_label = int(label_base)
        self.version = 0
        self._cache: tuple[int, Array, NDArray[np.int64], Array, NDArray[np.int64]] | None = None

    # ---- building ----------------------------------------------------------------------
    def add(self, id: str, geometry: Any, kind: ObjectKind | str | None = None) -> WorldObject:
        """Add an object.

        Args:
            id: unique object id.
            geometry: a segment ``(2, 2)``, segments ``(k, 2, 2)``, polygon points
                ``(k >= 3, 2)``, a circle ``(x, y, radius)``, or a shapely LineString /
                LinearRing / Polygon (holes included) / Multi* geometry.
            kind: force the interpretation of an array (``wall``: a polyline of points).

        Raises:
            ConfigError: ``id`` is already used.
            ShapeError: the geometry cannot be read.
        """
        key = str(id)
        if key in self._objects:
            raise ConfigError(f"world object id {key!r} is already used", key="id")
        k, segs, circle = _parse_geometry(geometry, None if kind is None else ObjectKind(kind))
        finite = np.all(np.isfinite(segs)) and (circle is None or np.all(np.isfinite(circle)))
        if not finite:
            raise ShapeError(f"world object {key!r} has non-finite coordinates")
        n_lab = 1 if circle is not None else segs.shape[0]
        labels = np.arange(self._next_label, self._next_label + n_lab, dtype=np.int64)
        self._next_label += n_lab
        obj = WorldObject(key, k, segs.copy(), circle, labels)
        self._objects[key] = obj
        self._changed()
        return obj

    def add_wall(self, id: str, p: ArrayLike, q: ArrayLike) -> WorldObject:
        """A wall from ``p`` to ``q`` (m)."""
        return self.add(id, np.stack([np.asarray(p, float), np.asarray(q, float)]),
                        ObjectKind.WALL)

    def add_polygon(self, id: str, points: ArrayLike) -> WorldObject:
        """A closed polygon of ``(k >= 3, 2)`` vertices (m)."""
        return self.add(id, points, ObjectKind.POLYGON)

    def add_pillar(self, id: str, x: float, y: float, radius: float) -> WorldObject:
        """A circular pillar at ``(x, y)`` (m) of ``radius`` (m)."""
        return self.add(id, (x, y, radius), ObjectKind.PILLAR)

    def move(self, id: str, by: ArrayLike) -> None:
        """Translate object ``id`` by ``(dx, dy)`` (m); its labels stay."""
        obj = self[id]
        d = np.asarray(by, dtype=float)
        if d.shape != (2,) or not np.all(np.isfinite(d)):
            raise ShapeError(f"move of {id!r}: by must be finite (dx, dy), got {by!r}")
        obj.segments = obj.segments + d
        if obj.circle is not None:
            obj.circle = obj.circle + np.array([d[0], d[1], 0.0])
        self._changed()

    def remove(self, id: str) -> WorldObject:
        """Remove object ``id`` and return it."""
        obj = self[id]
        del self._objects[obj.id]
        self._changed()
        return obj

    def apply(self, change: WorldChange) -> None:
        """Apply one :class:`WorldChange`."""
        action = ChangeAction(change.action)
        if action is ChangeAction.MOVE:
            if change.by is None:
                raise ConfigError(f"move of {change.id!r} needs 'by'", key="by")
            self.move(change.id, change.by)
        elif action is ChangeAction.REMOVE:
            self.remove(change.id)
        else:
            self.add(change.id, change.geometry)

    # ---- queries -----------------------------------------------------------------------
    def __getitem__(self, id: str) -> WorldObject:
        try:
            return self._objects[str(id)]
        except KeyError:
            raise UnknownEntityError(f"no world object with id {id!r}") from None

    def __contains__(self, id: object) -> bool:
        return str(id) in self._objects

    def __len__(self) -> int:
        return len(self._objects)

    def __iter__(self) -> Iterator[WorldObject]:
        return iter(self._objects.values())

    @property
    def ids(self) -> list[str]:
        return list(self._objects)

    def _changed(self) -> None:
        self.version += 1
        self._cache = None

    def _arrays(self) -> tuple[int, Array, NDArray[np.int64], Array, NDArray[np.int64]]:
        if self._cache is None:
            objs = list(self._objects.values())
            segs = [o.segments for o in objs if o.circle is None]
            slab = [o.labels for o in objs if o.circle is None]
            circ = [o.circle for o in objs if o.circle is not None]
            clab = [o.labels for o in objs if o.circle is not None]
            self._cache = (
                self.version,
                np.concatenate(segs) if segs else np.zeros((0, 2, 2)),
                np.concatenate(slab) if slab else np.zeros(0, np.int64),
                np.array(circ, dtype=float).reshape(-1, 3),
                np.concatenate(clab) if clab else np.zeros(0, np.int64),
            )
        return self._cache

    @property
    def segments(self) -> Array:
        """All edges ``(m, 2, 2)`` (m), walls and polygon edges."""
        return self._arrays()[1]

    @property
    def segment_labels(self) -> NDArray[np.int64]:
        """Label of each edge ``(m,)``."""
        return self._arrays()[2]

    @property
    def circles(self) -> Array:
        """All pillars ``(c, 3)``: ``(x, y, radius)`` (m)."""
        return self._arrays()[3]

    @property
    def circle_labels(self) -> NDArray[np.int64]:
        """Label of each pillar ``(c,)``."""
        return self._arrays()[4]

    def labelled_segments(self) -> dict[int, Array]:
        """``label -> (2, 2)`` endpoints of every edge (for scoring mapped walls)."""
        return {int(lab): seg for lab, seg in zip(self.segment_labels, self.segments, strict=True)}

    # ---- scenario input ----------------------------------------------------------------
    @classmethod
    def from_mapping(cls, walls: Iterable[Any] = (), pillars: Iterable[Any] = (),
                     polygons: Iterable[Any] = (), label_base: int = 0) -> GeometryWorld:
        """The scenario's ``world`` keys: ``walls`` ``[[[x1, y1], [x2, y2]], ...]`` (ids
        ``wall0, wall1, ...``), ``pillars`` ``[[x, y, radius], ...]`` (``pillar0, ...``) and
        ``polygons`` ``[{id, points: [[x, y], ...]}, ...]`` (mappings or objects with
        ``id`` and ``points``). Walls get labels first, in order, from ``label_base``.

        Raises:
            ConfigError: a malformed entry, with its key (``walls[3]``).
        """
        world = cls(label_base)
        for i, w in enumerate(walls):
            try:
                world.add(f"wall{i}", np.asarray(w, dtype=float).reshape(2, 2), ObjectKind.WALL)
            except (ShapeError, ValueError) as e:
                raise ConfigError(str(e), key=f"walls[{i}]") from None
        for i, p in enumerate(pillars):
            try:
                world.add(f"pillar{i}", np.asarray(p, dtype=float), ObjectKind.PILLAR)
            except (ShapeError, ValueError) as e:
                raise ConfigError(str(e), key=f"pillars[{i}]") from None
        for i, poly in enumerate(polygons):
            pid, pts = _id_points(poly, f"polygons[{i}]")
            try:
                world.add(pid, pts, ObjectKind.POLYGON)
            except (ShapeError, ValueError) as e:
                raise ConfigError(str(e), key=f"polygons[{i}]") from None
        return world


def _id_points(poly: Any, key: str) -> tuple[str, Any]:
    if isinstance(poly, Mapping):
        if "id" not in poly or "points" not in poly:
            raise ConfigError("a polygon needs 'id' and 'points'", key=key)
        return str(poly["id"]), poly["points"]
    if hasattr(poly, "id") and hasattr(poly, "points"):
        return str(poly.id), poly.points
    raise ConfigError("a polygon is {id, points}", key=key)


@dataclass
class ChangeSchedule:
    """Changes applied in step order: :meth:`advance` applies every change whose step is
    ``<= step`` and not yet applied."""

    changes: list[WorldChange] = field(default_factory=list)
    _applied: int = 0

    def __post_init__(self) -> None:
        self.changes = sorted(self.changes, key=lambda c: c.step)

    def advance(self, world: GeometryWorld, step: int) -> list[WorldChange]:
        """Apply the changes due by ``step``; returns them."""
        done = []
        while self._applied < len(self.changes) and self.changes[self._applied].step <= step:
            ch = self.changes[self._applied]
            world.apply(ch)
            done.append(ch)
            self._applied += 1
        return done

    @classmethod
    def from_mapping(cls, changes: Sequence[Any]) -> ChangeSchedule:
        """The scenario's ``changes`` key: ``[{step, id, action: move, by: [dx, dy]},
        {step, id, action: remove}, {step, action: add, polygon: {id, points}}]`` (mappings
        or objects with those attributes).

        Raises:
            ConfigError: a malformed entry, with its key (``changes[2].by``).
        """
        out = []
        for i, c in enumerate(changes):
            get = c.get if isinstance(c, Mapping) else (lambda k, d=None, c=c: getattr(c, k, d))
            key = f"changes[{i}]"
            try:
                action = ChangeAction(str(get("action")))
            except ValueError:
                raise ConfigError(f"action must be move, remove or add, got {get('action')!r}",
                                  key=f"{key}.action") from None
            step = get("step")
            if not isinstance(step, (int, np.integer)) or step < 0:
                raise ConfigError(f"step must be an integer >= 0, got {step!r}",
                                  key=f"{key}.step")
            geom = None
            cid = get("id")
            if action is ChangeAction.ADD:
                poly = get("polygon")
                if poly is None:
                    raise ConfigError("add needs a polygon", key=f"{key}.polygon")
                cid, geom = _id_points(poly, f"{key}.polygon")
            elif cid is None:
                raise ConfigError(f"{action.value} needs an id", key=f"{key}.id")
            by = get("by")
            if action is ChangeAction.MOVE:
                if by is None or len(by) != 2:
                    raise ConfigError("move needs by: [dx, dy]", key=f"{key}.by")
                by = (float(by[0]), float(by[1]))
            out.append(WorldChange(int(step), action, str(cid), by, geom))
        return cls(out)
