"""Run record: what the filter did at each step, for later cross-checks and replays.

For every step the pipeline records the motion increment with its covariance, every
accepted pairing (measurement, feature id, pose id) and every feature initialization, plus
the robot estimate. A record saves to and loads from JSON lines (one object per step), so a
smoothing cross-check can run long after the filter did.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel.errors import DataFormatError
from cmlkernel.types import Measurement, MeasurementKind

Array = NDArray[np.float64]


@dataclass
class RecordedMeasurement:
    """A measurement as recorded: kind, value, covariance, sensor pose on the robot, label."""

    kind: str
    z: list[float]
    R: list[list[float]]
    sensor: list[float]
    label: int | None = None

    @classmethod
    def of(cls, m: Measurement) -> RecordedMeasurement:
        kind = m.kind.value if isinstance(m.kind, MeasurementKind) else str(m.kind)
        return cls(kind, m.z.tolist(), m.R.tolist(), m.sensor.tolist(), m.label)

    def to_measurement(self) -> Measurement:
        try:
            kind: Any = MeasurementKind(self.kind)
        except ValueError:
            kind = self.kind
        return Measurement(kind, np.array(self.z), np.array(self.R), sensor=np.array(self.sensor),
                           label=self.label)


@dataclass
class RecordedPairing:
    measurement: RecordedMeasurement
    feature_id: int
    pose_id: int | None = None  #: None: the robot pose of this step
    #: association label of the feature when the pairing was made (simulation truth)
    feature_label: int | None = None

    @property
    def true(self) -> bool | None:
        """Whether the pairing is right by the labels: the measurement's label (none for
        clutter) equals the feature's. ``None`` when neither carries a label (no truth:
        real data, or clutter paired with a feature made from clutter)."""
        if self.feature_label is None and self.measurement.label is None:
            return None
        return self.measurement.label == self.feature_label


@dataclass
class RecordedInit:
    """A feature initialization: the feature, its type, the measurements it came from with
    the step (or trajectory-state) each was taken at, and its initial mean."""

    feature_id: int
    ftype: str
    x: list[float]
    measurements: list[RecordedMeasurement]
    steps: list[int]


@dataclass
class RecordedFeature:
    """A feature of the filter's final map: id, type, mean ``(dim,)`` and marginal covariance
    ``(dim, dim)`` in the world frame, association label."""

    feature_id: int
    ftype: str
    x: list[float]
    cov: list[list[float]]
    label: int | None = None


@dataclass
class StepRecord:
    step: int
    time: float
    delta: list[float] | None  #: robot-frame increment of this step's motion (None: no motion)
    delta_cov: list[list[float]] | None
    pairings: list[RecordedPairing] = field(default_factory=list)
    inits: list[RecordedInit] = field(default_factory=list)
    #: pose id -> step of the trajectory states referred to by pairings of this step
    pose_steps: dict[int, int] = field(default_factory=dict)
    robot: list[float] | None = None  #: robot estimate after the step
    robot_cov: list[list[float]] | None = None
    truth: list[float] | None = None


@dataclass
class RunRecord:
    """Everything needed to rebuild the estimation problem the filter solved."""

    initial_pose: list[float]
    initial_cov: list[list[float]]
    steps: list[StepRecord] = field(default_factory=list)
    #: true landmark positions by label (simulation), for evaluation
    landmarks_true: dict[int, list[float]] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    #: the filter's map at the end of the run (set by the driver when the run ends)
    final_map: list[RecordedFeature] = field(default_factory=list)

    def save(self, path: str | Path) -> None:
        """Write JSON lines: a header object, then one object per step."""
        path = Path(path)
        tmp = path.with_suffix(path.suffix + ".part")
        with tmp.open("w") as f:
            head = {"initial_pose": self.initial_pose, "initial_cov": self.initial_cov,
                    "landmarks_true": {str(k): v for k, v in self.landmarks_true.items()},
                    "meta": self.meta,
                    "final_map": [{"feature_id": f.feature_id, "ftype": f.ftype, "x": f.x,
                                   "cov": f.cov, "label": f.label} for f in self.final_map]}
            f.write(json.dumps(head) + "\n")
            for s in self.steps:
                f.write(json.dumps(_step_to_json(s)) + "\n")
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> RunRecord:
        """Read a record written by :meth:`save`.

        Every number the smoother uses (poses, increments, measurements, covariances,
        feature means) must be finite and of its shape.

        Raises:
            DataFormatError: naming the file and line: not UTF-8 text, not JSON, a missing
                key, a wrong shape or a non-finite number.
        """
        path = Path(path)
        with path.open("rb") as f:
            lines = iter(enumerate(f, 1))
            try:
                _, first = next(lines)
            except StopIteration:
                raise DataFormatError("empty run record", str(path), 1) from None
            try:
                head = _json_line(first)
                rec = cls(head["initial_pose"], head["initial_cov"],
                          landmarks_true={int(k): v for k, v in
                                          head.get("landmarks_true", {}).items()},
                          meta=head.get("meta", {}),
                          final_map=[RecordedFeature(int(f["feature_id"]), f["ftype"], f["x"],
                                                     f["cov"], f.get("label"))
                                     for f in head.get("final_map", [])])
                _check_header(rec)
            except _MALFORMED as e:
                raise DataFormatError(f"bad record header: {_reason(e)}", str(path), 1) from None
            for no, line in lines:
                if not line.strip():
                    continue
                try:
                    step = _step_from_json(_json_line(line))
                    _check_step(step)
                except _MALFORMED as e:
                    raise DataFormatError(f"bad step record: {_reason(e)}", str(path),
                                          no) from None
                rec.steps.append(step)
        return rec

    def __iter__(self) -> Iterator[StepRecord]:
        return iter(self.steps)


#: what malformed record data raises while it is converted
_MALFORMED = (KeyError, ValueError, TypeError, AttributeError, OverflowError)


def _json_line(raw: bytes) -> Any:
    """One JSON object of a record line (UTF-8); the record's own lines are objects."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError("not UTF-8 text") from None
    d = json.loads(text)
    if not isinstance(d, dict):
        raise ValueError(f"expected a JSON object, got {type(d).__name__}")
    return d


