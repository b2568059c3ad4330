"""One run loop over any time-ordered event stream: a simulator, a log reader, a ROS bag.

:func:`run` (or :class:`Runner`) consumes events in time order and drives
:meth:`cmlkernel.pipeline.Cml.step` with them:

- **motion** (:class:`~cmlkernel.types.Odometry`, :class:`~cmlkernel.types.Velocity`) is
  compounded by one :class:`MotionAccumulator` until the next observation; the filter then
  predicts once with the compounded increment, which equals the successive predictions;
- an **observation** -- an :class:`Observation` (measurements already extracted, with the
  step's truth where simulated), a :class:`~cmlkernel.types.Detections`, or any other event
  a front end turns into measurements -- is one filter step, even when it holds no
  measurement;
- a **reference** -- a :class:`~cmlkernel.types.GroundTruth` pose or a position fix
  (anything with ``time``, ``xy`` and ``jump``, :class:`PositionReference`) -- is scored
  against the estimate predicted to its time, without a filter step.

Motion left over after the last observation is one last step without measurements. What
the run produced is one :class:`RunTrace`: the estimate after every step, the truth and
the NEES where known, reference comparisons, ``(measurement label, feature label)`` of
every pairing, the NIS of every update and the wall and CPU time of every step.

The front end is a callable ``measurements_of(event) -> measurements | None`` (``None``:
the event is no observation); a user's own sensor is one function. The runner imports no
feature type and no sensor: readers and simulators produce the events, and commands build
the :class:`~cmlkernel.pipeline.Cml` the runner drives (``make_cml``).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, cast, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.checkpoint import Checkpointer
from cmlkernel.consistency import mahalanobis2, pose_nees_many
from cmlkernel.ekf import motion_increment
from cmlkernel.errors import ConfigError, CovarianceError, DataFormatError, NoEventsError
from cmlkernel.linalg import symmetrized
from cmlkernel.pipeline import Cml, StepReport, StepTruth
from cmlkernel.state import EntityKind, State
from cmlkernel.types import Detections, GroundTruth, Measurement, Odometry, Velocity

Array = NDArray[np.float64]

# ----------------------------------------------------------------------------- events


@dataclass(frozen=True, eq=False)
class Observation:
    """The measurements of one time, one filter step.

    Attributes:
        time: time stamp (s).
        measurements: the measurements (already through a front end), possibly none.
        truth: the step's truth where simulated (the true pose before and after the motion
            since the last step, the true feature states), else ``None``.
        data: the raw reading the measurements came from (a scan), for the step hooks.
    """

    time: float
    measurements: tuple[Measurement, ...] = ()
    truth: StepTruth | None = None
    data: Any = None


@runtime_checkable
class PositionReference(Protocol):
    """A reference position without heading (a GPS fix): ``time`` (s), ``xy`` ``(2,)`` (m)
    in the log's world frame, ``jump`` (the fix moved implausibly fast)."""

    time: float
    xy: Array
    jump: bool


Motion = Odometry | Velocity
#: ``measurements_of(event)``: the measurements of an observation event, ``None`` for others
FrontEnd = Callable[[Any], Sequence[Measurement] | None]
#: ``on_step(cml, report, event)``: after each filter step
StepHook = Callable[[Cml, StepReport, Any], None]


class StepObserver(Protocol):
    """A scorer that sees every filter step: ``before_step(cml)`` just before it, and
    ``after_step(cml, report, measurements)`` just after it."""

    def before_step(self, cml: Cml) -> None: ...

    def after_step(self, cml: Cml, report: StepReport,
                   measurements: Sequence[Measurement]) -> None: ...


# ----------------------------------------------------------------------------- motion


