"""2-D laser scans and scanner models.

A :class:`Scan` holds one sweep: beam angles (rad, anticlockwise in the sensor frame, 0
along the sensor's x axis), ranges (m) and a validity mask, plus the pose of the sensor on
the robot. Invalid returns (below the minimum, above the maximum, error codes, NaN) are
masked and never turned into points.

A :class:`ScannerModel` describes one real scanner: its beam angles, range limits, range
noise, scan rate and mounting. It turns the raw ranges of one sweep into a :class:`Scan`,
refusing sweeps whose length does not match the model. The named models carry the
manufacturers' figures:

* Hokuyo URG-04LX (:func:`urg04lx`): steps 44..725 of 1024 per turn, step 384 straight
  ahead, 20-5600 mm; values below 20 mm are error codes, not ranges.
* IBEO LADAR 2D (:func:`ladar`): 270 deg at 1 deg, beams ``j = 0..270`` numbered
  anticlockwise with the scanner ``l_d`` behind the robot centre (paper 000, section 2.1).
* SICK LMS 200 (:func:`sick_lms`): 180 deg at 0.5 deg (361 beams) or 1 deg (181 beams),
  8 m or 80 m range mode.
* a custom scanner (:func:`custom_scanner`): any field of view and resolution.

:func:`scanner_from_mapping` builds any of them from a scenario mapping
(``{model: urg04lx | ladar | sick_lms | custom, ...}``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from enum import Enum, unique
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError, ShapeError

Array = NDArray[np.float64]


@unique
class Frame(str, Enum):
    """Frames a scan's points can be expressed in."""

    SENSOR = "sensor"  #: the scanner's own frame
    ROBOT = "robot"  #: the robot frame (through the sensor mounting)
    WORLD = "world"  #: the world frame (needs the robot pose)


@unique
class ScannerKind(str, Enum):
    """The scanner models known by name (scenario key ``model``)."""

    URG04LX = "urg04lx"
    LADAR = "ladar"
    SICK_LMS = "sick_lms"
    CUSTOM = "custom"


@unique
class SickRangeMode(str, Enum):
    """Range modes of the SICK LMS 200 family."""

    M8 = "8m"  #: 1 mm resolution up to 8.19 m
    M80 = "80m"  #: 10 mm resolution up to 81.9 m


class ScanLengthError(ShapeError):
    """A sweep's number of ranges does not match its scanner model.

    Attributes:
        model: name of the scanner model.
        expected: number of beams of the model.
        got: number of ranges received.
    """

    def __init__(self, model: str, expected: int, got: int, time: float | None = None):
        self.model = model
        self.expected = expected
        self.got = got
        when = f" at t={time}" if time is not None else ""
        super().__init__(
            f"scan{when}: scanner model {model!r} has {expected} beams, got {got} ranges"
        )


@dataclass(frozen=True)
class RangeNoise:
    """Range noise of a scanner: standard deviation ``max(sigma, relative * r)`` (m).

    Attributes:
        sigma: absolute standard deviation (m), the floor at short range.
        relative: standard deviation as a fraction of the range (the URG-04LX's 1 % beyond
            1 m is ``relative=0.01``).
    """

    sigma: float = 0.01
    relative: float = 0.0

    def __post_init__(self) -> None:
        if not (self.sigma > 0 and math.isfinite(self.sigma)):
            raise ConfigError(f"must be a positive finite number, got {self.sigma}", key="sigma")
        if not (self.relative >= 0 and math.isfinite(self.relative)):
            raise ConfigError(f"must be >= 0, got {self.relative}", key="relative")

    def std(self, ranges: ArrayLike) -> Array:
        """Standard deviation (m) of each range in ``ranges`` (m, any shape)."""
        r = np.asarray(ranges, dtype=float)
        if self.relative == 0.0:
            return np.full(r.shape, self.sigma)
        return cast(Array, np.maximum(self.sigma, self.relative * np.abs(r)))


