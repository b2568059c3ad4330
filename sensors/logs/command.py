"""``cml run``: CML on a real log (Victoria Park, UTIAS MRCLAM, CARMEN, URG rover).

``cml run --dataset victoria-park | utias --robot N | carmen FILE | urg FILE
[--data-dir DIR] [--config YAML] [--out DIR] [--skip-bad-lines] [--max-time S]``

A reader of :mod:`sensors.logs` streams the log's events; motion between two
observations is compounded into one increment (exactly what successive EKF predictions
would do), and every observation becomes one :meth:`cmlkernel.pipeline.Cml.step`.
Association is never given: the defaults use JCBB; measurement labels (UTIAS barcodes) are
used only to score it. Laser scans (CARMEN, URG) go through a scan front end first
(line segments when a LINE feature type is registered, or point features from small
clusters).

Outputs in ``--out`` (default ``out/<dataset>``): ``config.yaml`` (the resolved
configuration), ``trajectory.tum`` (the estimated robot pose after every step),
``map.png`` and, last, ``summary.json`` with ``n_features_mapped``, ``realtime_factor``
(log duration / processing time) and, where the log has a reference,
``ate_vs_gps_m`` (Victoria Park, after the best rigid alignment, over GPS fix times without
the jumping fixes; ``ate_vs_gps_all_m`` with them), ``ate_rmse_m``, ``robot_nees_mean``,
``landmark_error_median_m`` and ``false_association_rate`` (UTIAS, against Vicon and the
landmark survey), ``rpe_trans_m`` and ``rpe_rot_deg`` (CARMEN, against the log's corrected
poses over scan pairs 1 to 10 s apart; ``reference_ate_rmse_m`` etc. the global error
against the same poses).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum, unique
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_factor, cho_solve

from cmlkernel import geometry as geo
from cmlkernel import liveview
from cmlkernel.checkpoint import CHECKPOINT_NAME, Checkpointer
from cmlkernel.config import from_mapping, read_mapping, save_yaml
from cmlkernel.ekf import motion_increment
from cmlkernel.errors import CmlError, ConfigError, DataFormatError, NoEventsError
from cmlkernel.metrics import align_rigid, ate_rmse, relative_pose_errors
from cmlkernel.outputs import plot_map, staged_outputs, write_json, write_tum
from cmlkernel.pipeline import Cml, FilterConfig
from cmlkernel.smoothing_command import add_options as add_smoothing_options
from cmlkernel.smoothing_command import require_check
from cmlkernel.state import EntityKind, State
from cmlkernel.types import (
    Detections,
    GroundTruth,
    Measurement,
    MeasurementKind,
    Odometry,
    Velocity,
)
from sensors.laser import Scan
from sensors.logs.carmen import CarmenConfig, CarmenReader
from sensors.logs.common import Event, PositionFix, resolve_data_dir
from sensors.logs.health import ClockMonitor, LogHealth
from sensors.logs.provisional import ProvisionalConfig, ProvisionalInitializer
from sensors.logs.scan_odometry import ScanOdometryConfig, with_odometry
from sensors.logs.urg import UrgConfig, UrgReader
from sensors.logs.utias import UtiasConfig, UtiasReader
from sensors.logs.victoria_park import (
    STEER_BIAS,
    SteerBiasConfig,
    VictoriaParkConfig,
    VictoriaParkReader,
)

Array = NDArray[np.float64]


@unique
class Dataset(str, Enum):
    """Logs ``cml run`` knows."""

    VICTORIA_PARK = "victoria-park"
    UTIAS = "utias"
    CARMEN = "carmen"
    URG = "urg"


# ----------------------------------------------------------------------------- config


@unique
class ScanFrontEnd(str, Enum):
    """How laser scans become measurements."""

    SEGMENTS = "segments"  #: line segments (needs a LINE feature type)
    CLUSTERS = "clusters"  #: small clusters as range-bearing points (poles, legs, corners)


@dataclass(frozen=True)
class ScanFrontEndConfig:
    """Scan front end of the laser logs.

    Attributes:
        kind: line segments or point clusters.
        breakpoint_distance: successive returns farther apart start a new cluster (m).
        min_points: smallest cluster kept.
        max_cluster_size: largest extent of a point cluster (m).
        sigma_range: range standard deviation of a cluster centre (m).
        sigma_bearing: bearing standard deviation of a cluster centre (rad).
        min_segment_length: shortest segment kept (m).
        line_sigma_rho: added in quadrature to each segment's rho standard deviation (m):
            real walls are not the straight lines the extractor's covariance assumes.
        line_sigma_theta: the same for theta (rad).
    """

    kind: ScanFrontEnd = ScanFrontEnd.SEGMENTS
    breakpoint_distance: float = 0.2
    min_points: int = 3
    max_cluster_size: float = 0.3
    sigma_range: float = 0.05
    sigma_bearing: float = float(np.deg2rad(1.0))
    min_segment_length: float = 0.5
    line_sigma_rho: float = 0.0
    line_sigma_theta: float = 0.0


@dataclass(frozen=True)
class RunOptions:
    """Options of the run loop.

    Attributes:
        max_time: stop after this many seconds of log (``None``: the whole log).
        provisional: pruning of unconfirmed features.
        record: keep the pipeline's run record (``record.jsonl``; memory grows with the
            run).
        min_step_interval: observations closer than this to the previous step (s) are
            skipped (``0``: use every observation).
    """

    max_time: float | None = None
    provisional: ProvisionalConfig = field(default_factory=ProvisionalConfig)
    record: bool = False
    min_step_interval: float = 0.0

    def __post_init__(self) -> None:
        if self.max_time is not None and not (math.isfinite(self.max_time)
                                              and self.max_time > 0):
            raise ConfigError(f"must be a finite number > 0, got {self.max_time}", "max_time")
        if not self.min_step_interval >= 0:
            raise ConfigError(f"must be >= 0, got {self.min_step_interval}",
                              "min_step_interval")


@dataclass(frozen=True)
class VictoriaParkRun:
    """``cml run --dataset victoria-park`` configuration."""

    reader: VictoriaParkConfig = field(default_factory=VictoriaParkConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    run: RunOptions = field(default_factory=RunOptions)


@dataclass(frozen=True)
class UtiasRun:
    """``cml run --dataset utias`` configuration."""

    reader: UtiasConfig = field(default_factory=UtiasConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    run: RunOptions = field(default_factory=RunOptions)


@dataclass(frozen=True)
class CarmenRun:
    """``cml run --dataset carmen`` configuration."""

    reader: CarmenConfig = field(default_factory=CarmenConfig)
    frontend: ScanFrontEndConfig = field(default_factory=ScanFrontEndConfig)
    odometry: ScanOdometryConfig = field(default_factory=ScanOdometryConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    run: RunOptions = field(default_factory=RunOptions)


@dataclass(frozen=True)
class UrgRun:
    """``cml run --dataset urg`` configuration."""

    reader: UrgConfig = field(default_factory=UrgConfig)
    frontend: ScanFrontEndConfig = field(default_factory=ScanFrontEndConfig)
    odometry: ScanOdometryConfig = field(default_factory=ScanOdometryConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    run: RunOptions = field(default_factory=RunOptions)


RUN_CONFIGS: dict[Dataset, type] = {
    Dataset.VICTORIA_PARK: VictoriaParkRun,
    Dataset.UTIAS: UtiasRun,
    Dataset.CARMEN: CarmenRun,
    Dataset.URG: UrgRun,
}

#: default configuration file of each dataset, in ``sensors/logs/configs``
DEFAULT_CONFIGS: dict[Dataset, str] = {
    Dataset.VICTORIA_PARK: "victoria_park.yaml",
    Dataset.UTIAS: "utias.yaml",
    Dataset.CARMEN: "carmen.yaml",
    Dataset.URG: "urg.yaml",
}


def default_config_data(dataset: Dataset) -> dict[str, Any]:
    """The packaged default configuration of ``dataset`` as plain data."""
    ref = resources.files("sensors.logs") / "configs" / DEFAULT_CONFIGS[dataset]
    with resources.as_file(ref) as path:
        return read_mapping(path)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_run_config(dataset: Dataset, path: Path | None = None) -> Any:
    """The run configuration of ``dataset``: the packaged defaults, overridden key by key by
    the YAML/TOML file ``path`` when given.

    Raises:
        ConfigError: naming the file and the key path.
    """
    data = default_config_data(dataset)
    source = "defaults"
    if path is not None:
        data = _merge(data, read_mapping(path))
        source = str(path)
    try:
        return from_mapping(RUN_CONFIGS[dataset], data)
    except ConfigError as e:
        raise ConfigError(e.message, e.key, source) from None


# ----------------------------------------------------------------------------- loop pieces


class MotionAccumulator:
    """Compounds motion events into one robot-frame increment with its covariance.

    ``x (+) u1 (+) u2`` with ``cov = J1 cov J1^T + J2 Q2 J2^T``: one EKF prediction with
    the result equals the successive predictions (the robot block only depends on the
    increments).

    Increments that carry ``extra_jacobians`` (dependence on parameters such as a
    steering bias) compound them too: ``dD/db = J1 dD_acc/db + J2 du/db``.
    """

    def __init__(self) -> None:
        self.delta = np.zeros(3)
        self.cov = np.zeros((3, 3))
        self.extra: dict[Any, Array] = {}
        self.time: float | None = None
        self.count = 0

    def add(self, motion: Odometry | Velocity) -> None:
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

    def take(self, ids: Mapping[Any, int] | None = None) -> Odometry | None:
        """The compounded increment (``None`` when nothing was added), and reset.

        Args:
            ids: re-keys the extra Jacobians (parameter name -> state entity id).
        """
        if self.count == 0:
            return None
        ids = ids or {}
        ex = {ids.get(k, k): G for k, G in self.extra.items()} or None
        out = Odometry(
            delta=self.delta, cov=0.5 * (self.cov + self.cov.T), time=float(self.time or 0.0),
            extra_jacobians=ex,
        )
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
        name: the key the reader's ``Odometry.extra_jacobians`` use for it.
        mean: prior mean ``(d,)``.
        cov: prior covariance ``(d, d)``.
        random_walk: random-walk covariance density ``(d, d)`` (per second; zero for a
            constant).
    """

    name: str
    mean: Array
    cov: Array
    random_walk: Array