class MotionAccumulator:
    """Compounds motion events into one robot-frame increment with its covariance.

    ``x (+) u1 (+) u2`` with ``cov = J1 cov J1^T + J2 Q2 J2^T``: one EKF prediction with
    the result equals the successive predictions (the robot block only depends on the
    increments). A lone motion event is handed on as it came (nothing to compound; speeds
    as the :class:`~cmlkernel.types.Odometry` of their arc, the same increment and
    covariance the filter would compute from them).

    Increments that carry ``extra_jacobians`` (dependence on parameters such as a
    steering bias) compound them too: ``dD/db = J1 dD_acc/db + J2 du/db``.
    """

    def __init__(self) -> None:
        self.delta = np.zeros(3)
        self.cov = np.zeros((3, 3))
        self.extra: dict[Any, Array] = {}
        self.time: float | None = None
        self.count = 0
        self._single: Motion | None = None
        self._single_uq: tuple[Array, Array] | None = None

    def add(self, motion: Motion) -> None:
        u, Q = motion_increment(motion)
        new, J1, J2 = geo.compose(self.delta, u, jacobians=True)
        self.cov = J1 @ self.cov @ J1.T + J2 @ Q @ J2.T
        ex = motion.extra_jacobians if isinstance(motion, Odometry) else None
        if self.extra or ex:
            ex = ex or {}
            extra: dict[Any, Array] = {}
            for k in {*self.extra, *ex}:
                parts = ([J1 @ self.extra[k]] if k in self.extra else []) + (
                    [J2 @ ex[k]] if k in ex else [])
                extra[k] = sum(parts[1:], parts[0])
            self.extra = extra
        self.delta = new
        self.time = motion.time
        self.count += 1
        self._single = motion if self.count == 1 else None
        self._single_uq = (u, Q) if self.count == 1 else None

    def take(self, ids: Mapping[Any, int] | None = None) -> Motion | None:
        """The compounded increment (``None`` when nothing was added), and reset.

        Args:
            ids: re-keys the extra Jacobians (parameter name -> state entity id).
        """
        if self.count == 0:
            return None
        single, uq = self._single, self._single_uq
        if isinstance(single, Velocity) and uq is not None:
            # the increment and covariance already computed, once (a filter step and its
            # record would each compute them again from the speeds)
            out = Odometry(delta=uq[0], cov=uq[1], time=single.time)
            self.__init__()  # type: ignore[misc]
            return out
        if single is not None and not (isinstance(single, Odometry) and single.extra_jacobians):
            self.__init__()  # type: ignore[misc]
            return single
        ids = ids or {}
        ex = {ids.get(k, k): G for k, G in self.extra.items()} or None
        out = Odometry(delta=self.delta, cov=symmetrized(self.cov),
                       time=float(self.time or 0.0), extra_jacobians=ex)
        self.__init__()  # type: ignore[misc]
        return out

    def predicted(self, pose: Array, cov: Array, state: State | None = None,
                  ids: Mapping[Any, int] | None = None) -> tuple[Array, Array]:
        """The robot pose ``(3,)`` and covariance ``(3, 3)`` now, from the pose and
        covariance after the last step (with ``state`` and ``ids``, the increment
        includes the parameters' current estimates; the covariance leaves them out)."""
        delta = self.delta
        if state is not None and ids:
            for k, G in self.extra.items():
                if k in ids:
                    delta = delta + G @ state.x(ids[k])
        new, J1, J2 = geo.compose(pose, delta, jacobians=True)
        return new, J1 @ cov @ J1.T + J2 @ self.cov @ J2.T


@dataclass(frozen=True)
class ParameterSpec:
    """A model parameter estimated with the map (a state entity of kind ``PARAMETER``).

    Attributes:
        name: the key the motion events' ``Odometry.extra_jacobians`` use for it.
        mean: prior mean ``(d,)``.
        cov: prior covariance ``(d, d)``.
        random_walk: random-walk covariance density ``(d, d)`` (per second; zero for a
            constant).
    """

    name: str
    mean: Array
    cov: Array
    random_walk: Array


# ----------------------------------------------------------------------------- the record


