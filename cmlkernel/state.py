"""SPMap-style stochastic state: one mean vector and one covariance matrix.

The state holds the robot pose (always entity 0 at offset 0), past trajectory poses and
features of any registered type. Each entity has a stable integer id, a kind, a type name
(features) and a contiguous slice of the mean. Adding an entity augments the state from an
initialization function with its Jacobians (paper 001, section 4, equations 5-6, and the
trajectory-state expansion that follows), keeping every cross-covariance; removing an
entity marginalizes it (drops its rows and columns) and compacts the storage.

Storage. The covariance lives in one square row-major array of the state's capacity
(its leading ``n x n`` block is the covariance). The **upper triangle** ``P[i, j]``,
``j >= i``, is authoritative; it is the lower triangle of the column-major (BLAS) view, so
the EKF update ``P -= W W^T`` is one in-place ``dsyrk`` on it
(:func:`cmlkernel.linalg.syrk_upper_inplace`: half the work of a full product, no
temporary). The lower triangle is mirrored from the upper one only when the whole matrix
is asked for (:attr:`State.cov`); the filter and the association read the covariance
through accessors that read the upper triangle (:meth:`State.cov_at`,
:meth:`State.cov_block`, :meth:`State.cov_rows`), so a step never pays that mirror.

The storage is a private anonymous memory map (advised for transparent huge pages: the
rank update over tens of megabytes measured 13-16 % slower on 4 KB pages). When full
it grows by a tenth (at least 16 states) in place: the map is resized (``mremap`` on Linux,
which moves pages without copying them) and the rows moved to their new stride from the
last one backwards. The peak memory of a run is then about ``8 (1.1)^2`` bytes per element
of the final covariance, instead of the old block and the new one alive together. When a
view of the old storage is held elsewhere the growth copies instead (the view stays valid).
"""

from __future__ import annotations

import copy
import mmap
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.errors import CovarianceError, NonFiniteError, ShapeError, UnknownEntityError
from cmlkernel.feature import FeatureType, get_feature_type
from cmlkernel.linalg import symmetrized, syrk_upper_inplace

Array = NDArray[np.float64]

ROBOT_ID = 0

#: the storage grows by ``capacity // GROWTH_DIVISOR`` (at least :data:`GROWTH_MIN`) states
GROWTH_DIVISOR = 10
GROWTH_MIN = 16
#: rows per block of the mirror of the upper triangle onto the lower one
_MIRROR_BLOCK = 128


@unique
class EntityKind(str, Enum):
    ROBOT = "robot"
    POSE = "pose"  #: a past trajectory pose (delayed mapping)
    FEATURE = "feature"
    #: a model parameter (e.g. a sensor bias) estimated with the map: never measured
    #: directly, never an association candidate; it enters through motion Jacobians
    #: (``Odometry.extra_jacobians``). Its angle components are ``info["state_angles"]``.
    PARAMETER = "parameter"


@dataclass
class Entity:
    """Bookkeeping of one block of the state.

    Attributes:
        id: stable integer id (never reused).
        kind: robot, trajectory pose or feature.
        dim: block size.
        offset: first index of the block in the mean.
        ftype: feature-type name (features only).
        extent: non-stochastic attributes kept by the feature type.
        label: association label carried over from the measurement that created it.
        created: step at which it was added.
        first_estimate: its mean when added (first-estimate Jacobians).
        info: free-form diagnostics (how it was initialized, times seen, ...).
        type_instance: the feature-type instance that models it (the pipeline's, built
            from its configuration; None: :meth:`feature_type` builds one with default
            options from ``ftype`` when first asked).
    """

    id: int
    kind: EntityKind
    dim: int
    offset: int
    ftype: str | None = None
    extent: Any = None
    label: int | None = None
    created: int = 0
    first_estimate: Array | None = None
    info: dict[str, Any] = field(default_factory=dict)
    type_instance: FeatureType | None = field(default=None, repr=False, compare=False)

    def feature_type(self) -> FeatureType:
        """The feature type instance of a feature entity (see ``type_instance``)."""
        if self.type_instance is None:
            if self.ftype is None:
                raise UnknownEntityError(f"entity {self.id} ({self.kind.value}) is not a feature")
            self.type_instance = get_feature_type(self.ftype)
        return self.type_instance

    @property
    def slice(self) -> slice:
        return slice(self.offset, self.offset + self.dim)

    @property
    def angle_indices(self) -> tuple[int, ...]:
        """Offsets (within the block) of angle components."""
        if self.kind in (EntityKind.ROBOT, EntityKind.POSE):
            return (2,)
        return tuple(self.info.get("state_angles", ()))


