"""Scoring a region map against the simulated world (ground truth).

* :class:`DeletionAudit` watches a run (as its ``on_scan`` hook) and flags every deletion of
  a region whose obstacle is still in the world and visible from the scanner at that scan:
  a static region deleted while in view.
* :func:`change_detection` checks, for every quasi-static change of the world, that the
  map noticed it: an added object is covered by a region created or changed after the
  change, a moved object is covered at its new place and no stale region is left where it
  was.

Geometry tests sample each region's major axis ``m +- extent_sigmas * lambda_1 phi``
(world frame, m) and compare the samples with the world's edges.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from sensors.laser import Scan
from sensors.regionmap import ChangeKind, ChangeRecord, Region, RegionMap
from sensors.sim.geometry_world import ChangeAction, GeometryWorld, WorldChange
from sensors.sim.raycast import cast_rays

Array = NDArray[np.float64]


def point_segment_distance(points: Array, segments: Array) -> Array:
    """Distance ``(p,)`` (m) from each point ``(p, 2)`` to the nearest of ``segments``
    ``(s, 2, 2)`` (``inf`` without segments)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    segs = np.asarray(segments, dtype=float).reshape(-1, 2, 2)
    if segs.shape[0] == 0:
        return np.full(pts.shape[0], np.inf)
    a = segs[None, :, 0]
    d = segs[None, :, 1] - a
    w = pts[:, None] - a
    dd = np.einsum("psk,psk->ps", d, d)
    t = np.clip(np.einsum("psk,psk->ps", w, d) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    near = a + t[..., None] * d
    return cast(Array, np.min(np.hypot(*(pts[:, None] - near).transpose(2, 0, 1)), axis=1))


def axis_samples(mean: Array, lam: Array, theta: float, scale: float = float(np.sqrt(3.0)),
                 n: int = 9) -> Array:
    """``n`` points ``(n, 2)`` along a region's major axis, ``+- scale * lambda_1``."""
    phi = np.array([np.cos(theta), np.sin(theta)])
    t = np.linspace(-1.0, 1.0, n)[:, None] * scale * float(lam[0])
    return cast(Array, np.asarray(mean, dtype=float) + t * phi)


def region_distance(region: Region, segments: Array, scale: float = float(np.sqrt(3.0))
                    ) -> float:
    """Largest distance (m) from the samples of a region's axis to ``segments``: small when
    the whole region lies on those edges."""
    return float(np.max(point_segment_distance(axis_samples(region.mean, region.lam,
                                                            region.theta, scale), segments)))


def covers(region: Region, segments: Array, tol: float) -> bool:
    """Whether some sample of the region's axis lies within ``tol`` (m) of ``segments``."""
    d = point_segment_distance(axis_samples(region.mean, region.lam, region.theta), segments)
    return bool(np.min(d) <= tol)


@dataclass
class FalseDeletion:
    """A deletion of a region whose obstacle was present and visible."""

    step: int
    region: Region
    present_visible: float  #: fraction of its axis samples on a world edge and in sight


@dataclass
class DeletionAudit:
    """``on_scan`` hook of :func:`sensors.regions_run.run_regions` flagging deletions of
    static regions in view.

    At each deletion (not a merge into another region) the region's axis samples (taken
    just before the update) are tested against the world as scanned: a sample is
    *present* within ``tol`` of a world edge, and *visible* when the noise-free ray from
    the scanner toward it is not stopped more than ``tol`` short of it. A deletion is
    false when at least ``fraction`` of the samples are both.

    Attributes:
        tol: distance tolerance (m).
        fraction: share of samples that makes a deletion false.
        deletions: number of deletions seen.
        false: the false deletions.
    """

    tol: float = 0.1
    fraction: float = 0.5
    deletions: int = 0
    false: list[FalseDeletion] = field(default_factory=list)

    def __call__(self, step: int, scan: Scan, pose: Array, world: GeometryWorld,
                 rmap: RegionMap, records: list[ChangeRecord], before: dict[int, Region]
                 ) -> None:
        sp = geo.compose(np.asarray(pose, dtype=float), scan.sensor)
        for r in records:
            if r.kind is not ChangeKind.DELETED or r.merged_into is not None:
                continue
            self.deletions += 1
            reg = before[r.region_id]
            q = axis_samples(reg.mean, reg.lam, reg.theta)
            present = point_segment_distance(q, world.segments) <= self.tol
            d = q - sp[:2]
            dist = np.hypot(d[:, 0], d[:, 1])
            hits = cast_rays(sp[:2], np.arctan2(d[:, 1], d[:, 0]), world.segments,
                             world.circles)
            visible = hits.ranges >= dist - self.tol
            frac = float(np.mean(present & visible))
            if frac >= self.fraction:
                self.false.append(FalseDeletion(step, reg, frac))


@dataclass
class ChangeCheck:
    """Whether one world change was detected.

    Attributes:
        change: the change.
        step: the step it was applied.
        detected: the map shows it.
        detail: what was found.
    """

    change: WorldChange
    step: int
    detected: bool
    detail: dict[str, Any]


def _outline(points: Any) -> Array:
    pts = np.asarray(points, dtype=float)
    return np.stack([pts, np.roll(pts, -1, axis=0)], axis=1)


def change_detection(rmap: RegionMap, world_changes: list[tuple[int, WorldChange]],
                     final_world: GeometryWorld, initial_segments: Array,
                     tol: float = 0.15, radius: float = 0.8) -> list[ChangeCheck]:
    """Check every applied world change against the final map and the change log.

    * ``add``: a record (created, resized, moved or updated) after the change within
      ``radius`` (m) of the object, and a final region within ``tol`` (m) of its outline
      that was created or changed after the change;
    * ``move``: the same at the new place, and no final region left on the old outline
      that lies off every edge of the final world (a stale region);
    * ``remove``: no final region on the old outline off every edge of the final world.
    """
    regions = rmap.regions()
    out = []
    final_segs = final_world.segments
    for step, ch in world_changes:
        detail: dict[str, Any] = {}
        ok = True
        if ch.action in (ChangeAction.ADD, ChangeAction.MOVE):
            segs = final_world[ch.id].segments
            centre = segs[:, 0].mean(axis=0)
            recs = [r for r in rmap.changes if r.step >= step
                    and r.kind in (ChangeKind.CREATED, ChangeKind.RESIZED, ChangeKind.MOVED,
                                   ChangeKind.UPDATED)
                    and np.hypot(*(np.asarray(r.position) - centre)) <= radius]
            near = [g for g in regions if g.updated >= step and covers(g, segs, tol)]
            detail["records"] = sorted({r.kind.value for r in recs})
            detail["regions"] = [g.id for g in near]
            ok = bool(recs) and bool(near)
        if ch.action in (ChangeAction.MOVE, ChangeAction.REMOVE):
            old = _old_segments(ch, final_world, initial_segments)
            stale = [g.id for g in regions if covers(g, old, 0.5 * tol)
                     and region_distance(g, final_segs) > tol]
            detail["stale_regions"] = stale
            ok = ok and not stale
        out.append(ChangeCheck(ch, step, ok, detail))
    return out


def _old_segments(ch: WorldChange, world: GeometryWorld, initial: Array) -> Array:
    if ch.action is ChangeAction.MOVE and ch.id in world and ch.by is not None:
        return cast(Array, world[ch.id].segments - np.asarray(ch.by, dtype=float))
    return initial  # a removed object: any initial edge (a stale region is off the final ones)
