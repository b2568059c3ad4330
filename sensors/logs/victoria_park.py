"""Victoria Park (Guivant & Nebot, ACFR) reader: car odometry, tree detections, GPS.

Files (see ``../shared/data/README.md``): ``inputs.dat`` (``t speed steering`` at 40 Hz,
speed from an encoder on the rear-left wheel), ``measurements.dat`` (``t range bearing
diameter``, one line per tree, lines of one scan share their time stamp; bearing in the
laser frame over ``[0, pi]``, ``pi/2`` straight ahead) and ``gps.dat`` (``t x y``).

Motion model (the dataset's documented car model, Guivant & Nebot): the encoder speed is
corrected to the rear-axle centre, ``v_c = v_e / (1 - tan(s) H / L)``, the turn rate is
``w = v_c tan(s) / L``, and the state is the *laser's* position with the vehicle heading,
so the robot-frame velocity of the state is ``(v_c - b w, a w, w)``. Each input is held
until the next one (Euler step, as in the model); intervals are cut at scan times so that
the filter predicts exactly to each scan.

Choice of motion event: this reader yields :class:`~cmlkernel.types.Odometry` increments
``delta = h (v_c - b w, a w, w)`` over each (sub-)interval of length ``h``, not
``Velocity`` events, because the car's increment has a lateral component (``a w``) that a
unicycle ``(v, omega)`` cannot express. The covariance comes from speed and steering
noise through the Jacobian ``J = d(rate)/d(v_e, s)``, computed vectorized over blocks of
inputs while the file is still streamed: for an input held over ``T`` seconds and a
sub-interval ``h`` of it, ``cov = h T J Q J^T`` with ``Q = diag(sigma_v^2, sigma_s^2)``, so
that cutting an interval does not change the total covariance (``sum h T = T^2``, the
usual per-step ``T^2 J Q J^T``).

Trees become RANGE_BEARING :class:`~cmlkernel.types.Measurement` s with robot-frame bearing
``bearing - pi/2`` (configurable offset), ``attrs={"diameter": d}`` and the laser's pose
on the state's frame as ``sensor`` (zero when the state is the laser position).
GPS fixes become :class:`~sensors.logs.common.PositionFix` events, flagged when they
jump faster than ``gps_jump_speed`` from the previous fix.
"""

from __future__ import annotations

import heapq
import itertools
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import Enum, unique
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError, NonFiniteError
from cmlkernel.types import Detections, Measurement, MeasurementKind, Odometry, check_covariance
from sensors.logs.common import (
    Array,
    Clock,
    Event,
    LineSource,
    PositionFix,
    ReaderStats,
    Reason,
    check_covariances,
    dataset_path,
    floats,
    merge_by_time,
    prevalidated,
    split_at,
)

#: Folder of the dataset inside the data folder.
SUBDIR = "victoria_park"


@unique
class VehicleOrigin(str, Enum):
    """Which point of the car the robot pose in the state refers to."""

    LASER = "laser"  #: the laser position (the dataset's model; sensor pose zero)
    REAR_AXLE = "rear_axle"  #: centre of the rear axle (sensor pose ``(a, b, 0)``)


@dataclass(frozen=True)
class CarModel:
    """Geometry of the utility car (dataset documentation).

    The laser is ``a`` = 3.78 m ahead of the rear axle, i.e. 0.95 m ahead of the front
    axle (the figure the data README gives as "ahead of the rear axle"). The log decides:
    tree detections of successive scans taken while the car turns, projected with dead
    reckoning, agree to 0.125 m (median, first 400 s) with a = 3.78 m but only to 0.27 m
    with a = 0.95 m; agreement is flat from 3.8 m on and worse below.

    Attributes:
        a: laser ahead of the rear axle (m).
        b: laser beside the rear axle centre, to the left (m).
        H: encoder (rear-left wheel) offset from the axle centre (m).
        L: wheel base (m).
    """

    a: float = 3.78
    b: float = 0.5
    H: float = 0.76
    L: float = 2.83

    def __post_init__(self) -> None:
        if not self.L > 0:
            raise ConfigError(f"wheel base must be > 0, got {self.L}", "L")


