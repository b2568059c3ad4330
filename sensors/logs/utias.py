"""UTIAS Multi-Robot Cooperative Localization and Mapping (MRCLAM) reader, one robot at a time.

Files of a dataset folder (Leung et al., IJRR 2011; see ``../shared/data/README.md``):
``Barcodes.dat`` (``subject barcode``; subjects 1-5 robots, 6-20 landmarks),
``Landmark_Groundtruth.dat`` (``subject x y x_std y_std``), and per robot ``N``:
``RobotN_Odometry.dat`` (``t v omega``, commanded speeds), ``RobotN_Measurement.dat``
(``t barcode range bearing``, bearing in the robot frame, anticlockwise from the heading)
and ``RobotN_Groundtruth.dat`` (``t x y theta``, Vicon).

Events, in time order:

* :class:`~cmlkernel.types.Velocity` -- each odometry record held until the next one,
  cut at every measurement and truth time so that the filter predicts exactly there;
  covariance from :class:`VelocityNoise`;
* :class:`~cmlkernel.types.GroundTruth` -- Vicon interpolated (linear, heading wrapped) to
  the first odometry time, to every measurement time and to odometry times at least
  ``truth_period`` apart; a time the Vicon record does not cover (robot 1's ends at
  772 s) or that falls in a Vicon gap longer than ``max_truth_gap`` gets none (counted as
  ``no_truth``);
* :class:`~cmlkernel.types.Detections` -- the landmark measurements of one time stamp as
  RANGE_BEARING measurements whose ``label`` is the landmark's subject number (from the
  barcode; for scoring only) and ``attrs={"barcode": b}``. Sightings of other robots
  (``other_robot``) and barcodes that match no subject (``unknown_barcode``) are dropped
  and counted in :attr:`UtiasReader.stats`.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import numpy as np

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError
from cmlkernel.types import (
    Detections,
    GroundTruth,
    Measurement,
    MeasurementKind,
    Velocity,
    check_covariance,
)
from sensors.logs.common import (
    Array,
    Clock,
    DataNotFoundError,
    Event,
    LineSource,
    ReaderStats,
    Reason,
    dataset_path,
    floats,
    integer,
    merge_by_time,
    prevalidated,
    split_at,
)

#: Folder of dataset 6 inside the data folder.
SUBDIR = "utias_mrclam/MRCLAM_Dataset6"


@dataclass(frozen=True)
class VelocityNoise:
    """Noise of commanded unicycle speeds, as a random walk of the pose.

    ``sigma_v = v_floor + v_fraction |v|`` and ``sigma_omega = omega_floor +
    omega_fraction |omega| + omega_per_v |v|`` are the standard deviations of the speeds
    averaged over ``tau`` seconds; the speeds held over an interval ``dt`` then have
    covariance ``diag(sigma_v^2, sigma_omega^2) tau / dt``, so the increment's covariance
    grows linearly with time and does not depend on how often the log samples the speeds.
    The two are uncorrelated.

    Attributes:
        v_floor: speed standard deviation at rest (m/s).
        v_fraction: extra speed standard deviation per unit speed.
        omega_floor: turn-rate standard deviation at rest (rad/s).
        omega_fraction: extra turn-rate standard deviation per unit turn rate.
        omega_per_v: extra turn-rate standard deviation per unit speed (rad/m).
        tau: averaging time of those standard deviations (s).
    """

    v_floor: float = 0.02
    v_fraction: float = 0.1
    omega_floor: float = 0.05
    omega_fraction: float = 0.1
    omega_per_v: float = 0.2
    tau: float = 1.0

    def __post_init__(self) -> None:
        if not self.tau > 0:
            raise ConfigError(f"must be > 0, got {self.tau}", "tau")
        for k in ("v_floor", "v_fraction", "omega_floor", "omega_fraction", "omega_per_v"):
            if not getattr(self, k) >= 0:
                raise ConfigError(f"must be >= 0, got {getattr(self, k)}", k)
        if not (self.v_floor > 0 and self.omega_floor > 0):
            raise ConfigError("floors must be > 0 (positive definite covariance)", "v_floor")

    def covariance(self, v: float, omega: float, dt: float | None = None) -> Array:
        """``2 x 2`` covariance of ``(v, omega)`` held over ``dt`` seconds (``None``:
        averaged over ``tau``)."""
        sv = self.v_floor + self.v_fraction * abs(v)
        sw = self.omega_floor + self.omega_fraction * abs(omega) + self.omega_per_v * abs(v)
        scale = 1.0 if dt is None else self.tau / dt
        return np.array([[sv * sv * scale, 0.0], [0.0, sw * sw * scale]])


@dataclass(frozen=True)
class UtiasConfig:
    """Options of the UTIAS MRCLAM reader.

    Attributes:
        noise: odometry noise model.
        sigma_range: landmark range standard deviation at zero range (m).
        range_fraction: extra range standard deviation per metre of range.
        sigma_bearing: landmark bearing standard deviation (rad).
        max_range: landmark measurements beyond this range are dropped (``out_of_range``;
            far ranges are the noisiest).
        max_truth_gap: longest Vicon gap (s) interpolated over.
        truth_period: emit Vicon poses at least this often (s) in addition to measurement
            times; ``0`` for measurement times only.
        odometry_lag: the robot moves this long after a velocity command (s); each
            odometry record is applied from ``t + odometry_lag``.
        v_scale: factor applied to the commanded speed.
        omega_scale: factor applied to the commanded turn rate.
        omega_bias: added to the scaled commanded turn rate (rad/s).
        sensor_id: name given to the camera's detections.

    The commanded speeds of MRCLAM are not exactly what the robots did. Fitted against
    Vicon over 2 s windows on all five robots of dataset 6: the motion follows the
    commands by about 0.15 s, the heading changes by ``0.91 x`` the commanded turn minus
    ``0.0023 rad/s`` and the robot covers ``0.93 x`` the commanded distance (per robot
    0.90-0.93, -0.0012 to -0.0029 rad/s and 0.91-0.95). The calibration fields default to
    the raw log (0 s, 1, 1, 0); the packaged ``configs/utias.yaml`` sets the fitted values.
    (A least-squares fit of differentiated Vicon turn rates against the commands gives a
    scale of 0.55-0.7: that fit is biased by the bang-bang turn commands the robots only
    follow low-pass; the heading-change fit over windows is not.)
    """

    noise: VelocityNoise = field(default_factory=VelocityNoise)
    sigma_range: float = 0.05
    range_fraction: float = 0.05
    sigma_bearing: float = float(np.deg2rad(1.0))
    max_range: float = float("inf")
    max_truth_gap: float = 0.5
    truth_period: float = 1.0
    odometry_lag: float = 0.0
    v_scale: float = 1.0
    omega_scale: float = 1.0
    omega_bias: float = 0.0
    sensor_id: str = "camera"

    def __post_init__(self) -> None:
        if not (self.sigma_range > 0 and self.sigma_bearing > 0):
            raise ConfigError("measurement standard deviations must be > 0", "sigma_range")
        if not self.range_fraction >= 0:
            raise ConfigError(f"must be >= 0, got {self.range_fraction}", "range_fraction")
        if not self.max_truth_gap > 0:
            raise ConfigError(f"must be > 0, got {self.max_truth_gap}", "max_truth_gap")


@dataclass(frozen=True)
class Landmark:
    """A landmark's surveyed position.

    Attributes:
        subject: subject number (6-20 in MRCLAM).
        xy: position ``(2,)`` (m, Vicon frame).
        std: standard deviations of ``x`` and ``y`` ``(2,)`` (m).
    """

    subject: int
    xy: Array
    std: Array


class TruthInterpolator:
    """Linear interpolation of a time-ordered pose stream at non-decreasing query times.

    Args:
        samples: ``(t, pose (3,))`` in time order.
        max_gap: the longest gap between samples (s) to interpolate over.
    """

    def __init__(self, samples: Iterator[tuple[float, Array]], max_gap: float):
        self._it = samples
        self.max_gap = max_gap
        self._a: tuple[float, Array] | None = next(self._it, None)
        self._b: tuple[float, Array] | None = next(self._it, None)

    def at(self, t: float) -> Array | None:
        """The pose ``(3,)`` at time ``t`` (s), or ``None`` when ``t`` is not covered."""
        while self._b is not None and self._b[0] < t:
            self._a, self._b = self._b, next(self._it, None)
        a, b = self._a, self._b
        if a is None or t < a[0]:
            return None
        if t == a[0]:
            return cast("Array", a[1].copy())
        if b is None:
            return None
        if t == b[0]:
            return cast("Array", b[1].copy())
        if b[0] - a[0] > self.max_gap:
            return None
        h = b[0] - a[0]
        s = 0.0 if h <= 0 else (t - a[0]) / h
        d = geo.pose_difference(b[1], a[1])
        out = a[1] + s * d
        out[2] = float(geo.wrap_angle(out[2]))
        return out


class UtiasReader:
    """Streams one robot of an MRCLAM dataset as time-ordered events.

    Args:
        robot: robot number (1-5).
        data_dir: the data folder (``None``: resolved as in
            :func:`sensors.logs.common.resolve_data_dir`) or the dataset folder itself.
        config: reader options.
        skip_bad_lines: count malformed lines in :attr:`stats` instead of raising.

    Attributes:
        barcodes: ``barcode -> subject``.
        landmarks: ``subject -> Landmark`` (landmark ground truth).
        robot_subjects: subject numbers of robots (those with a ground-truth file).
        stats: counts of dropped readings (filled while iterating).
    """

    def __init__(
        self,
        robot: int,
        data_dir: str | os.PathLike[str] | None = None,
        config: UtiasConfig | None = None,
        skip_bad_lines: bool = False,
    ):
        self.folder = _folder(data_dir)
        self.robot = int(robot)
        self.config = config or UtiasConfig()
        self.skip_bad_lines = skip_bad_lines
        self.stats = ReaderStats()
        for kind in ("Odometry", "Measurement", "Groundtruth"):
            if not self._file(kind).exists():
                raise DataNotFoundError(f"robot {robot}: {self._file(kind)} does not exist")
        self.barcodes = self._read_barcodes()
        self.landmarks = self._read_landmarks()
        self.robot_subjects = frozenset(
            s
            for s in self.barcodes.values()
            if (self.folder / f"Robot{s}_Groundtruth.dat").exists()
        )

    def _file(self, kind: str) -> Path:
        return self.folder / f"Robot{self.robot}_{kind}.dat"

    def _source(self, path: Path) -> LineSource:
        return LineSource(path, self.stats, self.skip_bad_lines)

    def _read_barcodes(self) -> dict[int, int]:
        src = self._source(self.folder / "Barcodes.dat")
        out: dict[int, int] = {}
        for lineno, (s, b) in src.records(
            lambda tk: (
                (integer(tk[0], "subject"), integer(tk[1], "barcode"))
                if len(tk) >= 2
                else _short(tk, 2)
            )
        ):
            if b in out:
                src.fail(f"barcode {b} listed twice", lineno)
                continue
            out[b] = s
        return out

    def _read_landmarks(self) -> dict[int, Landmark]:
        src = self._source(self.folder / "Landmark_Groundtruth.dat")
        out: dict[int, Landmark] = {}
        for _, (s, v) in src.records(
            lambda tk: (
                integer(tk[0] if tk else "", "subject"),
                floats(tk, 1, 4, "x y x_std y_std"),
            )
        ):
            out[s] = Landmark(subject=s, xy=v[:2].copy(), std=v[2:4].copy())
        return out

    # ------------------------------------------------------------------ raw streams

    def odometry_records(self) -> Iterator[tuple[float, float, float]]:
        """``(t s, v m/s, omega rad/s)`` of the robot's odometry file (with the
        configured lag and scales applied)."""
        src = self._source(self._file("Odometry"))
        clock = Clock(src)
        cfg = self.config
        for lineno, v in src.records(lambda tk: floats(tk, 0, 3, "t v omega")):
            if not math.isfinite(v[1] * v[1] + v[2] * v[2]):  # the noise model squares them
                src.fail(f"speed {v[1]:g} or turn rate {v[2]:g} out of range", lineno)
                continue
            if clock.check(float(v[0]), lineno) is not None:
                yield (
                    float(v[0]) + cfg.odometry_lag,
                    cfg.v_scale * float(v[1]),
                    cfg.omega_scale * float(v[2]) + cfg.omega_bias,
                )

    def truth_records(self) -> Iterator[tuple[float, Array]]:
        """``(t s, pose (3,))`` Vicon samples of the robot."""
        src = self._source(self._file("Groundtruth"))
        clock = Clock(src)
        for lineno, v in src.records(lambda tk: floats(tk, 0, 4, "t x y theta")):
            if clock.check(float(v[0]), lineno) is not None:
                yield float(v[0]), v[1:4].copy()

    def detections(self) -> Iterator[Detections]:
        """Landmark measurements grouped by time stamp (other robots and unknown barcodes
        dropped and counted)."""
        cfg = self.config
        src = self._source(self._file("Measurement"))
        clock = Clock(src)
        check_covariance(np.diag([cfg.sigma_range**2, cfg.sigma_bearing**2]), "utias R")
        var_b = cfg.sigma_bearing**2
        sensor = np.zeros(3)
        current: list[Measurement] = []
        t_cur: float | None = None

        def parse(tk: list[str]) -> tuple[float, int, float, float]:
            v = floats(tk, 0, 4, "t barcode range bearing")
            return float(v[0]), integer(tk[1], "barcode"), float(v[2]), float(v[3])

        for lineno, (t, barcode, r, b) in src.records(parse):
            if clock.check(t, lineno) is None:
                continue
            if r <= 0:
                src.fail(f"range {r} must be positive", lineno)
                continue
            if t_cur is not None and t != t_cur and current:
                yield Detections(time=t_cur, measurements=tuple(current), sensor_id=cfg.sensor_id)
                current = []
            t_cur = t
            if r > cfg.max_range:
                self.stats.add("out_of_range")
                continue
            sigma_r = cfg.sigma_range + cfg.range_fraction * r
            if not math.isfinite(sigma_r * sigma_r):
                src.fail(f"range {r:g} out of range", lineno)
                continue
            subject = self.barcodes.get(barcode)
            if subject is None:
                self.stats.add(Reason.UNKNOWN_BARCODE)
                continue
            if subject in self.robot_subjects or subject not in self.landmarks:
                self.stats.add(
                    Reason.OTHER_ROBOT if subject in self.robot_subjects else Reason.UNKNOWN_BARCODE
                )
                continue
            current.append(
                prevalidated(
                    Measurement,
                    kind=MeasurementKind.RANGE_BEARING,
                    z=np.array([r, float(geo.wrap_angle(b))]),
                    R=np.diag([sigma_r * sigma_r, var_b]),
                    time=t,
                    sensor=sensor,
                    attrs={"barcode": barcode},
                    label=subject,
                    sensor_id=cfg.sensor_id,
                )
            )
        if t_cur is not None and current:
            yield Detections(time=t_cur, measurements=tuple(current), sensor_id=cfg.sensor_id)

    # ------------------------------------------------------------------ event stream

    def _truth_times(self, dets: Iterator[Detections]) -> Iterator[float]:
        """Sorted query times of the truth: first odometry time, measurement times, odometry
        times thinned to ``truth_period``."""
        period = self.config.truth_period

        def odo_times() -> Iterator[float]:
            last = -np.inf
            for t, _, _ in self.odometry_records():
                if t == last:
                    continue
                if last == -np.inf or (period > 0 and t - last >= period):
                    last = t
                    yield t

        last = None
        for t in merge_by_time_floats(odo_times(), (d.time for d in dets)):
            if t != last:
                last = t
                yield t

    def ground_truth(self, times: Iterator[float]) -> Iterator[GroundTruth]:
        """Vicon interpolated at sorted ``times`` (uncovered times counted as ``no_truth``)."""
        interp = TruthInterpolator(self.truth_records(), self.config.max_truth_gap)
        for t in times:
            p = interp.at(t)
            if p is None:
                self.stats.add(Reason.NO_TRUTH)
                continue
            yield GroundTruth(time=t, pose=p)

    def motion(self, cut_times: Iterator[float] | None = None) -> Iterator[Velocity]:
        """Velocity events, each odometry record held until the next, cut at ``cut_times``."""
        noise = self.config.noise
        cuts = iter(cut_times) if cut_times is not None else iter(())
        pending: list[float] = []
        recs = self.odometry_records()
        prev = next(recs, None)
        if prev is None:
            return
        for rec in recs:
            t0, v, w = prev
            prev = rec
            if rec[0] <= t0:
                continue
            for _, a, b in split_at(np.array([t0]), np.array([rec[0]]), cuts, pending):
                cov = noise.covariance(v, w, b - a)
                yield prevalidated(Velocity, v=v, omega=w, dt=b - a, cov=cov, time=b)

    def __iter__(self) -> Iterator[Event]:
        return self.events()

    def events(self) -> Iterator[Event]:
        """The robot's log as one time-ordered stream: velocities, truth, detections."""
        dets_for_times, dets = itertools.tee(self.detections())
        times_for_cuts, times_for_truth = itertools.tee(self._truth_times(dets_for_times))
        return merge_by_time(self.motion(times_for_cuts), self.ground_truth(times_for_truth), dets)


def merge_by_time_floats(*streams: Iterator[float]) -> Iterator[float]:
    """Merge sorted streams of times."""
    import heapq

    return heapq.merge(*streams)


def _short(tokens: list[str], n: int) -> tuple[int, int]:
    from sensors.logs.common import BadLine

    raise BadLine(f"expected {n} values, line has {len(tokens)}")


def _folder(data_dir: str | os.PathLike[str] | None) -> Path:
    if data_dir is not None and (Path(data_dir) / "Barcodes.dat").exists():
        return Path(data_dir)
    return dataset_path(SUBDIR, data_dir)