class Rows:
    """Rows of one shape appended one at a time, in storage that grows geometrically
    (amortized O(1) per row, no per-row objects: a long run's trace stays compact)."""

    def __init__(self, shape: tuple[int, ...] = (), dtype: Any = np.float64,
                 capacity: int = 64):
        self._a = np.zeros((max(1, capacity),) + shape, dtype=dtype)
        self._n = 0

    def append(self, row: Any) -> None:
        if self._n == self._a.shape[0]:
            grown = np.zeros((2 * self._n,) + self._a.shape[1:], dtype=self._a.dtype)
            grown[: self._n] = self._a
            self._a = grown
        self._a[self._n] = row
        self._n += 1

    def reserve(self, rows: int) -> None:
        """Make room for ``rows`` rows in all (one allocation when the count is known)."""
        if rows > self._a.shape[0]:
            grown = np.zeros((rows,) + self._a.shape[1:], dtype=self._a.dtype)
            grown[: self._n] = self._a[: self._n]
            self._a = grown

    def __len__(self) -> int:
        return self._n

    def floats(self) -> Array:
        """A copy of the rows as floats."""
        return cast(Array, np.array(self._a[: self._n], dtype=np.float64))

    @property
    def values(self) -> NDArray[Any]:
        """The rows ``(N,) + shape`` (a view; copy to keep)."""
        return self._a[: self._n]


#: a missing label in the compact pairing storage
_NO_LABEL = -(2**62)


@dataclass
class RunTrace:
    """What a run produced, step by step (each per-step array has one row per step).

    Attributes:
        times: time of each filter step ``(N,)`` (s).
        poses: the robot estimate after each step ``(N, 3)``.
        covs: its covariance ``(N, 3, 3)``.
        truths: the true robot pose after each step ``(N, 3)`` (NaN without truth).
        nees: the robot NEES (3 dof) after each step against the step's truth ``(N,)``
            (NaN without truth, or while the covariance is singular; computed when the
            run ends).
        step_ms, step_cpu_ms: wall and CPU time of each ``Cml.step`` ``(N,)`` (ms).
        nis: ``(step, nis, dof)`` of every update.
        pairings: ``(measurement label, feature label)`` of every association pairing
            (``None``: no label).
        ref_times, ref_est, ref_poses, ref_nees: reference poses (``GroundTruth`` events)
            with the estimate predicted to their times and its NEES.
        fix_times, fix_est, fix_xy, fix_jump: position fixes with the estimate.
        t_first, t_end: times of the first and last event used (s).
        wall, cpu: processing time of the whole loop (s; reading the events included).
        score_cpu_s: CPU time spent outside ``Cml.step`` on each step: the observers
            (scoring), the step hook and the trace (s).
    """

    _times: Rows = field(default_factory=Rows)
    _poses: Rows = field(default_factory=lambda: Rows((3,)))
    _covs: Rows = field(default_factory=lambda: Rows((3, 3)))
    _truths: Rows = field(default_factory=lambda: Rows((3,)))
    _step_ms: Rows = field(default_factory=Rows)
    _step_cpu_ms: Rows = field(default_factory=Rows)
    _pairings: Rows = field(default_factory=lambda: Rows((2,), np.int64))
    _nees: Array | None = None
    nis: list[tuple[int, float, int]] = field(default_factory=list)
    ref_times: list[float] = field(default_factory=list)
    ref_est: list[Array] = field(default_factory=list)
    ref_poses: list[Array] = field(default_factory=list)
    ref_nees: list[float] = field(default_factory=list)
    fix_times: list[float] = field(default_factory=list)
    fix_est: list[Array] = field(default_factory=list)
    fix_xy: list[Array] = field(default_factory=list)
    fix_jump: list[bool] = field(default_factory=list)
    t_first: float | None = None
    t_end: float = 0.0
    wall: float = 0.0
    cpu: float = 0.0
    score_cpu_s: float = 0.0

    def reserve(self, steps: int) -> None:
        """Room for ``steps`` steps (when the run's length is known)."""
        for rows in (self._times, self._poses, self._covs, self._truths, self._step_ms,
                     self._step_cpu_ms):
            rows.reserve(steps)

    @property
    def steps(self) -> int:
        return len(self._times)

    @property
    def times(self) -> Array:
        return self._times.floats()

    @property
    def poses(self) -> Array:
        return self._poses.floats()

    @property
    def covs(self) -> Array:
        return self._covs.floats()

    @property
    def truths(self) -> Array:
        return self._truths.floats()

    @property
    def step_ms(self) -> Array:
        return self._step_ms.floats()

    @property
    def step_cpu_ms(self) -> Array:
        return self._step_cpu_ms.floats()

    @property
    def nees(self) -> Array:
        if self._nees is None or self._nees.size != self.steps:
            self._nees = pose_nees_many(self._poses.values, self._covs.values,
                                        self._truths.values)
        return cast(Array, self._nees.copy())

    @property
    def pairings(self) -> list[tuple[int | None, int | None]]:
        return [(None if a == _NO_LABEL else int(a), None if b == _NO_LABEL else int(b))
                for a, b in self._pairings.values.tolist()]

    @property
    def duration(self) -> float:
        """Time covered by the events used (s)."""
        return self.t_end - (self.t_first or 0.0)

    def array(self, name: str, shape: tuple[int, ...] = ()) -> Array:
        """``name`` (a per-step array or a reference list) as a float array
        ``(N,) + shape``."""
        return np.array(getattr(self, name), dtype=float).reshape((-1,) + shape)


