"""Reader of the UCI "Wall-Following Robot Navigation" sonar ring data (SCITOS G5).

``sensor_readings_24.csv``: one reading of the 24-transducer ultrasonic ring per row,
24 ranges (m, at most 5.0) then a class label (the wall-following action). The dataset
has no odometry and no time stamps: rows are sampled at 9 Hz, so row ``k`` gets time
``k / rate``. Transducer 1 looks ahead and the numbering proceeds clockwise in 15-degree
steps (the data's own description), so transducer ``k`` (from 0) looks along
``-k * 2 pi / 24`` in the robot frame (anticlockwise angles), mounted on a circle of
``ring_radius`` around the robot centre. A reading at ``max_range`` is a no-echo.

Yields :class:`~sensors.logs.common.SonarReturns` events -- :class:`~sensors.sonar.SonarRing`
firings (readings at or beyond ``max_range``, or below ``min_range``, are no returns); the
label of each row is available from
:meth:`UciSonarReader.rows`, and :meth:`UciSonarConfig.model` gives the ring model that
turns a reading into range measurements.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cmlkernel.errors import ConfigError
from cmlkernel.geometry import wrap_angle
from sensors.logs.common import (
    Array,
    BadLine,
    LineSource,
    ReaderStats,
    SonarReturns,
    dataset_path,
    floats,
)
from sensors.sonar import SonarRingModel

#: Folder of the dataset inside the data folder.
SUBDIR = "sonar_ring_uci"


@dataclass(frozen=True)
class UciSonarConfig:
    """Options of the UCI sonar ring reader.

    Attributes:
        n_sensors: transducers per row.
        rate: rows per second (Hz).
        clockwise: transducers are numbered clockwise from the front.
        ring_radius: radius of the circle the transducers sit on (m; the SCITOS G5 body
            is about 0.58 m across -- a default to check, not a published figure).
        max_range: a reading at or beyond this is a no-echo (m).
        min_range: a reading below this is no return (m; the Polaroid-like default of
            0.15 m is to check, the data's shortest reading is 0.34 m).
        beam_width: full opening angle of one transducer (rad).
        sigma_range_frac: range noise as a fraction of the reading (a default to check).
    """

    n_sensors: int = 24
    rate: float = 9.0
    clockwise: bool = True
    ring_radius: float = 0.29
    max_range: float = 5.0
    min_range: float = 0.15
    beam_width: float = float(np.deg2rad(30.0))
    sigma_range_frac: float = 0.01

    def __post_init__(self) -> None:
        if self.n_sensors < 1 or not self.rate > 0:
            raise ConfigError("n_sensors and rate must be positive", "n_sensors")

    def sensor_poses(self) -> Array:
        """Transducer poses ``(n, 3)`` on the robot (x m, y m, heading rad)."""
        k = np.arange(self.n_sensors)
        h = (-1.0 if self.clockwise else 1.0) * k * (2 * np.pi / self.n_sensors)
        h = wrap_angle(h)
        return np.stack([self.ring_radius * np.cos(h), self.ring_radius * np.sin(h), h], -1)

    def model(self) -> SonarRingModel:
        """The ring as a :class:`~sensors.sonar.SonarRingModel` (layout, range limits,
        noise), e.g. for :meth:`~sensors.sonar.SonarRing.measurements`."""
        return SonarRingModel(count=self.n_sensors, radius=self.ring_radius,
                              beam_width_deg=float(np.rad2deg(self.beam_width)),
                              min_range=self.min_range, max_range=self.max_range,
                              sigma_range_frac=self.sigma_range_frac, clockwise=self.clockwise)


class UciSonarReader:
    """Streams the UCI sonar ring readings.

    Args:
        path: the CSV file, or ``None`` for ``sensor_readings_24.csv`` in the data folder.
        data_dir: the data folder when ``path`` is ``None``.
        config: ring options.
        skip_bad_lines: count malformed lines in :attr:`stats` instead of raising.
    """

    def __init__(
        self,
        path: str | os.PathLike[str] | None = None,
        data_dir: str | os.PathLike[str] | None = None,
        config: UciSonarConfig | None = None,
        skip_bad_lines: bool = False,
    ):
        self.path = (
            Path(path)
            if path is not None
            else dataset_path(f"{SUBDIR}/sensor_readings_24.csv", data_dir)
        )
        self.config = config or UciSonarConfig()
        self.skip_bad_lines = skip_bad_lines
        self.stats = ReaderStats()

    def rows(self) -> Iterator[tuple[SonarReturns, str]]:
        """``(reading, class label)`` per row."""
        cfg = self.config
        n = cfg.n_sensors
        poses = cfg.sensor_poses()
        poses.setflags(write=False)
        src = LineSource(self.path, self.stats, self.skip_bad_lines, comment="#", delimiter=",")

        def parse(tk: list[str]) -> tuple[Array, str]:
            if len(tk) != n + 1:
                raise BadLine(f"expected {n} ranges and a label, line has {len(tk)} fields")
            r = floats(tk, 0, n, "ranges")
            if np.any(r < 0):
                raise BadLine("negative range")
            return r, tk[n]

        for k, (_, (r, label)) in enumerate(src.records(parse)):
            yield (
                SonarReturns(
                    time=k / cfg.rate,
                    ranges=r,
                    valid=(r >= cfg.min_range) & (r < cfg.max_range),
                    sensors=poses,
                    beam_width=cfg.beam_width,
                    sensor_id="ring",
                ),
                label,
            )

    def __iter__(self) -> Iterator[SonarReturns]:
        return self.events()

    def events(self) -> Iterator[SonarReturns]:
        """The readings as time-ordered events."""
        return (s for s, _ in self.rows())
