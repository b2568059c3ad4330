"""The CML loop: ``Cml.step`` predicts, associates, updates, initializes and prunes.

The pipeline owns the state, the EKF, the associator, the initializer and the front ends,
and records what it did (:mod:`cmlkernel.record`). It is the only writer of the state: the
stages read a :class:`~cmlkernel.stages.StepView` and return decisions, which it applies
(:mod:`cmlkernel.stages`). It knows no concrete feature type or sensor: measurements
arrive already extracted by a front end, and the feature types are the pipeline's own
instances, built from ``filter.feature_types`` (:class:`~cmlkernel.feature.FeatureTypes`).
"""

from __future__ import annotations

import time
from collections.abc import Hashable, Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numpy as np
from numpy.typing import NDArray

from cmlkernel import association
from cmlkernel import geometry as geo
from cmlkernel.association import AssociationConfig
from cmlkernel.config import require
from cmlkernel.delayed import DelayedConfig, iterated_update, multi_view_solutions
from cmlkernel.deletion import DeletionConfig, FeatureDeletion
from cmlkernel.ekf import Ekf, Linearization, UpdateResult, motion_increment
from cmlkernel.errors import ConfigError
from cmlkernel.feature import FeatureType, FeatureTypes, Initialization, get_feature_type
from cmlkernel.health import check_health
from cmlkernel.record import (
    RecordedFeature,
    RecordedInit,
    RecordedMeasurement,
    RecordedPairing,
    RunRecord,
    StepRecord,
)
from cmlkernel.stages import (
    Associator,
    Decision,
    Decisions,
    FrontEnd,
    Initializer,
    NewFeature,
    NewTrajectoryState,
    Removal,
    StepView,
)
from cmlkernel.stages import StepTruth as StepTruth  # where it was first defined
from cmlkernel.state import ROBOT_ID, Entity, EntityKind, State
from cmlkernel.submaps import LocalMaps, SubmapConfig
from cmlkernel.transient import TransientConfig, confirming
from cmlkernel.types import Measurement, Motion, Pairing

if TYPE_CHECKING:
    from cmlkernel.delayed import CandidateSource

Array = NDArray[np.float64]
R = TypeVar("R")


@unique
class InitializationMode(str, Enum):
    IMMEDIATE = "immediate"  #: a new feature from one unpaired measurement
    DELAYED = "delayed"  #: buffered measurements, multi-view initialization (paper 001 s.4)


