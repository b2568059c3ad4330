"""Stages of the CML step and the decisions they return.

``Cml.step`` runs three kinds of stage -- an :class:`Associator`, an :class:`Initializer`
and any number of :class:`FrontEnd` objects -- and is the only writer of the filter state.
A stage receives a :class:`StepView`: read access to the state (:class:`StateView`: means
and covariances as read-only arrays, the entities, marginals), the EKF's linearization
points, the step index and time, the feature types of the run and, in a simulation, the
truth. It returns what it decided:

- an associator: a :class:`~cmlkernel.association.base.Hypothesis` (the pairings);
- a front end: the hypothesis it keeps (it may refuse pairings) and the features it
  removes (:class:`Removal`);
- an initializer: a generator of decisions -- :class:`NewFeature` (an initialization,
  with the :class:`BatchPairing` measurements to update the new feature with at once),
  :class:`NewTrajectoryState` (a copy of the robot pose for measurements that wait) and
  :class:`Removal`. ``Cml`` applies each decision before asking for the next, and sends
  back the id of the entity it created (``fid = yield NewFeature(...)``), so a later
  decision of the same step sees the state the earlier ones left.

The view has no method that changes the state: the arrays it hands out are read-only
and it holds no reference a stage is meant to write through.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Hashable, Iterable, Iterator, Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING, Protocol, TypeVar, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from cmlkernel.feature import FeatureType, Initialization
from cmlkernel.state import Entity, EntityKind, State
from cmlkernel.types import Measurement, Pairing

if TYPE_CHECKING:
    from cmlkernel.association.base import Hypothesis
    from cmlkernel.delayed import BufferView, Candidate
    from cmlkernel.ekf import Ekf, Linearization, Linearized

Array = NDArray[np.float64]


def _read_only(a: Array) -> Array:
    v: Array = a.view()
    v.flags.writeable = False
    return v


# ---------------------------------------------------------------------------------------
# what a stage reads
# ---------------------------------------------------------------------------------------
class StateReader(Protocol):
    """Read access to an SPMap state (what :class:`~cmlkernel.state.State` and
    :class:`StateView` both give)."""

    @property
    def n(self) -> int: ...
    @property
    def mean(self) -> Array: ...
    @property
    def cov(self) -> Array: ...
    @property
    def robot(self) -> Array: ...
    @property
    def angle_indices(self) -> NDArray[np.intp]: ...
    def entity(self, eid: int) -> Entity: ...
    def __contains__(self, eid: object) -> bool: ...
    def __iter__(self) -> Iterator[Entity]: ...
    def __len__(self) -> int: ...
    def entities(self, kind: EntityKind | None = None) -> list[Entity]: ...
    def features(self) -> list[Entity]: ...
    def poses(self) -> list[Entity]: ...
    def slice(self, eid: int) -> slice: ...
    def x(self, eid: int) -> Array: ...
    def indices(self, ids: Iterable[int]) -> NDArray[np.intp]: ...
    def marginal(self, ids: Iterable[int]) -> tuple[Array, Array]: ...
    @property
    def next_id(self) -> int: ...
    @property
    def layout_version(self) -> int: ...
    @property
    def cov_writes(self) -> int: ...
    @property
    def entity_map(self) -> Mapping[int, Entity]: ...
    @property
    def token(self) -> object: ...
    @property
    def robot_cov(self) -> Array: ...
    def cov_at(self, rows: object, cols: object) -> Array: ...
    def cov_block(self, idx: object) -> Array: ...
    def cov_rows(self, idx: object) -> Array: ...


@runtime_checkable
class FilterReader(Protocol):
    """What association reads of a filter: the state, where Jacobians are evaluated, and
    the innovation covariance of a linearization (:class:`~cmlkernel.ekf.Ekf` and
    :class:`StepView` both give it)."""

    @property
    def state(self) -> StateReader: ...
    @property
    def linearization(self) -> Linearization: ...
    def lin_point(self, ent: Entity) -> Array: ...
    def linearize(self, pairings: Sequence[Pairing]) -> Linearized: ...
    def innovation_covariance(self, lin: Linearized) -> tuple[Array, Array]: ...
    def innovation_cov(self, lin: Linearized) -> Array: ...


class StateView:
    """Read-only view of a :class:`~cmlkernel.state.State`: the same read accessors, the
    arrays (mean ``(n,)``, covariance ``(n, n)``, blocks) as read-only numpy views, no
    method that adds, removes or changes anything. Entity records are the state's own
    (stable ids, kinds, extents): read them, never assign to them."""

    __slots__ = ("_s",)

    def __init__(self, state: State):
        self._s = state

    @property
    def n(self) -> int:
        return self._s.n

    @property
    def next_id(self) -> int:
        """The id the next added entity gets."""
        return self._s.next_id

    @property
    def mean(self) -> Array:
        return _read_only(self._s.mean)

    @property
    def cov(self) -> Array:
        return self._s.cov_read()

    @property
    def robot(self) -> Array:
        return _read_only(self._s.robot)

    @property
    def angle_indices(self) -> NDArray[np.intp]:
        out: NDArray[np.intp] = self._s.angle_indices.copy()
        return out

    def entity(self, eid: int) -> Entity:
        return self._s.entity(eid)

    def __contains__(self, eid: object) -> bool:
        return eid in self._s

    def __iter__(self) -> Iterator[Entity]:
        return iter(self._s)

    def __len__(self) -> int:
        return len(self._s)

    def entities(self, kind: EntityKind | None = None) -> list[Entity]:
        return self._s.entities(kind)

    def features(self) -> list[Entity]:
        return self._s.features()

    def poses(self) -> list[Entity]:
        return self._s.poses()

    def slice(self, eid: int) -> slice:
        return self._s.slice(eid)

    def x(self, eid: int) -> Array:
        return _read_only(self._s.x(eid))

    def indices(self, ids: Iterable[int]) -> NDArray[np.intp]:
        return self._s.indices(ids)

    def marginal(self, ids: Iterable[int]) -> tuple[Array, Array]:
        return self._s.marginal(ids)

    @property
    def layout_version(self) -> int:
        return self._s.layout_version

    @property
    def cov_writes(self) -> int:
        return self._s.cov_writes

    @property
    def entity_map(self) -> Mapping[int, Entity]:
        return MappingProxyType(self._s.entity_map)

    @property
    def token(self) -> object:
        return self._s.token

    @property
    def robot_cov(self) -> Array:
        return self._s.robot_cov  # a copy

    def cov_at(self, rows: object, cols: object) -> Array:
        return self._s.cov_at(rows, cols)  # fancy indexing: a copy

    def cov_block(self, idx: object) -> Array:
        return self._s.cov_block(idx)  # a copy

    def cov_rows(self, idx: object) -> Array:
        return self._s.cov_rows(idx)  # a copy


@dataclass(frozen=True)
class StepTruth:
    """What a simulation knows at a step: the true robot pose before and after the motion,
    and the true state of a mapped feature (by its label) or None."""

    pose_before: Array
    pose: Array
    feature: Callable[[Entity], Array | None]


class StepView:
    """What a stage reads at one step (see the module): :attr:`state`, the linearization
    points of the EKF (:meth:`lin_point`, :meth:`linearize`, :meth:`innovation_covariance`),
    :attr:`step`, :attr:`time`, :attr:`truth` (simulations only) and the run's feature
    types (:meth:`feature_type`, :meth:`feature_type_for`).

    Built by ``Cml`` (:meth:`cmlkernel.pipeline.Cml.view`); it reads the live filter, so
    a decision applied during the step shows in it at once.
    """

    __slots__ = ("_ekf", "_state", "_step", "_time", "_truth", "_types")

    def __init__(self, ekf: Ekf, step: int, time: float, truth: StepTruth | None,
                 types: FeatureTypeSource):
        self._ekf = ekf
        self._state = StateView(ekf.state)
        self._step = step
        self._time = time
        self._truth = truth
        self._types = types

    @property
    def state(self) -> StateView:
        return self._state

    @property
    def step(self) -> int:
        """Index of the current step (1 at the first)."""
        return self._step

    @property
    def time(self) -> float:
        """Time of the current step (s)."""
        return self._time

    @property
    def truth(self) -> StepTruth | None:
        """The truth of a simulated step, else None."""
        return self._truth

    @property
    def linearization(self) -> Linearization:
        return self._ekf.linearization

    def lin_point(self, ent: Entity) -> Array:
        """Where the EKF evaluates Jacobians of ``ent`` (estimate, first estimate or truth)."""
        return _read_only(np.asarray(self._ekf.lin_point(ent), dtype=float))

    def linearize(self, pairings: Sequence[Pairing]) -> Linearized:
        """:meth:`cmlkernel.ekf.Ekf.linearize` (innovations and block-sparse Jacobian)."""
        return self._ekf.linearize(pairings)

    def innovation_covariance(self, lin: Linearized) -> tuple[Array, Array]:
        """``P H^T`` ``(n, M)`` and ``S`` ``(M, M)`` (fresh arrays)."""
        return self._ekf.innovation_covariance(lin)

    def innovation_cov(self, lin: Linearized) -> Array:
        """``S`` ``(M, M)`` alone, from the covariance block over the touched columns
        (a fresh array)."""
        return self._ekf.innovation_cov(lin)

    def feature_type(self, name: str) -> FeatureType:
        """The run's instance of the feature type ``name``."""
        return self._types.get(name)

    def feature_type_for(self, kind: Hashable) -> FeatureType:
        """The feature type new features of measurement ``kind`` get in this run."""
        return self._types.for_kind(kind)


