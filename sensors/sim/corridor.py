"""Corridor worlds with door mouldings, for sonar and laser scenarios (paper 001, Figs. 1-2
and 13-18: corridors of a few tens of metres whose walls carry doors and mouldings).

:func:`corridor_walls` builds the wall segments of a straight corridor closed at both
ends, along +x from ``x = 0`` to ``length`` between ``y = -half_width`` and
``y = +half_width``, with door recesses (the wall steps back by ``door_depth`` over
``door_width``) and pilasters (the wall steps forward by ``pilaster_depth`` over
``pilaster_width``) at given positions along either wall. The result is the scenario's
``world.walls`` list.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from cmlkernel.config import require

Segment = list[list[float]]


@dataclass(frozen=True)
class CorridorConfig:
    """A corridor with door mouldings (all lengths in metres).

    Attributes:
        length: length along +x.
        half_width: the walls are at ``y = +-half_width``.
        doors_north, doors_south: x of the near edge of each door recess in the north
            (``+y``) and south wall.
        pilasters_north, pilasters_south: x of the near edge of each pilaster.
        door_width, door_depth: size of a door recess.
        pilaster_width, pilaster_depth: size of a pilaster.
    """

    length: float = 30.0
    half_width: float = 1.2
    doors_north: tuple[float, ...] = (4.0, 10.0, 16.0, 22.0)
    doors_south: tuple[float, ...] = (7.0, 13.0, 19.0, 25.0)
    pilasters_north: tuple[float, ...] = (13.0, 26.5)
    pilasters_south: tuple[float, ...] = (3.0, 28.0)
    door_width: float = 1.0
    door_depth: float = 0.3
    pilaster_width: float = 0.3
    pilaster_depth: float = 0.1

    def __post_init__(self) -> None:
        require(self.length > 0 and self.half_width > 0, "length", "must be > 0")
        require(self.door_width > 0 and self.door_depth > 0, "door_width", "must be > 0")
        require(self.pilaster_width > 0 and 0 < self.pilaster_depth < self.half_width,
                "pilaster_width", "must be > 0 (and the depth below the half width)")
        for side, doors, pils in (("north", self.doors_north, self.pilasters_north),
                                  ("south", self.doors_south, self.pilasters_south)):
            spans = sorted([(x, x + self.door_width) for x in doors]
                           + [(x, x + self.pilaster_width) for x in pils])
            prev = 0.0
            for a, b in spans:
                require(a > prev and b < self.length, f"doors_{side}",
                        f"mouldings must lie apart inside (0, {self.length}); got {spans}")
                prev = b


def corridor_walls(config: CorridorConfig | None = None) -> list[Segment]:
    """The wall segments ``[[x1, y1], [x2, y2]]`` of a :class:`CorridorConfig`: the north
    wall from west to east, the south wall, then the two end walls."""
    c = config or CorridorConfig()
    walls: list[Segment] = []

    def side(y: float, outward: float, doors: Sequence[float], pils: Sequence[float]) -> None:
        mouldings = sorted([(x, c.door_width, c.door_depth) for x in doors]
                           + [(x, c.pilaster_width, -c.pilaster_depth) for x in pils])
        x = 0.0
        for x0, w, d in mouldings:
            yy = y + outward * d
            walls.append([[x, y], [x0, y]])
            walls.append([[x0, y], [x0, yy]])
            walls.append([[x0, yy], [x0 + w, yy]])
            walls.append([[x0 + w, yy], [x0 + w, y]])
            x = x0 + w
        walls.append([[x, y], [c.length, y]])

    side(c.half_width, 1.0, c.doors_north, c.pilasters_north)
    side(-c.half_width, -1.0, c.doors_south, c.pilasters_south)
    walls.append([[0.0, -c.half_width], [0.0, c.half_width]])
    walls.append([[c.length, -c.half_width], [c.length, c.half_width]])
    return walls