def _reason(e: Exception) -> str:
    if isinstance(e, KeyError):
        return f"missing key {e}"
    return str(e) or type(e).__name__


def _numbers(value: Any, what: str, ndim: int, size: int | None = None) -> Array:
    """``value`` as a finite float array of ``ndim`` dimensions (each of ``size`` when
    given; square when 2-D), or ``ValueError`` naming ``what``."""
    if not _all_numbers(value):
        raise ValueError(f"{what}: not an array of numbers")
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: not an array of numbers") from None
    if a.ndim != ndim or (size is not None and any(n != size for n in a.shape)) or (
            ndim == 2 and a.shape[0] != a.shape[1]):
        raise ValueError(f"{what}: shape {a.shape} is not {'square ' if ndim == 2 else ''}"
                         f"{ndim}-D" + (f" of size {size}" if size is not None else ""))
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: non-finite value")
    return a


def _all_numbers(value: Any) -> bool:
    if isinstance(value, list):
        return all(_all_numbers(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_measurement(m: RecordedMeasurement, what: str) -> None:
    z = _numbers(m.z, f"{what}.z", 1)
    _numbers(m.R, f"{what}.R", 2, z.size)
    _numbers(m.sensor, f"{what}.sensor", 1, 3)


def _check_header(rec: RunRecord) -> None:
    x = _numbers(rec.initial_pose, "initial_pose", 1)
    _numbers(rec.initial_cov, "initial_cov", 2, x.size)
    for i, f in enumerate(rec.final_map):
        fx = _numbers(f.x, f"final_map[{i}].x", 1)
        _numbers(f.cov, f"final_map[{i}].cov", 2, fx.size)


def _check_step(s: StepRecord) -> None:
    if not np.isfinite(s.time):
        raise ValueError("time: non-finite value")
    if (s.delta is None) != (s.delta_cov is None):
        raise ValueError("delta and delta_cov come together")
    if s.delta is not None:
        _numbers(s.delta, "delta", 1, 3)
        _numbers(s.delta_cov, "delta_cov", 2, 3)
    for i, p in enumerate(s.pairings):
        _check_measurement(p.measurement, f"pairings[{i}].measurement")
    for i, init in enumerate(s.inits):
        _numbers(init.x, f"inits[{i}].x", 1)
        for j, m in enumerate(init.measurements):
            _check_measurement(m, f"inits[{i}].measurements[{j}]")
    if s.robot is not None:
        _numbers(s.robot, "robot", 1)


def _meas_from(d: dict[str, Any]) -> RecordedMeasurement:
    return RecordedMeasurement(d["kind"], d["z"], d["R"], d["sensor"], d.get("label"))


def _meas_to_json(m: RecordedMeasurement) -> dict[str, Any]:
    return {"kind": m.kind, "z": m.z, "R": m.R, "sensor": m.sensor, "label": m.label}


def _step_to_json(s: StepRecord) -> dict[str, Any]:
    """A step as plain data (the fields of :class:`StepRecord`, written out: a generic
    ``dataclasses.asdict`` deep-copies every nested list and costs more than the run)."""
    return {
        "step": s.step, "time": s.time, "delta": s.delta, "delta_cov": s.delta_cov,
        "pairings": [{"measurement": _meas_to_json(p.measurement),
                      "feature_id": p.feature_id, "pose_id": p.pose_id,
                      "feature_label": p.feature_label} for p in s.pairings],
        "inits": [{"feature_id": i.feature_id, "ftype": i.ftype, "x": i.x,
                   "measurements": [_meas_to_json(m) for m in i.measurements],
                   "steps": i.steps} for i in s.inits],
        "pose_steps": {str(k): v for k, v in s.pose_steps.items()},
        "robot": s.robot, "robot_cov": s.robot_cov, "truth": s.truth,
    }


def _step_from_json(d: dict[str, Any]) -> StepRecord:
    return StepRecord(
        step=int(d["step"]), time=float(d["time"]), delta=d["delta"], delta_cov=d["delta_cov"],
        pairings=[RecordedPairing(_meas_from(p["measurement"]), int(p["feature_id"]),
                                  p.get("pose_id"),
                                  p.get("feature_label"))
                  for p in d.get("pairings", [])],
        inits=[RecordedInit(int(i["feature_id"]), i["ftype"], i["x"],
                            [_meas_from(m) for m in i["measurements"]], list(i["steps"]))
               for i in d.get("inits", [])],
        pose_steps={int(k): int(v) for k, v in d.get("pose_steps", {}).items()},
        robot=d.get("robot"), robot_cov=d.get("robot_cov"), truth=d.get("truth"),
    )