class FeatureTypeSource(Protocol):
    """The feature-type instances of one run (:class:`cmlkernel.feature.FeatureTypes`)."""

    def get(self, name: str) -> FeatureType: ...
    def for_kind(self, kind: Hashable) -> FeatureType: ...


# ---------------------------------------------------------------------------------------
# what a stage decides
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BatchPairing:
    """A measurement of a new feature, taken from pose entity ``pose_id`` (None: the
    robot), to update the feature with right after it is added (delayed mapping's batch
    update)."""

    measurement: Measurement
    pose_id: int | None


@dataclass(frozen=True)
class NewFeature:
    """Add a feature.

    Attributes:
        feature_type: its type.
        initialization: state and inverse-model Jacobians; ``G_poses[i]`` refers to
            ``pose_ids[i]``.
        measurements: the measurements it is initialized from (one per pose id).
        pose_ids: the pose entities they were taken from (``ROBOT_ID`` or trajectory
            states).
        info: entity info to store (how and when it was initialized).
        batch: further measurements of the feature for one joint update after adding it.
        iterations: linearizations of that update (iterated EKF; 1: the plain update).
        start: the first linearization point of the new feature in that update (a
            refined estimate), or None: its initial state.
    """

    feature_type: FeatureType
    initialization: Initialization
    measurements: tuple[Measurement, ...]
    pose_ids: tuple[int, ...]
    info: Mapping[str, object] | None = None
    batch: tuple[BatchPairing, ...] = ()
    iterations: int = 1
    start: Array | None = None