def scan_measurements(scan: Scan, cfg: ScanFrontEndConfig) -> list[Measurement]:
    """Measurements of one scan through the configured front end.

    Raises:
        CmlError: segments were asked for but no feature type explains LINE measurements.
    """
    if cfg.kind is ScanFrontEnd.SEGMENTS:
        from cmlkernel.errors import UnknownFeatureTypeError
        from cmlkernel.feature import feature_type_for

        try:
            feature_type_for(MeasurementKind.LINE)
        except (UnknownFeatureTypeError, KeyError, LookupError):
            raise CmlError(
                "the 'segments' scan front end needs a feature type for LINE measurements; "
                "none is registered (use frontend.kind: clusters)"
            ) from None
        from sensors.extract.segments import extract_segments

        ms = [m for m in extract_segments(scan) if _segment_length(m) >= cfg.min_segment_length]
        if cfg.line_sigma_rho > 0 or cfg.line_sigma_theta > 0:
            extra = np.diag([cfg.line_sigma_rho**2, cfg.line_sigma_theta**2])
            ms = [dataclasses.replace(m, R=m.R + extra) for m in ms]
        return ms
    return cluster_points(scan, cfg)


def _segment_length(m: Measurement) -> float:
    ep = m.attrs.get("endpoints") if m.attrs else None
    if ep is None:
        return math.inf
    ep = np.asarray(ep, dtype=float)
    return float(np.hypot(*(ep[1] - ep[0])))