@dataclass
class FilterConfig:
    """Filter options (the scenario's ``filter`` key).

    Attributes:
        linearization: ``standard``, ``ideal`` (simulation only) or ``fej``.
        association: ``known`` (by label), ``nn``, ``scnn`` or ``jcbb``.
        association_options: options of the associator (gate probability, budgets, ...;
            :class:`~cmlkernel.association.AssociationConfig`).
        initialization: ``immediate`` or ``delayed``.
        joseph: Joseph-form covariance update.
        feature_types: feature type name -> its options (``{line: {overlap_tolerance:
            0.3}, region: {gate: {lambda_th: 0.06}}}``; :meth:`FeatureType.from_options`);
            every pipeline builds its own instances from them
            (:class:`~cmlkernel.feature.FeatureTypes`).
        new_features: measurement kind -> the feature type name new features of that
            kind get (default: the type declared for the kind,
            :func:`~cmlkernel.feature.default_feature_type`).
        initial_sigma_xy: std of the initial robot position (m).
        initial_sigma_theta_deg: std of the initial heading (deg).
        delayed: delayed-mapping options (:class:`~cmlkernel.delayed.DelayedConfig`).
        submaps: local maps and map joining (:class:`~cmlkernel.submaps.SubmapConfig`);
            None: one map for the whole run.
        transient: when given, new features are mapped only once seen static over several
            views (:class:`~cmlkernel.transient.TransientConfig`; people are kept out).
        deletion: deletion of features predicted in view and not paired
            (:class:`~cmlkernel.deletion.DeletionConfig`; off by default).
        check_health: after every step, check that the covariance is symmetric positive
            definite and the mean finite (:func:`cmlkernel.health.check_health`; raises
            naming the step).
    """

    linearization: Linearization = Linearization.STANDARD
    association: str = "known"
    association_options: AssociationConfig = field(default_factory=AssociationConfig)
    initialization: InitializationMode = InitializationMode.IMMEDIATE
    joseph: bool = False
    feature_types: dict[str, dict[str, Any]] = field(default_factory=dict)
    new_features: dict[str, str] = field(default_factory=dict)
    initial_sigma_xy: float = 0.0
    initial_sigma_theta_deg: float = 0.0
    delayed: DelayedConfig = field(default_factory=DelayedConfig)
    submaps: SubmapConfig | None = None
    transient: TransientConfig | None = None
    deletion: DeletionConfig = field(default_factory=DeletionConfig)
    check_health: bool = False

    def __post_init__(self) -> None:
        # options built in code may be given as strings: coerce, naming the key when bad
        for key, enum in (("linearization", Linearization), ("initialization", InitializationMode)):
            value = getattr(self, key)
            try:
                setattr(self, key, enum(value))
            except ValueError:
                allowed = ", ".join(m.value for m in enum)
                require(False, key, f"must be one of {allowed}; got {value!r}")
        require(self.association in ("known", "nn", "scnn", "jcbb"), "association",
                f"must be one of known, nn, scnn, jcbb; got {self.association!r}")
        for name, options in self.feature_types.items():
            require(options is None or isinstance(options, Mapping), f"feature_types.{name}",
                    "must be a mapping of the type's options (a measurement kind's type "
                    f"for new features goes in new_features: {{KIND: NAME}}); got {options!r}")
        self.feature_type_set()  # every type name and option checked before a run
        require(self.initial_sigma_xy >= 0, "initial_sigma_xy", "must be >= 0")
        require(self.initial_sigma_theta_deg >= 0, "initial_sigma_theta_deg", "must be >= 0")
        require(self.initialization != InitializationMode.DELAYED or self.delayed.window >= 1,
                "delayed.window", "must be >= 1 with initialization: delayed")
        if self.submaps is not None:
            # trajectory states and ideal Jacobians do not cross a local map's base
            require(self.initialization is InitializationMode.IMMEDIATE, "submaps",
                    "local maps need initialization: immediate")
            require(self.linearization is not Linearization.IDEAL, "submaps",
                    "local maps cannot use linearization: ideal")

    def feature_type_set(self) -> FeatureTypes:
        """New feature-type instances built from ``feature_types`` and ``new_features``."""
        return FeatureTypes(self.feature_types, self.new_features, key="")

    def initial_cov(self) -> Array:
        s = self.initial_sigma_xy
        t = np.deg2rad(self.initial_sigma_theta_deg)
        return np.diag([s * s, s * s, t * t])


@dataclass
class StepReport:
    """Diagnostics of one step.

    ``pairings`` are the association's; ``batch_pairings`` the ones an initializer updated
    with after it (delayed mapping pairs buffered measurements with each new feature).
    """

    step: int
    time: float
    n_measurements: int
    pairings: tuple[Pairing, ...]
    new_features: tuple[int, ...]
    update: UpdateResult | None
    hypothesis: Any
    timings_ms: dict[str, float]
    batch_pairings: tuple[Pairing, ...] = ()