@dataclass(frozen=True, eq=False)
class Scan:
    """One laser sweep.

    Attributes:
        time: time stamp (s).
        angles: beam angles ``(n,)`` in the sensor frame (rad).
        ranges: ranges ``(n,)`` (m); entries where ``valid`` is False are meaningless.
        valid: mask ``(n,)`` of usable returns; after construction it also excludes NaN,
            non-positive ranges and ranges outside ``[min_range, max_range]``.
        sensor: pose of the sensor on the robot ``(3,)``.
        sensor_id: name of the scanner.
        min_range: shortest usable range (m); shorter returns are masked.
        max_range: longest usable range (m); longer returns are masked.
        noise: the scanner's range noise, when known (feature extractors use it for the
            measurement covariances).
    """

    time: float
    angles: Array
    ranges: Array
    valid: NDArray[np.bool_] | None = None
    sensor: Array = field(default_factory=lambda: np.zeros(3))
    sensor_id: str = "laser"
    min_range: float = 0.0
    max_range: float = math.inf
    noise: RangeNoise | None = None

    def __post_init__(self) -> None:
        a = np.asarray(self.angles, dtype=float)
        r = np.asarray(self.ranges, dtype=float)
        if a.ndim != 1 or r.shape != a.shape:
            raise ShapeError(
                f"scan at t={self.time}: angles {a.shape} and ranges {r.shape} must be equal 1-D"
            )
        with np.errstate(invalid="ignore"):
            v = np.isfinite(r) & (r > 0) & (r >= self.min_range) & (r <= self.max_range)
        if self.valid is not None:
            vv = np.asarray(self.valid, dtype=bool)
            if vv.shape != r.shape:
                raise ShapeError(f"scan at t={self.time}: valid mask shape {vv.shape} != {r.shape}")
            v &= vv
        s = np.asarray(self.sensor, dtype=float)
        if s.shape != (3,):
            raise ShapeError(
                f"scan at t={self.time}: sensor pose must have shape (3,), got {s.shape}"
            )
        object.__setattr__(self, "angles", a)
        object.__setattr__(self, "ranges", r)
        object.__setattr__(self, "valid", v)
        object.__setattr__(self, "sensor", s)

    def __len__(self) -> int:
        return int(self.ranges.size)

    @property
    def n_valid(self) -> int:
        """Number of usable returns."""
        assert self.valid is not None
        return int(np.count_nonzero(self.valid))

    def valid_indices(self) -> NDArray[np.intp]:
        """Beam indices ``(k,)`` of the usable returns, in scan order."""
        assert self.valid is not None
        return np.flatnonzero(self.valid)

    def range_std(self, default: RangeNoise | None = None) -> Array:
        """Range standard deviation ``(n,)`` (m) of every beam, from :attr:`noise` (or
        ``default`` when the scan carries none; ``RangeNoise()`` when both are missing)."""
        noise = self.noise or default or RangeNoise()
        return noise.std(self.ranges)

    def points(self, frame: Frame | str = Frame.SENSOR, pose: ArrayLike | None = None) -> Array:
        """Usable returns as points ``(k, 2)`` (m) in scan order.

        Args:
            frame: :class:`Frame` of the result (``sensor``, ``robot`` or ``world``).
            pose: robot pose ``(3,)`` in the world frame; needed for ``world``.

        Returns:
            ``(k, 2)`` points, one per valid beam (masked beams never appear).
        """
        try:
            fr = Frame(frame)
        except ValueError:
            raise ConfigError(
                f"unknown frame {frame!r} (sensor, robot or world)", key="frame"
            ) from None
        v = self.valid
        assert v is not None
        a, r = self.angles[v], self.ranges[v]
        pts = np.stack([r * np.cos(a), r * np.sin(a)], -1)
        if fr is Frame.SENSOR:
            return pts
        if np.any(self.sensor):
            pts = geo.transform_point(self.sensor, pts)
        if fr is Frame.ROBOT:
            return pts
        if pose is None:
            raise ConfigError("frame='world' needs the robot pose", key="pose")
        return geo.transform_point(np.asarray(pose, dtype=float), pts)