def cluster_points(scan: Scan, cfg: ScanFrontEndConfig) -> list[Measurement]:
    """Small clusters of a scan as RANGE_BEARING measurements of their centres."""
    from sensors.extract.clustering import breakpoint_clusters

    pts = scan.points("sensor")
    if len(pts) == 0:
        return []
    R = np.diag([cfg.sigma_range**2, cfg.sigma_bearing**2])
    out = []
    for c in breakpoint_clusters(pts, cfg.breakpoint_distance, cfg.min_points):
        p = pts[c]
        if np.hypot(*(p.max(0) - p.min(0))) > cfg.max_cluster_size:
            continue
        ctr = p.mean(0)
        out.append(
            Measurement(
                MeasurementKind.RANGE_BEARING,
                np.array([np.hypot(*ctr), np.arctan2(ctr[1], ctr[0])]),
                R,
                time=scan.time,
                sensor=scan.sensor,
                sensor_id=scan.sensor_id,
            )
        )
    return out


# ----------------------------------------------------------------------------- the run


@dataclass
class RunResult:
    """What a run produced.

    Attributes:
        cml: the filter at the end.
        times: step times ``(K,)`` (s).
        poses: estimated robot poses after each step ``(K, 3)``.
        truth_times, truth_est, truth_poses, truth_nees: reference poses (GroundTruth
            events) with the estimate and its NEES at their times.
        fix_times, fix_est, fix_xy, fix_jump: position fixes (GPS) with the estimate.
        pairings: ``(measurement label, feature label)`` of every pairing.
        duration: log time covered (s).
        wall: processing time (s, wall clock).
        cpu: processing time (s, this process's CPU).
        reader_stats: the reader's counts.
        removed_features: provisional features pruned.
    """

    cml: Cml
    times: Array
    poses: Array
    truth_times: Array
    truth_est: Array
    truth_poses: Array
    truth_nees: Array
    fix_times: Array
    fix_est: Array
    fix_xy: Array
    fix_jump: NDArray[np.bool_]
    pairings: list[tuple[int | None, int | None]]
    duration: float
    wall: float
    cpu: float
    reader_stats: dict[str, Any]
    removed_features: int


