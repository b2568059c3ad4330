"""CARMEN log reader (plain or gzip): odometry, laser scans, sonar, corrected poses.

Line layouts (CARMEN logger; see ``../shared/data/README.md`` and ``REFERENCE.md``), each
ending with ``ipc_timestamp ipc_hostname logger_timestamp``:

* ``PARAM name value`` -- kept in :attr:`CarmenReader.params`; ``robot_frontlaser_offset``,
  ``robot_rearlaser_offset``, ``robot_front_laser_max`` and ``robot_rear_laser_max`` set the
  laser poses on the robot and their maximum ranges;
* ``ODOM x y theta tv rv accel`` -- odometry pose; successive poses become
  :class:`~cmlkernel.types.Odometry` increments ``(-)p_{k-1} (+) p_k`` with an
  :class:`~sensors.logs.common.IncrementNoise` covariance. In the Radish "corrected"
  logs the odometry frame is re-based after every scan: an ``ODOM`` with time stamp 0
  carrying the corrected pose follows each ``FLASER``. Such a line re-bases the reference
  pose without yielding an increment (counted as ``odometry_reset``);
* ``FLASER n r1..rn x y theta odom_x odom_y odom_theta`` (``RLASER`` alike) -- a front
  (rear) :class:`~sensors.laser.Scan`, 180 beams = 1 degree steps from -90 to +89 degrees
  (odd counts span -90..+90); ``x y theta`` become a
  :class:`~cmlkernel.types.GroundTruth` when ``laser_pose_is_truth`` (the corrected logs);
* ``ROBOTLASER1 type start fov res max_range accuracy remission_mode n r1..rn m
  rem1..remm laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv
  forward_safety side_safety turn_axis`` -- a scan with its own angles; the sensor pose
  on the robot is ``(-)robot (+) laser``;
* ``SONAR cone n r1..rn [x y theta] * n`` -- a :class:`~sensors.logs.common.SonarReturns`
  (a :class:`~sensors.sonar.SonarRing`; beam width ``cone``) with the transducer poses
  when given (else None: a ring model's layout applies); ranges of 0 or at or beyond
  ``sonar_max_range`` are no returns.

Other message types (``NEFF``, ``SYNC``, ``TRUEPOS``, raw lasers, ...) are ignored and
counted (``ignored_message:TYPE``). Time stamps that go backwards (the Intel log's
odometry jitters by a few tenths of a second while the file order is the true order)
are repaired and counted (``time_backwards``) so that the stream stays time-ordered:
the odometry increments between two sensor lines are buffered and their stamps lowered
to the next stamp that follows them (a running minimum from the next sensor line back),
so a scan keeps its own stamp; a sensor stamp earlier than the last event is raised to it.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import Enum, unique
from pathlib import Path

import numpy as np

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError
from cmlkernel.types import GroundTruth, Odometry
from sensors.laser import RangeNoise, Scan
from sensors.logs.common import (
    Array,
    BadLine,
    Event,
    IncrementNoise,
    LineSource,
    ReaderStats,
    Reason,
    SonarReturns,
    floats,
    integer,
    prevalidated,
)


@unique
class TimeStamp(str, Enum):
    """Which of a CARMEN line's two time stamps to use."""

    IPC = "ipc"  #: when the message was published (third token from the end)
    LOGGER = "logger"  #: when the logger wrote it (last token)