def reference_nees(estimate: Array, cov: Array, reference: Array) -> float:
    """NEES (3 dof) of a pose estimate against a reference pose, NaN when the covariance
    is not positive definite (heading error wrapped)."""
    try:
        return mahalanobis2(geo.pose_difference(reference, estimate), symmetrized(cov))
    except CovarianceError:
        return float("nan")


# ----------------------------------------------------------------------------- the loop


@dataclass(frozen=True)
class RunnerOptions:
    """Options of the run loop.

    Attributes:
        max_time: stop at the first event more than this many seconds after the first
            (``None``: the whole stream).
        max_steps: stop after this many filter steps (``None``: no limit).
        min_step_interval: observations closer than this to the previous step (s) are
            skipped, their motion kept (``0``: use every observation).
        start_from_truth: the filter starts at the first ``GroundTruth`` pose (events
            before it are skipped); else at the first event, at ``initial_pose``.
    """

    max_time: float | None = None
    max_steps: int | None = None
    min_step_interval: float = 0.0
    start_from_truth: bool = False

    def __post_init__(self) -> None:
        if self.max_time is not None and not (math.isfinite(self.max_time)
                                              and self.max_time > 0):
            raise ConfigError(f"must be a finite number > 0, got {self.max_time}", "max_time")
        if self.max_steps is not None and self.max_steps < 0:
            raise ConfigError(f"must be >= 0, got {self.max_steps}", "max_steps")
        if not self.min_step_interval >= 0:
            raise ConfigError(f"must be >= 0, got {self.min_step_interval}",
                              "min_step_interval")


@dataclass
class _Loop:
    """Everything the loop carries from one event to the next (what a checkpoint saves)."""

    cml: Cml | None = None
    acc: MotionAccumulator = field(default_factory=MotionAccumulator)
    trace: RunTrace = field(default_factory=RunTrace)
    ids: dict[str, int] = field(default_factory=dict)
    walks: dict[int, Array] = field(default_factory=dict)
    labels: dict[int, int | None] = field(default_factory=dict)
    last_step: float = -math.inf
    observers: tuple[Any, ...] = ()