def run_events(
    events: Iterator[Event],
    filter_config: FilterConfig,
    options: RunOptions,
    measurements_of: Callable[[Event], Sequence[Measurement] | None],
    initial_pose: Array | None = None,
    start_from_truth: bool = False,
    progress: bool = False,
    parameters: Sequence[ParameterSpec] = (),
    checkpoint: Checkpointer | None = None,
    on_step: Callable[[Cml, Any, Event], None] | None = None,
) -> RunResult:
    """Run CML over an event stream.

    Args:
        events: time-ordered events of a reader.
        filter_config: the filter.
        options: loop options.
        measurements_of: the measurements of an observation event, ``None`` for events
            that are not observations.
        initial_pose: the starting pose (default zero).
        start_from_truth: take the starting pose from the first GroundTruth event (which
            must come before any observation).
        progress: show a progress bar (log seconds).
        parameters: model parameters added to the state when the filter starts; motion
            events' extra Jacobians keyed by their names are re-keyed to them.
        checkpoint: saves the loop's state every N steps and, when resuming, restores it
            and skips the events it had consumed (:mod:`cmlkernel.checkpoint`); the
            resumed run's results are identical to an uninterrupted run's.
        on_step: ``on_step(cml, report, event)`` after each filter step (a live view).

    Returns:
        The :class:`RunResult`.
    """
    from cmlkernel.pipeline import make_initializer

    init = ProvisionalInitializer(options.provisional, make_initializer(filter_config))
    cml: Cml | None = None
    acc = MotionAccumulator()
    times: list[float] = []
    poses: list[Array] = []
    t_truth: list[float] = []
    est_truth: list[Array] = []
    truth: list[Array] = []
    nees: list[float] = []
    t_fix: list[float] = []
    est_fix: list[Array] = []
    fix_xy: list[Array] = []
    fix_jump: list[bool] = []
    pairs: list[tuple[int | None, int | None]] = []
    t_first: float | None = None
    t_end = 0.0
    t_shown = 0.0
    last_step = -math.inf
    bar = _progress_bar(progress, options.max_time)
    wall0 = time.perf_counter()
    cpu0 = time.process_time()

    ids: dict[str, int] = {}
    walks: dict[int, Array] = {}
    t_state = -math.inf

    def make(pose: Array | None) -> Cml:
        c = Cml(
            filter_config,
            pose if pose is not None else initial_pose,
            initializer=init,
            record=options.record,
        )
        for spec in parameters:
            eid = c.state.add(EntityKind.PARAMETER, spec.mean, {}, spec.cov,
                              info={"name": spec.name})
            ids[spec.name] = eid
            if np.any(spec.random_walk):
                walks[eid] = np.asarray(spec.random_walk, dtype=float)
        return c

    consumed = 0
    resumed = checkpoint.restore() if checkpoint is not None else None
    if resumed is not None:
        (init, cml, acc, times, poses, t_truth, est_truth, truth, nees, t_fix, est_fix, fix_xy,
         fix_jump, pairs, t_first, t_end, last_step, ids, walks, t_state) = resumed.state
        consumed = resumed.events
        events = itertools.islice(events, consumed, None)
    for ev in events:
        consumed += 1
        t = float(ev.time)
        if t_first is None:
            t_first = t_shown = t
        if options.max_time is not None and t - t_first > options.max_time:
            break
        t_end = t
        if bar is not None and t - t_shown >= 1.0:
            bar.update(int(t - t_shown))
            t_shown += int(t - t_shown)
        if isinstance(ev, (Odometry, Velocity)):
            if cml is not None or not start_from_truth:
                acc.add(ev)
            continue
        if isinstance(ev, GroundTruth):
            if cml is None and start_from_truth:
                cml = make(ev.pose)
                continue
            if cml is None:
                cml = make(None)
            p, P = acc.predicted(*cml.robot_pose(), cml.state, ids)
            t_truth.append(t)
            est_truth.append(p)
            truth.append(ev.pose)
            nees.append(_nees(geo.pose_difference(ev.pose, p), P))
            continue
        if isinstance(ev, PositionFix):
            if cml is None:
                cml = make(None)
            p, _ = acc.predicted(*cml.robot_pose(), cml.state, ids)
            t_fix.append(t)
            est_fix.append(p)
            fix_xy.append(ev.xy)
            fix_jump.append(ev.jump)
            continue
        ms = measurements_of(ev)
        if ms is None:
            continue
        if cml is None:
            if start_from_truth:
                continue  # no starting pose yet
            cml = make(None)
        if t - last_step < options.min_step_interval:
            continue
        if walks and t_state > -math.inf:
            for eid, W in walks.items():
                cml.ekf.diffuse(eid, W * (t - t_state))
        rep = cml.step(acc.take(ids), ms, time_s=t)
        if on_step is not None:
            on_step(cml, rep, ev)
        last_step = t_state = t
        s = cml.state
        for pr in rep.pairings:
            fid = pr.feature_id
            label = s.entity(fid).label if fid in s else init.removed_labels.get(fid)
            pairs.append((pr.measurement.label, label))
        times.append(t)
        poses.append(cml.robot_pose()[0])
        if checkpoint is not None and checkpoint.due(len(times)):
            checkpoint.save(consumed, len(times), (
                init, cml, acc, times, poses, t_truth, est_truth, truth, nees, t_fix, est_fix,
                fix_xy, fix_jump, pairs, t_first, t_end, last_step, ids, walks, t_state))
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    if bar is not None:
        bar.close()
    if cml is None:
        raise NoEventsError("the log produced no events")
    # motion after the last observation
    tail = acc.take(ids)
    if tail is not None:
        cml.ekf.predict(tail)
        times.append(tail.time)
        poses.append(cml.robot_pose()[0])
    cml.finish_record()  # the final map, for a smoothing cross-check

    def arr(x: list[Any], shape: tuple[int, ...]) -> Array:
        return np.array(x, dtype=float).reshape((-1,) + shape)

    return RunResult(
        cml=cml,
        times=arr(times, ()),
        poses=arr(poses, (3,)),
        truth_times=arr(t_truth, ()),
        truth_est=arr(est_truth, (3,)),
        truth_poses=arr(truth, (3,)),
        truth_nees=arr(nees, ()),
        fix_times=arr(t_fix, ()),
        fix_est=arr(est_fix, (3,)),
        fix_xy=arr(fix_xy, (2,)),
        fix_jump=np.array(fix_jump, dtype=bool),
        pairings=pairs,
        duration=t_end - (t_first or 0.0),
        wall=wall,
        cpu=cpu,
        reader_stats={},
        removed_features=init.removed,
    )


def _nees(e: Array, P: Array) -> float:
    try:
        c = cho_factor(0.5 * (P + P.T))
    except np.linalg.LinAlgError:
        return float("nan")
    return float(e @ cho_solve(c, e))


def _progress_bar(enabled: bool, total: float | None = None) -> Any:
    """A progress bar in seconds of log (``total`` when the run is cut short)."""
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=None if total is None else int(total), unit="s", desc="log time", leave=False)


# ----------------------------------------------------------------------------- summaries


def base_summary(dataset: Dataset, res: RunResult) -> dict[str, Any]:
    """Figures every run has."""
    cml = res.cml
    n_pair = len(res.pairings)
    return {
        "dataset": dataset.value,
        "steps": int(res.times.size),
        "n_features_mapped": len(cml.state.features()),
        "provisional_features_removed": res.removed_features,
        "n_pairings": n_pair,
        "log_duration_s": res.duration,
        "processing_s": res.wall,
        "realtime_factor": res.duration / res.wall if res.wall > 0 else None,
        "processing_cpu_s": res.cpu,
        "realtime_factor_cpu": res.duration / res.cpu if res.cpu > 0 else None,
        "reader": res.reader_stats,
    }


def parameter_figures(res: RunResult) -> dict[str, Any]:
    """Final estimates of the model parameters in the state (mean and standard
    deviations per component)."""
    s = res.cml.state
    out = {}
    for e in s.entities(EntityKind.PARAMETER):
        sl = e.slice
        out[str(e.info.get("name", e.id))] = {
            "mean": s.mean[sl].tolist(),
            "sigma": np.sqrt(np.clip(np.diag(s.cov[sl, sl]), 0.0, None)).tolist(),
        }
    return {"parameters": out} if out else {}


