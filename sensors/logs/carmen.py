"""CARMEN log reader (plain or gzip): odometry, laser scans, sonar, corrected poses.

Line layouts (CARMEN logger), each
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
counted (``ignored_message:TYPE``).

Clock: before streaming, a first pass over the file reads every laser, odometry and
sonar line's chosen stamp and its text's resolution, and :mod:`sensors.logs.health`
checks and repairs them (:attr:`CarmenReader.health`): the laser stamps by
:func:`~sensors.logs.health.repair_clock` (backwards steps, repeated or zero stamps and
jumps replaced by the scan period, a clock too coarse for its period rebuilt from message
order), the odometry and sonar stamps placed between the repaired laser stamps around
them (:func:`~sensors.logs.health.retime_between`; the file order is the true order: the
Intel log's odometry jitters by a few tenths of a second). The stream is then
time-ordered; any stamp the rules still leave earlier than the last event is raised to it
and counted (``time_backwards``).

Odometry resets: in the corrected logs each laser line is followed by an ``ODOM`` that
repeats the laser line's corrected pose, with time stamp 0 (or garbage: the Intel log has
69 such lines stamped ``1e-42``, ``1.13``, ...). With ``reset_on_zero_time`` such a line
(directly after a laser line, the same pose to ``1e-6``) re-bases the odometry whatever
its stamp; an ``ODOM`` with time 0 anywhere else is an odometry reading with a missing
stamp (a log whose odometry stamps are all 0 still moves instead of re-basing on every
line).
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
from sensors.logs.health import (
    ClockReport,
    HealthConfig,
    LogHealth,
    repair_clock,
    retime_between,
    stamp_resolution,
)

#: the laser message types (each carries the corrected pose of the corrected logs)
LASER_MESSAGES = ("FLASER", "RLASER", "ROBOTLASER1")


def laser_pose_tokens(tk: list[str]) -> tuple[float, ...] | None:
    """The ``x y theta`` of a laser line's tokens (the robot pose for ``ROBOTLASER1``),
    or None when they cannot be read."""
    try:
        if tk[0] == "ROBOTLASER1":  # robot x y theta, then tv rv and three more fields
            return tuple(float(v) for v in tk[len(tk) - 11:len(tk) - 8])
        n = int(float(tk[1]))
        return tuple(float(v) for v in tk[2 + n:5 + n])
    except (ValueError, IndexError):
        return None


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
        reset_on_zero_time: the corrected logs' re-basing ``ODOM`` lines (module text)
            re-base the odometry.
        sonar_max_range: sonar ranges at or beyond this are no-echo (m).
        range_noise: range noise of the lasers, attached to every scan for the feature
            extractors (the logs round ranges to 1 cm; SICK LMS about 1 cm, check).
        health: the clock check and repair rules.
    """

    noise: IncrementNoise = field(default_factory=IncrementNoise)
    timestamp: TimeStamp = TimeStamp.IPC
    max_range: float = 50.0
    flaser_fov: float | None = None
    laser_pose_is_truth: bool = True
    reset_on_zero_time: bool = True
    sonar_max_range: float = 10.7
    range_noise: RangeNoise = field(default_factory=lambda: RangeNoise(sigma=0.02))
    health: HealthConfig = field(default_factory=HealthConfig)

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
        #: the clock's health and repairs (set when :meth:`events` starts)
        self.health: LogHealth | None = None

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

    # ------------------------------------------------------------------ clock

    def _clock_pass(self) -> dict[int, float]:
        """Read every laser, odometry and sonar line's stamp, check and repair them
        (module text); the repaired stamp of each line by line number. Lines whose stamp
        cannot be read are left to the streaming pass (which reports them)."""
        cfg = self.config
        idx = -3 if cfg.timestamp is TimeStamp.IPC else -1
        laser_ln: list[int] = []
        laser_t: list[float] = []
        laser_res: list[float] = []
        other_ln: list[int] = []
        other_t: list[float] = []
        other_slot: list[int] = []
        other_kind: list[bool] = []  # True for odometry
        resets = 0
        after_laser: tuple[float, ...] | None = None
        src = LineSource(self.path, ReaderStats(), True)
        try:
            for lineno, tk in src.lines():
                kind = tk[0]
                if kind not in LASER_MESSAGES and kind not in ("ODOM", "SONAR") or len(tk) < 4:
                    continue
                try:
                    t = float(tk[idx])
                except ValueError:
                    continue
                if kind in LASER_MESSAGES:
                    laser_ln.append(lineno)
                    laser_t.append(t)
                    laser_res.append(stamp_resolution(tk[idx]))
                    after_laser = laser_pose_tokens(tk)
                    continue
                if kind == "ODOM" and self._is_reset(tk, t, after_laser):
                    resets += 1
                    after_laser = None
                    continue
                after_laser = None
                other_ln.append(lineno)
                other_t.append(t)
                other_slot.append(len(laser_ln) - 1)
                other_kind.append(kind == "ODOM")
        except (OSError, EOFError, ValueError):
            pass  # an unreadable file is reported by the streaming pass
        h = HealthConfig() if cfg.health is None else cfg.health
        lt, laser_rep, kept = repair_clock(laser_t, laser_res, h, "laser")
        raw = np.asarray(other_t, dtype=float)
        slot = np.asarray(other_slot, dtype=np.intp)
        ot, _ = retime_between(raw, slot, lt, np.asarray(laser_t, float), kept,
                               laser_rep.period_s if laser_rep.period_s == laser_rep.period_s
                               else h.nominal_period)
        is_odom = np.asarray(other_kind, dtype=bool)
        health = LogHealth(source=str(self.path))
        if laser_t:
            health.clocks["laser"] = laser_rep
        if is_odom.any():
            health.clocks["odometry"] = self._odometry_report(
                raw[is_odom], ot[is_odom], h,
                laser_rep.period_s if laser_rep.period_s == laser_rep.period_s else 0.0)
            with_odo = np.unique(slot[is_odom])
            n_int = max(len(laser_t) - 1, 0)
            health.counts["scan_intervals_without_odometry"] = int(
                n_int - np.count_nonzero((with_odo >= 0) & (with_odo < n_int)))
        health.counts["odometry_resets"] = resets
        self.health = health
        out = dict(zip(laser_ln, lt.tolist()))
        out.update(zip(other_ln, ot.tolist()))
        return out

    @staticmethod
    def _odometry_report(raw: Array, repaired: Array, h: HealthConfig,
                         scan_period: float) -> ClockReport:
        """The odometry stamps' own health (the repair follows the laser clock); gaps are
        intervals longer than both ``gap_factor`` odometry periods and a scan period (the
        corrected logs skip the odometry of a standing robot)."""
        d = np.diff(raw)
        rep = ClockReport("odometry", n=int(raw.size), zero=int(np.count_nonzero(raw == 0)),
                          backwards=int(np.count_nonzero(d < 0)),
                          duplicates=int(np.count_nonzero(d == 0)))
        dr = np.diff(repaired)
        pos = dr[dr > 0]
        if pos.size:
            rep.period_s = float(np.median(pos))
            gaps = dr > max(h.gap_factor * rep.period_s, scan_period)
            rep.gaps = int(np.count_nonzero(gaps))
            rep.max_gap_s = float(dr[gaps].max()) if rep.gaps else 0.0
        rep.repaired = int(np.count_nonzero(repaired != raw))
        rep.rule = ("placed between the laser stamps around them, evenly by message order "
                    "where their own does not fit")
        return rep

    def _is_reset(self, tk: list[str], t: float, laser_pose: tuple[float, ...] | None) -> bool:
        """An ``ODOM`` that re-bases the odometry (module text)."""
        if not self.config.reset_on_zero_time or laser_pose is None:
            return False
        try:
            pose = [float(v) for v in tk[1:4]]
        except ValueError:
            return False
        return len(laser_pose) == 3 and all(abs(a - b) <= 1e-6 for a, b in zip(pose, laser_pose))

    # ------------------------------------------------------------------ stream

    def __iter__(self) -> Iterator[Event]:
        return self.events()

    def events(self) -> Iterator[Event]:
        """The log as one time-ordered stream: odometry increments, reference poses,
        scans and sonar readings."""
        cfg = self.config
        clock = self._clock_pass()
        src = LineSource(self.path, self.stats, self.skip_bad_lines)
        ref: Array | None = None
        after_laser: tuple[float, ...] | None = None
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
                    reset = self._is_reset(tk, t, after_laser)
                    after_laser = None
                    if reset and ref is not None:
                        ref = pose
                        self.stats.add(Reason.ODOMETRY_RESET)
                        continue
                    t = clock.get(lineno, t)
                    if ref is not None:
                        pending.append((t, geo.relative(ref, pose)))
                    ref = pose
                    continue
                if kind in LASER_MESSAGES:
                    t, scan, pose = (
                        self._flaser(tk) if kind != "ROBOTLASER1" else self._robotlaser(tk)
                    )
                    after_laser = tuple(float(v) for v in pose)
                    if lineno in clock and clock[lineno] != t:
                        t = clock[lineno]
                        scan = dataclasses.replace(scan, time=t)
                    yield from flush(t)
                    tt = stamp(t)
                    if tt != t:
                        scan = dataclasses.replace(scan, time=tt)
                    if cfg.laser_pose_is_truth:
                        yield GroundTruth(time=tt, pose=pose)
                    yield scan
                elif kind == "SONAR":
                    after_laser = None
                    s = self._sonar(tk)
                    if lineno in clock and clock[lineno] != s.time:
                        s = dataclasses.replace(s, time=clock[lineno])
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