@dataclass(frozen=True)
class CarNoise:
    """Noise of the car's inputs, held constant over one input interval.

    Attributes:
        sigma_speed: speed standard deviation (m/s).
        speed_fraction: extra speed standard deviation per unit speed (fraction).
        sigma_steer: steering angle standard deviation (rad).
    """

    sigma_speed: float = 0.5
    speed_fraction: float = 0.05
    sigma_steer: float = float(np.deg2rad(3.0))

    def __post_init__(self) -> None:
        for k in ("sigma_speed", "speed_fraction", "sigma_steer"):
            if not getattr(self, k) >= 0:
                raise ConfigError(f"must be >= 0, got {getattr(self, k)}", k)


#: key of the steering-bias Jacobian in ``Odometry.extra_jacobians`` (re-keyed to the
#: state entity's id by the run)
STEER_BIAS = "steer_bias"


@dataclass(frozen=True)
class SteerBiasConfig:
    """Estimation of the steering sensor's zero offset as a filter state.

    When ``estimate`` is on, each odometry increment carries its Jacobian with respect to
    an additive steering offset ``beta`` (on top of the fixed ``steer_offset``), and the
    run adds ``beta`` to the state as a 1-dof parameter: the tree observations decide
    how much of it to apply.

    With ``scale`` the parameter gains the steering gain error ``k``: the steering angle is
    ``s (1 + k) + steer_offset + beta``. With ``lateral`` it gains ``db``, an error of the
    laser's lateral offset ``car.b`` (the state is the laser's position, so ``b`` enters
    the motion only, through the laser point's forward rate ``v_c - b w``; to first order
    together with the encoder's offset ``H`` as ``(H - b) w``). The order is
    ``(beta, k, db)`` with the components switched off left out.

    Attributes:
        estimate: estimate the offset.
        sigma0: prior standard deviation of ``beta`` (rad), mean zero.
        random_walk: its random-walk density (rad / sqrt(s)); ``0``: a constant.
        scale: also estimate the steering gain error ``k``.
        sigma_scale: prior standard deviation of ``k`` (fraction), mean zero.
        lateral: also estimate the lateral offset error ``db``.
        sigma_lateral: prior standard deviation of ``db`` (m), mean zero.
    """

    estimate: bool = False
    sigma0: float = 0.005
    random_walk: float = 0.0
    scale: bool = False
    sigma_scale: float = 0.05
    lateral: bool = False
    sigma_lateral: float = 0.5

    @property
    def dim(self) -> int:
        """Size of the parameter entity."""
        return 1 + int(self.scale) + int(self.lateral)

    def prior(self) -> tuple[Array, Array]:
        """Prior standard deviations and random-walk densities ``(dim,)`` of the
        components (only the offset walks)."""
        sig = [self.sigma0] + [self.sigma_scale] * self.scale + [self.sigma_lateral] * self.lateral
        walk = np.zeros(self.dim)
        walk[0] = self.random_walk
        return np.array(sig), walk

    def __post_init__(self) -> None:
        if not self.sigma0 > 0:
            raise ConfigError(f"must be > 0, got {self.sigma0}", "sigma0")
        if not self.random_walk >= 0:
            raise ConfigError(f"must be >= 0, got {self.random_walk}", "random_walk")
        if not self.sigma_scale > 0:
            raise ConfigError(f"must be > 0, got {self.sigma_scale}", "sigma_scale")
        if not self.sigma_lateral > 0:
            raise ConfigError(f"must be > 0, got {self.sigma_lateral}", "sigma_lateral")