def gps_figures(res: RunResult) -> dict[str, Any]:
    """ATE against position fixes after the best rigid alignment (with and without jumps)."""
    out: dict[str, Any] = {"n_gps_fixes": int(res.fix_times.size)}
    if res.fix_times.size < 3:
        return out
    ok = ~res.fix_jump
    _, al = align_rigid(res.fix_est[ok, :2], res.fix_xy[ok])
    out["ate_vs_gps_m"] = ate_rmse(al, res.fix_xy[ok])
    _, al_all = align_rigid(res.fix_est[:, :2], res.fix_xy)
    out["ate_vs_gps_all_m"] = ate_rmse(al_all, res.fix_xy)
    out["n_gps_jumps"] = int(res.fix_jump.sum())
    return out


def truth_alignment(res: RunResult) -> Array:
    """The rigid transform ``(3,)`` that best maps the estimated positions onto the
    reference ones at the reference times (least squares, no scale)."""
    if res.truth_times.size < 3:
        return np.zeros(3)
    pose, _ = align_rigid(res.truth_est[:, :2], res.truth_poses[:, :2])
    return pose


def truth_figures(res: RunResult) -> dict[str, Any]:
    """ATE and robot NEES against reference poses.

    ``ate_rmse_m`` is the position RMSE after the best rigid alignment of the estimated
    trajectory onto the reference (the usual ATE); ``ate_rmse_unaligned_m`` the same in the
    common frame (the run starts at the reference pose). NEES is in the common frame.
    """
    if res.truth_times.size == 0:
        return {}
    nees = res.truth_nees[np.isfinite(res.truth_nees)]
    d = geo.pose_difference(res.truth_est, res.truth_poses)
    al = geo.transform_point(truth_alignment(res), res.truth_est[:, :2])
    return {
        "ate_rmse_m": ate_rmse(al, res.truth_poses),
        "ate_rmse_unaligned_m": ate_rmse(res.truth_est, res.truth_poses),
        "heading_rmse_deg": float(np.rad2deg(np.sqrt(np.mean(d[:, 2] ** 2)))),
        "robot_nees_mean": float(np.mean(nees)) if nees.size else None,
        "robot_nees_median": float(np.median(nees)) if nees.size else None,
        "n_truth_poses": int(res.truth_times.size),
    }


def association_figures(
    res: RunResult, truth: dict[int, Array] | None = None, cluster_radius: float = 0.4
) -> dict[str, Any]:
    """False association rate of pairings whose measurement and feature carry labels.

    With the landmark positions ``truth``, also the rate counting a pairing with a
    landmark less than ``cluster_radius`` from the measured one as right
    (``false_association_rate_clusters``): MRCLAM's landmarks stand in groups 0.18-0.36 m
    apart, less than the camera's range noise at 4-7 m.
    """
    scored = [(a, b) for a, b in res.pairings if a is not None and b is not None]
    if not scored:
        return {}
    false = sum(1 for a, b in scored if a != b)
    out: dict[str, Any] = {
        "false_association_rate": false / len(scored),
        "n_scored_pairings": len(scored),
    }
    if truth:
        far = sum(
            1
            for a, b in scored
            if a != b
            and (
                a not in truth
                or b not in truth
                or float(np.hypot(*(truth[a] - truth[b]))) >= cluster_radius
            )
        )
        out["false_association_rate_clusters"] = far / len(scored)
    return out


def landmark_figures(
    res: RunResult,
    truth: dict[int, Array],
    mapped: Sequence[tuple[int | None, Array]] | None = None,
) -> dict[str, Any]:
    """Position errors of mapped features against surveyed landmarks (by the label the
    feature was created with), after the trajectory's rigid alignment
    (``landmark_error_median_m``) and in the common frame (``..._unaligned_m``).
    ``mapped``: ``(label, position)`` of the features to score (default the filter's
    final map)."""
    if mapped is None:
        mapped = [(f.label, f.position[:2]) for f in res.cml.map()]
    align = truth_alignment(res)
    errs, raw = [], []
    for label, p in mapped:
        if label is not None and label in truth:
            raw.append(float(np.hypot(*(p - truth[label]))))
            errs.append(float(np.hypot(*(geo.transform_point(align, p) - truth[label]))))
    if not errs:
        return {}
    return {
        "landmark_error_median_m": float(np.median(errs)),
        "landmark_error_max_m": float(np.max(errs)),
        "landmark_error_median_unaligned_m": float(np.median(raw)),
        "n_landmarks_true": len(truth),
        "n_landmarks_mapped_distinct": len({lab for lab, _ in mapped if lab is not None}),
    }


def rpe_figures(res: RunResult) -> dict[str, Any]:
    """Relative pose errors against the reference over pairs 1 to 10 s apart."""
    if res.truth_times.size < 2:
        return {}
    tr, rot = relative_pose_errors(res.truth_est, res.truth_poses, res.truth_times, 1.0, 10.0)
    if tr.size == 0:
        return {}
    return {
        "rpe_trans_m": float(np.mean(tr)),
        "rpe_rot_deg": float(np.rad2deg(np.mean(rot))),
        "rpe_pairs": int(tr.size),
    }