def _new_storage(cap: int) -> tuple[mmap.mmap, Array]:
    """A private anonymous map holding a ``cap x cap`` float64 array (zero pages until
    touched; private, so that growing it with ``mremap`` keeps it backed)."""
    mm = mmap.mmap(-1, max(8 * cap * cap, 8), flags=mmap.MAP_PRIVATE)
    _advise_huge(mm)
    return mm, np.frombuffer(mm, dtype=np.float64, count=cap * cap).reshape(cap, cap)


def _advise_huge(mm: mmap.mmap) -> None:
    advice = getattr(mmap, "MADV_HUGEPAGE", None)
    if advice is not None:
        try:
            mm.madvise(advice)
        except OSError:  # pragma: no cover - kernels without transparent huge pages
            pass


#: ``madvise(MADV_COLLAPSE)`` (Linux 6.1): fold a range's small pages into huge pages now
_MADV_COLLAPSE = 25
#: storage of at least this many bytes is collapsed into huge pages after growing to
#: twice the size it had at its last collapse (the collapses copy about twice the final
#: storage over a run)
_COLLAPSE_BYTES = 8 << 20


def _collapse_huge(mm: mmap.mmap) -> bool:
    """Fold the map's pages into huge pages (the pages kept by ``mremap`` stay small:
    the rank update over them measured 13-16 % slower). False where the kernel cannot."""
    try:
        mm.madvise(_MADV_COLLAPSE)
    except (OSError, ValueError):
        return False
    return True


def _check_array(a: Array, shape: tuple[int, ...], name: str) -> Array:
    a = np.asarray(a, dtype=float)
    if a.shape != shape:
        raise ShapeError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise NonFiniteError(f"{name} holds non-finite values")
    return a


