"""``cml run --dataset carmen FILE`` and ``--dataset urg FILE``: laser logs (CARMEN, the
URG-04LX rover) through the scan front end, with wheel or scan-matched odometry."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from cmlkernel.pipeline import FilterConfig
from cmlkernel.types import Measurement
from sensors.laser import Scan
from sensors.logs.carmen import CarmenConfig, CarmenReader
from sensors.logs.command import (
    DatasetContext,
    RunOptions,
    RunResult,
    ScanFrontEndConfig,
    rpe_figures,
    scan_measurements,
    stream_of,
    truth_figures,
)
from sensors.logs.common import Event
from sensors.logs.health import ClockMonitor, LogHealth
from sensors.logs.registry import DatasetSpec, InputKind, Reference, register_dataset
from sensors.logs.scan_odometry import ScanOdometryConfig, with_odometry
from sensors.logs.urg import UrgConfig, UrgReader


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


def scan_front_end(cfg: ScanFrontEndConfig) -> Any:
    """``measurements_of(event)`` of laser logs: the measurements of scans (through
    :func:`sensors.logs.command.scan_measurements`), ``None`` for other events (sonar
    readings of CARMEN logs are not used by these runs)."""

    def of(ev: Event) -> Sequence[Measurement] | None:
        return scan_measurements(ev, cfg) if isinstance(ev, Scan) else None

    return of


def run_laser(ctx: DatasetContext, reader: Any, start_from_truth: bool
              ) -> tuple[dict[str, Any], RunResult, dict[str, Any], LogHealth]:
    """Run a laser log's ``reader`` with the configured odometry source and scan front
    end; the figures against the log's corrected poses where it has them."""
    cfg = ctx.config
    monitor = ClockMonitor(stream_of)
    events, scan_odo = with_odometry(monitor.watch(reader.events()), cfg.odometry)
    res = ctx.run(events, scan_front_end(cfg.frontend), start_from_truth=start_from_truth)
    res.reader_stats = reader.stats.as_dict()
    health = getattr(reader, "health", None) or monitor.health(str(ctx.file))
    figures = (
        {"file": str(ctx.file), "odometry": cfg.odometry.source.value}
        | ({"odometry_counts": dict(scan_odo.counts)} if scan_odo is not None else {})
        | rpe_figures(res)
        | {f"reference_{k}": v for k, v in truth_figures(res).items()}
    )
    return figures, res, {}, health


def execute_carmen(ctx: DatasetContext) -> tuple[dict[str, Any], RunResult, dict[str, Any],
                                                 LogHealth]:
    reader = CarmenReader(ctx.input_file(), ctx.config.reader, ctx.skip_bad_lines)
    return run_laser(ctx, reader, ctx.config.reader.laser_pose_is_truth)


def execute_urg(ctx: DatasetContext) -> tuple[dict[str, Any], RunResult, dict[str, Any],
                                              LogHealth]:
    reader = UrgReader(ctx.input_file(), ctx.config.reader, ctx.skip_bad_lines)
    return run_laser(ctx, reader, False)


CARMEN = register_dataset(DatasetSpec(
    name="carmen",
    help="a CARMEN log FILE (odometry, laser, corrected poses)",
    config=CarmenRun,
    default_config="carmen.yaml",
    expected="a CARMEN log: lines 'ODOM x y theta ...', 'FLASER n r1..rn ...'",
    input=InputKind.FILE,
    reference=Reference.CORRECTED,
    execute=execute_carmen,
    reference_label="reference trajectory (corrected poses)",
))

URG = register_dataset(DatasetSpec(
    name="urg",
    help="a URG-04LX rover log FILE (encoder ticks and scans)",
    config=UrgRun,
    default_config="urg.yaml",
    expected="a URG rover log: lines 'time ticks_l ticks_r ... ranges' of integers",
    input=InputKind.FILE,
    reference=Reference.NONE,
    execute=execute_urg,
))