class Cml:
    """Concurrent mapping and localization with an EKF on an SPMap state.

    ``Cml`` is the only writer of its state: the stages (:mod:`cmlkernel.stages`) read a
    :class:`~cmlkernel.stages.StepView` and return decisions, which :meth:`step` applies.

    Args:
        config: filter options.
        initial_pose: the robot's starting pose ``(3,)``; the map frame.
        initial_cov: its covariance ``(3, 3)`` (default from the config).
        associator: an :class:`~cmlkernel.stages.Associator` (default from
            ``config.association``).
        initializer: an :class:`~cmlkernel.stages.Initializer` (default from
            ``config.initialization``, with the candidate sources of ``front_ends``).
        front_ends: the sensors' :class:`~cmlkernel.stages.FrontEnd` stages (a sonar
            ring's grouping and free-space test), in the order they run.
        record: keep a :class:`RunRecord` of the run.

    Raises:
        ConfigError: a front end groups measurements and the initialization is not
            delayed (key ``filter.initialization``).
    """

    def __init__(
        self,
        config: FilterConfig | None = None,
        initial_pose: Array | None = None,
        initial_cov: Array | None = None,
        *,
        associator: Associator | None = None,
        initializer: Initializer | None = None,
        front_ends: Sequence[FrontEnd] = (),
        record: bool = True,
    ):
        self.config = config or FilterConfig()
        pose = np.zeros(3) if initial_pose is None else np.asarray(initial_pose, dtype=float)
        cov = self.config.initial_cov() if initial_cov is None else np.asarray(initial_cov, float)
        self.state = State(pose, cov)
        self._truth: StepTruth | None = None
        self.ekf = Ekf(self.state, self.config.linearization, self.config.joseph,
                       truth=self._true_block)
        #: this pipeline's feature-type instances (from ``config.feature_types``)
        self.types = self.config.feature_type_set()
        self.front_ends: tuple[FrontEnd, ...] = tuple(front_ends)
        grouping = [fe for fe in self.front_ends if fe.groups_measurements]
        if grouping and initializer is None \
                and self.config.initialization is not InitializationMode.DELAYED:
            raise ConfigError("a front end that groups measurements over several robot "
                              "positions needs initialization: delayed",
                              key="filter.initialization")
        self.associator: Associator = (associator if associator is not None
                                       else make_associator(self.config))
        self.initializer: Initializer = (
            initializer if initializer is not None
            else make_initializer(self.config, [fe.candidates for fe in grouping]))
        self.deletion = FeatureDeletion(self.config.deletion)
        self.step_index = 0
        self.time = 0.0
        self.record = RunRecord(pose.tolist(), cov.tolist()) if record else None
        self._step_record: StepRecord | None = None
        #: the pairings of this step's new features (their batch updates)
        self._batch: list[Pairing] = []
        #: finished local maps and their joining (None: one map for the whole run)
        self.local_maps = (LocalMaps(self.config.submaps) if self.config.submaps is not None
                           else None)

    # ---- the algorithm ---------------------------------------------------------------
    def step(
        self,
        motion: Motion | None,
        measurements: Sequence[Measurement] = (),
        truth: StepTruth | None = None,
        time_s: float | None = None,
    ) -> StepReport:
        """One filter cycle for a motion increment and the measurements taken after it."""
        self.step_index += 1
        self.time = time_s if time_s is not None else self.time
        self._truth = truth
        self._begin_record(motion, truth)
        t = _Timer()
        # 0. local maps: at a bound, keep the local map and start the next at the robot
        if self.local_maps is not None and self.local_maps.full(self.state):
            self.local_maps.close(self.state)
            self.ekf.reset_priors()
        # 1. predict: compound the motion onto the robot (robot rows/columns only)
        if motion is not None:
            self.ekf.predict(motion, None if truth is None else truth.pose_before)
        else:
            self.ekf.mark_prior()
        t.lap("predict")
        view = self.view()
        # 2. associate: pair measurements with map features (a front end may refuse some)
        hyp = self.associator.associate(view, measurements)
        for fe in self.front_ends:
            hyp = fe.review(view, measurements, hyp)
        t.lap("associate")
        # 3. update: one joint EKF update with every pairing, then the features' extents
        result = self.update(hyp.pairings) if hyp.pairings else None
        t.lap("update")
        # 4. initialize: new features from measurements that paired with nothing
        for fe in self.front_ends:
            self._remove(fe.removals(view))
        self._batch = []
        new = self.apply(self.initializer.decide(view, measurements, hyp.unpaired, hyp.gated))
        batch = tuple(self._batch)
        t.lap("initialize")
        # 5. prune: release what nobody needs any more (trajectory states, ...)
        self._remove(self.initializer.prune(view))
        # 6. delete: features predicted in view and missed too many times in a row
        paired = {p.feature_id for p in (*hyp.pairings, *batch)}
        self.state.remove(*self.deletion.decide(view.state, measurements, paired, new))
        t.lap("prune")
        if self.config.check_health:
            check_health(self.state, self.step_index)
        self._end_record()
        return StepReport(self.step_index, self.time, len(measurements), tuple(hyp.pairings),
                          tuple(new), result, hyp, t.laps, batch)

    # ---- stages and their decisions ---------------------------------------------------
    def view(self) -> StepView:
        """What a stage reads at this step: the state (read-only), the linearization
        points, the step, the time and the truth of a simulated step."""
        return StepView(self.ekf, self.step_index, self.time, self._truth, self.types)

    def apply(self, decisions: Decisions[R]) -> R:
        """Apply a stage's decisions in order, sending back the id of the entity each
        created (see :mod:`cmlkernel.stages`); returns the stage's result."""
        try:
            decision = next(decisions)
            while True:
                decision = decisions.send(self.apply_decision(decision))
        except StopIteration as stop:
            return cast(R, stop.value)

    def apply_decision(self, d: Decision | None) -> int | None:
        """Apply one decision: add a feature (and batch-update it) or a trajectory state,
        or remove entities; returns the id of the entity created (None otherwise)."""
        if d is None:
            return None
        if isinstance(d, NewFeature):
            fid = self.add_feature(d.feature_type, d.initialization, d.measurements,
                                   d.pose_ids, info=dict(d.info) if d.info else None)
            if d.batch:
                pairings = [Pairing(b.measurement, fid, b.pose_id) for b in d.batch]
                self.update(pairings, iterations=d.iterations,
                            start=None if d.start is None else {fid: d.start})
                self._batch.extend(pairings)
            return fid
        if isinstance(d, NewTrajectoryState):
            pid = self.state.add_pose_copy(step=self.step_index, time=self.time)
            if self._truth is not None:  # for ideal linearization in simulations
                self.state.entity(pid).info["truth"] = np.array(self._truth.pose, dtype=float)
            return pid
        self._remove(d)
        return None

    def _remove(self, removal: Removal | None) -> None:
        if removal is not None and removal.ids:
            self.state.remove(*removal.ids)

    def update(
        self,
        pairings: Sequence[Pairing],
        *,
        iterations: int = 1,
        start: Mapping[int, Array] | None = None,
    ) -> UpdateResult:
        """Joint EKF update with ``pairings``, then each paired feature's extent.
        ``iterations > 1``: the iterated update of delayed mapping's batch update
        (:func:`cmlkernel.delayed.iterated_update`, first linearized at ``start`` for the
        entities it names)."""
        result = (iterated_update(self.ekf, pairings, iterations, start=start)
                  if iterations > 1 else self.ekf.update(pairings))
        s = self.state
        for p in pairings:
            ent = s.entity(p.feature_id)
            ft = ent.feature_type()
            pose = s.x(ROBOT_ID if p.pose_id is None else p.pose_id)
            sensor_pose = geo.compose(pose, p.measurement.sensor)
            ent.extent = ft.update_extent(ent.extent, s.x(ent.id), p.measurement, sensor_pose)
            ent.info["observations"] = ent.info.get("observations", 0) + 1
        if self._step_record is not None:
            rec = self._step_record
            for p in pairings:
                rec.pairings.append(RecordedPairing(RecordedMeasurement.of(p.measurement),
                                                    p.feature_id, p.pose_id,
                                                    s.entity(p.feature_id).label))
                if p.pose_id is not None:
                    rec.pose_steps[p.pose_id] = s.entity(p.pose_id).created
        return result

    def feature_type_for(self, kind: Hashable) -> FeatureType:
        """The feature type new features of measurement ``kind`` get (this pipeline's
        instance)."""
        return self.types.for_kind(kind)

    def add_feature(
        self,
        ftype: FeatureType,
        init: Initialization,
        measurements: Sequence[Measurement],
        pose_ids: Sequence[int],
        info: dict[str, Any] | None = None,
    ) -> int:
        """Augment the state with a feature from an :class:`~cmlkernel.feature.Initialization`
        whose ``G_poses`` refer to the pose entities ``pose_ids`` (robot or trajectory)."""
        s = self.state
        if self.ekf.linearization is Linearization.IDEAL:
            init = self._ideal_initialization(ftype, init, measurements, pose_ids)
        jac: dict[int, Array] = {}
        for pid, G in zip(pose_ids, init.G_poses):
            jac[pid] = jac[pid] + G if pid in jac else G
        first = measurements[0]
        pose0 = s.x(pose_ids[0])
        sensor_pose = geo.compose(pose0, first.sensor)
        x = ftype.wrap_state(np.array(init.x, dtype=float))
        extent = ftype.new_extent(x, first, sensor_pose)
        for m, pid in zip(measurements[1:], pose_ids[1:]):
            extent = ftype.update_extent(extent, x, m, geo.compose(s.x(pid), m.sensor))
        label = next((m.label for m in measurements if m.label is not None), None)
        fid = s.add(EntityKind.FEATURE, x, jac, init.noise_covariance(measurements),
                    ftype=ftype, extent=extent, label=label, step=self.step_index,
                    state_angles=ftype.state_angles, info=info)
        if self._step_record is not None:
            steps = [self.step_index if pid == ROBOT_ID else s.entity(pid).created
                     for pid in pose_ids]
            self._step_record.inits.append(RecordedInit(
                fid, ftype.name, x.tolist(), [RecordedMeasurement.of(m) for m in measurements],
                steps))
        return fid

    def _ideal_initialization(
        self,
        ftype: FeatureType,
        init: Initialization,
        measurements: Sequence[Measurement],
        pose_ids: Sequence[int],
    ) -> Initialization:
        """``ideal`` linearization: the initialization Jacobians (G_x, G_z) re-evaluated at
        the true poses, the new feature's mean kept from the estimate.

        The ideal EKF of Huang, Mourikis & Roumeliotis (2010, section 3) evaluates every
        Jacobian at the true state; initialization Jacobians at the estimate would give
        the new feature a cross-covariance with the robot that is linearized elsewhere than
        all its later updates, and the ideal filter drifts optimistic. Of several
        multi-view solutions at the true poses (two range circles meet twice) the one
        nearest the estimate, on its branch. Unchanged when a true pose is unknown.
        """
        truths = [self._true_block(self.state.entity(pid)) for pid in pose_ids]
        if any(t is None for t in truths):
            return init
        poses = np.asarray(truths, dtype=float).reshape(-1, 3)
        if len(measurements) == 1:
            at_truth = ftype.initialize(poses[0], measurements[0])
        else:  # of several solutions (two circles meet twice), the estimate's branch
            sols = multi_view_solutions(ftype, poses, measurements)
            at_truth = min(sols, key=lambda a: float(np.sum(ftype.wrap_state(
                np.asarray(a.x, dtype=float) - init.x) ** 2))) if sols else None
        if at_truth is None or len(at_truth.G_poses) != len(init.G_poses):
            return init
        return Initialization(init.x, at_truth.G_poses, at_truth.G_measurements)

    # ---- truth and records -----------------------------------------------------------
    def _true_block(self, ent: Entity) -> Array | None:
        truth = self._truth
        if truth is None:
            return None
        if ent.kind is EntityKind.ROBOT:
            return truth.pose
        if ent.kind is EntityKind.POSE:
            return ent.info.get("truth")
        return truth.feature(ent)

    def _begin_record(self, motion: Motion | None, truth: StepTruth | None) -> None:
        if self.record is None:
            return
        if motion is not None:
            u, Q = motion_increment(motion)
            delta, cov = u.tolist(), Q.tolist()
        else:
            delta = cov = None
        self._step_record = StepRecord(self.step_index, self.time, delta, cov,
                                       truth=None if truth is None else truth.pose.tolist())

    def _end_record(self) -> None:
        rec = self._step_record
        if rec is None or self.record is None:
            return
        pose, cov = self.robot_pose()
        rec.robot = pose.tolist()
        rec.robot_cov = cov.tolist()
        self.record.steps.append(rec)
        self._step_record = None

    def finish_record(self) -> RunRecord | None:
        """Store the final map (means and marginal covariances) in the run record, which a
        smoothing cross-check compares against; call once when the run ends."""
        if self.record is not None:
            self.record.final_map = [RecordedFeature(f.id, f.ftype, f.x.tolist(), f.cov.tolist(),
                                                     f.label) for f in self.map()]
        return self.record

    # ---- results ---------------------------------------------------------------------
    def robot_pose(self) -> tuple[Array, Array]:
        """The robot's pose ``(3,)`` and covariance ``(3, 3)`` in the map frame (with local
        maps: compounded onto the finished maps' bases)."""
        if self.local_maps is None:
            return self.state.robot.copy(), self.state.robot_cov
        return self.local_maps.robot(self.state)

    def global_state(self) -> State:
        """The whole map as one state in the map frame: the filter's state, or with local
        maps their join (computed once per step, the run's state left as it is)."""
        if self.local_maps is None:
            return self.state
        return self.local_maps.joined(self.state, self.step_index)

    def submap_summary(self) -> dict[str, Any]:
        """``summary.json``'s local-map figures: ``submaps`` (local maps made; 1 without
        them), ``joins``, ``join_ms_total``, ``shared_features_fused``."""
        if self.local_maps is None:
            return {"submaps": 1, "joins": 0, "join_ms_total": 0.0, "shared_features_fused": 0}
        return self.local_maps.stats.as_dict()

    def map(self) -> list[MappedFeature]:
        """The features of the map with their marginal covariances (with local maps: of
        the joined map)."""
        s = self.global_state()
        out = []
        for e in s.features():
            sl = e.slice
            out.append(MappedFeature(e.id, e.ftype or "", s.mean[sl].copy(),
                                     s.cov_block(np.arange(sl.start, sl.stop)), e.extent,
                                     e.label, e.created, e.feature_type()))
        return out