@dataclass(frozen=True)
class NewTrajectoryState:
    """Add a trajectory state: a copy of the robot pose (``P_tt = P_rr``, ``P_t* = P_r*``),
    for measurements buffered until their feature can be initialized."""


@dataclass(frozen=True)
class Removal:
    """Remove (marginalize) the entities ``ids``; ``reason`` names why (diagnostics)."""

    ids: tuple[int, ...]
    reason: str = ""


#: one decision of an initializer
Decision = NewFeature | NewTrajectoryState | Removal

R = TypeVar("R")
#: a stage's decisions, one at a time; ``Cml`` sends back the id of the entity each
#: created (None for a removal) and takes the generator's return value as its result
Decisions = Generator[Decision, int | None, R]


# ---------------------------------------------------------------------------------------
# the stages
# ---------------------------------------------------------------------------------------
@runtime_checkable
class Associator(Protocol):
    """Pairs measurements with mapped features (returns a
    :class:`~cmlkernel.association.base.Hypothesis`)."""

    def associate(
        self,
        ekf: FilterReader,
        measurements: Sequence[Measurement],
        candidates: Sequence[int] | None = None,
    ) -> Hypothesis:
        """Pair ``measurements`` (taken from the current robot pose) with features of
        ``ekf.state``; ``candidates`` restricts the feature ids considered."""
        ...


@runtime_checkable
class Initializer(Protocol):
    """Turns measurements that paired with nothing into new features."""

    @property
    def buffers_ambiguous(self) -> bool:
        """Whether it uses also the unpaired measurements that gate with a mapped feature
        (they may come from a new feature: delayed mapping); a wrapper that filters
        measurements for it reads this."""
        ...

    def decide(self, view: StepView, measurements: Sequence[Measurement],
               unpaired: Sequence[int], gated: AbstractSet[int]) -> Decisions[list[int]]:
        """Decisions for this step's measurements that paired with nothing (indices
        ``unpaired``; ``gated``: those of them inside some feature's gate); returns the
        ids of the features it created."""
        ...

    def prune(self, view: StepView) -> Removal | None:
        """Entities nobody needs any more (released trajectory states), after the step's
        initialization."""
        ...


@runtime_checkable
class FrontEnd(Protocol):
    """A sensor's part in the step, given to ``Cml`` at construction.

    ``groups_measurements``: the front end groups buffered measurements into candidate
    features (:meth:`candidates`; needs ``initialization: delayed``, and turns the
    delayed initializer's ``grouping: auto`` into ``external``).
    """

    groups_measurements: bool

    def review(self, view: StepView, measurements: Sequence[Measurement],
               hypothesis: Hypothesis) -> Hypothesis:
        """The association's hypothesis with the pairings this sensor refuses undone."""
        ...

    def removals(self, view: StepView) -> Removal | None:
        """Features this sensor's evidence rules out, before the step's initialization."""
        ...

    def candidates(self, view: StepView, buffer: BufferView,
                   fresh: Sequence[int]) -> Iterable[Candidate]:
        """Candidate new features from buffered measurements (``fresh``: ids buffered at
        this step)."""
        ...


__all__ = [
    "Associator", "BatchPairing", "Decision", "Decisions", "FeatureTypeSource",
    "FilterReader", "FrontEnd", "Initializer", "NewFeature", "NewTrajectoryState", "Removal",
    "StateReader", "StateView", "StepTruth", "StepView",
]