class Runner:
    """Drives :meth:`Cml.step` with an event stream (see the module).

    Args:
        make_cml: ``make_cml(initial_pose)`` builds the filter when the stream starts
            (``initial_pose`` the first ``GroundTruth`` pose with ``start_from_truth``,
            else ``None``); front ends that take part in the filter are installed here.
        measurements_of: the front end of events that are not :class:`Observation` or
            ``Detections`` (``None``: such events are skipped).
        options: loop options.
        parameters: model parameters added to the state when the filter is made; motion
            events' extra Jacobians keyed by their names are re-keyed to them, and their
            random walks diffuse with the time between steps.
        observers: scorers called around each step (:class:`StepObserver`).
        on_step: ``on_step(cml, report, event)`` after each step (a live view, a region
            map).
        checkpoint: saves the loop every N steps and, when resuming, restores it and skips
            the events it had consumed; the resumed run computes exactly what the
            uninterrupted one would have.
        progress: a progress bar, ``"time"`` (seconds of events) or ``"steps"``
            (``progress_total`` steps); ``None``: none.
        keep_pairings: record the labels of every pairing in the trace (off where an
            observer scores the association itself, e.g. against simulation truth).
    """

    def __init__(
        self,
        make_cml: Callable[[Array | None], Cml],
        measurements_of: FrontEnd | None = None,
        options: RunnerOptions | None = None,
        *,
        parameters: Sequence[ParameterSpec] = (),
        observers: Sequence[StepObserver] = (),
        on_step: StepHook | None = None,
        checkpoint: Checkpointer | None = None,
        progress: str | None = None,
        progress_total: float | None = None,
        progress_label: str = "",
        keep_pairings: bool = True,
    ):
        self.make_cml = make_cml
        self.measurements_of = measurements_of
        self.options = options or RunnerOptions()
        self.parameters = tuple(parameters)
        self.observers = tuple(observers)
        self.on_step = on_step
        self.checkpoint = checkpoint
        self.progress = progress
        self.progress_total = progress_total
        self.progress_label = progress_label
        self.keep_pairings = keep_pairings
        self._loop = _Loop(observers=self.observers)

    # ---- results ---------------------------------------------------------------------
    @property
    def cml(self) -> Cml | None:
        """The filter (``None`` before the first event)."""
        return self._loop.cml

    @property
    def trace(self) -> RunTrace:
        return self._loop.trace

    @property
    def observer_state(self) -> tuple[Any, ...]:
        """The observers, as restored from a checkpoint when resuming (the same objects
        as given otherwise)."""
        return self._loop.observers

    # ---- the loop --------------------------------------------------------------------
    def run(self, events: Iterable[Any]) -> RunTrace:
        """Consume ``events`` and return the :class:`RunTrace` (the filter is
        :attr:`cml`; its record, when kept, holds the final map).

        Raises:
            NoEventsError: the stream held no event the filter could start from.
        """
        opts = self.options
        consumed = 0
        stream: Iterator[Any] = iter(events)
        resumed = self.checkpoint.restore() if self.checkpoint is not None else None
        if resumed is not None:
            if not isinstance(resumed.state, _Loop):
                raise DataFormatError("not a checkpoint of this run loop (made by another "
                                      "version); rerun without --resume",
                                      str(self.checkpoint.path) if self.checkpoint else None)
            self._loop = resumed.state
            self.observers = self._loop.observers
            consumed = resumed.events
            stream = itertools.islice(stream, consumed, None)
        loop = self._loop
        tr = loop.trace
        if resumed is None and opts.max_steps is not None:
            tr.reserve(opts.max_steps + 1)
        bar = _ProgressBar.make(self.progress, self.progress_total, self.progress_label)
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for ev in stream:
            consumed += 1
            t = float(ev.time)
            if tr.t_first is None:
                tr.t_first = t
                if bar is not None:
                    bar.start(t)
            if opts.max_time is not None and t - tr.t_first > opts.max_time:
                break
            if opts.max_steps is not None and tr.steps >= opts.max_steps:
                break
            tr.t_end = t
            if bar is not None:
                bar.at(t, tr.steps)
            if isinstance(ev, (Odometry, Velocity)):
                if loop.cml is not None or not opts.start_from_truth:
                    loop.acc.add(ev)
                continue
            truth: StepTruth | None = None
            ms: Sequence[Measurement] | None
            if isinstance(ev, Observation):
                ms, truth = ev.measurements, ev.truth
            elif isinstance(ev, GroundTruth):
                if loop.cml is None and opts.start_from_truth:
                    loop.cml = self._make(ev.pose)
                    continue
                cml = self._ensure()
                p, P = loop.acc.predicted(*cml.robot_pose(), cml.state, loop.ids)
                tr.ref_times.append(t)
                tr.ref_est.append(p)
                tr.ref_poses.append(np.asarray(ev.pose, dtype=float))
                tr.ref_nees.append(reference_nees(p, P, ev.pose))
                continue
            elif isinstance(ev, Detections):
                ms = ev.measurements
            elif isinstance(ev, PositionReference):
                cml = self._ensure()
                p, _ = loop.acc.predicted(*cml.robot_pose(), cml.state, loop.ids)
                tr.fix_times.append(t)
                tr.fix_est.append(p)
                tr.fix_xy.append(np.asarray(ev.xy, dtype=float))
                tr.fix_jump.append(bool(ev.jump))
                continue
            else:
                ms = self.measurements_of(ev) if self.measurements_of is not None else None
            if ms is None:
                continue
            if loop.cml is None:
                if opts.start_from_truth:
                    continue  # no starting pose yet
                loop.cml = self._make(None)
            if t - loop.last_step < opts.min_step_interval:
                continue
            self._step(loop.cml, loop.acc.take(loop.ids), ms, truth, t, ev)
            if self.checkpoint is not None and self.checkpoint.due(tr.steps):
                self.checkpoint.save(consumed, tr.steps, loop)
        if bar is not None:
            bar.close()
        if loop.cml is None:
            raise NoEventsError("the event stream produced no events")
        tail = loop.acc.take(loop.ids)  # motion after the last observation
        if tail is not None:
            self._step(loop.cml, tail, (), None, tail.time, None)
        s0 = time.process_time()
        tr.nees  # noqa: B018 - the NEES of every step against its truth, in one batch
        tr.score_cpu_s += time.process_time() - s0
        tr.wall += time.perf_counter() - wall0
        tr.cpu += time.process_time() - cpu0
        loop.cml.finish_record()  # the final map, for a smoothing cross-check
        return tr

    def _make(self, pose: Array | None) -> Cml:
        loop = self._loop
        cml = self.make_cml(pose)
        for spec in self.parameters:
            eid = cml.state.add(EntityKind.PARAMETER, spec.mean, {}, spec.cov,
                                info={"name": spec.name})
            loop.ids[spec.name] = eid
            if np.any(spec.random_walk):
                loop.walks[eid] = np.asarray(spec.random_walk, dtype=float)
        return cml

    def _ensure(self) -> Cml:
        if self._loop.cml is None:
            self._loop.cml = self._make(None)
        return self._loop.cml

    def _step(self, cml: Cml, motion: Motion | None, ms: Sequence[Measurement],
              truth: StepTruth | None, t: float, event: Any) -> None:
        loop, tr = self._loop, self._loop.trace
        if loop.walks and loop.last_step > -math.inf:
            for eid, W in loop.walks.items():
                cml.ekf.diffuse(eid, W * (t - loop.last_step))
        s0 = time.process_time()
        for ob in loop.observers:
            ob.before_step(cml)
        tr.score_cpu_s += time.process_time() - s0
        w0, c0 = time.perf_counter(), time.process_time()
        rep = cml.step(motion, ms, truth, time_s=t)
        cpu_ms = (time.process_time() - c0) * 1e3
        tr._step_ms.append((time.perf_counter() - w0) * 1e3)
        tr._step_cpu_ms.append(cpu_ms)
        loop.last_step = t
        for ob in loop.observers:
            ob.after_step(cml, rep, ms)
        if self.on_step is not None:
            self.on_step(cml, rep, event)
        self._score(cml, rep, truth, t)
        tr.score_cpu_s += time.process_time() - c0 - cpu_ms / 1e3

    def _score(self, cml: Cml, rep: StepReport, truth: StepTruth | None, t: float) -> None:
        """The one scoring path of every step: labels of the pairings, NIS, the
        estimate and, with truth, its NEES."""
        loop, tr = self._loop, self._loop.trace
        s = cml.state
        labels = loop.labels
        for fid in rep.new_features:
            if fid in s:
                labels[fid] = s.entity(fid).label
        for pr in rep.pairings if self.keep_pairings else ():
            fid = pr.feature_id
            lab = labels[fid] if fid in labels else (s.entity(fid).label if fid in s else None)
            ml = pr.measurement.label
            tr._pairings.append((_NO_LABEL if ml is None else ml,
                                 _NO_LABEL if lab is None else lab))
        if rep.update is not None:
            tr.nis.append((rep.step, rep.update.nis, rep.update.dof))
        pose, cov = cml.robot_pose()
        tr._times.append(t)
        tr._poses.append(pose)
        tr._covs.append(cov)
        tr._truths.append(np.nan if truth is None else truth.pose)