@dataclass(frozen=True)
class VictoriaParkConfig:
    """Options of the Victoria Park reader.

    Attributes:
        car: car geometry.
        noise: input noise.
        origin: which point the robot pose refers to.
        sigma_range: tree range standard deviation (m).
        sigma_bearing: tree bearing standard deviation (rad).
        bearing_offset: added to the logged bearing to get the robot-frame bearing (rad).
        range_to_centre: add half the trunk diameter to the range (the laser sees the
            trunk's surface).
        steer_offset: added to the logged steering angle (rad): the steering sensor's
            zero offset.
        steer_bias: estimation of a further steering offset in the filter.
        laser_time_offset: added to the scan time stamps (s): a scan taken
            ``-laser_time_offset`` seconds before it was stamped.
        min_range: detections closer than this are dropped (m).
        max_range: detections farther than this are dropped (m).
        gps_jump_speed: a fix implying a speed above this from the previous one is
            flagged as a jump (m/s).
        block: inputs processed per vectorized block.
        sensor_id: name given to the laser's detections.
    """

    car: CarModel = field(default_factory=CarModel)
    noise: CarNoise = field(default_factory=CarNoise)
    origin: VehicleOrigin = VehicleOrigin.LASER
    sigma_range: float = 0.5
    sigma_bearing: float = float(np.deg2rad(1.0))
    bearing_offset: float = float(-np.pi / 2)
    range_to_centre: bool = False
    steer_offset: float = 0.0
    steer_bias: SteerBiasConfig = field(default_factory=SteerBiasConfig)
    laser_time_offset: float = 0.0
    min_range: float = 0.0
    max_range: float = float("inf")
    gps_jump_speed: float = 10.0
    block: int = 2048
    sensor_id: str = "laser"

    def __post_init__(self) -> None:
        if not (self.sigma_range > 0 and self.sigma_bearing > 0):
            raise ConfigError("measurement standard deviations must be > 0", "sigma_range")
        if self.block < 1:
            raise ConfigError(f"must be >= 1, got {self.block}", "block")
        object.__setattr__(self, "origin", VehicleOrigin(self.origin))
        if self.steer_bias.lateral and self.origin is not VehicleOrigin.LASER:
            raise ConfigError("the lateral offset is estimated only with origin 'laser' (it "
                              "enters the motion of the laser point)", "steer_bias.lateral")

    def sensor_pose(self) -> Array:
        """Pose ``(3,)`` of the laser in the robot frame of the state."""
        if self.origin is VehicleOrigin.LASER:
            return np.zeros(3)
        return np.array([self.car.a, self.car.b, 0.0])


def car_rates(
    speed: Array, steer: Array, car: CarModel, origin: VehicleOrigin = VehicleOrigin.LASER
) -> tuple[Array, Array]:
    """Robot-frame velocity of the state point and its Jacobian (the car model).

    Args:
        speed: encoder speeds ``(k,)`` (m/s, rear-left wheel).
        steer: steering angles ``(k,)`` (rad).
        car: the car's geometry.
        origin: the point of the car the state refers to.

    Returns:
        ``rate (k, 3)``: ``(dx/dt, dy/dt, dtheta/dt)`` in the robot frame (m/s, rad/s), and
        ``J (k, 3, 2)``: its derivative with respect to ``(speed, steer)``.
    """
    t = np.tan(steer)
    sec2 = 1.0 + t * t
    D = 1.0 - t * car.H / car.L
    vc = speed / D
    dvc_dv = 1.0 / D
    dvc_ds = speed * (car.H / car.L) * sec2 / (D * D)
    w = vc * t / car.L
    dw_dv = dvc_dv * t / car.L
    dw_ds = (dvc_ds * t + vc * sec2) / car.L
    rate = np.zeros(speed.shape + (3,))
    J = np.zeros(speed.shape + (3, 2))
    if origin is VehicleOrigin.LASER:
        rate[..., 0] = vc - car.b * w
        rate[..., 1] = car.a * w
        J[..., 0, 0] = dvc_dv - car.b * dw_dv
        J[..., 0, 1] = dvc_ds - car.b * dw_ds
        J[..., 1, 0] = car.a * dw_dv
        J[..., 1, 1] = car.a * dw_ds
    else:
        rate[..., 0] = vc
        J[..., 0, 0] = dvc_dv
        J[..., 0, 1] = dvc_ds
    rate[..., 2] = w
    J[..., 2, 0] = dw_dv
    J[..., 2, 1] = dw_ds
    return rate, J