# ----------------------------------------------------------------------------- command


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--dataset", required=True, choices=[d.value for d in Dataset], help="which log to run"
    )
    p.add_argument("file", nargs="?", type=Path, default=None, help="the log file (carmen, urg)")
    p.add_argument("--robot", type=int, default=None, help="UTIAS robot number (1-5)")
    p.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="data folder (default $CML_DATA or ../shared/data)",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="YAML/TOML overriding the dataset's default configuration",
    )
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/<dataset>)")
    p.add_argument(
        "--skip-bad-lines",
        action="store_true",
        help="count malformed lines instead of stopping at the first",
    )
    p.add_argument(
        "--max-time", type=float, default=None, help="stop after this many seconds of log"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plot", action="store_true", help="skip map.png")
    p.add_argument("--checkpoint-every", type=int, default=1000, metavar="N",
                   help="save the run's state every N steps to DIR/checkpoint.pkl (default "
                   "1000; 0: never); removed when the run completes")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run from DIR/checkpoint.pkl (same inputs "
                   "and configuration); the results equal an uninterrupted run's")
    p.add_argument(
        "--smoothing-check",
        action="store_true",
        help="cross-check the run with GTSAM smoothing (smoothing.json) and score the "
        "smoother's trajectory against the log's reference",
    )
    add_smoothing_options(p)
    liveview.add_options(p)


def run(args: argparse.Namespace) -> int:
    dataset = Dataset(args.dataset)
    cfg = load_run_config(dataset, args.config)
    if args.max_time is not None:
        if not (math.isfinite(args.max_time) and args.max_time > 0):
            raise ConfigError(f"must be a finite number > 0, got {args.max_time}",
                              "--max-time")
        cfg = _replace_run(cfg, max_time=args.max_time)
    require_check(args)
    smoothing = bool(getattr(args, "smoothing_check", False))
    if smoothing:
        if dataset is Dataset.VICTORIA_PARK and cfg.reader.steer_bias.estimate:
            raise ConfigError("--smoothing-check: the smoother does not model parameter "
                              "states; turn the estimate off", "reader.steer_bias.estimate")
        cfg = _replace_run(cfg, record=True)
    out = args.out or Path("out") / (
        dataset.value if args.robot is None else f"{dataset.value}-robot{args.robot}"
    )
    from threadpoolctl import threadpool_limits

    ckpt = Checkpointer(out / CHECKPOINT_NAME, args.checkpoint_every,
                        run_identity(dataset, cfg, args), resume=args.resume)
    view = liveview.from_args(args, "cml run")
    with staged_outputs(out, "run") as folder, threadpool_limits(1):  # small matrices
        stage = folder.path
        save_yaml(cfg, stage / "config.yaml")
        folder.final.mkdir(parents=True, exist_ok=True)  # the checkpoint is kept in DIR
        with liveview.recording(view):
            summary, res, extras = execute(dataset, cfg, args, ckpt,
                                           None if view is None else liveview.run_hook(view))
        summary["checkpoints_written"] = ckpt.saved
        summary["resumed_from_step"] = ckpt.resumed_steps
        write_tum(stage / "trajectory.tum", res.times, res.poses)
        if res.truth_times.size:
            write_tum(stage / "trajectory_reference.tum", res.truth_times, res.truth_poses)
        if cfg.run.record and res.cml.record is not None:
            res.cml.record.save(stage / "record.jsonl")
        if not args.no_plot:
            _plot(stage / "map.png", dataset, res, extras)
        if smoothing:
            summary["smoothing"] = smoothing_figures(dataset, res, stage, args,
                                                     extras.get("landmark_truth"))
            if not summary.get("log_health", {}).get("clock_trusted", True):
                for k in ("rpe_trans_m", "rpe_rot_deg", "rpe_pairs"):
                    summary["smoothing"].pop(k, None)
        write_json(stage / "summary.json", summary)
    ckpt.remove()  # the run is complete
    print(format_summary(summary))
    print(f"outputs in {out}/")
    return 0


def run_identity(dataset: Dataset, cfg: Any, args: argparse.Namespace) -> dict[str, Any]:
    """What makes a ``cml run`` the same run (its checkpoint fingerprint): the dataset,
    the input file or folder (path, size and modification time), the robot, the reader
    mode and the resolved configuration."""
    from cmlkernel.config import to_mapping

    src = args.file if args.file is not None else resolve_data_dir(args.data_dir)
    st = Path(src).stat()
    return {"dataset": dataset.value, "input": str(Path(src).resolve()), "size": st.st_size,
            "mtime_ns": st.st_mtime_ns, "robot": args.robot,
            "skip_bad_lines": bool(args.skip_bad_lines), "config": to_mapping(cfg)}


def smoothing_figures(
    dataset: Dataset, res: RunResult, out: Path, args: argparse.Namespace,
    truth: dict[int, Array] | None = None,
) -> dict[str, Any]:
    """Cross-check the run with GTSAM smoothing (:func:`cmlkernel.smoothing.cross_check`,
    outputs beside the run's) and score the smoother's trajectory as the filter's is
    scored: against GPS (Victoria Park), Vicon (UTIAS, without NEES) or the corrected poses
    (CARMEN), and with the surveyed landmarks ``truth`` its map as the filter's is. The
    smoother's poses at the reference times come from
    :func:`cmlkernel.smoothing.smoothed_at`."""
    from cmlkernel.smoothing import cross_check, smoothed_at, summary_figures, write_cross_check
    from cmlkernel.smoothing_command import format_figures, smoothing_config

    if res.cml.record is None:  # pragma: no cover - run() turns the record on
        raise ConfigError("the run kept no record to cross-check", "run.record")
    check = cross_check(res.cml.record, smoothing_config(args), source=str(out / "record.jsonl"))
    write_cross_check(check, out, plot=not getattr(args, "no_plot", False))
    sm = res
    if res.fix_times.size:
        sm = dataclasses.replace(sm, fix_est=smoothed_at(check, res.fix_times, res.fix_est))
    if res.truth_times.size:
        sm = dataclasses.replace(
            sm,
            truth_est=smoothed_at(check, res.truth_times, res.truth_est),
            truth_nees=np.full(res.truth_times.size, np.nan),
        )
    figures = summary_figures(check)
    if dataset is Dataset.VICTORIA_PARK:
        figures |= {k: v for k, v in gps_figures(sm).items() if k.startswith("ate")}
    elif dataset is Dataset.UTIAS:
        figures |= {k: v for k, v in truth_figures(sm).items() if "nees" not in k}
        if truth:  # the filter's final map at the smoother's estimates
            figures |= landmark_figures(sm, truth, [
                (lm.label, check.landmarks[fid][0][:2])
                for fid, lm in check.problem.landmarks.items() if lm.ekf is not None])
    elif dataset is Dataset.CARMEN:
        figures |= rpe_figures(sm) | {
            f"reference_{k}": v for k, v in truth_figures(sm).items() if "nees" not in k
        }
    # A log's record holds no reference at its steps, so the cross-check's own ATE figures
    # are undefined there: fill them with the filter's and the smoother's ATE against the
    # log's reference at the reference times, the figures the summary holds.
    key = {Dataset.VICTORIA_PARK: "ate_vs_gps_m", Dataset.UTIAS: "ate_rmse_m",
           Dataset.CARMEN: "reference_ate_rmse_m"}.get(dataset)
    if key is not None and key in figures:
        ekf = (gps_figures(res) if dataset is Dataset.VICTORIA_PARK else
               {f"reference_{k}" if dataset is Dataset.CARMEN else k: v
                for k, v in truth_figures(res).items()})
        for name, v in (("ekf_ate_rmse_m", ekf.get(key)), ("smoother_ate_rmse_m", figures[key])):
            old = figures.get(name)
            if v is not None and (old is None or not math.isfinite(old)):
                figures[name] = v
    print("smoothing cross-check:")
    print(format_figures(check.figures | figures))
    return figures


def _replace_run(cfg: Any, **kw: Any) -> Any:
    import dataclasses

    return dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, **kw))


