"""Spatial index over feature positions: the features a sensor may see, at a cost that
follows the features in view rather than the map.

:class:`GridIndex` is a uniform grid (hash of cells) over 2-D points. Each point is binned
at an *indexed position*; a query for a disc is answered from the cells covering the disc
widened by the index's ``slack``, so it returns every point whose current position lies in
the disc as long as no point has moved more than ``slack`` from its indexed position.
:meth:`GridIndex.refresh` keeps that true: it re-bins the points that moved farther (one
vectorized pass over the positions; only the moved points are touched in Python).

:class:`ViewIndex` keeps a grid in step with a :class:`~cmlkernel.state.State`, one per
state (:func:`view_index`):

* features appended since the last query are inserted (appending never moves the others'
  offsets); a removal or a restart (``State.layout_version``) rebuilds the index;
* only *positioned* types are indexed: a type that overrides ``in_view`` and whose first
  two state components are a position (not angles), for which ``in_view`` accepts only
  features within ``max_range + margin`` of the sensor (points, regions). Other types
  (lines) are returned with every query, for the exact test;
* each indexed feature keeps a bound on its position's standard deviation: the largest
  std of its 2 x 2 position covariance when it was indexed. An EKF update only shrinks a
  feature's covariance, so the bound stays valid until something else writes the
  covariance (``State.cov_writes``), which refreshes the bounds. Features whose bound is
  wide (beyond :data:`WIDE_FRACTION` of the grid cell) are kept aside and returned with
  every query until it narrows.

A query returns a superset of the features that the view test of
:func:`~cmlkernel.association.compatibility.candidate_features` accepts; that test then
runs on the superset only.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from cmlkernel.feature import get_feature_type
from cmlkernel.state import Entity, EntityKind

if TYPE_CHECKING:
    from cmlkernel.stages import StateReader

Array = NDArray[np.float64]

#: a feature whose position std bound exceeds this fraction of the cell is kept aside
WIDE_FRACTION = 0.25


class GridIndex:
    """Uniform grid over 2-D points with integer keys.

    Args:
        cell: cell side (m), > 0.
        slack: how far (m) a point may move from its indexed position before
            :meth:`refresh` re-bins it (default a quarter of the cell).
    """

    def __init__(self, cell: float, slack: float | None = None):
        if not (cell > 0 and math.isfinite(cell)):
            raise ValueError(f"grid cell must be a positive number of metres, got {cell}")
        self.cell = float(cell)
        self.slack = 0.25 * self.cell if slack is None else float(slack)
        self._cells: dict[tuple[int, int], set[int]] = {}
        self._slot: dict[int, int] = {}  # key -> slot
        self._keys: list[int] = []  # slot -> key
        self._pos = np.zeros((16, 2))  # slot -> indexed position
        self._cell_of: list[tuple[int, int]] = []  # slot -> cell
        self.rebinned = 0

    def __len__(self) -> int:
        return len(self._keys)

    def __contains__(self, key: object) -> bool:
        return key in self._slot

    def _cell(self, p: Array) -> tuple[int, int]:
        return (math.floor(p[0] / self.cell), math.floor(p[1] / self.cell))

    def insert(self, key: int, pos: Array) -> None:
        """Index ``key`` at ``pos`` ``(2,)`` (re-binned when already there)."""
        p = np.asarray(pos, dtype=float)
        if key in self._slot:
            self._move(self._slot[key], p)
            return
        slot = len(self._keys)
        if slot == self._pos.shape[0]:
            self._pos = np.concatenate([self._pos, np.zeros_like(self._pos)])
        self._slot[key] = slot
        self._keys.append(key)
        self._pos[slot] = p
        c = self._cell(p)
        self._cell_of.append(c)
        self._cells.setdefault(c, set()).add(key)

    def remove(self, key: int) -> None:
        """Drop ``key`` (the last slot takes its place)."""
        slot = self._slot.pop(key)
        c = self._cell_of[slot]
        members = self._cells[c]
        members.discard(key)
        if not members:
            del self._cells[c]
        last = len(self._keys) - 1
        if slot != last:
            moved = self._keys[last]
            self._keys[slot] = moved
            self._pos[slot] = self._pos[last]
            self._cell_of[slot] = self._cell_of[last]
            self._slot[moved] = slot
        self._keys.pop()
        self._cell_of.pop()

    def _move(self, slot: int, p: Array) -> None:
        key = self._keys[slot]
        self._pos[slot] = p
        c = self._cell(p)
        old = self._cell_of[slot]
        if c != old:
            members = self._cells[old]
            members.discard(key)
            if not members:
                del self._cells[old]
            self._cells.setdefault(c, set()).add(key)
            self._cell_of[slot] = c

    def refresh(self, positions: Array) -> int:
        """Re-bin the points whose current position (``positions`` ``(k, 2)`` in slot
        order, see :meth:`slots`) is farther than ``slack`` from the indexed one.

        Returns:
            how many were re-binned.
        """
        k = len(self._keys)
        if k == 0:
            return 0
        d = positions - self._pos[:k]
        far = np.flatnonzero(np.einsum("ij,ij->i", d, d) > self.slack * self.slack)
        for slot in far.tolist():
            self._move(slot, positions[slot])
        self.rebinned += far.size
        return int(far.size)

    def slots(self) -> list[int]:
        """The keys in slot order (the order :meth:`refresh` reads positions in)."""
        return self._keys

    def query_disc(self, centre: Array, radius: float) -> list[int]:
        """Keys of every point whose current position is within ``radius`` of ``centre``
        (and possibly a few more: whole cells, widened by ``slack``)."""
        r = radius + self.slack
        cx0 = math.floor((centre[0] - r) / self.cell)
        cx1 = math.floor((centre[0] + r) / self.cell)
        cy0 = math.floor((centre[1] - r) / self.cell)
        cy1 = math.floor((centre[1] + r) / self.cell)
        out: list[int] = []
        cells = self._cells
        if (cx1 - cx0 + 1) * (cy1 - cy0 + 1) > len(cells):
            for (ix, iy), members in cells.items():
                if cx0 <= ix <= cx1 and cy0 <= iy <= cy1:
                    out.extend(members)
            return out
        for ix in range(cx0, cx1 + 1):
            for iy in range(cy0, cy1 + 1):
                found = cells.get((ix, iy))
                if found:
                    out.extend(found)
        return out


_POSITIONED: dict[str, bool] = {}


def positioned(ftype: str) -> bool:
    """Whether features of ``ftype`` are indexed by position: the type overrides
    ``in_view`` and its first two state components are a position, not angles. For such
    a type ``in_view`` is taken to test the range as ``|p - sensor| <= max_range +
    margin`` (``p`` the first two components) with the rest of its test independent of
    the range, as the point and region types do."""
    from cmlkernel.feature import FeatureType

    known = _POSITIONED.get(ftype)
    if known is None:
        ft = get_feature_type(ftype)
        angles = set(ft.state_angles)
        known = (ft.dim >= 2 and 0 not in angles and 1 not in angles
                 and type(ft).in_view is not FeatureType.in_view)
        _POSITIONED[ftype] = known
    return known


class ViewIndex:
    """The grid of a state's positioned features, kept in step with the state.

    Args:
        state: the state indexed.
        cell: grid cell side (m).
    """

    def __init__(self, state: StateReader, cell: float):
        self.grid = GridIndex(cell)
        self._offset: dict[int, int] = {}
        self._sigma: dict[int, float] = {}
        self._aside: set[int] = set()  # wide bound, or a type not indexed by position
        self._positioned: dict[str, bool] = {}
        self._seen_next = 1
        self._layout = state.layout_version
        self._cov_writes = state.cov_writes
        self._sigma_max = 0.0
        self.rebuilds = 0
        self.rebinned = 0
        self._add_from(state, 1)

    # ---- keeping in step ---------------------------------------------------------------
    def _is_positioned(self, ftype: str | None) -> bool:
        if ftype is None:
            return False
        if ftype not in self._positioned:
            self._positioned[ftype] = positioned(ftype)
        return self._positioned[ftype]

    def _position_sigma(self, state: StateReader, offsets: Sequence[int]) -> Array:
        o = np.asarray(offsets, dtype=np.intp)
        a = state.cov_at(o, o)
        b = state.cov_at(o, o + 1)
        c = state.cov_at(o + 1, o + 1)
        lam = 0.5 * (a + c) + np.sqrt(np.maximum(0.25 * (a - c) ** 2 + b * b, 0.0))
        return np.sqrt(np.maximum(lam, 0.0))

    def _place(self, state: StateReader, ents: Sequence[Entity]) -> None:
        pos = [e for e in ents if self._is_positioned(e.ftype)]
        for e in ents:
            if not self._is_positioned(e.ftype):
                self._aside.add(e.id)
        if not pos:
            return
        offs = [e.offset for e in pos]
        sig = self._position_sigma(state, offs)
        xy = state.mean[np.asarray(offs, dtype=np.intp)[:, None] + np.arange(2)]
        wide = WIDE_FRACTION * self.grid.cell
        for e, s, p in zip(pos, sig.tolist(), xy, strict=True):
            self._offset[e.id] = e.offset
            self._sigma[e.id] = s
            if s > wide:
                self._aside.add(e.id)
            else:
                self._aside.discard(e.id)
                self.grid.insert(e.id, p)
                self._sigma_max = max(self._sigma_max, s)

    def _add_from(self, state: StateReader, first_id: int) -> None:
        new = [state.entity(i) for i in range(first_id, state.next_id) if i in state]
        self._place(state, [e for e in new if e.kind is EntityKind.FEATURE])
        self._seen_next = state.next_id

    def _rebuild(self, state: StateReader) -> None:
        self.grid = GridIndex(self.grid.cell)
        self._offset.clear()
        self._sigma.clear()
        self._aside.clear()
        self._sigma_max = 0.0
        self._place(state, state.features())
        self._seen_next = state.next_id
        self._layout = state.layout_version
        self._cov_writes = state.cov_writes
        self.rebuilds += 1

    def sync(self, state: StateReader) -> None:
        """Bring the index up to date with ``state``: new features inserted, moved ones
        re-binned, wide ones re-examined; rebuilt after a removal, a restart or a write
        of the covariance from outside the filter's update."""
        if state.layout_version != self._layout or state.cov_writes != self._cov_writes:
            self._rebuild(state)
        elif state.next_id != self._seen_next:
            self._add_from(state, self._seen_next)
        keys = self.grid.slots()
        if keys:
            offs = np.fromiter((self._offset[k] for k in keys), dtype=np.intp, count=len(keys))
            self.rebinned += self.grid.refresh(state.mean[offs[:, None] + np.arange(2)])
        wide = [i for i in self._aside if i in self._offset]
        if wide:
            self._place(state, [state.entity(i) for i in wide])

    # ---- queries -----------------------------------------------------------------------
    def candidates(self, state: StateReader, centres: Sequence[Array], radius: float,
                   robot_sigma: float, n_sigma: float) -> set[int]:
        """Ids of features that may lie within ``radius`` (m) of one of the sensor
        positions ``centres`` ``(2,)`` once their range extension (``n_sigma`` times the
        std of their position relative to the robot, at most ``n_sigma`` times the sum
        of the robot's and their own bound) is added, plus the features kept aside."""
        self.sync(state)
        r = radius + n_sigma * (robot_sigma + self._sigma_max)
        out: set[int] = set(self._aside)
        for c in centres:
            out.update(self.grid.query_disc(c, r))
        return out


_INDEXES: weakref.WeakKeyDictionary[object, ViewIndex] = weakref.WeakKeyDictionary()


def view_index(state: StateReader, cell: float) -> ViewIndex:
    """The :class:`ViewIndex` of ``state``, made on first use with cells of ``cell`` (m)
    (later calls keep the first cell size)."""
    idx = _INDEXES.get(state.token)  # one index through every view of the state
    if idx is None:
        idx = ViewIndex(state, cell)
        _INDEXES[state.token] = idx
    return idx