@dataclass(frozen=True)
class CarmenConfig:
    """Options of the CARMEN reader.

    Attributes:
        noise: covariance model of odometry increments.
        timestamp: which time stamp to use.
        max_range: beams at or beyond this range are no-returns (m), unless the log's
            ``robot_front_laser_max`` / ``robot_rear_laser_max`` parameter says otherwise.
        flaser_fov: field of view of FLASER/RLASER scans (rad); ``None`` guesses from the
            beam count (even: ``pi`` in ``n`` steps, -90..+89 degrees for 180; odd:
            ``pi`` in ``n - 1`` steps).
        laser_pose_is_truth: treat the poses on laser lines as reference poses (true for
            the corrected logs: they hold the output of a laser SLAM system).
        reset_on_zero_time: an ``ODOM`` with time stamp 0 re-bases the odometry.
        sonar_max_range: sonar ranges at or beyond this are no-echo (m).
        range_noise: range noise of the lasers, attached to every scan for the feature
            extractors (the logs round ranges to 1 cm; SICK LMS about 1 cm, check).
    """

    noise: IncrementNoise = field(default_factory=IncrementNoise)
    timestamp: TimeStamp = TimeStamp.IPC
    max_range: float = 50.0
    flaser_fov: float | None = None
    laser_pose_is_truth: bool = True
    reset_on_zero_time: bool = True
    sonar_max_range: float = 10.7
    range_noise: RangeNoise = field(default_factory=lambda: RangeNoise(sigma=0.02))

    def __post_init__(self) -> None:
        object.__setattr__(self, "timestamp", TimeStamp(self.timestamp))
        if not self.max_range > 0:
            raise ConfigError(f"must be > 0, got {self.max_range}", "max_range")
        if self.flaser_fov is not None and not 0 < self.flaser_fov <= 2 * np.pi:
            raise ConfigError(f"must be in (0, 2 pi], got {self.flaser_fov}", "flaser_fov")


def flaser_angles(n: int, fov: float | None = None) -> Array:
    """Beam angles ``(n,)`` (rad, sensor frame, anticlockwise, 0 ahead) of an old-style
    ``FLASER``/``RLASER`` scan of ``n`` beams starting at ``-fov/2``.

    Without ``fov`` the field is 180 degrees: an even count has ``n`` steps of
    ``pi / n`` (180 beams: -90..+89 degrees), an odd count ``n - 1`` steps (181 beams:
    -90..+90 degrees).
    """
    if n < 1:
        return np.zeros(0)
    if fov is None:
        span = np.pi
        res = span / n if n % 2 == 0 else span / max(n - 1, 1)
    else:
        span = fov
        res = span / max(n - 1, 1)
    return np.asarray(-0.5 * span + res * np.arange(n), dtype=float)


#: the PARAM values the reader uses: numbers, checked when their line is read
NUMERIC_PARAMS = frozenset({"robot_frontlaser_offset", "robot_rearlaser_offset",
                            "robot_front_laser_max", "robot_rear_laser_max"})

#: what a CARMEN message type looks like (``ODOM``, ``ROBOTLASER1``, ``NEFF``)
MESSAGE_TYPE = re.compile(r"[A-Z][A-Z0-9_]{0,39}")