def execute(
    dataset: Dataset, cfg: Any, args: argparse.Namespace, checkpoint: Checkpointer | None = None,
    on_step: Callable[[Cml, Any, Event], None] | None = None,
) -> tuple[dict[str, Any], RunResult, dict[str, Any]]:
    """Run ``dataset`` with ``cfg``; returns the summary, the result and plot extras
    (``checkpoint`` and ``on_step``: see :func:`run_events`).

    Raises:
        DataFormatError: the log holds no events of the dataset's format (an empty file,
            a file of another format), naming the file and the format expected.
    """
    try:
        return _execute(dataset, cfg, args, checkpoint, on_step)
    except NoEventsError:
        where = args.file if dataset in (Dataset.CARMEN, Dataset.URG) else args.data_dir
        raise DataFormatError(f"no {dataset.value} events in this input (expected "
                              f"{EXPECTED_FORMAT[dataset]})",
                              str(where or resolve_data_dir(None))) from None


#: what each dataset's input looks like, for the message on a file of another format
EXPECTED_FORMAT: dict[Dataset, str] = {
    Dataset.VICTORIA_PARK: "the Victoria Park text files of odometry, laser and GPS",
    Dataset.UTIAS: "the UTIAS MRCLAM robot files of odometry and measurements",
    Dataset.CARMEN: "a CARMEN log: lines 'ODOM x y theta ...', 'FLASER n r1..rn ...'",
    Dataset.URG: "a URG rover log: lines 'time ticks_l ticks_r ... ranges' of integers",
}