class VictoriaParkReader:
    """Streams the Victoria Park log as time-ordered events.

    Args:
        data_dir: the data folder (``None``: resolved as in
            :func:`sensors.logs.common.resolve_data_dir`) or the ``victoria_park`` folder
            itself.
        config: reader options.
        skip_bad_lines: count malformed lines in :attr:`stats` instead of raising.

    Attributes:
        stats: counts of dropped readings (filled while iterating).
    """

    def __init__(
        self,
        data_dir: str | os.PathLike[str] | None = None,
        config: VictoriaParkConfig | None = None,
        skip_bad_lines: bool = False,
    ):
        self.folder = _folder(data_dir)
        self.config = config or VictoriaParkConfig()
        self.skip_bad_lines = skip_bad_lines
        self.stats = ReaderStats()

    def _source(self, name: str) -> LineSource:
        return LineSource(self.folder / name, self.stats, self.skip_bad_lines)

    # ------------------------------------------------------------------ streams

    def inputs(self) -> Iterator[tuple[float, float, float]]:
        """``(t s, speed m/s, steering rad)`` rows of ``inputs.dat``."""
        src = self._source("inputs.dat")
        clock = Clock(src)
        for lineno, v in src.records(lambda tk: floats(tk, 0, 3, "t speed steering")):
            if not math.isfinite(v[1] * v[1] + v[2] * v[2]):  # the noise model squares them
                src.fail(f"speed {v[1]:g} or steering {v[2]:g} out of range", lineno)
                continue
            if len(v) and clock.check(float(v[0]), lineno) is not None:
                yield float(v[0]), float(v[1]), float(v[2])

    def _input_blocks(self) -> Iterator[tuple[Array, Array, Array, Array, Array]]:
        """Blocks of held inputs: times ``(k+1,)`` (input ``i`` is held over
        ``[times[i], times[i+1])``), encoder speeds ``(k,)``, robot-frame rates ``(k, 3)``,
        rate covariances ``(k, 3, 3)`` (``J Q J^T``, per second squared) and the rates'
        derivatives with respect to the steering parameters ``(k, 3, d)`` (offset: per
        second per rad; gain error: per second, when ``steer_bias.scale``)."""
        cfg = self.config
        rows = self.inputs()
        prev: tuple[float, float, float] | None = next(rows, None)
        if prev is None:
            return
        while True:
            block = list(itertools.islice(rows, cfg.block))
            if not block:
                return
            arr = np.array([prev] + block)
            speed, steer = arr[:-1, 1], arr[:-1, 2] + cfg.steer_offset
            rate, J = car_rates(speed, steer, cfg.car, cfg.origin)
            sv = cfg.noise.sigma_speed + cfg.noise.speed_fraction * np.abs(speed)
            Q = np.zeros(speed.shape + (2, 2))
            Q[:, 0, 0] = sv**2
            Q[:, 1, 1] = cfg.noise.sigma_steer**2
            C = J @ Q @ np.swapaxes(J, -1, -2)
            C = 0.5 * (C + np.swapaxes(C, -1, -2))
            check_covariances(C, f"{self.folder / 'inputs.dat'} near t={arr[0, 0]}")
            if not np.all(np.isfinite(rate)):
                raise NonFiniteError(f"{self.folder / 'inputs.dat'} near t={arr[0, 0]}: car "
                                     "model: non-finite rate")
            dsteer = J[:, :, 1:2]
            dpar = [dsteer]
            if cfg.steer_bias.scale:
                dpar.append(arr[:-1, 2, None, None] * dsteer)
            if cfg.steer_bias.lateral:
                db = np.zeros_like(dsteer)
                db[:, 0, 0] = -rate[:, 2]
                dpar.append(db)
            yield arr[:, 0], speed, rate, C, np.concatenate(dpar, axis=2)
            prev = block[-1]

    def motion(self, cut_times: Iterator[float] | None = None) -> Iterator[Odometry]:
        """Odometry increments of the car model, one per input interval, cut at
        ``cut_times`` (sorted, s)."""
        cuts = iter(cut_times) if cut_times is not None else iter(())
        pending: list[float] = []
        bias = self.config.steer_bias.estimate
        for times, _, rate, C, dsteer in self._input_blocks():
            starts, ends = times[:-1], times[1:]
            T = ends - starts
            for i, t0, t1 in split_at(starts, ends, cuts, pending):
                h = t1 - t0
                ex = {STEER_BIAS: h * dsteer[i]} if bias else None
                yield prevalidated(Odometry, delta=h * rate[i], cov=(h * T[i]) * C[i], time=t1,
                                   extra_jacobians=ex)

    def compounded_motion(self, cut_times: Iterator[float]) -> Iterator[Odometry]:
        """The car's motion compounded from one cut time to the next: one
        :class:`Odometry` ending exactly at each cut time after the first input (and one
        for the motion after the last cut), equal to compounding the increments of
        :meth:`motion` one by one (as successive EKF predictions would), computed per
        block of inputs without a Python loop over them (see :func:`compound_segments`).
        With ``steer_bias.estimate`` each carries its Jacobian ``(3, d)`` with respect to
        the steering parameters (``sum_r J_r du_r/dp``, the same chain rule).

        Args:
            cut_times: sorted times (s) at which an increment must end (scans, fixes).
        """
        cuts = iter(cut_times)
        nxt = next(cuts, None)
        carry: tuple[Array, Array, Array] | None = None
        t_last = None
        bias = self.config.steer_bias.estimate
        for times, _, rate, C, dsteer in self._input_blocks():
            t_last = float(times[-1])
            inside = []
            while nxt is not None and nxt <= t_last:
                if nxt > times[0]:
                    inside.append(nxt)
                nxt = next(cuts, None)
            bounds = np.union1d(times, inside)
            h = np.diff(bounds)
            if h.size == 0:  # every input of the block at one time stamp: no motion
                continue
            i = np.searchsorted(times, bounds[:-1], side="right") - 1
            T = times[1:] - times[:-1]
            u = h[:, None] * rate[i]
            Q = (h * T[i])[:, None, None] * C[i]
            ends = np.isin(bounds[1:], inside)
            du = h[:, None, None] * dsteer[i] if bias else None
            deltas, covs, last_row, gs = _compound(u, Q, ends, du)
            if not (np.all(np.isfinite(deltas)) and np.all(np.isfinite(covs))):
                raise NonFiniteError(f"{self.folder / 'inputs.dat'} near t={times[0]:.3f}: "
                                     "the inputs give a non-finite motion increment (speed "
                                     "or steering out of range)")
            if gs is None:
                gs = np.zeros((len(deltas), 3, 0))
            if carry is not None:  # the block's first segment continues the last one
                d0, J1, J2 = geo.compose(carry[0], deltas[0], jacobians=True)
                covs[0] = J1 @ carry[1] @ J1.T + J2 @ covs[0] @ J2.T
                gs[0] = J1 @ carry[2] + J2 @ gs[0]
                deltas[0] = d0
            end_times = bounds[1:][last_row]
            n_closed = int(ends.sum())
            for k in range(n_closed):
                yield prevalidated(Odometry, delta=deltas[k], cov=covs[k],
                                   time=float(end_times[k]),
                                   extra_jacobians={STEER_BIAS: gs[k]} if bias else None)
            carry = (deltas[-1], covs[-1], gs[-1]) if n_closed < len(deltas) else None
        if carry is not None and t_last is not None:
            yield prevalidated(Odometry, delta=carry[0], cov=carry[1], time=t_last,
                               extra_jacobians={STEER_BIAS: carry[2]} if bias else None)

    def detections(self) -> Iterator[Detections]:
        """One :class:`Detections` per laser scan (lines sharing a time stamp)."""
        cfg = self.config
        src = self._source("measurements.dat")
        clock = Clock(src)
        R = np.diag([cfg.sigma_range**2, cfg.sigma_bearing**2])
        check_covariance(R, "victoria park tree R")
        sensor = cfg.sensor_pose()
        current: list[Measurement] = []
        t_cur: float | None = None
        for lineno, v in src.records(lambda tk: floats(tk, 0, 4, "t range bearing diameter")):
            t = clock.check(float(v[0]), lineno)
            if t is None:
                continue
            t += cfg.laser_time_offset
            r, b, d = float(v[1]), float(v[2]), float(v[3])
            if r <= 0 or d < 0:
                src.fail(f"range {r} and diameter {d} must be positive", lineno)
                continue
            if t_cur is not None and t != t_cur:
                yield Detections(time=t_cur, measurements=tuple(current), sensor_id=cfg.sensor_id)
                current = []
            t_cur = t
            if not (cfg.min_range <= r <= cfg.max_range):
                self.stats.add("out_of_range")
                continue
            if cfg.range_to_centre:
                r += 0.5 * d
            b += cfg.bearing_offset
            bearing = math.atan2(math.sin(b), math.cos(b))
            current.append(
                prevalidated(
                    Measurement,
                    kind=MeasurementKind.RANGE_BEARING,
                    z=np.array([r, bearing]),
                    R=R,
                    time=t,
                    sensor=sensor,
                    attrs={"diameter": d},
                    sensor_id=cfg.sensor_id,
                )
            )
        if t_cur is not None:
            yield Detections(time=t_cur, measurements=tuple(current), sensor_id=cfg.sensor_id)

    def gps(self) -> Iterator[PositionFix]:
        """GPS fixes of ``gps.dat`` (``t x y``), jumps flagged."""
        src = self._source("gps.dat")
        clock = Clock(src)
        prev: tuple[float, Array] | None = None
        for lineno, v in src.records(lambda tk: floats(tk, 0, 3, "t x y")):
            t = clock.check(float(v[0]), lineno)
            if t is None:
                continue
            xy = v[1:3].copy()
            jump = False
            if prev is not None and t > prev[0]:
                speed = float(np.hypot(*(xy - prev[1]))) / (t - prev[0])
                jump = speed > self.config.gps_jump_speed
            if jump:
                self.stats.add(Reason.GPS_JUMP)
            prev = (t, xy)
            yield PositionFix(time=t, xy=xy, jump=jump)

    def __iter__(self) -> Iterator[Event]:
        return self.events()

    def events(self, gps: bool = True, compound: bool = True) -> Iterator[Event]:
        """The whole log as one time-ordered stream: odometry (ending at every scan time
        and, when ``gps``, every fix time), GPS fixes (when ``gps``) and tree detections.

        Args:
            gps: include the GPS fixes (and end motion at their times, so that the
                estimate at a fix is the pose at its time stamp).
            compound: one increment per interval between scans/fixes
                (:meth:`compounded_motion`); else one per input interval (:meth:`motion`).
        """
        dets_for_cuts, dets = itertools.tee(self.detections())
        streams: list[Iterator[Event]] = [dets]
        cuts: Iterator[float] = (d.time for d in dets_for_cuts)
        if gps:
            fixes_for_cuts, fixes = itertools.tee(self.gps())
            streams.insert(0, fixes)
            cuts = heapq.merge(cuts, (f.time for f in fixes_for_cuts))
        motion = self.compounded_motion(cuts) if compound else self.motion(cuts)
        return merge_by_time(motion, *streams)


