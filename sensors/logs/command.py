"""``cml run``: CML on a real log of any registered dataset.

``cml run --dataset victoria-park | utias --robot N | carmen FILE | urg FILE | rosbag BAG
| sonar_uci [FILE] [--data-dir DIR] [--config YAML] [--out DIR] [--skip-bad-lines]
[--max-time S]``

Each dataset registers itself (:mod:`sensors.logs.registry`; the built-in ones are in
:mod:`sensors.logs.datasets`): its reader streams the log's events and its front end turns
observations into measurements; :class:`cmlkernel.runner.Runner` compounds the motion
between two observations into one increment (exactly what successive EKF predictions
would do) and makes every observation one :meth:`cmlkernel.pipeline.Cml.step`.
Association is never given: the defaults use JCBB; measurement labels (UTIAS barcodes) are
used only to score it. Laser scans (CARMEN, URG, ROS bags) go through a scan front end
first (line segments when a LINE feature type is registered, or point features from small
clusters); sonar rings (UCI) through the sonar front end.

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
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from enum import Enum, unique
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel import liveview
from cmlkernel.checkpoint import CHECKPOINT_NAME, Checkpointer
from cmlkernel.config import from_mapping, read_mapping, save_yaml
from cmlkernel.errors import CmlError, ConfigError, DataFormatError, NoEventsError
from cmlkernel.metrics import align_rigid, ate_rmse, relative_pose_errors
from cmlkernel.outputs import plot_map, staged_outputs, write_json, write_tum
from cmlkernel.pipeline import Cml, FilterConfig
from cmlkernel.runner import MotionAccumulator as MotionAccumulator  # re-exported
from cmlkernel.runner import (
    ParameterSpec,
    Runner,
    RunnerOptions,
    RunTrace,
)
from cmlkernel.smoothing_command import add_options as add_smoothing_options
from cmlkernel.smoothing_command import require_check
from cmlkernel.state import EntityKind
from cmlkernel.types import (
    Detections,
    GroundTruth,
    Measurement,
    MeasurementKind,
    Odometry,
    Velocity,
)
from sensors.laser import Scan
from sensors.logs.common import Event, PositionFix, resolve_data_dir
from sensors.logs.health import LogHealth
from sensors.logs.provisional import ProvisionalConfig, ProvisionalInitializer
from sensors.logs.registry import (
    DatasetSpec,
    InputKind,
    Reference,
    dataset_names,
    get_dataset,
)
from sensors.logs.victoria_park import STEER_BIAS, SteerBiasConfig

Array = NDArray[np.float64]


@unique
class Dataset(str, Enum):
    """Names of the built-in datasets (shorthands: every function here takes any name
    registered with :func:`sensors.logs.registry.register_dataset`)."""

    VICTORIA_PARK = "victoria-park"
    UTIAS = "utias"
    CARMEN = "carmen"
    URG = "urg"
    ROSBAG = "rosbag"
    SONAR_UCI = "sonar_uci"


def dataset_spec(dataset: str | DatasetSpec) -> DatasetSpec:
    """The registered dataset of a name (or the spec itself)."""
    return dataset if isinstance(dataset, DatasetSpec) else get_dataset(str(
        dataset.value if isinstance(dataset, Enum) else dataset))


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


def default_config_data(dataset: str | DatasetSpec) -> dict[str, Any]:
    """The packaged default configuration of ``dataset`` as plain data (empty when it
    has none: the configuration dataclass's defaults)."""
    spec = dataset_spec(dataset)
    if spec.default_config is None:
        return {}
    ref = resources.files("sensors.logs") / "configs" / spec.default_config
    with resources.as_file(ref) as path:
        return read_mapping(path)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_run_config(dataset: str | DatasetSpec, path: Path | None = None) -> Any:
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
        return from_mapping(dataset_spec(dataset).config, data)
    except ConfigError as e:
        raise ConfigError(e.message, e.key, source) from None


# ----------------------------------------------------------------------------- loop pieces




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
        trace: the runner's record of the run (step timing, NIS, ...).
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
    trace: RunTrace | None = None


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
    front_ends: Sequence[Any] = (),
) -> RunResult:
    """Run CML over a log's event stream with :class:`cmlkernel.runner.Runner`.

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
        front_ends: front ends that take part in the filter (given to ``Cml``; a sonar
            front end's grouping), installed when the filter is made.

    Returns:
        The :class:`RunResult`.
    """
    from cmlkernel.pipeline import make_initializer

    # known association: a feature is its label's landmark, and pruning it unconfirmed
    # would only throw its information away (the label's next reading maps it anew)
    provisional = (ProvisionalConfig(0, options.provisional.window)
                   if filter_config.association == "known" else options.provisional)
    init: Any = make_initializer(filter_config)
    if provisional.min_observations > 0:
        init = ProvisionalInitializer(provisional, init)

    def make(pose: Array | None) -> Cml:
        return Cml(filter_config, pose if pose is not None else initial_pose,
                   initializer=init, record=options.record, front_ends=front_ends)

    runner = Runner(
        make, measurements_of,
        RunnerOptions(max_time=options.max_time, min_step_interval=options.min_step_interval,
                      start_from_truth=start_from_truth),
        parameters=parameters, on_step=on_step, checkpoint=checkpoint,
        progress="time" if progress else None, progress_total=options.max_time)
    try:
        tr = runner.run(events)
    except NoEventsError:
        raise NoEventsError("the log produced no events") from None
    cml = runner.cml
    assert cml is not None
    return RunResult(
        cml=cml,
        times=tr.array("times"),
        poses=tr.array("poses", (3,)),
        truth_times=tr.array("ref_times"),
        truth_est=tr.array("ref_est", (3,)),
        truth_poses=tr.array("ref_poses", (3,)),
        truth_nees=tr.array("ref_nees"),
        fix_times=tr.array("fix_times"),
        fix_est=tr.array("fix_est", (3,)),
        fix_xy=tr.array("fix_xy", (2,)),
        fix_jump=np.array(tr.fix_jump, dtype=bool),
        pairings=list(tr.pairings),
        duration=tr.duration,
        wall=tr.wall,
        cpu=tr.cpu,
        reader_stats={},
        removed_features=getattr(cml.initializer, "removed", 0),
        trace=tr,
    )


