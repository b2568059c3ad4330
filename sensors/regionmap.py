"""The stochastic obstacle-region map builder of paper 000 (ARES-II), section 3.

:class:`RegionMap` keeps the obstacle regions ``M_k = {m_k, C_k, lambda_k, theta_k}`` of the
world map (as arrays, so every test runs over all regions at once) and updates them from
each laser scan with the five steps of section 3.2:

1. clustered regions ``R_i`` of the scan (:mod:`sensors.extract.regions`);
2. the local map: the regions with ``|p_c - m_k| < d_c + lambda_d`` (the active circle);
3. association by conditions (1)-(3) of section 3.3 (widened by the pose uncertainty of
   section 3.4) and, for each associated region, the update of a fixed region (3.i) by the
   merge rule or the replacement of a resized (3.ii) or moved (3.iii) one;
4. deletion of the regions of the local map that are in the field of view and were not
   associated with any clustered region (section 3.3, Figs. 9-10: the angle interval of
   each region against the scanner's range and the nearer clustered regions);
5. creation of a new region from every clustered region associated with none.

Every change goes to a change log of :class:`ChangeRecord` (created, updated, moved,
resized, deleted).

Where the paper leaves a case open, this module decides as follows (each is a config
switch):

* several clustered regions associated with one obstacle region (an obstacle split by a
  noisy or hidden return, section 2.1: "the two clustered regions will be merged into one
  obstacle region") are merged first (exact moments of the union of their points) and the
  merged cluster is tested again;
* a clustered region associated with several obstacle regions updates the one it matches
  best (fixed before resized or moved, then the smallest normalized offset); another region
  it covers completely is a duplicate of the same obstacle and is merged away
  (``absorb_duplicates``, logged as ``deleted`` with ``merged_into``);
* an associated region is not updated while part of it is out of the field of view (the
  paper's M7 in Fig. 9) and, with ``hold_when_occluded``, also while part of it is hidden
  behind a nearer clustered region (only part of it can have been seen);
* step 4 (:class:`DeletionRule`): the ``paper`` rule deletes every unassociated region in
  the angular range that nearer clustered regions do not hide; the default
  ``seen_through`` rule reads "in the field of view" as *short of the view distance*: a
  region is deleted only when the beams pass behind its place, and a region the view ends
  on was seen again (replaced when its shape changed beyond conditions (1)-(2));
* returns beyond ``d_c`` are ignored (the active circle is the detection limit), so no
  region is created from a cluster whose own region lies outside the local map;
* with a pose covariance (CML), the view test allows the region to sit ``3 sigma`` off
  where it is drawn, as section 3.4 widens the matching conditions.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError, ShapeError
from cmlkernel.linalg import symmetrized
from features.region import (
    MergeWeighting,
    RegionCase,
    RegionGateConfig,
    angle_intervals,
    association,
    axis_angle,
    floored,
    lambda_d,
    merge_shapes,
    segment_ends,
    shape_covariance,
)
from sensors.extract.regions import (
    ClusteredRegions,
    RegionExtractionConfig,
    ScanRegions,
    scan_regions,
    within_range,
)
from sensors.laser import Scan

Array = NDArray[np.float64]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


@unique
class ChangeKind(str, Enum):
    """Kinds of change of an obstacle region."""

    CREATED = "created"  #: step 5: a new region from an unassociated clustered region
    UPDATED = "updated"  #: step 3, (3.i): a fixed region merged with its re-observation
    MOVED = "moved"  #: step 3, (3.iii): replaced at its new place
    RESIZED = "resized"  #: step 3, (3.ii): obstacles added or removed; replaced
    DELETED = "deleted"  #: step 4: in view and not re-observed (or merged into another)


@unique
class DeletionRule(str, Enum):
    """When step 4 deletes a region that no clustered region is associated with.

    Along each beam of the region's angle interval the view (section 3.3: the range to the
    clustered region the beam hit, otherwise ``d_c``) ends in front of the region (the
    beam is *hidden*), on it, or behind it (the beam *sees through* the region's place).
    """

    #: the literal rule: delete unless the interval is hidden behind nearer clustered
    #: regions (at least ``hidden_fraction`` of it; the paper: fully covered, 1.0)
    PAPER = "paper"
    #: delete only when at least ``through_fraction`` of the beams see through the region's
    #: place (the region lies inside the field of view, short of the view distance); a
    #: region the view ends on was seen again: replaced by the clustered region it ends on
    #: when that one is associated with nothing (its shape changed so much that conditions
    #: (1)-(2) failed; logged ``resized``), merged away when that clustered region updated
    #: another region, otherwise kept
    SEEN_THROUGH = "seen_through"


@dataclass(frozen=True)
class ChangeRecord:
    """One entry of the change log.

    Attributes:
        step: scan counter of the map update.
        kind: what happened.
        region_id: the obstacle region's id.
        position: its mean after the change (for ``deleted``: its last mean), world (m).
        from_position: for ``moved``, the mean before the move.
        merged_into: for a ``deleted`` duplicate, the region it was merged into.
    """

    step: int
    kind: ChangeKind
    region_id: int
    position: tuple[float, float]
    from_position: tuple[float, float] | None = None
    merged_into: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """``{step, kind, region_id, position: [x, y]}`` plus ``from`` for ``moved`` and
        ``merged_into`` for merged duplicates (JSON-ready)."""
        out: dict[str, Any] = {"step": self.step, "kind": self.kind.value,
                               "region_id": self.region_id, "position": list(self.position)}
        if self.from_position is not None:
            out["from"] = list(self.from_position)
        if self.merged_into is not None:
            out["merged_into"] = self.merged_into
        return out


@dataclass(frozen=True)
class RegionMapConfig:
    """Parameters of the map builder (paper 000, sections 2-3).

    Attributes:
        d_th: D_th (m), section 2.1 (paper: 20 cm).
        n_l: n_l, section 2.1: minimum points of a clustered region (no number in the paper).
        d_c: radius (m) of the active circle, section 3.2, which is also the far limit of
            the field of view (section 3.3); keep it within the scanner's maximum range
            (no number in the paper).
        gate: thresholds of the association conditions (lambda_th, Delta L_max, Delta
            p_max, floors).
        weighting: the merge weights of a fixed region (paper: equal).
        occlusion_margin: a beam ends on a region when it ends within this (m) of the
            region's rectangle (``extent_sigmas * lambda``); nearer, the region is hidden on
            that beam, farther, the beam sees through it.
        deletion: which regions step 4 deletes (:class:`DeletionRule`).
        hidden_fraction: with the ``paper`` rule, a region not re-observed is kept (behind
            nearer regions) when at least this fraction of the beams over its angle
            interval is hidden; 1.0 is the paper's rule (the interval fully covered by
            nearer clustered regions).
        through_fraction: with the ``seen_through`` rule, the fraction of the beams over
            the interval that must see through the region's place to delete it.
        reobserved_fraction: with the ``seen_through`` rule, a region the view ends on for
            at least this fraction of its beams was seen again.
        min_beams: with the ``seen_through`` rule, the fewest beams that must see through a
            region to delete it (one beam grazing past a leg proves little).
        view_ends_on_any_return: the view along a beam also ends on a return that belongs
            to no clustered region (a cluster of fewer than ``n_l`` points is still an
            obstacle); ``False`` is the paper's definition (clustered regions only).
        hold_when_occluded: do not update an associated region while part of it is hidden.
        extent_sigmas: points of a region lie within this many ``lambda`` of its mean
            along each axis (``sqrt(3)``: a uniform segment), used to tell along each beam
            whether the view ends in front of, on or behind the region.
        absorb_duplicates: merge away a region completely covered by a clustered region
            that updated another one.
        pose_sigma_scale: with a pose covariance, Delta p_max and Delta L_max are at least
            this many standard deviations of the position and heading (section 3.4), and
            the view test allows the same error.
        log_updates: also log ``updated`` records (one per fixed region and scan).
    """

    d_th: float = 0.20
    n_l: int = 5
    d_c: float = 6.0
    gate: RegionGateConfig = field(default_factory=RegionGateConfig)
    weighting: MergeWeighting = MergeWeighting.EQUAL
    occlusion_margin: float = 0.10
    deletion: DeletionRule = DeletionRule.SEEN_THROUGH
    hidden_fraction: float = 1.0
    through_fraction: float = 0.5
    reobserved_fraction: float = 0.5
    min_beams: int = 2
    view_ends_on_any_return: bool = True
    hold_when_occluded: bool = True
    extent_sigmas: float = float(np.sqrt(3.0))
    absorb_duplicates: bool = True
    pose_sigma_scale: float = 3.0
    log_updates: bool = True

    def __post_init__(self) -> None:
        RegionExtractionConfig(self.d_th, self.n_l)  # validates d_th and n_l
        if not self.d_c > 0:
            raise ConfigError(f"must be > 0, got {self.d_c}", "d_c")
        if not self.occlusion_margin >= 0:
            raise ConfigError(f"must be >= 0, got {self.occlusion_margin}", "occlusion_margin")
        if not 0 < self.hidden_fraction <= 1:
            raise ConfigError(f"must be in (0, 1], got {self.hidden_fraction}",
                              "hidden_fraction")
        if not 0 < self.through_fraction <= 1:
            raise ConfigError(f"must be in (0, 1], got {self.through_fraction}",
                              "through_fraction")
        if self.min_beams < 1:
            raise ConfigError(f"must be >= 1, got {self.min_beams}", "min_beams")
        if not 0 < self.reobserved_fraction <= 1:
            raise ConfigError(f"must be in (0, 1], got {self.reobserved_fraction}",
                              "reobserved_fraction")
        if not self.extent_sigmas > 0:
            raise ConfigError(f"must be > 0, got {self.extent_sigmas}", "extent_sigmas")
        if not self.pose_sigma_scale >= 0:
            raise ConfigError(f"must be >= 0, got {self.pose_sigma_scale}", "pose_sigma_scale")

    @property
    def extraction(self) -> RegionExtractionConfig:
        return RegionExtractionConfig(self.d_th, self.n_l)


@dataclass(frozen=True)
class Region:
    """A snapshot of one obstacle region ``M_k`` (world frame).

    Attributes:
        id: stable id.
        mean: ``m_k`` ``(2,)`` (m).
        lam: ``(lambda_1k, lambda_2k)`` (m).
        theta: major-axis angle (rad).
        n: points summarised.
        created: step of creation.
        updated: step of the last change (update, move or resize).
        seen: number of scans that associated it.
    """

    id: int
    mean: Array
    lam: Array
    theta: float
    n: int
    created: int
    updated: int
    seen: int

    @property
    def cov(self) -> Array:
        """``C_k`` ``(2, 2)`` (m^2)."""
        return shape_covariance(self.lam, self.theta)

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "mean": self.mean.tolist(), "cov": self.cov.tolist(),
                "lambda": self.lam.tolist(), "theta": self.theta, "n": self.n,
                "created": self.created, "updated": self.updated, "seen": self.seen}


@dataclass(frozen=True, eq=False)
class Visibility:
    """Field-of-view state of some regions for one scan (section 3.3, Figs. 9-10).

    Along each beam of a region's angle interval the view (the range to the clustered
    region the beam hit, otherwise ``d_c``) ends in front of the region (the beam is
    *hidden*), on it, or behind it (the beam *sees through* where the region is).

    Attributes:
        in_fov: ``(L,)`` the angle interval lies inside the scanner's angular range and
            both ends of the major axis within the view distance ``d_c``.
        hidden: ``(L,)`` fraction of the beams over the interval that end on a nearer
            clustered region (0 for regions outside the angular range).
        on: ``(L,)`` fraction of the beams that end on the region.
        through: ``(L,)`` fraction of the beams that see through the region's place.
        on_cluster: ``(L,)`` the clustered region (index in this scan) most of those
            beams ended on, -1 if none.
    """

    in_fov: NDArray[np.bool_]
    hidden: Array
    on: Array
    through: Array
    on_cluster: NDArray[np.intp]


@dataclass(frozen=True, eq=False)
class StepReport:
    """What one map update did (diagnostics and tests).

    Attributes:
        step: the step counter.
        clusters: the clustered regions in the world frame.
        local_ids: ids of the regions of the local map (step 2).
        case: ``(L_local, N)`` association cases.
        chosen: ``(N,)`` id of the region each clustered region updated or was held by,
            -1 for new regions.
        changes: the change records of this step.
    """

    step: int
    clusters: ClusteredRegions
    local_ids: NDArray[np.intp]
    case: NDArray[np.int_]
    chosen: NDArray[np.intp]
    changes: list[ChangeRecord]


class RegionMap:
    """The world map of stochastic obstacle regions (paper 000, section 3).

    Args:
        config: parameters (:class:`RegionMapConfig`).
    """

    def __init__(self, config: RegionMapConfig | None = None):
        self.config = config or RegionMapConfig()
        cap = 64
        self._id = np.zeros(cap, dtype=np.intp)
        self._mean = np.zeros((cap, 2))
        self._lam = np.zeros((cap, 2))
        self._theta = np.zeros(cap)
        self._n = np.zeros(cap, dtype=np.intp)
        self._created = np.zeros(cap, dtype=np.intp)
        self._updated = np.zeros(cap, dtype=np.intp)
        self._seen = np.zeros(cap, dtype=np.intp)
        self._size = 0
        self._next_id = 1
        self._step = 0
        self.changes: list[ChangeRecord] = []
        self.last: StepReport | None = None

    # ---- views -------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._size

    @property
    def ids(self) -> NDArray[np.intp]:
        return cast(NDArray[np.intp], self._id[: self._size].copy())

    @property
    def means(self) -> Array:
        """``(L, 2)`` region means (m, world)."""
        return cast(Array, self._mean[: self._size].copy())

    @property
    def lams(self) -> Array:
        return cast(Array, self._lam[: self._size].copy())

    @property
    def thetas(self) -> Array:
        return cast(Array, self._theta[: self._size].copy())

    def regions(self) -> list[Region]:
        """Snapshots of every region, in storage order."""
        return [self._region(k) for k in range(self._size)]

    def region(self, rid: int) -> Region:
        return self._region(self._index(rid))

    def _index(self, rid: int) -> int:
        hit = np.flatnonzero(self._id[: self._size] == rid)
        if hit.size == 0:
            from cmlkernel.errors import UnknownEntityError

            raise UnknownEntityError(f"no obstacle region with id {rid}")
        return int(hit[0])

    def _region(self, k: int) -> Region:
        return Region(int(self._id[k]), self._mean[k].copy(), self._lam[k].copy(),
                      float(self._theta[k]), int(self._n[k]), int(self._created[k]),
                      int(self._updated[k]), int(self._seen[k]))

    def to_json(self) -> list[dict[str, Any]]:
        """Every region as a JSON-ready mapping."""
        return [r.to_dict() for r in self.regions()]

    # ---- storage -----------------------------------------------------------------------
    def _grow(self, extra: int) -> None:
        need = self._size + extra
        cap = self._id.size
        if need <= cap:
            return
        new = max(need, 2 * cap)
        for name in ("_id", "_mean", "_lam", "_theta", "_n", "_created", "_updated", "_seen"):
            old = getattr(self, name)
            arr = np.zeros((new,) + old.shape[1:], dtype=old.dtype)
            arr[: self._size] = old[: self._size]
            setattr(self, name, arr)

    def insert(self, mean: ArrayLike, lam: ArrayLike, theta: ArrayLike, n: ArrayLike,
               step: int = 0) -> NDArray[np.intp]:
        """Add regions ``(k, 2)``, ``(k, 2)``, ``(k,)``, ``(k,)`` (world frame) and return
        their new ids. Used by step 5 and to load or hand-build a map."""
        mean = np.asarray(mean, dtype=float).reshape(-1, 2)
        lam = np.asarray(lam, dtype=float).reshape(-1, 2)
        theta = np.asarray(theta, dtype=float).reshape(-1)
        n = np.asarray(n).reshape(-1)
        k = mean.shape[0]
        if not (lam.shape[0] == theta.size == n.size == k):
            raise ShapeError(f"insert: {k} means but {lam.shape[0]} lam, {theta.size} theta, "
                             f"{n.size} counts")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(lam))
                and np.all(np.isfinite(theta))):
            from cmlkernel.errors import NonFiniteError

            raise NonFiniteError("insert: non-finite region parameters")
        lam = np.sort(np.abs(lam), axis=1)[:, ::-1]
        self._grow(k)
        s = slice(self._size, self._size + k)
        ids = np.arange(self._next_id, self._next_id + k)
        self._id[s] = ids
        self._mean[s] = mean
        self._lam[s] = lam
        self._theta[s] = axis_angle(theta)
        self._n[s] = np.maximum(n.astype(np.intp), 1)
        self._created[s] = step
        self._updated[s] = step
        self._seen[s] = 0
        self._size += k
        self._next_id += k
        return ids

    def _remove(self, idx: NDArray[np.intp]) -> None:
        if idx.size == 0:
            return
        keep = np.ones(self._size, dtype=bool)
        keep[idx] = False
        m = int(keep.sum())
        for name in ("_id", "_mean", "_lam", "_theta", "_n", "_created", "_updated", "_seen"):
            arr = getattr(self, name)
            arr[:m] = arr[: self._size][keep]
        self._size = m

    # ---- the steps -----------------------------------------------------------------------
    def local_map(self, p_c: ArrayLike) -> NDArray[np.intp]:
        """Step 2: indices of the regions with ``|p_c - m_k| < d_c + lambda_d`` (section
        3.2), ``p_c`` the sensor position ``(2,)`` (m, world)."""
        L = self._size
        if L == 0:
            return np.zeros(0, dtype=np.intp)
        p = np.asarray(p_c, dtype=float)
        m = self._mean[:L]
        dist = np.hypot(m[:, 0] - p[0], m[:, 1] - p[1])
        span = lambda_d(m, self._lam[:L], self._theta[:L], p, self.config.gate.lambda_floor)
        return np.flatnonzero(dist < self.config.d_c + span)

    def pose_bounds(self, pose_cov: ArrayLike | None) -> tuple[float, float]:
        """``(Delta L_max rad, Delta p_max m)`` of section 3.4: the configured bounds,
        raised to ``pose_sigma_scale`` standard deviations of a ``(3, 3)`` pose
        covariance when one is given."""
        gate = self.config.gate
        if pose_cov is None:
            return gate.delta_l_max, gate.delta_p_max
        P = np.asarray(pose_cov, dtype=float)
        if P.shape != (3, 3):
            raise ShapeError(f"pose covariance must be 3x3, got {P.shape}")
        k = self.config.pose_sigma_scale
        sp = float(np.sqrt(max(np.linalg.eigvalsh(symmetrized(P[:2, :2]))[-1], 0.0)))
        st = float(np.sqrt(max(P[2, 2], 0.0)))
        return max(gate.delta_l_max, k * st), max(gate.delta_p_max, k * sp)

    def _pose_sigma(self, pose_cov: ArrayLike | None) -> tuple[float, float]:
        """``pose_sigma_scale`` standard deviations of the position (m, largest axis) and
        heading (rad) of a ``(3, 3)`` pose covariance; zero without one."""
        if pose_cov is None:
            return (0.0, 0.0)
        P = np.asarray(pose_cov, dtype=float)
        k = self.config.pose_sigma_scale
        sp = float(np.sqrt(max(np.linalg.eigvalsh(symmetrized(P[:2, :2]))[-1], 0.0)))
        return (k * sp, k * float(np.sqrt(max(P[2, 2], 0.0))))

    def visibility(self, scan: Scan, sr: ScanRegions, sensor_pose: ArrayLike,
                   idx: NDArray[np.intp], max_range: float | None = None,
                   pose_sigma: tuple[float, float] = (0.0, 0.0)) -> Visibility:
        """Field of view of regions ``idx`` for a scan (section 3.3, Figs. 9-10).

        The field of view is the scanner's angular range; along each beam the view ends
        on the clustered region the beam hit, otherwise at ``d_c``. A region is in the
        field of view when its angle interval ``[angle s_k, angle e_k]`` lies inside the
        angular range and both ends of its major axis lie within ``d_c``; it is hidden on
        a beam of its interval when that beam ends on a clustered region more than
        ``occlusion_margin`` in front of the region (its major axis along the beam).

        Args:
            scan: the sweep.
            sr: its clustered regions (sensor frame, with the beam bookkeeping).
            sensor_pose: world pose of the sensor ``(3,)``.
            idx: region indices (storage order).
            max_range: the scanner's maximum range (m); the view distance is
                ``min(d_c, max_range)``.
            pose_sigma: bounds ``(position m, heading rad)`` of the error of the sensor
                pose; a region at range ``r`` may then sit ``s = position + r heading``
                off where it is drawn, so a beam sees through it only when it crosses the
                region's rectangle shrunk by ``s`` and ends ``s`` beyond it, and is hidden
                only when it ends ``s`` short of it (section 3.4 applied to the view).
        """
        cfg = self.config
        L = idx.size
        in_fov = np.zeros(L, dtype=bool)
        zero = np.zeros(L)
        none = np.full(L, -1, dtype=np.intp)
        if L == 0 or len(scan) == 0:
            return Visibility(in_fov, zero, zero.copy(), zero.copy(), none)
        sp = np.asarray(sensor_pose, dtype=float)
        d_view = cfg.d_c if max_range is None else min(cfg.d_c, float(max_range))
        m, lam, th = self._mean[idx], self._lam[idx], self._theta[idx]
        centre, lo, hi = angle_intervals(m, lam, th, sp)
        angles = scan.angles
        order = None
        if np.any(np.diff(angles) <= 0):
            order = np.argsort(angles, kind="stable")
            angles = angles[order]
        a_min, a_max = float(angles[0]), float(angles[-1])
        res = float(np.median(np.diff(angles))) if angles.size > 1 else 0.0
        full_turn = (a_max - a_min + res) >= 2 * np.pi - 1e-9
        mid = 0.5 * (a_min + a_max)
        c_span = mid + geo.wrap_angle(centre - mid)
        a_lo, a_hi = c_span + lo, c_span + hi
        in_span = np.ones(L, dtype=bool) if full_turn else (a_lo >= a_min) & (a_hi <= a_max)
        s, e = segment_ends(m, lam, th)
        o = sp[:2]
        far = np.maximum(np.hypot(*(s - o).T), np.hypot(*(e - o).T))
        in_fov = in_span & (far < d_view)
        # the beams over each interval (at least the beam nearest to the mean's bearing)
        b0 = np.searchsorted(angles, a_lo, side="left")
        b1 = np.searchsorted(angles, a_hi, side="right")
        near = np.clip(np.searchsorted(angles, c_span), 1, max(angles.size - 1, 1))
        near = np.minimum(near, angles.size - 1)
        near = np.where(np.abs(angles[near - 1] - c_span) < np.abs(angles[near] - c_span),
                        near - 1, near)
        empty = b1 <= b0
        b0 = np.where(in_span, np.where(empty, near, b0), 0)
        b1 = np.where(in_span, np.where(empty, near + 1, b1), 0)
        counts = b1 - b0
        if counts.sum() == 0:
            return Visibility(in_fov, zero, zero.copy(), zero.copy(), none)
        label = np.repeat(np.arange(L), counts)
        beams = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts) \
            + np.repeat(b0, counts)
        beam_region = sr.beam_region if order is None else sr.beam_region[order]
        ranges = scan.ranges if order is None else scan.ranges[order]
        hit = beam_region[beams]
        assert scan.valid is not None  # set by Scan.__post_init__
        valid = scan.valid if order is None else scan.valid[order]
        ends = (hit >= 0) | (valid[beams] if cfg.view_ends_on_any_return else False)
        view = np.where(ends, np.minimum(ranges[beams], d_view), d_view)
        ms = geo.inverse_transform_point(sp, m)
        slack = pose_sigma[0] + np.hypot(ms[:, 0], ms[:, 1]) * pose_sigma[1]
        t_near, t_far, crosses = self._depths(sp, m, lam, th, angles[beams], label)
        # only beams that cross the region's rectangle are evidence about it; with pose
        # error, seeing through needs a beam well inside the (shifted) rectangle
        if np.any(slack > 0):
            core = self._depths(sp, m, lam, th, angles[beams], label, -slack)[2]
        else:
            core = crosses
        margin = cfg.occlusion_margin + slack[label]
        hid = crosses & (view < t_near - margin)
        thr = crosses & core & (view > t_far + margin)
        on = crosses & ~hid & ~thr
        norm = np.maximum(np.bincount(label, weights=crosses.astype(float), minlength=L), 1.0)
        hidden = np.bincount(label, weights=hid.astype(float), minlength=L) / norm
        on_frac = np.bincount(label, weights=on.astype(float), minlength=L) / norm
        n_thr = np.bincount(label, weights=thr.astype(float), minlength=L)
        through = np.where(n_thr >= cfg.min_beams, n_thr / norm, 0.0)
        on_cluster = none.copy()
        n_cl = len(sr.regions)
        on_c = on & (hit >= 0)
        if n_cl and np.any(on_c):
            votes = np.bincount(label[on_c] * n_cl + hit[on_c],
                                minlength=L * n_cl).reshape(L, n_cl)
            on_cluster = np.where(votes.max(1) > 0, votes.argmax(1), -1).astype(np.intp)
        out_span = ~in_span
        for arr in (hidden, on_frac, through):
            arr[out_span] = 0.0
        on_cluster[out_span] = -1
        return Visibility(in_fov, hidden, on_frac, through, on_cluster)

    def _depths(self, sp: Array, m: Array, lam: Array, th: Array, beam_angles: Array,
                label: NDArray[np.intp], grow: Array | float = 0.0
                ) -> tuple[Array, Array, NDArray[np.bool_]]:
        """Where each beam (angle in the sensor frame, for region ``label``) enters and
        leaves the rectangle of half-sides ``extent_sigmas * lambda + grow`` (``grow``
        ``(L,)`` m, negative to shrink) around the region's mean (m, slab method), and
        whether it crosses the rectangle at all."""
        cfg = self.config
        half = cfg.extent_sigmas * floored(lam, cfg.gate.lambda_floor) \
            + np.reshape(grow, (-1, 1))
        gone = np.any(half <= 0, axis=1)  # shrunk away: no beam crosses
        ms = geo.inverse_transform_point(sp, m)
        ths = th - sp[2]
        c, s = np.cos(ths), np.sin(ths)
        # the sensor origin and the beam direction in each region's frame
        q0x = -(c * ms[:, 0] + s * ms[:, 1])
        q0y = -(-s * ms[:, 0] + c * ms[:, 1])
        rel = beam_angles - ths[label]
        dx, dy = np.cos(rel), np.sin(rel)
        with np.errstate(divide="ignore", invalid="ignore"):
            tx1 = (-half[label, 0] - q0x[label]) / dx
            tx2 = (half[label, 0] - q0x[label]) / dx
            ty1 = (-half[label, 1] - q0y[label]) / dy
            ty2 = (half[label, 1] - q0y[label]) / dy
        inside_x = np.abs(q0x[label]) <= half[label, 0]
        inside_y = np.abs(q0y[label]) <= half[label, 1]
        par_x = np.abs(dx) < 1e-12
        par_y = np.abs(dy) < 1e-12
        lo_x = np.where(par_x, np.where(inside_x, -np.inf, np.inf), np.minimum(tx1, tx2))
        hi_x = np.where(par_x, np.where(inside_x, np.inf, -np.inf), np.maximum(tx1, tx2))
        lo_y = np.where(par_y, np.where(inside_y, -np.inf, np.inf), np.minimum(ty1, ty2))
        hi_y = np.where(par_y, np.where(inside_y, np.inf, -np.inf), np.maximum(ty1, ty2))
        t_in = np.maximum(np.maximum(lo_x, lo_y), 0.0)
        t_out = np.minimum(hi_x, hi_y)
        crosses = (t_out >= t_in) & ~gone[label]
        return t_in, np.where(crosses, t_out, t_in), crosses

    def update(
        self,
        scan: Scan,
        pose: ArrayLike,
        step: int | None = None,
        pose_cov: ArrayLike | None = None,
        max_range: float | None = None,
    ) -> list[ChangeRecord]:
        """Update the map with one scan: the five steps of section 3.2.

        Args:
            scan: the sweep (sensor pose on the robot inside).
            pose: world pose of the robot ``(3,)`` when the scan was taken.
            step: step number for the change log (default: a counter of updates).
            pose_cov: ``(3, 3)`` covariance of ``pose``, widening conditions (1) and (2)
                (section 3.4); ``None`` uses the configured Delta L_max and Delta p_max.
            max_range: the scanner's maximum range (m), limiting the field of view
                (default: the scan's own ``max_range``).

        Returns:
            The change records of this scan (also appended to :attr:`changes`).
        """
        cfg = self.config
        step = self._step if step is None else int(step)
        self._step = step + 1
        pose = np.asarray(pose, dtype=float)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise ShapeError(f"update: the robot pose must be a finite (3,) vector, got {pose}")
        sp = geo.compose(pose, scan.sensor)
        p_c = sp[:2]
        records: list[ChangeRecord] = []
        if max_range is None and np.isfinite(getattr(scan, "max_range", np.inf)):
            max_range = float(scan.max_range)
        d_view = cfg.d_c if max_range is None else min(cfg.d_c, float(max_range))
        scan = within_range(scan, d_view)  # d_c is the detection limit

        # Step 1: clustered regions R_i of this scan within d_c (sensor, then world frame)
        sr = scan_regions(scan, cfg.extraction)
        cl = sr.regions.transformed(sp)
        N = len(cl)

        # Step 2: the local map (regions near the active circle)
        local = self.local_map(p_c)
        L = local.size
        local_ids = self._id[local].copy()
        d_l, d_p = self.pose_bounds(pose_cov)

        # Step 3: association (conditions (1)-(3)) and update of the associated regions
        a = association(self._mean[local], self._lam[local], self._theta[local],
                        cl.mean, cl.lam, cl.theta, cfg.gate, d_l, d_p)
        assoc = a.associated
        vis = self.visibility(scan, sr, sp, local, max_range, self._pose_sigma(pose_cov))
        chosen = np.full(N, -1, dtype=np.intp)
        removed: list[int] = []
        if L and N:
            best = self._best_region(a, self._lam[local], cl.lam, d_p)
            used = np.flatnonzero(best >= 0)
            if used.size:
                ks, inv, gm, glam, gth, gn, gcase = self._groups(best, used, cl, local, a,
                                                                 d_l, d_p)
                rows = local[ks]
                chosen[used] = self._id[rows][inv]
                self._seen[rows] += 1
                held = ~vis.in_fov[ks] | (cfg.hold_when_occluded & (vis.hidden[ks] > 0))
                act = ~held
                records.extend(self._apply(rows[act], gcase[act], gm[act], glam[act], gth[act],
                                           gn[act], step))
                if cfg.absorb_duplicates:
                    removed.extend(self._absorb(ks, act, used, inv, assoc, vis, local, step,
                                                records))

        # Step 4: delete regions in the field of view that no clustered region explains
        taken = np.zeros(N, dtype=bool)
        if L:
            lone = (~assoc.any(axis=1)) & vis.in_fov
            if cfg.deletion is DeletionRule.PAPER:
                gone = lone & (vis.hidden < cfg.hidden_fraction)
                again = np.zeros(L, dtype=bool)
            else:
                gone = lone & (vis.through >= cfg.through_fraction)
                again = lone & ~gone & (vis.on >= cfg.reobserved_fraction) \
                    & (vis.on_cluster >= 0)
            for k in np.flatnonzero(again):  # seen again with a changed shape
                kk = int(local[k])
                rid = int(self._id[kk])
                i = int(vis.on_cluster[k])
                if not assoc[:, i].any() and not taken[i]:
                    # replaced, as for (3.ii)
                    taken[i] = True
                    chosen[i] = rid
                    self._seen[kk] += 1
                    records.extend(self._apply(
                        np.array([kk]), np.array([int(RegionCase.RESIZED)]), cl.mean[i:i + 1],
                        cl.lam[i:i + 1], cl.theta[i:i + 1], cl.n[i:i + 1], step))
                elif chosen[i] >= 0 and chosen[i] != rid:  # a duplicate of that region
                    records.append(ChangeRecord(step, ChangeKind.DELETED, rid,
                                                _pt(self._mean[kk]), merged_into=int(chosen[i])))
                    removed.append(kk)
                # else: on a clustered region held by another region: keep
            plain = local[gone]
            records.extend(ChangeRecord(step, ChangeKind.DELETED, rid, (x, y))
                           for rid, (x, y) in zip(self._id[plain].tolist(),
                                                  self._mean[plain].tolist(), strict=True))
            removed.extend(plain.tolist())
        self._remove(np.asarray(sorted(set(removed)), dtype=np.intp))

        # Step 5: create regions from the clustered regions associated with none
        new = np.flatnonzero(~assoc.any(axis=0) & ~taken) if L else np.arange(N)
        if new.size:
            ids = self.insert(cl.mean[new], cl.lam[new], cl.theta[new], cl.n[new], step)
            records.extend(ChangeRecord(step, ChangeKind.CREATED, rid, (x, y))
                           for rid, (x, y) in zip(ids.tolist(), cl.mean[new].tolist(),
                                                  strict=True))

        self.changes.extend(records)
        self.last = StepReport(step, cl, local_ids, a.case, chosen, records)
        return records

    # ---- step 3 helpers --------------------------------------------------------------
    def _best_region(self, a: Any, lam_k: Array, lam_i: Array, d_p: float) -> NDArray[np.intp]:
        """For each clustered region, the local region it matches best (-1: none): fixed
        before resized or moved, then the smallest offsets normalized by their gates
        (``|phi . dm| / (lambda_1k + lambda_1i) + d_i / (lambda_2k + Delta p_max)``)."""
        floor = self.config.gate.lambda_floor
        lk = floored(lam_k, floor)
        li = floored(lam_i, floor)
        score = a.proj / (lk[:, :1] + li[None, :, 0]) + a.dist / (lk[:, 1:2] + d_p)
        total = np.where(a.case == RegionCase.FIXED, 0.0, 10.0) + score
        total = np.where(a.associated, total, np.inf)
        best = np.argmin(total, axis=0).astype(np.intp)
        best[~np.isfinite(np.min(total, axis=0))] = -1
        return cast(NDArray[np.intp], best)

    def _groups(self, best: NDArray[np.intp], used: NDArray[np.intp], cl: ClusteredRegions,
                local: NDArray[np.intp], a: Any, d_l: float, d_p: float
                ) -> tuple[NDArray[np.intp], NDArray[np.intp], Array, Array, Array,
                           NDArray[np.intp], NDArray[np.int_]]:
        """Group the clustered regions ``used`` by the local region ``best`` they chose.

        A group of one takes its case from the association matrix; a group of several
        (one obstacle split by noise or by a nearer obstacle, section 2.1) is merged (exact
        moments of the union of its points) and the merged cluster is classified again;
        if it no longer passes conditions (1)-(3) its pieces together changed the region's
        shape, which counts as (3.ii).

        Returns:
            ``(ks, inv, mean, lam, theta, n, case)``: the chosen local regions ``(G,)``,
            the group of each used cluster ``(len(used),)`` and the group's clustered
            region ``(G, 2)``, ``(G, 2)``, ``(G,)``, ``(G,)`` and case ``(G,)``.
        """
        cfg = self.config
        ks, inv, cnt = np.unique(best[used], return_inverse=True, return_counts=True)
        G = ks.size
        first = np.zeros(G, dtype=np.intp)
        first[inv[::-1]] = used[::-1]  # one member of each group
        gm = cl.mean[first].copy()
        glam = cl.lam[first].copy()
        gth = cl.theta[first].copy()
        gn = cl.n[first].copy()
        gcase = a.case[ks, first].copy()
        for g in np.flatnonzero(cnt > 1):
            members = used[inv == g]
            m_i, _, lam_i, th_i, n_i = cl.union(members)
            kk = int(local[ks[g]])
            a1 = association(self._mean[kk], self._lam[kk], self._theta[kk], m_i, lam_i, th_i,
                             cfg.gate, d_l, d_p)
            case = int(a1.case[0, 0])
            gm[g], glam[g], gth[g], gn[g] = m_i, lam_i, th_i, n_i
            gcase[g] = case if case != RegionCase.NONE else int(RegionCase.RESIZED)
        return ks, inv, gm, glam, gth, gn, gcase

    def _apply(self, kk: NDArray[np.intp], case: NDArray[np.int_], m_i: Array, lam_i: Array,
               th_i: Array, n_i: NDArray[np.intp], step: int) -> list[ChangeRecord]:
        """Update the fixed regions (3.i) among ``kk`` with the merge rule and replace the
        resized (3.ii) and moved (3.iii) ones by their clustered regions, all at once."""
        recs: list[ChangeRecord] = []
        fixed = case == RegionCase.FIXED
        if np.any(fixed):
            k = kk[fixed]
            n_new = n_i[fixed]
            w = 0.5 if self.config.weighting is MergeWeighting.EQUAL \
                else self._n[k] / (self._n[k] + n_new)
            m, lam, th = merge_shapes(self._mean[k], self._lam[k], self._theta[k], m_i[fixed],
                                      lam_i[fixed], th_i[fixed], w)
            self._mean[k], self._lam[k], self._theta[k] = m, lam, th
            self._n[k] += n_new
            self._updated[k] = step
            if self.config.log_updates:
                recs.extend(ChangeRecord(step, ChangeKind.UPDATED, rid, (x, y))
                            for rid, (x, y) in zip(self._id[k].tolist(), m.tolist(),
                                                   strict=True))
        rep = ~fixed
        if np.any(rep):
            k = kk[rep]
            old = self._mean[k].tolist()
            self._mean[k] = m_i[rep]
            self._lam[k] = lam_i[rep]
            self._theta[k] = axis_angle(th_i[rep])
            self._n[k] = n_i[rep]
            self._updated[k] = step
            for rid, c, (x, y), (x0, y0) in zip(self._id[k].tolist(), case[rep].tolist(),
                                                m_i[rep].tolist(), old, strict=True):
                if c == RegionCase.MOVED:
                    recs.append(ChangeRecord(step, ChangeKind.MOVED, rid, (x, y),
                                             from_position=(x0, y0)))
                else:
                    recs.append(ChangeRecord(step, ChangeKind.RESIZED, rid, (x, y)))
        return recs

    def _absorb(self, ks: NDArray[np.intp], act: NDArray[np.bool_], used: NDArray[np.intp],
                inv: NDArray[np.intp], assoc: NDArray[np.bool_], vis: Visibility,
                local: NDArray[np.intp], step: int, records: list[ChangeRecord]) -> list[int]:
        """Regions associated with a clustered region that updated another region, not
        chosen themselves, completely in view and lying within that updated region along
        its major axis: duplicates of the same obstacle, merged away (storage indices)."""
        gate = self.config.gate
        multi = assoc[:, used].sum(axis=0) > 1
        if not np.any(multi):
            return []
        chosen_local = set(ks.tolist())
        out: list[int] = []
        for j in np.flatnonzero(multi):
            g = int(inv[j])
            if not act[g]:
                continue
            kk = int(local[ks[g]])
            m0 = self._mean[kk]
            l0 = floored(self._lam[kk], gate.lambda_floor)
            phi = np.array([np.cos(self._theta[kk]), np.sin(self._theta[kk])])
            for c in np.flatnonzero(assoc[:, used[j]]):
                cc = int(local[c])
                if int(c) in chosen_local or cc in out:
                    continue
                if not vis.in_fov[c] or vis.hidden[c] > 0:
                    continue
                lc = floored(self._lam[cc], gate.lambda_floor)
                if abs(float(phi @ (self._mean[cc] - m0))) + lc[0] <= l0[0] + gate.lambda_th:
                    records.append(ChangeRecord(step, ChangeKind.DELETED, int(self._id[cc]),
                                                _pt(self._mean[cc]), merged_into=int(self._id[kk])))
                    out.append(cc)
        return out


def _pt(p: ArrayLike) -> tuple[float, float]:
    q = np.asarray(p, dtype=float)
    return (float(q[0]), float(q[1]))