def compound_segments(u: Array, Q: Array, ends: NDArray[np.bool_]) -> tuple[Array, Array,
                                                                            NDArray[np.intp]]:
    """Compound consecutive robot-frame increments segment by segment, vectorized.

    The increments ``u_1 .. u_k`` are split into segments, each ending at a row flagged in
    ``ends`` (the rows after the last flag make one more, open, segment). A segment's
    increment is ``D = u_a (+) ... (+) u_b`` (paper 001, section 4: compounding) and its
    covariance ``sum_r J_r Q_r J_r^T`` with ``J_r = dD/du_r``, exactly what compounding the
    increments one at a time with first-order covariance propagation gives. With the prefix
    poses ``G_r = u_1 (+) ... (+) u_r`` (``G_0`` the identity), a segment is
    ``D = (-)G_{a-1} (+) G_b`` and, writing ``D = A (+) u_r (+) B``,
    ``J_r = J_1(A (+) u_r, B) J_2(A, u_r)`` with ``A = (-)G_{a-1} (+) G_{r-1}`` and
    ``B = (-)G_r (+) G_b`` (both Jacobians from :func:`cmlkernel.geometry.compose`).

    Args:
        u: increments ``(k, 3)`` (m, m, rad) in the frame of the pose before each.
        Q: their covariances ``(k, 3, 3)``.
        ends: ``(k,)`` True where a segment ends (after that row).

    Returns:
        the segment increments ``(s, 3)``, their covariances ``(s, 3, 3)`` (symmetric) and
        the last row of each segment ``(s,)``.
    """
    D, cov, last, _ = _compound(u, Q, ends, None)
    return D, cov, last


