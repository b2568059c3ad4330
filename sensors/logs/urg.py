"""Reader of the URG-04LX rover logs (CoreSLAM authors' data, ``urg04lx/exp1.dat``).

One scan per line of integers: token 0 the time stamp (microseconds), tokens 2 and 3 the
cumulative left and right wheel encoder ticks, tokens 24..705 the 682 ranges (mm) of
steps 44..725 of the URG-04LX (anticlockwise, step 384 straight ahead, 1024 steps per
turn), 0 meaning no return; the other tokens are unused robot fields.

Odometry: a differential-drive rover (wheel radius 77 mm, half axle 165 mm, 2000 ticks per
wheel turn). The wheel travels ``d_l, d_r`` since the previous line give the arc
``d = (d_l + d_r) / 2``, ``dtheta = (d_r - d_l) / (2 * half_axle)``, integrated exactly
(:func:`cmlkernel.geometry.unicycle_increment` over unit time). Each wheel's travel has
variance ``wheel_noise**2 * |d_wheel| + wheel_floor**2`` (random walk), mapped to the
increment through the arc's Jacobian. A tick count of 2000 per turn is what the scans
say: with it, scan matching between scans two apart agrees with the odometry's
translation to 2 % (the authors' code writes ``ticks * 180 / 2000`` degrees, then sums
the two wheels without halving, which is the same scale).

The laser sits ``laser_x`` = 145 mm ahead of the axle centre, which is the robot origin.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cmlkernel import geometry as geo
from cmlkernel.errors import CmlError, ConfigError
from cmlkernel.linalg import symmetrized
from cmlkernel.types import Odometry
from sensors.laser import RangeNoise, Scan
from sensors.logs.common import (
    Array,
    BadLine,
    Clock,
    Event,
    LineSource,
    ReaderStats,
    floats,
)


@dataclass(frozen=True)
class UrgConfig:
    """Options of the URG rover reader.

    Attributes:
        wheel_radius: wheel radius (m).
        half_axle: half the distance between the wheels (m).
        ticks_per_turn: encoder ticks per wheel turn.
        laser_x: laser ahead of the axle centre (m).
        wheel_noise: wheel travel noise density (m per sqrt(m)).
        wheel_floor: wheel travel standard deviation of any increment (m).
        first_step: URG step of the first logged range.
        front_step: URG step straight ahead.
        steps_per_turn: URG steps per full turn.
        n_beams: number of logged ranges.
        first_range_token: index of the first range in a line.
        min_range: ranges below this are error codes or no return (m).
        max_range: ranges above this are invalid (m).
        range_noise: range noise attached to every scan (URG-04LX: about 10 mm below 1 m,
            1 % beyond; check).
    """

    wheel_radius: float = 0.077
    half_axle: float = 0.165
    ticks_per_turn: float = 2000.0
    laser_x: float = 0.145
    wheel_noise: float = 0.03
    wheel_floor: float = 1e-3
    first_step: int = 44
    front_step: int = 384
    steps_per_turn: int = 1024
    n_beams: int = 682
    first_range_token: int = 24
    min_range: float = 0.02
    max_range: float = 5.6
    range_noise: RangeNoise = field(default_factory=lambda: RangeNoise(sigma=0.01, relative=0.01))

    def __post_init__(self) -> None:
        for k in ("wheel_radius", "half_axle", "ticks_per_turn", "steps_per_turn", "n_beams"):
            if not getattr(self, k) > 0:
                raise ConfigError(f"must be > 0, got {getattr(self, k)}", k)
        if not self.wheel_floor > 0:
            raise ConfigError("must be > 0 (positive definite covariance)", "wheel_floor")

    def angles(self) -> Array:
        """Beam angles ``(n_beams,)`` (rad, sensor frame, anticlockwise, 0 ahead)."""
        steps = self.first_step + np.arange(self.n_beams)
        step = 2 * np.pi / self.steps_per_turn
        return np.asarray((steps - self.front_step) * step, dtype=float)

    def metres_per_tick(self) -> float:
        return 2 * np.pi * self.wheel_radius / self.ticks_per_turn


def wheel_increment(d_left: float, d_right: float, cfg: UrgConfig) -> tuple[Array, Array]:
    """Robot-frame increment ``(3,)`` of a differential drive and its covariance.

    Args:
        d_left: left wheel travel (m).
        d_right: right wheel travel (m).
        cfg: rover geometry and wheel noise.

    Returns:
        ``delta (3,)`` and ``cov (3, 3)`` (exact arc; covariance through the Jacobian with
        respect to the two wheel travels).
    """
    d = 0.5 * (d_left + d_right)
    th = (d_right - d_left) / (2 * cfg.half_axle)
    u, J = geo.unicycle_increment(d, th, 1.0, jacobians=True)
    # d(d, th)/d(d_left, d_right)
    A = np.array([[0.5, 0.5], [-0.5 / cfg.half_axle, 0.5 / cfg.half_axle]])
    Jw = J @ A
    var = cfg.wheel_noise**2 * np.abs([d_left, d_right]) + cfg.wheel_floor**2
    cov = Jw @ np.diag(var) @ Jw.T
    return u, symmetrized(cov)


class UrgReader:
    """Streams a URG rover log as time-ordered odometry and scans.

    Args:
        path: the log file (plain or gzip).
        config: rover and scanner options.
        skip_bad_lines: count malformed lines in :attr:`stats` instead of raising.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        config: UrgConfig | None = None,
        skip_bad_lines: bool = False,
    ):
        self.path = Path(path)
        self.config = config or UrgConfig()
        self.skip_bad_lines = skip_bad_lines
        self.stats = ReaderStats()

    def __iter__(self) -> Iterator[Event]:
        return self.events()

    def events(self) -> Iterator[Event]:
        """One :class:`~cmlkernel.types.Odometry` (from the second line on) and one
        :class:`~sensors.laser.Scan` per line."""
        cfg = self.config
        src = LineSource(self.path, self.stats, self.skip_bad_lines)
        clock = Clock(src)
        angles = cfg.angles()
        angles.setflags(write=False)
        sensor = np.array([cfg.laser_x, 0.0, 0.0])
        end = cfg.first_range_token + cfg.n_beams
        mpt = cfg.metres_per_tick()

        def parse(tk: list[str]) -> tuple[float, float, float, Array]:
            if len(tk) < end:
                raise BadLine(f"expected at least {end} tokens, line has {len(tk)}")
            head = floats(tk, 0, 4, "time and encoder ticks")
            r = floats(tk, cfg.first_range_token, cfg.n_beams, "ranges") * 1e-3
            if np.any(r < 0):
                raise BadLine("negative range")
            return float(head[0]) * 1e-6, float(head[2]), float(head[3]), r

        prev: tuple[float, float] | None = None
        for lineno, (t, left, right, r) in src.records(parse):
            if clock.check(t, lineno) is None:
                continue
            if prev is not None:
                delta, cov = wheel_increment((left - prev[0]) * mpt, (right - prev[1]) * mpt, cfg)
                try:
                    odometry = Odometry(delta=delta, cov=cov, time=t)
                except CmlError as e:  # ticks so far apart the increment is not a number
                    src.fail(f"encoder ticks give no valid increment ({e})", lineno)
                    continue
                yield odometry
            prev = (left, right)
            yield Scan(
                time=t,
                angles=angles,
                ranges=r,
                valid=(r >= cfg.min_range) & (r <= cfg.max_range),
                sensor=sensor,
                sensor_id="urg",
                noise=cfg.range_noise,
            )