@dataclass
class MappedFeature:
    """A feature of the map: id, type name, mean ``x`` and marginal covariance, extent,
    label, creation step and the type instance that models it."""

    id: int
    ftype: str
    x: Array
    cov: Array
    extent: Any
    label: int | None
    created: int
    type_instance: FeatureType | None = field(default=None, repr=False, compare=False)

    def feature_type(self) -> FeatureType:
        """The feature type instance (one with default options when none was kept)."""
        if self.type_instance is None:
            self.type_instance = get_feature_type(self.ftype)
        return self.type_instance

    @property
    def position(self) -> Array:
        return self.feature_type().position(self.x, self.extent)


class ImmediateInitializer:
    """New features from single unpaired measurements whose type can invert one measurement;
    the others wait for a delayed initializer (paper 001 eq. 4-6). Measurements that gate
    with a mapped feature (``gated``) start none."""

    buffers_ambiguous = False

    def decide(self, view: StepView, measurements: Sequence[Measurement],
               unpaired: Sequence[int], gated: AbstractSet[int] = frozenset()
               ) -> Decisions[list[int]]:
        new = []
        for i in unpaired:
            if i in gated:
                continue
            m = measurements[i]
            ft = view.feature_type_for(m.kind)
            init = ft.initialize(view.state.robot, m)
            if init is None:
                continue
            fid = yield NewFeature(ft, init, (m,), (ROBOT_ID,),
                                   info={"initialization": "immediate", "n_measurements": 1})
            assert fid is not None
            new.append(fid)
        return new

    def prune(self, view: StepView) -> Removal | None:
        return None


def make_initializer(config: FilterConfig,
                     candidate_sources: Sequence[CandidateSource] = ()) -> Initializer:
    """The initializer for ``config.initialization`` (behind the static-view confirmation
    of ``config.transient`` when given); a delayed one groups also with
    ``candidate_sources`` (front ends' perceptual grouping)."""
    if config.initialization is InitializationMode.DELAYED:
        from cmlkernel.delayed import DelayedInitializer

        return confirming(DelayedInitializer(config, candidate_sources=candidate_sources),
                          config.transient)
    return confirming(ImmediateInitializer(), config.transient)


def make_associator(config: FilterConfig) -> Associator:
    """The associator for ``config.association`` (see :mod:`cmlkernel.association`)."""
    return association.make_associator(config.association, config.association_options)


class _Timer:
    def __init__(self) -> None:
        self.t = time.perf_counter()
        self.laps: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps[name] = (now - self.t) * 1e3
        self.t = now