class State:
    """Mean and covariance of robot, trajectory poses and features.

    Args:
        robot_pose: initial robot pose ``(3,)`` (x m, y m, theta rad).
        robot_cov: its covariance ``(3, 3)``, symmetric positive semi-definite.
        capacity: initial storage size (grows by a tenth, at least 16).

    Attributes:
        reallocations: storage growths so far.
        mirrors: times the lower triangle was rebuilt from the upper one (a full
            :attr:`cov` read after an update); the filter's own reads never cause one.
        layout_version: bumped whenever entities are removed or the state restarts
            (offsets may move; appending an entity does not bump it).
        cov_writes: bumped whenever the covariance may have grown or changed outside the
            filter's update (a whole-matrix :attr:`cov` view handed out, a block added):
            indexes that rely on feature covariances only shrinking refresh on it.
    """

    def __init__(self, robot_pose: Array, robot_cov: Array, capacity: int = 64):
        pose = _check_array(robot_pose, (3,), "robot_pose")
        cov = _check_array(robot_cov, (3, 3), "robot_cov")
        if not np.allclose(cov, cov.T) or np.min(np.linalg.eigvalsh(cov)) < -1e-12:
            raise CovarianceError("robot_cov is not symmetric positive semi-definite")
        cap = max(int(capacity), 3)
        self._x = np.zeros(cap)
        self._mm: mmap.mmap | None
        self._mm, self._P = _new_storage(cap)
        self._collapsed = 0  # storage bytes at the last collapse into huge pages
        self._sym = True  # the lower triangle mirrors the upper one
        self.mirrors = 0
        self.layout_version = 0
        self.cov_writes = 0
        self._n = 3
        self._x[:3] = pose
        self._x[2] = geo.wrap_angle(pose[2])
        self._P[:3, :3] = symmetrized(cov)
        self._entities: dict[int, Entity] = {
            ROBOT_ID: Entity(ROBOT_ID, EntityKind.ROBOT, 3, 0, first_estimate=self._x[:3].copy())
        }
        self._next_id = 1
        self._angles: NDArray[np.intp] | None = None
        self.reallocations = 0

    # ---- views -------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """Current state size."""
        return self._n

    @property
    def next_id(self) -> int:
        """The id the next added entity gets (ids are never reused)."""
        return self._next_id

    @property
    def entity_map(self) -> Mapping[int, Entity]:
        """``id -> entity`` of every entity (the state's own mapping: read, never write)."""
        return self._entities

    @property
    def token(self) -> object:
        """A stable identity of this state, the same through every read-only view of it
        (a key for caches kept per state, e.g. the label index of known association)."""
        return self

    @property
    def capacity(self) -> int:
        return self._x.size

    @property
    def mean(self) -> Array:
        """View ``(n,)`` of the mean (writes go to the state)."""
        return self._x[: self._n]

    @property
    def cov(self) -> Array:
        """View ``(n, n)`` of the whole covariance (writes go to the state; write both
        triangles). Mirrors the upper triangle onto the lower one first when an update
        left it stale (O(n^2)): the filter's own reads use :meth:`cov_at`,
        :meth:`cov_block` and :meth:`cov_rows` instead, and a view taken before an
        update is stale below the diagonal after it."""
        if not self._sym:
            self._mirror()
        self.cov_writes += 1
        return self._P[: self._n, : self._n]

    def cov_read(self) -> Array:
        """Read-only view ``(n, n)`` of the whole covariance, both triangles current (a
        mirror first when an update left the lower one stale): a read, so it does not
        count in ``cov_writes``."""
        if not self._sym:
            self._mirror()
        out = self._P[: self._n, : self._n]
        out.flags.writeable = False
        return out

    def _mirror(self) -> None:
        n, P, b = self._n, self._P, _MIRROR_BLOCK
        for r in range(0, n, b):
            e = min(r + b, n)
            D = P[r:e, r:e]
            D[...] = np.triu(D) + np.triu(D, 1).T
            if e < n:
                P[e:n, r:e] = P[r:e, e:n].T
        self._sym = True
        self.mirrors += 1

    def cov_at(self, rows: Any, cols: Any) -> Array:
        """Covariance entries ``P[rows, cols]`` for broadcasting integer index arrays (as
        numpy's fancy indexing), read from the upper triangle: no mirror."""
        r = np.asarray(rows, dtype=np.intp)
        c = np.asarray(cols, dtype=np.intp)
        if self._sym:
            return self._P[r, c]
        return self._P[np.minimum(r, c), np.maximum(r, c)]

    def cov_block(self, idx: Any) -> Array:
        """``P[idx][:, idx]`` ``(k, k)`` (a copy, exactly symmetric) for state indices
        ``idx`` ``(k,)`` in any order."""
        i = np.asarray(idx, dtype=np.intp).ravel()
        return self.cov_at(i[:, None], i[None, :])

    def cov_rows(self, idx: Any) -> Array:
        """Whole rows ``P[idx, :n]`` ``(k, n)`` (a copy) for state indices ``idx`` ``(k,)``:
        the entries right of the diagonal from the rows, those left of it from the
        columns above each run of consecutive indices (O(k n); an entity's block is one
        run, read as one strided column block)."""
        i = np.asarray(idx, dtype=np.intp).ravel()
        n = self._n
        P = self._P
        out = P[i, :n]
        if self._sym or i.size == 0:
            return out
        breaks = (np.flatnonzero(np.diff(i) != 1) + 1).tolist()
        for p0, p1 in zip([0, *breaks], [*breaks, i.size], strict=True):
            a = int(i[p0])
            b = a + p1 - p0
            if a > 0:
                out[p0:p1, :a] = P[:a, a:b].T
            D = P[a:b, a:b]
            out[p0:p1, a:b] = np.triu(D) + np.triu(D, 1).T
        return out

    @property
    def robot_cov(self) -> Array:
        """The robot pose's covariance ``(3, 3)`` (a copy)."""
        P = self._P[:3, :3]
        return cast(Array, np.triu(P) + np.triu(P, 1).T)

    def add_to_block(self, idx: Any, Q: Array) -> None:
        """``P[idx][:, idx] += Q`` for state indices ``idx`` ``(k,)`` and a symmetric
        ``Q`` ``(k, k)``, on both triangles."""
        i = np.asarray(idx, dtype=np.intp).ravel()
        self._P[np.ix_(i, i)] += Q
        self.cov_writes += 1

    def set_robot_rows(self, cross: Array, Prr: Array) -> None:
        """Set the robot's covariance ``P_rr = Prr`` ``(3, 3)`` (symmetric) and its
        cross-covariances ``P_r* = cross`` ``(3, n - 3)`` (the prediction's O(n) write)."""
        n = self._n
        P = self._P
        P[:3, 3:n] = cross
        P[:3, :3] = Prr
        if self._sym:
            P[3:n, :3] = cross.T

    @property
    def robot(self) -> Array:
        """View ``(3,)`` of the robot pose."""
        return self._x[:3]

    def entity(self, eid: int) -> Entity:
        try:
            return self._entities[eid]
        except KeyError:
            raise UnknownEntityError(f"unknown entity id {eid}") from None

    def __contains__(self, eid: object) -> bool:
        return eid in self._entities

    def __iter__(self) -> Iterator[Entity]:
        return iter(self._entities.values())

    def __len__(self) -> int:
        return len(self._entities)

    def entities(self, kind: EntityKind | None = None) -> list[Entity]:
        """Entities in storage order, optionally of one kind."""
        return [e for e in self._entities.values() if kind is None or e.kind is kind]

    def features(self) -> list[Entity]:
        return self.entities(EntityKind.FEATURE)

    def poses(self) -> list[Entity]:
        return self.entities(EntityKind.POSE)

    def slice(self, eid: int) -> slice:
        return self.entity(eid).slice

    def x(self, eid: int) -> Array:
        """View of one entity's mean."""
        return self._x[self.entity(eid).slice]

    def indices(self, ids: Iterable[int]) -> NDArray[np.intp]:
        """State indices of the blocks of ``ids``, in the order given."""
        parts = [np.arange(e.offset, e.offset + e.dim) for e in (self.entity(i) for i in ids)]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.intp)

    def marginal(self, ids: Iterable[int]) -> tuple[Array, Array]:
        """Mean and covariance (copies) of the entities ``ids`` jointly."""
        idx = self.indices(list(ids))
        return self._x[idx].copy(), self.cov_block(idx)

    @property
    def angle_indices(self) -> NDArray[np.intp]:
        """Indices of every angle component in the mean (cached between changes)."""
        if self._angles is None:
            self._angles = np.array(
                [e.offset + k for e in self._entities.values() for k in e.angle_indices],
                dtype=np.intp,
            )
        return self._angles

    def wrap_angles(self) -> None:
        idx = self.angle_indices
        self._x[idx] = geo.wrap_angle(self._x[idx])

    def subtract_outer(self, W: Array) -> None:
        """``P -= W W^T`` in place, ``W`` ``(n, M)`` (the EKF's covariance update).

        One BLAS ``dsyrk`` on the upper triangle of the storage (the lower triangle of its
        column-major view, the storage width as leading dimension): ``n^2 M`` flops, no
        ``n x n`` temporary, the padding beyond ``n`` untouched. The lower triangle is
        left stale until the whole matrix is read (:attr:`cov`).
        """
        n = self._n
        if W.shape[0] != n:
            raise ShapeError(f"W must have {n} rows, got {W.shape}")
        syrk_upper_inplace(self._P, n, W)
        self._sym = False

    # ---- augmentation ------------------------------------------------------------------
    def _reserve(self, extra: int) -> None:
        need = self._n + extra
        cap = self.capacity
        if need <= cap:
            return
        new = max(cap + max(cap // GROWTH_DIVISOR, GROWTH_MIN), need)
        n = self._n
        x = np.zeros(new)
        x[:n] = self._x[:n]
        self._x = x
        if not self._grow_in_place(cap, new):
            mm, P = _new_storage(new)
            P[:n, :n] = self._P[:n, :n]
            self._mm, self._P = mm, P
        self.reallocations += 1

    def _grow_in_place(self, old: int, new: int) -> bool:
        """Resize the covariance map to ``new x new`` and move its rows to the new stride,
        last row first (each row's new place lies past the old places of the rows before
        it). False, with nothing changed, when the storage is not a map of its own or a
        view of it is held elsewhere."""
        mm = self._mm
        if mm is None:
            return False
        self._P = np.empty((0, 0))  # drop the storage's own view before the resize
        try:
            mm.resize(max(8 * new * new, 8))
        except (BufferError, ValueError, OSError, SystemError):
            self._P = np.frombuffer(mm, dtype=np.float64, count=old * old).reshape(old, old)
            return False
        _advise_huge(mm)
        buf = np.frombuffer(mm, dtype=np.float64, count=new * new)
        n = self._n
        upper = not self._sym  # only the upper triangle needs to move
        for i in range(n - 1, 0, -1):
            lo = i if upper else 0
            buf[i * new + lo : i * new + n] = buf[i * old + lo : i * old + n]
        self._P = buf.reshape(new, new)
        size = 8 * new * new
        if size >= _COLLAPSE_BYTES and size >= 2 * self._collapsed:
            _collapse_huge(mm)
            self._collapsed = size
        return True

    def add(
        self,
        kind: EntityKind,
        mean: Array,
        jacobians: Mapping[int, Array],
        noise: Array | None = None,
        *,
        ftype: str | FeatureType | None = None,
        extent: Any = None,
        label: int | None = None,
        step: int = 0,
        state_angles: tuple[int, ...] = (),
        info: Mapping[str, Any] | None = None,
    ) -> int:
        """Augment the state with a new entity ``x_new = g(entities, z)``.

        Args:
            kind: ``POSE``, ``FEATURE`` or ``PARAMETER``.
            mean: the new block ``(d,)``.
            jacobians: ``{entity id: G_i (d, dim_i)}``, the Jacobians of the
                initialization function w.r.t. the entities it reads (G_x).
            noise: ``G_z R G_z^T`` ``(d, d)``, the measurement part of the new covariance
                (zero for a trajectory state copied from the robot).
            ftype: a feature's type: an instance (kept as the entity's
                ``type_instance``) or a registered name.

        The new covariance block is ``sum_ij G_i P_ij G_j^T + noise`` and the new
        cross-covariances ``sum_i G_i P_i,:`` (paper 001, equations 5-6).

        Returns:
            the new entity's id.
        """
        if kind is EntityKind.ROBOT:
            raise ShapeError("the robot entity exists already; add POSE or FEATURE entities")
        mean = np.atleast_1d(np.asarray(mean, dtype=float))
        d = mean.size
        _check_array(mean, (d,), "mean of the new entity")
        N = np.zeros((d, d)) if noise is None else _check_array(noise, (d, d), "noise")
        blocks = [(self.entity(i), _check_array(G, (d, self.entity(i).dim), f"G[{i}]"))
                  for i, G in jacobians.items()]
        n = self._n
        self._reserve(d)
        P = self._P
        cross = np.zeros((d, n))
        for e, G in blocks:
            cross += G @ self.cov_rows(np.arange(e.offset, e.offset + e.dim))
        block = N.copy()
        for e, G in blocks:
            block += cross[:, e.slice] @ G.T
        block = symmetrized(block)
        P[:n, n : n + d] = cross.T
        if self._sym:
            P[n : n + d, :n] = cross
        P[n : n + d, n : n + d] = block
        self._x[n : n + d] = mean
        eid = self._next_id
        self._next_id += 1
        inst, name = (ftype, ftype.name) if isinstance(ftype, FeatureType) else (None, ftype)
        ent = Entity(eid, kind, d, n, ftype=name, extent=extent, label=label, created=step,
                     first_estimate=mean.copy(), info=dict(info or {}), type_instance=inst)
        if state_angles:
            ent.info["state_angles"] = tuple(state_angles)
        self._entities[eid] = ent
        self._n = n + d
        self._angles = None
        return eid

    def add_pose_copy(self, step: int = 0, time: float | None = None) -> int:
        """Add a trajectory state equal to the current robot pose: the new rows and columns
        equal the robot's (``x_t = x_r``, ``P_tt = P_rr``, ``P_t* = P_r*``)."""
        eid = self.add(EntityKind.POSE, self.robot.copy(), {ROBOT_ID: np.eye(3)}, step=step)
        if time is not None:
            self._entities[eid].info["time"] = time
        return eid

    # ---- marginalization ---------------------------------------------------------------
    def remove(self, *ids: int) -> None:
        """Marginalize the entities ``ids`` out of the state and compact the storage."""
        if not ids:
            return
        ents = sorted((self.entity(i) for i in set(ids)), key=lambda e: e.offset)
        if any(e.kind is EntityKind.ROBOT for e in ents):
            raise ShapeError("the robot entity cannot be removed")
        n = self._n
        if len(ents) == 1:
            e = ents[0]
            o, d = e.offset, e.dim
            self._x[o : n - d] = self._x[o + d : n].copy()
            self._P[o : n - d, :n] = self._P[o + d : n, :n].copy()
            self._P[: n - d, o : n - d] = self._P[: n - d, o + d : n].copy()
        else:
            keep = np.ones(n, dtype=bool)
            for e in ents:
                keep[e.slice] = False
            idx = np.flatnonzero(keep)
            k = idx.size
            self._x[:k] = self._x[idx]
            self._P[:k, :k] = self._P[np.ix_(idx, idx)]
        removed = {e.id for e in ents}
        shift = 0
        for ent in list(self._entities.values()):
            if ent.id in removed:
                shift += ent.dim
                del self._entities[ent.id]
            else:
                ent.offset -= shift
        self._n = n - shift
        self._angles = None
        self.layout_version += 1

    def restart(self, robot_pose: Array, robot_cov: Array) -> None:
        """Drop every entity but the robot and set the robot to ``robot_pose`` ``(3,)`` with
        covariance ``robot_cov`` ``(3, 3)``: a new local map (its base at the robot). The
        storage and the entity-id counter are kept, so ids stay unique across local maps."""
        pose = _check_array(robot_pose, (3,), "robot_pose")
        cov = _check_array(robot_cov, (3, 3), "robot_cov")
        self._entities = {ROBOT_ID: self._entities[ROBOT_ID]}
        robot = self._entities[ROBOT_ID]
        self._n = 3
        self._x[:3] = pose
        self._x[2] = geo.wrap_angle(pose[2])
        self._P[:3, :3] = symmetrized(cov)
        self._sym = True
        robot.first_estimate = self._x[:3].copy()
        self._angles = None
        self.layout_version += 1

    def _take_arrays(self, mean: Array, cov: Array) -> None:
        """Storage over ``mean`` ``(n,)`` and the C-ordered ``cov`` ``(n, n)`` themselves
        (no map: the first growth copies into one), both triangles current."""
        self._x = mean
        self._P = cov
        self._mm = None
        self._collapsed = 0
        self._sym = True
        self.mirrors = 0
        self.layout_version = 0
        self.cov_writes = 0
        self._n = mean.shape[0]

    @classmethod
    def from_arrays(cls, mean: Array, cov: Array, entities: Iterable[Entity],
                    next_id: int) -> State:
        """A state over ``mean`` ``(n,)`` and ``cov`` ``(n, n)`` (taken, not copied) whose
        blocks are ``entities`` (the robot at offset 0 among them); ids from ``next_id`` on
        are free."""
        s = State.__new__(State)
        n = mean.shape[0]
        if cov.shape != (n, n):
            raise ShapeError(f"cov must be {n}x{n}, got {cov.shape}")
        s._take_arrays(mean, cov if cov.dtype == np.float64 and cov.flags.c_contiguous
                       else np.ascontiguousarray(cov, dtype=np.float64))
        s._entities = {e.id: e for e in sorted(entities, key=lambda e: e.offset)}
        if s._entities.get(ROBOT_ID) is None or s._entities[ROBOT_ID].offset != 0:
            raise ShapeError("the robot entity must be at offset 0")
        if sum(e.dim for e in s._entities.values()) != n:
            raise ShapeError(f"the entities' blocks do not cover the {n} states")
        s._next_id = next_id
        s._angles = None
        s.reallocations = 0
        return s

    # ---- pickling (checkpoints, copies) ------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        """The compact mean and whole covariance instead of the storage map (which does
        not pickle)."""
        d = self.__dict__.copy()
        n = self._n
        d["_P"] = self.cov.copy()
        d["_x"] = self._x[:n].copy()
        d["_mm"] = None
        d["_sym"] = True
        return d

    def __setstate__(self, d: dict[str, Any]) -> None:
        self.__dict__.update(d)
        n = int(d["_n"])
        cap = max(n, 3)
        self._mm, self._P = _new_storage(cap)
        self._P[:n, :n] = d["_P"][:n, :n]
        self._x = np.zeros(cap)
        self._x[:n] = d["_x"][:n]

    # ---- checks and copies -------------------------------------------------------------
    def check(self, tol: float = 1e-9) -> None:
        """Raise :class:`CovarianceError` unless the covariance is finite, symmetric and
        positive semi-definite (up to ``tol`` relative to its scale)."""
        P = self.cov
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(self.mean))):
            raise NonFiniteError("state mean or covariance holds non-finite values")
        scale = max(1.0, float(np.max(np.abs(np.diag(P)))))
        if np.max(np.abs(P - P.T)) > tol * scale:
            raise CovarianceError("state covariance is not symmetric")
        if np.min(np.linalg.eigvalsh(P)) < -tol * scale:
            raise CovarianceError("state covariance is not positive semi-definite")

    def snapshot(self) -> State:
        """A deep copy with compact storage."""
        s = State.__new__(State)
        n = self._n
        s._take_arrays(self._x[:n].copy(), self.cov.copy())
        s._entities = copy.deepcopy(self._entities)
        s._next_id = self._next_id
        s._angles = None
        s.reallocations = 0
        return s