def run(
    events: Iterable[Any],
    make_cml: Callable[[Array | None], Cml] | Cml | None = None,
    measurements_of: FrontEnd | None = None,
    options: RunnerOptions | None = None,
    **kwargs: Any,
) -> tuple[Cml, RunTrace]:
    """Run ``events`` through a filter; returns the filter and the :class:`RunTrace`.

    ``make_cml`` is a :class:`Cml` to drive, a factory ``make_cml(initial_pose)``, or
    ``None`` for ``Cml()`` at the origin (or at the first ``GroundTruth`` pose with
    ``options.start_from_truth``). Other keyword arguments go to :class:`Runner`.
    """
    factory: Callable[[Array | None], Cml]
    if make_cml is None:
        factory = _default_cml
    elif isinstance(make_cml, Cml):
        made = make_cml
        factory = lambda _: made  # noqa: E731
    else:
        factory = make_cml
    r = Runner(factory, measurements_of, options, **kwargs)
    trace = r.run(events)
    assert r.cml is not None
    return r.cml, trace


def _default_cml(pose: Array | None) -> Cml:
    return Cml(initial_pose=pose)


class _ProgressBar:
    """A tqdm bar in seconds of events or in steps."""

    def __init__(self, unit: str, total: float | None, label: str):
        from tqdm import tqdm

        self.unit = unit
        self.bar = tqdm(total=None if total is None else int(total),
                        unit="s" if unit == "time" else "step",
                        desc=label or ("log time" if unit == "time" else "steps"), leave=False)
        self.shown = 0.0
        self.t0 = 0.0

    @classmethod
    def make(cls, unit: str | None, total: float | None, label: str) -> _ProgressBar | None:
        if unit is None:
            return None
        if unit not in ("time", "steps"):
            raise ConfigError(f"must be 'time' or 'steps', got {unit!r}", "progress")
        return cls(unit, total, label)

    def start(self, t: float) -> None:
        self.t0 = t

    def at(self, t: float, steps: int) -> None:
        pos = t - self.t0 if self.unit == "time" else float(steps)
        if pos - self.shown >= 1.0:
            n = int(pos - self.shown)
            self.bar.update(n)
            self.shown += n

    def close(self) -> None:
        self.bar.close()


__all__ = ["FrontEnd", "MotionAccumulator", "Observation", "ParameterSpec",
           "PositionReference", "RunTrace", "Runner", "RunnerOptions", "StepHook",
           "StepObserver", "reference_nees", "run"]