# ----------------------------------------------------------------------------- summaries


def base_summary(dataset: str | DatasetSpec, res: RunResult) -> dict[str, Any]:
    """Figures every run has."""
    cml = res.cml
    n_pair = len(res.pairings)
    return {
        "dataset": dataset_spec(dataset).name,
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
        # known association: pairings by label and those its gate refused as outliers
        **({"known_association": dict(known_counts)}
           if isinstance(known_counts := getattr(cml.associator, "counts", None), dict)
           else {}),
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
    names = dataset_names()
    p.add_argument("--dataset", required=True, choices=names,
                   help="which log to run: " + "; ".join(
                       f"{n}: {get_dataset(n).help}" for n in names))
    p.add_argument("file", nargs="?", type=Path, default=None,
                   help="the log file or bag (" + ", ".join(
                       n for n in names if get_dataset(n).input is InputKind.FILE) + ")")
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
    dataset = get_dataset(args.dataset)
    cfg = load_run_config(dataset, args.config)
    if args.max_time is not None:
        if not (math.isfinite(args.max_time) and args.max_time > 0):
            raise ConfigError(f"must be a finite number > 0, got {args.max_time}",
                              "--max-time")
        cfg = _replace_run(cfg, max_time=args.max_time)
    require_check(args)
    smoothing = bool(getattr(args, "smoothing_check", False))
    if smoothing:
        steer_bias = getattr(getattr(cfg, "reader", None), "steer_bias", None)
        if steer_bias is not None and steer_bias.estimate:
            raise ConfigError("--smoothing-check: the smoother does not model parameter "
                              "states; turn the estimate off", "reader.steer_bias.estimate")
        cfg = _replace_run(cfg, record=True)
    out = args.out or Path("out") / (
        dataset.name if args.robot is None else f"{dataset.name}-robot{args.robot}"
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


def run_identity(dataset: str | DatasetSpec, cfg: Any,
                 args: argparse.Namespace) -> dict[str, Any]:
    """What makes a ``cml run`` the same run (its checkpoint fingerprint): the dataset,
    the input file or folder (path, size and modification time), the robot, the reader
    mode and the resolved configuration."""
    from cmlkernel.config import to_mapping

    src = args.file if args.file is not None else resolve_data_dir(args.data_dir)
    st = Path(src).stat()
    return {"dataset": dataset_spec(dataset).name, "input": str(Path(src).resolve()),
            "size": st.st_size,
            "mtime_ns": st.st_mtime_ns, "robot": args.robot,
            "skip_bad_lines": bool(args.skip_bad_lines), "config": to_mapping(cfg)}


def smoothing_figures(
    dataset: str | DatasetSpec, res: RunResult, out: Path, args: argparse.Namespace,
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
    ref = dataset_spec(dataset).reference
    if ref is Reference.GPS:
        figures |= {k: v for k, v in gps_figures(sm).items() if k.startswith("ate")}
    elif ref is Reference.TRUTH:
        figures |= {k: v for k, v in truth_figures(sm).items() if "nees" not in k}
        if truth:  # the filter's final map at the smoother's estimates
            figures |= landmark_figures(sm, truth, [
                (lm.label, check.landmarks[fid][0][:2])
                for fid, lm in check.problem.landmarks.items() if lm.ekf is not None])
    elif ref is Reference.CORRECTED:
        figures |= rpe_figures(sm) | {
            f"reference_{k}": v for k, v in truth_figures(sm).items() if "nees" not in k
        }
    # A log's record holds no reference at its steps, so the cross-check's own ATE figures
    # are undefined there: fill them with the filter's and the smoother's ATE against the
    # log's reference at the reference times, the figures the summary holds.
    key = {Reference.GPS: "ate_vs_gps_m", Reference.TRUTH: "ate_rmse_m",
           Reference.CORRECTED: "reference_ate_rmse_m"}.get(ref)
    if key is not None and key in figures:
        ekf = (gps_figures(res) if ref is Reference.GPS else
               {f"reference_{k}" if ref is Reference.CORRECTED else k: v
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


@dataclass
class DatasetContext:
    """What a dataset's ``execute`` gets (:class:`sensors.logs.registry.DatasetSpec`).

    Attributes:
        spec: the dataset.
        config: its resolved run configuration (``filter``, ``run`` and its own keys).
        file: the positional FILE (``None`` when not given).
        data_dir: ``--data-dir`` (``None``: ``$CML_DATA`` or the default folder).
        robot: ``--robot`` (``None`` when not given).
        skip_bad_lines: count malformed lines instead of stopping.
        progress: show a progress bar.
        checkpoint: the run's checkpointer.
        on_step: ``on_step(cml, report, event)`` after each step (a live view).
    """

    spec: DatasetSpec
    config: Any
    file: Path | None = None
    data_dir: Path | None = None
    robot: int | None = None
    skip_bad_lines: bool = False
    progress: bool = False
    checkpoint: Checkpointer | None = None
    on_step: Callable[[Cml, Any, Event], None] | None = None

    def input_file(self) -> Path:
        """The log FILE.

        Raises:
            ConfigError: (key ``file``) none was given.
        """
        if self.file is None:
            raise ConfigError(f"the {self.spec.name} dataset needs the log FILE", "file")
        return self.file

    def data_folder(self) -> Path:
        """The data folder (``--data-dir``, ``$CML_DATA`` or the default)."""
        return resolve_data_dir(self.data_dir)

    def run(self, events: Iterator[Event],
            measurements_of: Callable[[Event], Sequence[Measurement] | None], *,
            start_from_truth: bool = False, parameters: Sequence[ParameterSpec] = (),
            front_ends: Sequence[Any] = ()) -> RunResult:
        """Run ``events`` with the configured filter and loop options (:func:`run_events`)."""
        return run_events(events, self.config.filter, self.config.run, measurements_of,
                          start_from_truth=start_from_truth, progress=self.progress,
                          parameters=parameters, checkpoint=self.checkpoint,
                          on_step=self.on_step, front_ends=front_ends)


def execute(
    dataset: str | DatasetSpec, cfg: Any, args: argparse.Namespace,
    checkpoint: Checkpointer | None = None,
    on_step: Callable[[Cml, Any, Event], None] | None = None,
) -> tuple[dict[str, Any], RunResult, dict[str, Any]]:
    """Run ``dataset`` with ``cfg``; returns the summary, the result and plot extras
    (``checkpoint`` and ``on_step``: see :func:`run_events`).

    Raises:
        DataFormatError: the log holds no events of the dataset's format (an empty file,
            a file of another format), naming the file and the format expected.
    """
    spec = dataset_spec(dataset)
    if spec.needs_robot and getattr(args, "robot", None) is None:
        raise ConfigError(f"--robot N is required for the {spec.name} dataset", "robot")
    ctx = DatasetContext(spec, cfg, getattr(args, "file", None),
                         getattr(args, "data_dir", None), getattr(args, "robot", None),
                         bool(getattr(args, "skip_bad_lines", False)),
                         not getattr(args, "no_progress", False), checkpoint, on_step)
    try:
        figures, res, extras, health = spec.execute(ctx)
    except NoEventsError:
        where = ctx.file if spec.input is InputKind.FILE else ctx.data_dir
        raise DataFormatError(f"no {spec.name} events in this input (expected "
                              f"{spec.expected})",
                              str(where or resolve_data_dir(None))) from None
    return apply_health(base_summary(spec, res) | figures, health), res, extras


def stream_of(ev: Event) -> str | None:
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


def detections(ev: Event) -> Sequence[Measurement] | None:
    """The measurements of a ``Detections`` event (``None`` for other events)."""
    return ev.measurements if isinstance(ev, Detections) else None


def _plot(path: Path, dataset: DatasetSpec, res: RunResult, extras: dict[str, Any]) -> None:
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
        title=f"cml run {dataset.name}",
        extra_points=extra,
        true_label=dataset.reference_label,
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