@dataclass(frozen=True, eq=False)
class ScannerModel:
    """A scanner: beam geometry, range limits, noise, rate and mounting.

    Attributes:
        name: model name (``"urg04lx"``, ``"ladar"``, ...).
        kind: :class:`ScannerKind` of the model.
        angles: beam angles ``(n,)`` in the sensor frame (rad, anticlockwise, 0 ahead).
        min_range: shortest valid range (m).
        max_range: longest valid range (m).
        noise: range noise model.
        rate_hz: sweeps per second.
        sensor: pose of the scanner on the robot ``(3,)`` (m, m, rad).
        sensor_id: name given to the scans it produces.
    """

    name: str
    kind: ScannerKind
    angles: Array
    min_range: float
    max_range: float
    noise: RangeNoise = field(default_factory=RangeNoise)
    rate_hz: float = 10.0
    sensor: Array = field(default_factory=lambda: np.zeros(3))
    sensor_id: str = "laser"

    def __post_init__(self) -> None:
        a = np.asarray(self.angles, dtype=float)
        if a.ndim != 1 or a.size < 2 or not np.all(np.isfinite(a)):
            raise ShapeError(f"scanner {self.name!r}: angles must be a finite 1-D array of >= 2")
        if not np.all(np.diff(a) > 0):
            raise ShapeError(f"scanner {self.name!r}: beam angles must increase (anticlockwise)")
        if not (0 <= self.min_range < self.max_range):
            raise ConfigError(
                f"scanner {self.name!r}: need 0 <= min_range < max_range, got "
                f"{self.min_range}, {self.max_range}",
                key="min_range",
            )
        if not self.rate_hz > 0:
            raise ConfigError(f"scanner {self.name!r}: rate_hz must be > 0", key="rate_hz")
        s = np.asarray(self.sensor, dtype=float)
        if s.shape != (3,):
            raise ShapeError(f"scanner {self.name!r}: sensor pose must have shape (3,)")
        a.setflags(write=False)
        object.__setattr__(self, "angles", a)
        object.__setattr__(self, "sensor", s)

    @property
    def n_beams(self) -> int:
        """Number of beams per sweep."""
        return int(self.angles.size)

    @property
    def fov(self) -> float:
        """Angular span from the first to the last beam (rad)."""
        return float(self.angles[-1] - self.angles[0])

    @property
    def resolution(self) -> float:
        """Mean angular step between beams (rad)."""
        return self.fov / (self.n_beams - 1)

    @property
    def period(self) -> float:
        """Time between sweeps (s)."""
        return 1.0 / self.rate_hz

    def with_sensor(self, sensor: ArrayLike, sensor_id: str | None = None) -> ScannerModel:
        """The same model mounted at ``sensor`` ``(3,)`` on the robot."""
        return replace(self, sensor=np.asarray(sensor, dtype=float),
                       sensor_id=self.sensor_id if sensor_id is None else sensor_id)

    def scan(self, ranges: ArrayLike, time: float = 0.0,
             valid: ArrayLike | None = None) -> Scan:
        """A :class:`Scan` from one sweep of raw ranges.

        Args:
            ranges: ``(n_beams,)`` ranges (m) in beam order; NaN, values below
                :attr:`min_range` and above :attr:`max_range` are masked.
            time: time stamp (s).
            valid: optional extra mask ``(n_beams,)``.

        Returns:
            The scan, carrying this model's limits, noise and mounting.

        Raises:
            ScanLengthError: ``ranges`` does not hold :attr:`n_beams` values.
        """
        r = np.asarray(ranges, dtype=float)
        if r.ndim != 1 or r.size != self.n_beams:
            raise ScanLengthError(self.name, self.n_beams, int(r.size), time)
        return Scan(time, self.angles, r, None if valid is None else np.asarray(valid, bool),
                    self.sensor, self.sensor_id, self.min_range, self.max_range, self.noise)

    def scan_from_mm(self, values: ArrayLike, time: float = 0.0) -> Scan:
        """A :class:`Scan` from integer ranges in millimetres (the URG's raw values).

        Values below :attr:`min_range` (the URG's error codes 0-19) and above
        :attr:`max_range` are masked, never turned into ranges.
        """
        v = np.asarray(values)
        return self.scan(v.astype(float) / 1000.0, time)

    def points(self, ranges: ArrayLike) -> Array:
        """Sensor-frame points ``(..., n_beams, 2)`` of ranges ``(..., n_beams)`` (NaN where a
        return is invalid). Vectorized over any leading axes (many sweeps at once)."""
        r = np.asarray(ranges, dtype=float)
        if r.shape[-1:] != (self.n_beams,):
            raise ScanLengthError(self.name, self.n_beams, int(r.shape[-1]) if r.ndim else 1)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(r) & (r > 0) & (r >= self.min_range) & (r <= self.max_range)
        r = np.where(ok, r, np.nan)
        return np.stack([r * np.cos(self.angles), r * np.sin(self.angles)], -1)