def _execute(
    dataset: Dataset, cfg: Any, args: argparse.Namespace, checkpoint: Checkpointer | None,
    on_step: Callable[[Cml, Any, Event], None] | None,
) -> tuple[dict[str, Any], RunResult, dict[str, Any]]:
    progress = not getattr(args, "no_progress", False)
    skip = bool(getattr(args, "skip_bad_lines", False))
    extras: dict[str, Any] = {}
    if dataset is Dataset.VICTORIA_PARK:
        vp = VictoriaParkReader(resolve_data_dir(args.data_dir), cfg.reader, skip)
        params = steer_bias_parameters(cfg.reader.steer_bias)
        monitor = ClockMonitor(_stream_of)
        res = run_events(monitor.watch(vp.events()), cfg.filter, cfg.run, _detections,
                         progress=progress, parameters=params, checkpoint=checkpoint,
                         on_step=on_step)
        health = monitor.health("victoria-park")
        res.reader_stats = vp.stats.as_dict()
        summary = base_summary(dataset, res) | gps_figures(res) | parameter_figures(res)
        extras["fixes"] = res.fix_xy
    elif dataset is Dataset.UTIAS:
        if args.robot is None:
            raise ConfigError("--robot N is required for the utias dataset", "robot")
        ut = UtiasReader(args.robot, resolve_data_dir(args.data_dir), cfg.reader, skip)
        monitor = ClockMonitor(_stream_of)
        res = run_events(
            monitor.watch(ut.events()), cfg.filter, cfg.run, _detections,
            start_from_truth=True, progress=progress, checkpoint=checkpoint, on_step=on_step,
        )
        health = monitor.health(f"utias robot {args.robot}")
        res.reader_stats = ut.stats.as_dict()
        lm = {s: l.xy for s, l in ut.landmarks.items()}
        summary = (
            base_summary(dataset, res)
            | {"robot": args.robot}
            | truth_figures(res)
            | landmark_figures(res, lm)
            | association_figures(res, lm)
        )
        extras["landmarks"] = np.array(list(lm.values()))
        extras["landmark_truth"] = lm
    elif dataset in (Dataset.CARMEN, Dataset.URG):
        if args.file is None:
            raise ConfigError(f"the {dataset.value} dataset needs the log FILE", "file")
        reader: Any = (
            CarmenReader(args.file, cfg.reader, skip)
            if dataset is Dataset.CARMEN
            else UrgReader(args.file, cfg.reader, skip)
        )
        fe = cfg.frontend

        def of(ev: Event) -> Sequence[Measurement] | None:
            # laser scans only; sonar readings of CARMEN logs are not used by these runs
            return scan_measurements(ev, fe) if isinstance(ev, Scan) else None

        monitor = ClockMonitor(_stream_of)
        events, scan_odo = with_odometry(monitor.watch(reader.events()), cfg.odometry)
        res = run_events(
            events,
            cfg.filter,
            cfg.run,
            of,
            progress=progress,
            start_from_truth=dataset is Dataset.CARMEN and cfg.reader.laser_pose_is_truth,
            checkpoint=checkpoint,
            on_step=on_step,
        )
        res.reader_stats = reader.stats.as_dict()
        health = getattr(reader, "health", None) or monitor.health(str(args.file))
        summary = (
            base_summary(dataset, res)
            | {"file": str(args.file), "odometry": cfg.odometry.source.value}
            | ({"odometry_counts": dict(scan_odo.counts)} if scan_odo is not None else {})
            | rpe_figures(res)
            | {f"reference_{k}": v for k, v in truth_figures(res).items()}
        )
    else:  # pragma: no cover - argparse restricts the choices
        raise ConfigError(f"unknown dataset {dataset}", "dataset")
    return apply_health(summary, health), res, extras


def _stream_of(ev: Event) -> str | None:
    """The clock stream an event belongs to, for :class:`ClockMonitor`."""
    if isinstance(ev, (Odometry, Velocity)):
        return "motion"
    if isinstance(ev, (GroundTruth, PositionFix)):
        return "reference"
    return "sensor"


def apply_health(summary: dict[str, Any], health: LogHealth) -> dict[str, Any]:
    """``summary`` with the log's health as ``log_health``, each warning on stderr (one
    line per kind), and, when the clock cannot be trusted, without the figures that need
    real seconds (log duration, real-time factors, relative pose errors)."""
    import sys

    for line in health.warnings():
        print(line, file=sys.stderr)
    out = dict(summary) | {"log_health": health.as_dict()}
    if not health.trusted:
        for k in ("log_duration_s", "realtime_factor", "realtime_factor_cpu"):
            if k in out:
                out[k] = None
        for k in ("rpe_trans_m", "rpe_rot_deg", "rpe_pairs"):
            out.pop(k, None)
        out["clock_untrusted_reason"] = health.reason
    return out


def steer_bias_parameters(sb: SteerBiasConfig) -> list[ParameterSpec]:
    """The Victoria Park car parameters to estimate (none unless ``estimate``): the
    steering offset (rad, random walk ``random_walk`` rad/sqrt(s)) and, with ``scale`` and
    ``lateral``, the steering gain error and the laser's lateral offset error (m), both
    constant."""
    if not sb.estimate:
        return []
    sig, walk = sb.prior()
    return [ParameterSpec(STEER_BIAS, np.zeros(sb.dim), np.diag(np.square(sig)),
                          np.diag(np.square(walk)))]


def _detections(ev: Event) -> Sequence[Measurement] | None:
    return ev.measurements if isinstance(ev, Detections) else None


def _plot(path: Path, dataset: Dataset, res: RunResult, extras: dict[str, Any]) -> None:
    extra = []
    if "fixes" in extras and len(extras["fixes"]):
        # GPS in the estimate's frame: align the fixes to the estimate
        ok = ~res.fix_jump
        pose, _ = align_rigid(res.fix_xy[ok], res.fix_est[ok, :2])
        extra.append((geo.transform_point(pose, res.fix_xy), "g.", "GPS (aligned)"))
    plot_map(
        path,
        est_traj=res.poses,
        true_traj=res.truth_poses if res.truth_poses.size else None,
        features=res.cml.map(),
        true_points=extras.get("landmarks"),
        title=f"cml run {dataset.value}",
        extra_points=extra,
        true_label={Dataset.CARMEN: "reference trajectory (corrected poses)",
                    Dataset.UTIAS: "reference trajectory (Vicon)"}.get(
                        dataset, "reference trajectory"),
    )


def format_summary(summary: dict[str, Any]) -> str:
    """The main figures as a two-column table."""
    keys = [
        "steps",
        "n_features_mapped",
        "realtime_factor",
        "ate_vs_gps_m",
        "ate_vs_gps_all_m",
        "ate_rmse_m",
        "robot_nees_mean",
        "landmark_error_median_m",
        "false_association_rate",
        "rpe_trans_m",
        "rpe_rot_deg",
    ]
    rows = []
    for k in keys:
        if k in summary:
            v = summary[k]
            rows.append(f"  {k:<26} {v:.4g}" if isinstance(v, float) else f"  {k:<26} {v}")
    return "\n".join(rows)
