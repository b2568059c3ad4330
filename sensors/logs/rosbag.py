"""ROS 1 / ROS 2 bag reader for ``sensor_msgs/LaserScan`` and ``nav_msgs/Odometry``.

Uses the pure-Python ``rosbags`` package (optional extra ``ros``: ``pip install
cmlkernel[ros]``), imported only when a bag is opened, so ROS is never needed.

* ``sensor_msgs/LaserScan`` -> :class:`~sensors.laser.Scan`: beam ``i`` at
  ``angle_min + i * angle_increment`` (anticlockwise about +z, 0 along +x); a range is
  valid when finite and within ``[range_min, range_max]``; the scanner's pose on the robot
  is :attr:`RosbagConfig.laser_pose` (static transforms are not read);
* ``nav_msgs/Odometry`` -> :class:`~cmlkernel.types.Odometry` increments
  ``(-)p_{k-1} (+) p_k`` between successive planar poses (yaw from the quaternion), with
  an :class:`~sensors.logs.common.IncrementNoise` covariance (the message's covariance is
  that of the absolute pose, not of the increment).

Messages are streamed in the bag's time order; the event time is the message header's
stamp (or the bag's receive time, :attr:`RosbagConfig.use_header_stamp`), clamped so that
the stream never goes back in time (counted as ``time_backwards``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cmlkernel import geometry as geo
from cmlkernel.errors import CmlError, ConfigError, DataFormatError
from cmlkernel.types import Odometry
from sensors.laser import Scan
from sensors.logs.common import Event, IncrementNoise, ReaderStats, Reason

#: Message types the reader turns into events.
LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"


class MissingExtraError(CmlError, ImportError):
    """An optional dependency (extra) is not installed."""


@dataclass(frozen=True)
class RosbagConfig:
    """Options of the bag reader.

    Attributes:
        scan_topics: topics read as scans; empty: every ``LaserScan`` topic.
        odom_topic: the odometry topic; ``None``: the only ``Odometry`` topic (an error if
            there are several).
        laser_pose: pose ``(x m, y m, theta rad)`` of the scanner on the robot.
        noise: covariance model of odometry increments.
        use_header_stamp: event time from the header stamp (else the bag's receive time).
    """

    scan_topics: tuple[str, ...] = ()
    odom_topic: str | None = None
    laser_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    noise: IncrementNoise = field(default_factory=IncrementNoise)
    use_header_stamp: bool = True

    def __post_init__(self) -> None:
        if len(self.laser_pose) != 3:
            raise ConfigError(f"must be (x, y, theta), got {self.laser_pose}", "laser_pose")
        object.__setattr__(self, "scan_topics", tuple(self.scan_topics))


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Rotation about +z (rad) of a unit quaternion ``(x, y, z, w)``."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _stamp(header: Any) -> float:
    s = header.stamp
    return float(s.sec) + 1e-9 * float(s.nanosec)


class RosbagReader:
    """Streams laser scans and odometry of a ROS 1 (``.bag``) or ROS 2 (folder) bag.

    Args:
        path: the bag file (ROS 1) or folder (ROS 2).
        config: topics and noise.

    Attributes:
        stats: counts of clamped time stamps.
    """

    def __init__(self, path: str | os.PathLike[str], config: RosbagConfig | None = None):
        self.path = Path(path)
        self.config = config or RosbagConfig()
        self.stats = ReaderStats()
        if not self.path.exists():
            raise DataFormatError("bag does not exist", str(self.path))

    def _reader(self) -> Any:
        try:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore
        except ImportError:  # pragma: no cover - depends on the installation
            raise MissingExtraError(
                "reading ROS bags needs the 'rosbags' package: pip install cmlkernel[ros]"
            ) from None
        return AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))

    def _select(self, connections: Sequence[Any]) -> tuple[list[Any], list[Any]]:
        cfg = self.config
        scans = [
            c
            for c in connections
            if c.msgtype == LASER_SCAN and (not cfg.scan_topics or c.topic in cfg.scan_topics)
        ]
        odoms = [c for c in connections if c.msgtype == ODOMETRY]
        if cfg.odom_topic is not None:
            odoms = [c for c in odoms if c.topic == cfg.odom_topic]
            if not odoms:
                raise ConfigError(
                    f"no nav_msgs/Odometry topic {cfg.odom_topic!r} in {self.path}", "odom_topic"
                )
        elif len({c.topic for c in odoms}) > 1:
            raise ConfigError(
                f"several odometry topics {sorted({c.topic for c in odoms})}: choose one",
                "odom_topic",
            )
        missing = set(cfg.scan_topics) - {c.topic for c in scans}
        if missing:
            raise ConfigError(
                f"no LaserScan topics {sorted(missing)} in {self.path}", "scan_topics"
            )
        return scans, odoms

    def __iter__(self) -> Iterator[Event]:
        return self.events()

    def events(self) -> Iterator[Event]:
        """Scans and odometry increments in time order."""
        cfg = self.config
        sensor = np.asarray(cfg.laser_pose, dtype=float)
        last_t = -np.inf
        prev_pose: np.ndarray | None = None
        try:
            reader = self._reader()
            reader.open()
        except MissingExtraError:
            raise
        except Exception as e:  # rosbags raises its own error types for unreadable bags
            raise DataFormatError(f"cannot read bag: {e}", str(self.path)) from None
        try:
            scans, odoms = self._select(reader.connections)
            scan_ids = {id(c) for c in scans}
            for conn, bag_time, raw in reader.messages(connections=scans + odoms):
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as e:
                    raise DataFormatError(
                        f"cannot decode a {conn.msgtype} message on {conn.topic} "
                        f"at {bag_time} ns: {e}",
                        str(self.path),
                    ) from None
                t = _stamp(msg.header) if cfg.use_header_stamp else bag_time * 1e-9
                if t < last_t:
                    self.stats.add(Reason.TIME_BACKWARDS)
                    t = last_t
                last_t = t
                if id(conn) in scan_ids:
                    r = np.asarray(msg.ranges, dtype=float)
                    a = msg.angle_min + msg.angle_increment * np.arange(r.size)
                    valid = np.isfinite(r) & (r >= msg.range_min) & (r <= msg.range_max)
                    yield Scan(
                        time=t,
                        angles=a,
                        ranges=np.where(valid, r, 0.0),
                        valid=valid,
                        sensor=sensor,
                        sensor_id=conn.topic,
                    )
                else:
                    p = msg.pose.pose
                    q = p.orientation
                    pose = np.array(
                        [p.position.x, p.position.y, yaw_from_quaternion(q.x, q.y, q.z, q.w)]
                    )
                    if prev_pose is not None:
                        d = geo.relative(prev_pose, pose)
                        yield Odometry(delta=d, cov=cfg.noise.covariance(d), time=t)
                    prev_pose = pose
        finally:
            reader.close()