# ---- named models -----------------------------------------------------------------------


@dataclass(frozen=True)
class Urg04lxConfig:
    """Hokuyo URG-04LX parameters (the figures of its PP reply).

    Attributes:
        amin: first valid step (AMIN).
        amax: last valid step (AMAX).
        afrt: step straight ahead (AFRT).
        ares: steps per full turn (ARES).
        dmin_mm: shortest range (DMIN, mm); smaller values are error codes.
        dmax_mm: longest range (DMAX, mm).
        rate_hz: sweeps per second (600 rpm -> 10 Hz).
        sigma: range noise floor (m): about 10 mm below 1 m.
        relative: relative range noise: about 1 % beyond 1 m.
        cluster: number of adjacent steps merged into one beam (GD/MD cluster count).
    """

    amin: int = 44
    amax: int = 725
    afrt: int = 384
    ares: int = 1024
    dmin_mm: int = 20
    dmax_mm: int = 5600
    rate_hz: float = 10.0
    sigma: float = 0.01
    relative: float = 0.01
    cluster: int = 1


def urg_step_angles(start: int, end: int, cluster: int, afrt: int, ares: int) -> Array:
    """Beam angles (rad) of URG steps ``start..end`` grouped by ``cluster``.

    ``angle = (step - AFRT) * 2 pi / ARES``; a cluster of steps is given the mean angle of
    its steps (the last group may be shorter). Returns ``(ceil((end-start+1)/cluster),)``.
    """
    if cluster < 1 or end < start:
        raise ConfigError(f"need end >= start and cluster >= 1, got {start}..{end}/{cluster}",
                          key="cluster")
    steps = np.arange(start, end + 1, dtype=float)
    n = -(-steps.size // cluster)
    pad = n * cluster - steps.size
    groups = np.concatenate([steps, np.full(pad, np.nan)]).reshape(n, cluster)
    centre = np.nanmean(groups, axis=1)
    return cast(Array, (centre - afrt) * (2.0 * np.pi / ares))


def urg04lx(config: Urg04lxConfig | None = None, sensor: ArrayLike = (0.0, 0.0, 0.0),
            sensor_id: str = "urg04lx", start: int | None = None,
            end: int | None = None) -> ScannerModel:
    """The Hokuyo URG-04LX model: 682 beams (steps 44..725 of 1024), 0.02-5.6 m.

    Args:
        config: the sensor's parameters (defaults from the data sheet; a PP reply gives the
            device's own, see :meth:`sensors.urg.UrgParameters.model`).
        sensor: mounting pose on the robot ``(3,)``.
        sensor_id: name of the scans.
        start, end: a sub-range of steps (GD/MD start and end); default AMIN..AMAX.
    """
    c = config or Urg04lxConfig()
    s = c.amin if start is None else start
    e = c.amax if end is None else end
    if not (0 <= s <= e):
        raise ConfigError(f"URG steps {s}..{e} are not an increasing range", key="start")
    angles = urg_step_angles(s, e, c.cluster, c.afrt, c.ares)
    return ScannerModel("urg04lx", ScannerKind.URG04LX, angles, c.dmin_mm / 1000.0,
                        c.dmax_mm / 1000.0, RangeNoise(c.sigma, c.relative), c.rate_hz,
                        np.asarray(sensor, dtype=float), sensor_id)


@dataclass(frozen=True)
class LadarConfig:
    """IBEO LADAR 2D as used in paper 000 (section 2.1 and section 4).

    Attributes:
        l_d: distance (m) from the scanner centre to the robot centre. Following the
            paper's conversion ``p_j = p_c + l_j u_j - l_d (cos theta_c, sin theta_c)`` the
            scanner sits ``l_d`` *behind* the robot centre; a negative value puts it ahead.
        resolution_deg: angular step (deg); the paper used 1 deg (0.6 deg is available).
        fov_deg: field of view (deg), 270 deg centred on the robot's heading.
        min_range: shortest range (m) (check: not given in the paper).
        max_range: longest range (m) (check: not given in the paper).
        rate_hz: sweeps per second; the paper used 5 (8 available).
        sigma: range noise (m) (check).
    """

    l_d: float = 0.0
    resolution_deg: float = 1.0
    fov_deg: float = 270.0
    min_range: float = 0.3
    max_range: float = 40.0
    rate_hz: float = 5.0
    sigma: float = 0.03


def ladar_beam_angle(j: ArrayLike, resolution_deg: float = 1.0) -> Array:
    """Robot-frame direction (rad) of LADAR beam ``j`` (paper 000, section 2.1).

    The paper numbers beams ``j = 0, 1, ..., 270`` anticlockwise and writes the direction
    as ``(j - 45) pi / 180 - pi / 2`` relative to the robot heading, i.e. ``j = 135`` looks
    straight ahead. For other resolutions beam ``j`` is ``j * resolution_deg - 135`` deg.
    """
    j = np.asarray(j, dtype=float)
    return np.deg2rad(j * resolution_deg - 45.0) - np.pi / 2


def ladar(config: LadarConfig | None = None, sensor_id: str = "ladar") -> ScannerModel:
    """The IBEO LADAR 2D model with the paper-000 beam numbering and offset ``l_d``.

    Beam ``j`` of the returned model is the paper's beam ``j``; the scanner is mounted at
    ``(-l_d, 0, 0)`` on the robot, so ``Scan.points('world', pose)`` reproduces the
    paper's ``p_j`` exactly.
    """
    c = config or LadarConfig()
    n = _beam_count(c.fov_deg, c.resolution_deg, "resolution_deg")
    # beam j at j * resolution - fov / 2; for 270 deg this is the paper's (j - 45) - 90 deg
    angles = np.deg2rad(-c.fov_deg / 2.0 + c.resolution_deg * np.arange(n))
    return ScannerModel("ladar", ScannerKind.LADAR, angles, c.min_range, c.max_range,
                        RangeNoise(c.sigma), c.rate_hz, np.array([-c.l_d, 0.0, 0.0]), sensor_id)


@dataclass(frozen=True)
class SickLmsConfig:
    """SICK LMS 200 family: 180 deg scans.

    Attributes:
        resolution_deg: 0.5 (361 beams) or 1.0 (181 beams).
        range_mode: :class:`SickRangeMode` (8 m at 1 mm or 80 m at 10 mm).
        min_range: shortest range (m) (check).
        rate_hz: sweeps per second (75 Hz at 1 deg; 37.5 at 0.5 deg).
        sigma: range noise (m), about 1 cm (check).
    """

    resolution_deg: float = 0.5
    range_mode: SickRangeMode = SickRangeMode.M8
    min_range: float = 0.05
    rate_hz: float = 37.5
    sigma: float = 0.01


def sick_lms(config: SickLmsConfig | None = None, sensor: ArrayLike = (0.0, 0.0, 0.0),
             sensor_id: str = "sick_lms") -> ScannerModel:
    """The SICK LMS model: beams from -90 to +90 deg at 0.5 or 1 deg, 8 or 80 m."""
    c = config or SickLmsConfig()
    if c.resolution_deg not in (0.5, 1.0):
        raise ConfigError(f"SICK LMS resolution must be 0.5 or 1 deg, got {c.resolution_deg}",
                          key="resolution_deg")
    mode = SickRangeMode(c.range_mode)
    max_range = 8.0 if mode is SickRangeMode.M8 else 80.0
    n = _beam_count(180.0, c.resolution_deg, "resolution_deg")
    angles = np.deg2rad(-90.0 + c.resolution_deg * np.arange(n))
    return ScannerModel("sick_lms", ScannerKind.SICK_LMS, angles, c.min_range, max_range,
                        RangeNoise(c.sigma), c.rate_hz, np.asarray(sensor, dtype=float),
                        sensor_id)


@dataclass(frozen=True)
class CustomScannerConfig:
    """A scanner of any geometry: beams every ``resolution_deg`` over ``fov_deg`` centred
    on the sensor's x axis.

    Attributes:
        fov_deg: field of view (deg), at most 360.
        resolution_deg: angular step (deg).
        min_range: shortest range (m).
        max_range: longest range (m).
        rate_hz: sweeps per second.
        sigma: range noise floor (m).
        relative: relative range noise.
    """

    fov_deg: float = 180.0
    resolution_deg: float = 1.0
    min_range: float = 0.05
    max_range: float = 10.0
    rate_hz: float = 10.0
    sigma: float = 0.01
    relative: float = 0.0


def custom_scanner(config: CustomScannerConfig | None = None,
                   sensor: ArrayLike = (0.0, 0.0, 0.0), sensor_id: str = "laser") -> ScannerModel:
    """A scanner from a :class:`CustomScannerConfig`."""
    c = config or CustomScannerConfig()
    if not 0 < c.fov_deg <= 360.0:
        raise ConfigError(f"fov_deg must be in (0, 360], got {c.fov_deg}", key="fov_deg")
    n = _beam_count(c.fov_deg, c.resolution_deg, "resolution_deg")
    if c.fov_deg >= 360.0 and math.isclose((n - 1) * c.resolution_deg, 360.0):
        n -= 1  # a full turn: the last beam would repeat the first
    angles = np.deg2rad(-c.fov_deg / 2.0 + c.resolution_deg * np.arange(n))
    return ScannerModel("custom", ScannerKind.CUSTOM, angles, c.min_range, c.max_range,
                        RangeNoise(c.sigma, c.relative), c.rate_hz,
                        np.asarray(sensor, dtype=float), sensor_id)


def _beam_count(fov_deg: float, resolution_deg: float, key: str) -> int:
    if not (resolution_deg > 0 and math.isfinite(resolution_deg)):
        raise ConfigError(f"must be a positive number of degrees, got {resolution_deg}", key=key)
    n = int(math.floor(fov_deg / resolution_deg + 1e-9)) + 1
    if n < 2:
        raise ConfigError(f"{resolution_deg} deg over {fov_deg} deg gives fewer than 2 beams",
                          key=key)
    return n


_CONFIGS: dict[ScannerKind, type] = {
    ScannerKind.URG04LX: Urg04lxConfig,
    ScannerKind.LADAR: LadarConfig,
    ScannerKind.SICK_LMS: SickLmsConfig,
    ScannerKind.CUSTOM: CustomScannerConfig,
}

#: Keys accepted by :func:`scanner_from_mapping` besides the model's own parameters.
COMMON_KEYS = ("model", "type", "sensor", "pose", "sensor_id", "id", "name", "rate_hz",
               "sigma_range", "relative_range")


def scanner_from_mapping(spec: Mapping[str, Any], key: str = "sensor",
                         source: str | None = None, ignore: tuple[str, ...] = ()) -> ScannerModel:
    """Build a scanner model from a scenario mapping.

    Accepted keys: ``model`` (``urg04lx | ladar | sick_lms | custom``), ``rate_hz``,
    ``sigma_range`` (m), ``relative_range``, ``pose`` or ``sensor`` (mounting ``[x, y,
    theta]``), ``sensor_id``/``id``/``name``, and the model's own parameters (the fields
    of :class:`Urg04lxConfig`, :class:`LadarConfig` -- e.g. ``l_d`` --,
    :class:`SickLmsConfig` or :class:`CustomScannerConfig` -- ``fov_deg``,
    ``resolution_deg``, ``min_range``, ``max_range``). Keys in ``ignore`` are skipped
    (other subsystems' keys in the same mapping).

    Raises:
        ConfigError: an unknown model or key, or an impossible value; ``key`` names the
            offending entry (``sensors[0].model``).
    """
    name = spec.get("model", "custom")
    try:
        kind = ScannerKind(str(name).lower())
    except ValueError:
        known = ", ".join(k.value for k in ScannerKind)
        raise ConfigError(f"unknown laser model {name!r} (known: {known})",
                          key=f"{key}.model", source=source) from None
    cfg_type = _CONFIGS[kind]
    names = {f.name for f in fields(cfg_type)}
    params: dict[str, Any] = {}
    for k, v in spec.items():
        if k in ignore or k in COMMON_KEYS and k not in names:
            continue
        if k not in names:
            allowed = ", ".join(sorted(names | set(COMMON_KEYS)))
            raise ConfigError(f"unknown key for laser model {kind.value} (allowed: {allowed})",
                              key=f"{key}.{k}", source=source)
        params[k] = v
    if "rate_hz" in spec:
        params["rate_hz"] = float(spec["rate_hz"])
    if "sigma_range" in spec:
        params["sigma"] = float(spec["sigma_range"])
    if "relative_range" in spec:
        if "relative" not in names:
            raise ConfigError(f"laser model {kind.value} has no relative range noise",
                              key=f"{key}.relative_range", source=source)
        params["relative"] = float(spec["relative_range"])
    if kind is ScannerKind.SICK_LMS and "range_mode" in params:
        try:
            params["range_mode"] = SickRangeMode(str(params["range_mode"]))
        except ValueError:
            raise ConfigError("range_mode must be '8m' or '80m'", key=f"{key}.range_mode",
                              source=source) from None
    pose = spec.get("pose", spec.get("sensor", (0.0, 0.0, 0.0)))
    pose_arr = np.asarray(pose, dtype=float)
    if pose_arr.shape != (3,):
        raise ConfigError(f"mounting pose must be [x, y, theta], got {pose!r}",
                          key=f"{key}.pose", source=source)
    sensor_id = str(spec.get("sensor_id", spec.get("id", spec.get("name", kind.value))))
    try:
        cfg = cfg_type(**params)
        if kind is ScannerKind.URG04LX:
            model = urg04lx(cfg, pose_arr, sensor_id)
        elif kind is ScannerKind.LADAR:
            if np.any(pose_arr) and "l_d" in params:
                raise ConfigError("give either l_d or a mounting pose for the LADAR, not both",
                                  key="pose")
            model = ladar(cfg, sensor_id)
            if np.any(pose_arr):
                model = model.with_sensor(pose_arr)
        elif kind is ScannerKind.SICK_LMS:
            model = sick_lms(cfg, pose_arr, sensor_id)
        else:
            model = custom_scanner(cfg, pose_arr, sensor_id)
    except ConfigError as e:
        raise ConfigError(e.message, key=f"{key}.{e.key}" if e.key else key,
                          source=source) from None
    except (TypeError, ValueError) as e:
        raise ConfigError(str(e), key=key, source=source) from None
    return model
