"""``cml run --dataset rosbag BAG``: a ROS 1 (``.bag``) or ROS 2 (folder) bag's
``sensor_msgs/LaserScan`` and ``nav_msgs/Odometry`` (:mod:`sensors.logs.rosbag`, optional
extra ``ros``) through the laser logs' scan front end and odometry source."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from cmlkernel.pipeline import FilterConfig
from sensors.logs.command import DatasetContext, RunOptions, RunResult, ScanFrontEndConfig
from sensors.logs.datasets.laser import run_laser
from sensors.logs.health import LogHealth
from sensors.logs.registry import DatasetSpec, InputKind, Reference, register_dataset
from sensors.logs.rosbag import RosbagConfig, RosbagReader
from sensors.logs.scan_odometry import ScanOdometryConfig


@dataclass(frozen=True)
class RosbagRun:
    """``cml run --dataset rosbag`` configuration."""

    reader: RosbagConfig = field(default_factory=RosbagConfig)
    frontend: ScanFrontEndConfig = field(default_factory=ScanFrontEndConfig)
    odometry: ScanOdometryConfig = field(default_factory=ScanOdometryConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    run: RunOptions = field(default_factory=RunOptions)


def execute(ctx: DatasetContext) -> tuple[dict[str, Any], RunResult, dict[str, Any],
                                          LogHealth]:
    return run_laser(ctx, RosbagReader(ctx.input_file(), ctx.config.reader), False)


SPEC = register_dataset(DatasetSpec(
    name="rosbag",
    help="a ROS 1 .bag FILE or ROS 2 bag folder (LaserScan and Odometry topics)",
    config=RosbagRun,
    default_config="rosbag.yaml",
    expected="a ROS 1 or ROS 2 bag with sensor_msgs/LaserScan and nav_msgs/Odometry",
    input=InputKind.FILE,
    reference=Reference.NONE,
    execute=execute,
))