def _compound(u: Array, Q: Array, ends: NDArray[np.bool_], du: Array | None
              ) -> tuple[Array, Array, NDArray[np.intp], Array | None]:
    """:func:`compound_segments`, plus the segments' Jacobians ``sum_r J_r du_r``
    ``(s, 3, d)`` with respect to parameters when ``du`` ``(k, 3, d)`` (the increments'
    own Jacobians) is given."""
    k = u.shape[0]
    theta = np.concatenate([[0.0], np.cumsum(u[:, 2])])
    step_xy = np.einsum("rij,rj->ri", geo.rotation(theta[:-1]), u[:, :2])
    G = np.zeros((k + 1, 3))
    G[1:, :2] = np.cumsum(step_xy, axis=0)
    G[:, 2] = geo.wrap_angle(theta)
    last = np.flatnonzero(ends)
    if last.size == 0 or last[-1] != k - 1:
        last = np.append(last, k - 1)
    first = np.concatenate([[0], last[:-1] + 1])
    seg = np.repeat(np.arange(last.size), last - first + 1)  # segment of each row
    D = geo.relative(G[first], G[last + 1])
    rows = np.arange(k)
    A = geo.relative(G[first[seg]], G[rows])
    X, _, J2 = geo.compose(A, u, jacobians=True)
    B = geo.relative(G[rows + 1], G[last[seg] + 1])
    _, J1, _ = geo.compose(X, B, jacobians=True)
    J = J1 @ J2
    JQJ = J @ Q @ np.swapaxes(J, -1, -2)
    cov = np.add.reduceat(JQJ, first, axis=0)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    gs = None if du is None else np.add.reduceat(J @ du, first, axis=0)
    return D, cov, last, gs


def _folder(data_dir: str | os.PathLike[str] | None) -> Path:
    if data_dir is not None and (Path(data_dir) / "inputs.dat").exists():
        return Path(data_dir)
    return dataset_path(SUBDIR, data_dir)
