"""SPMap-style stochastic state: one mean vector and one covariance matrix.

The state holds the robot pose (always entity 0 at offset 0), past trajectory poses and
features of any registered type. Each entity has a stable integer id, a kind, a type name
(features) and a contiguous slice of the mean. Adding an entity augments the state from an
initialization function with its Jacobians (paper 001, section 4, equations 5-6, and the
trajectory-state expansion that follows), keeping every cross-covariance; removing an
entity marginalizes it (drops its rows and columns) and compacts the storage.

Storage is preallocated and doubles when full, so adding an entity copies the covariance
only O(log n) times over a run.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import blas

from cmlkernel import geometry as geo
from cmlkernel.errors import CovarianceError, NonFiniteError, ShapeError, UnknownEntityError
from cmlkernel.feature import FeatureType, get_feature_type
from cmlkernel.linalg import symmetrized

Array = NDArray[np.float64]

ROBOT_ID = 0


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
        capacity: initial storage size (grows by a quarter, at least 16: the storage's
            padding is work for :meth:`subtract_outer`).
    """

    def __init__(self, robot_pose: Array, robot_cov: Array, capacity: int = 64):
        pose = _check_array(robot_pose, (3,), "robot_pose")
        cov = _check_array(robot_cov, (3, 3), "robot_cov")
        if not np.allclose(cov, cov.T) or np.min(np.linalg.eigvalsh(cov)) < -1e-12:
            raise CovarianceError("robot_cov is not symmetric positive semi-definite")
        cap = max(int(capacity), 3)
        self._x = np.zeros(cap)
        self._P = np.zeros((cap, cap))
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
    def capacity(self) -> int:
        return self._x.size

    @property
    def mean(self) -> Array:
        """View ``(n,)`` of the mean (writes go to the state)."""
        return self._x[: self._n]

    @property
    def cov(self) -> Array:
        """View ``(n, n)`` of the covariance (writes go to the state)."""
        return self._P[: self._n, : self._n]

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
        return self._x[idx].copy(), self._P[np.ix_(idx, idx)].copy()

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

    def subtract_outer(self, W: Array, block: int = 192) -> None:
        """``P -= W W^T`` in place, ``W`` ``(n, M)`` (the EKF's covariance update).

        Up to ``block`` states numpy forms ``W W^T`` as a symmetric rank-M product, exactly
        symmetric. Beyond, by blocks of storage rows: a block of whole rows of the storage
        is contiguous memory, and numpy's in-place arithmetic runs 2-3x faster on that than
        on the strided ``(n, n)`` view. The product is taken against ``W`` padded with zero
        rows to the storage width, so the padding columns are left as they are; entries
        ``(i, j)`` and ``(j, i)`` come from different product tiles and agree to round-off
        (1e-16 relative per update; :meth:`check` allows 1e-9). No ``n x n`` temporary is
        held.
        """
        n = self._n
        if W.shape[0] != n:
            raise ShapeError(f"W must have {n} rows, got {W.shape}")
        if n <= block:
            self.cov[:] -= W @ W.T
            return
        rows = self._P[:n]  # (n, capacity), C-contiguous
        Wp = np.zeros((rows.shape[1], W.shape[1]), order="F")
        Wp[:n] = W
        Wb = np.ascontiguousarray(W)
        for r in range(0, n, block):
            # the block's transpose is Fortran-ordered: BLAS updates it in place,
            # rows^T -= Wp W_r^T (no temporary)
            c = rows[r : r + block].T
            out = blas.dgemm(-1.0, Wp, Wb[r : r + block], beta=1.0, c=c, trans_b=1,
                             overwrite_c=1)
            if out is not c and not np.shares_memory(out, c):  # pragma: no cover
                c[...] = out

    # ---- augmentation ------------------------------------------------------------------
    def _reserve(self, extra: int) -> None:
        need = self._n + extra
        if need <= self.capacity:
            return
        cap = max(self.capacity + max(self.capacity // 4, 16), need)
        x = np.zeros(cap)
        P = np.zeros((cap, cap))
        x[: self._n] = self._x[: self._n]
        P[: self._n, : self._n] = self._P[: self._n, : self._n]
        self._x, self._P = x, P
        self.reallocations += 1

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
            cross += G @ P[e.slice, :n]
        block = N.copy()
        for e, G in blocks:
            block += cross[:, e.slice] @ G.T
        block = symmetrized(block)
        P[n : n + d, :n] = cross
        P[:n, n : n + d] = cross.T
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
        robot.first_estimate = self._x[:3].copy()
        self._angles = None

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
        s._x = mean
        s._P = cov
        s._n = n
        s._entities = {e.id: e for e in sorted(entities, key=lambda e: e.offset)}
        if s._entities.get(ROBOT_ID) is None or s._entities[ROBOT_ID].offset != 0:
            raise ShapeError("the robot entity must be at offset 0")
        if sum(e.dim for e in s._entities.values()) != n:
            raise ShapeError(f"the entities' blocks do not cover the {n} states")
        s._next_id = next_id
        s._angles = None
        s.reallocations = 0
        return s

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
        s._x = self._x[:n].copy()
        s._P = self._P[:n, :n].copy()
        s._n = n
        s._entities = copy.deepcopy(self._entities)
        s._next_id = self._next_id
        s._angles = None
        s.reallocations = 0
        return s