class CarmenReader:
    """Streams a CARMEN log as time-ordered events.

    Args:
        path: the log file (plain or gzip).
        config: reader options.
        skip_bad_lines: count malformed lines in :attr:`stats` instead of raising.

    Attributes:
        params: ``PARAM`` values read so far (strings).
        stats: counts of ignored and dropped readings (filled while iterating).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        config: CarmenConfig | None = None,
        skip_bad_lines: bool = False,
    ):
        self.path = Path(path)
        self.config = config or CarmenConfig()
        self.skip_bad_lines = skip_bad_lines
        self.stats = ReaderStats()
        self.params: dict[str, str] = {}

    # ------------------------------------------------------------------ helpers

    def _param(self, name: str, default: float) -> float:
        try:
            return float(self.params[name])
        except (KeyError, ValueError):
            return default

    def _time(self, tk: list[str], body: int) -> float:
        """The chosen time stamp of a line whose message body has ``body`` tokens after the
        message name."""
        if len(tk) < 1 + body + 3:
            raise BadLine(
                f"{tk[0]}: expected {body} values and 3 time/host fields, line has {len(tk)} tokens"
            )
        idx = -3 if self.config.timestamp is TimeStamp.IPC else -1
        return float(floats(tk, len(tk) + idx, 1, f"{tk[0]} time stamp")[0])

    def _laser_max(self, front: bool) -> float:
        name = "robot_front_laser_max" if front else "robot_rear_laser_max"
        return self._param(name, self.config.max_range)

    # ------------------------------------------------------------------ parsers

    def _odom(self, tk: list[str]) -> tuple[float, Array]:
        v = floats(tk, 1, 6, "ODOM x y theta tv rv accel")
        return self._time(tk, 6), v[:3].copy()

    def _flaser(self, tk: list[str]) -> tuple[float, Scan, Array]:
        front = tk[0] == "FLASER"
        if len(tk) < 2:
            raise BadLine(f"{tk[0]}: missing beam count")
        n = integer(tk[1], f"{tk[0]} beam count")
        if n < 0:
            raise BadLine(f"{tk[0]}: negative beam count {n}")
        if len(tk) != 2 + n + 6 + 3:
            raise BadLine(f"{tk[0]}: {n} beams need {2 + n + 9} tokens, line has {len(tk)}")
        t = self._time(tk, 1 + n + 6)
        r = floats(tk, 2, n, f"{tk[0]} ranges")
        pose = floats(tk, 2 + n, 3, f"{tk[0]} x y theta")
        offset = self._param("robot_frontlaser_offset" if front else "robot_rearlaser_offset", 0.0)
        sensor = np.array([offset, 0.0, 0.0]) if front else np.array([offset, 0.0, np.pi])
        scan = Scan(
            time=t,
            angles=flaser_angles(n, self.config.flaser_fov),
            ranges=r,
            valid=r < self._laser_max(front),
            sensor=sensor,
            sensor_id="front" if front else "rear",
            noise=self.config.range_noise,
        )
        return t, scan, pose

    def _robotlaser(self, tk: list[str]) -> tuple[float, Scan, Array]:
        head = floats(tk, 2, 5, "ROBOTLASER1 start fov res max_range accuracy")
        n = integer(tk[8] if len(tk) > 8 else "", "ROBOTLASER1 beam count")
        if n < 0 or len(tk) < 10 + n:
            raise BadLine(f"ROBOTLASER1: {n} beams do not fit in {len(tk)} tokens")
        r = floats(tk, 9, n, "ROBOTLASER1 ranges")
        m = integer(tk[9 + n], "ROBOTLASER1 remission count")
        rest = 10 + n + m
        if m < 0 or len(tk) != rest + 11 + 3:
            raise BadLine(
                f"ROBOTLASER1: {n} beams and {m} remissions need {rest + 14} tokens, "
                f"line has {len(tk)}"
            )
        poses = floats(tk, rest, 6, "ROBOTLASER1 laser and robot poses")
        t = self._time(tk, rest + 11 - 1)
        laser, robot = poses[:3], poses[3:6]
        start, _, res, max_range = head[0], head[1], head[2], head[3]
        limit = min(max_range, self._laser_max(True)) if max_range > 0 else self._laser_max(True)
        scan = Scan(
            time=t,
            angles=start + res * np.arange(n),
            ranges=r,
            valid=r < limit,
            sensor=geo.relative(robot, laser),
            sensor_id="robotlaser1",
            noise=self.config.range_noise,
        )
        return t, scan, robot.copy()

    def _sonar(self, tk: list[str]) -> SonarReturns:
        head = floats(tk, 1, 1, "SONAR cone angle")
        n = integer(tk[2] if len(tk) > 2 else "", "SONAR count")
        if n < 0:
            raise BadLine(f"SONAR: negative count {n}")
        r = floats(tk, 3, n, "SONAR ranges")
        extra = len(tk) - 3 - n - 3
        if extra == 3 * n:
            sensors = floats(tk, 3 + n, 3 * n, "SONAR offsets").reshape(n, 3)
        elif extra == 0:
            sensors = None
        else:
            raise BadLine(f"SONAR: {n} ranges need 0 or {3 * n} offset values, found {extra}")
        t = self._time(tk, len(tk) - 4)
        return SonarReturns(
            time=t,
            ranges=r,
            valid=(r > 0) & (r < self.config.sonar_max_range),
            sensors=sensors,
            beam_width=float(head[0]),
        )

    def _param_line(self, tk: list[str]) -> None:
        if len(tk) < 3:
            raise BadLine("PARAM: expected a name and a value")
        if tk[1] in NUMERIC_PARAMS:
            value = floats(tk, 2, 1, f"PARAM {tk[1]}")  # finite, or a bad line
            if tk[1].endswith("_max") and not value[0] > 0:
                raise BadLine(f"PARAM {tk[1]}: must be > 0, got {tk[2]}")
        self.params[tk[1]] = tk[2]

    # ------------------------------------------------------------------ stream

    def __iter__(self) -> Iterator[Event]:
        return self.events()

    def events(self) -> Iterator[Event]:
        """The log as one time-ordered stream: odometry increments, reference poses,
        scans and sonar readings."""
        cfg = self.config
        src = LineSource(self.path, self.stats, self.skip_bad_lines)
        ref: Array | None = None
        pending: list[tuple[float, Array]] = []  # odometry increments since the last sensor line
        last_t = -np.inf

        def flush(until: float) -> Iterator[Odometry]:
            """Emit the buffered increments with monotone times, none later than ``until``
            (the next sensor line's stamp) and none earlier than the last event."""
            nonlocal last_t
            times = [t for t, _ in pending] + [until]
            for k in range(len(times) - 2, -1, -1):
                times[k] = min(times[k], times[k + 1])
            for k, (t0, d) in enumerate(pending):
                t = max(times[k], last_t)
                if t != t0:
                    self.stats.add(Reason.TIME_BACKWARDS)
                last_t = t
                yield prevalidated(Odometry, delta=d, cov=cfg.noise.covariance(d), time=t)
            pending.clear()

        def stamp(t: float) -> float:
            nonlocal last_t
            if t < last_t:
                self.stats.add(Reason.TIME_BACKWARDS)
                return last_t
            last_t = t
            return t

        for lineno, tk in src.lines():
            kind = tk[0]
            try:
                if kind == "ODOM":
                    t, pose = self._odom(tk)
                    if cfg.reset_on_zero_time and t == 0.0 and ref is not None:
                        ref = pose
                        self.stats.add(Reason.ODOMETRY_RESET)
                        continue
                    if ref is not None:
                        pending.append((t, geo.relative(ref, pose)))
                    ref = pose
                elif kind in ("FLASER", "RLASER", "ROBOTLASER1"):
                    t, scan, pose = (
                        self._flaser(tk) if kind != "ROBOTLASER1" else self._robotlaser(tk)
                    )
                    yield from flush(t)
                    tt = stamp(t)
                    if tt != t:
                        scan = dataclasses.replace(scan, time=tt)
                    if cfg.laser_pose_is_truth:
                        yield GroundTruth(time=tt, pose=pose)
                    yield scan
                elif kind == "SONAR":
                    s = self._sonar(tk)
                    yield from flush(s.time)
                    tt = stamp(s.time)
                    if tt != s.time:
                        s = SonarReturns(
                            time=tt,
                            ranges=s.ranges,
                            valid=s.valid,
                            sensors=s.sensors,
                            beam_width=s.beam_width,
                            sensor_id=s.sensor_id,
                        )
                    yield s
                elif kind == "PARAM":
                    self._param_line(tk)
                elif MESSAGE_TYPE.fullmatch(kind):
                    self.stats.add(f"{Reason.IGNORED_MESSAGE.value}:{kind}")
                else:
                    raise BadLine(f"{kind[:40]!r} is not a CARMEN message type")
            except BadLine as e:
                src.fail(str(e), lineno)
        yield from flush(np.inf)
