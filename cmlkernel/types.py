"""Measurement and event types shared by front ends, readers and the filter.

Measurements and events are small frozen dataclasses, validated on construction so that a
malformed value is refused where it enters, not deep inside the filter.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel.errors import CovarianceError, NonFiniteError, ShapeError

Array = NDArray[np.float64]


@unique
class MeasurementKind(str, Enum):
    """Built-in measurement kinds. Feature types may also use kinds of their own (any
    hashable); the kernel only uses the kind as a key."""

    RANGE_BEARING = "range_bearing"  #: (range m, bearing rad) in the sensor frame
    RANGE = "range"  #: (range m,)
    BEARING = "bearing"  #: (bearing rad,)
    LINE = "line"  #: (rho m, theta rad) of an infinite line in the sensor frame
    REGION = "region"  #: (x m, y m) mean of an obstacle region in the sensor frame


def check_covariance(R: Array, name: str = "covariance") -> None:
    """Raise unless ``R`` is finite, square, symmetric and positive definite.

    Cheap for the small matrices of single measurements (closed form up to 2 x 2, a
    Cholesky factorization beyond).
    """
    if R.ndim != 2 or R.shape[0] != R.shape[1]:
        raise ShapeError(f"{name} must be square, got shape {R.shape}")
    if not np.isfinite(R).all():
        raise NonFiniteError(f"{name} holds non-finite values")
    m = R.shape[0]
    if m == 1:
        if not R[0, 0] > 0:
            raise CovarianceError(f"{name} is not positive definite")
        return
    scale = float(np.abs(R).max())
    if float(np.abs(R - R.T).max()) > 1e-9 * scale:
        raise CovarianceError(f"{name} is not symmetric")
    if m == 2:
        if not (R[0, 0] > 0 and R[0, 0] * R[1, 1] - R[0, 1] * R[1, 0] > 0):
            raise CovarianceError(f"{name} is not positive definite")
        return
    try:
        np.linalg.cholesky(R)
    except np.linalg.LinAlgError:
        raise CovarianceError(f"{name} is not positive definite") from None


@dataclass(frozen=True, eq=False)
class Measurement:
    """One measurement of one feature by one sensor.

    Attributes:
        kind: what is measured (:class:`MeasurementKind` or a user kind).
        z: the value ``(m,)`` in the sensor frame (units per kind).
        R: its covariance ``(m, m)``.
        time: time stamp in seconds.
        sensor: pose of the sensor on the robot ``(3,)`` (x m, y m, theta rad).
        attrs: non-stochastic attributes (segment endpoints, region shape, diameter).
        label: an association label when one is known (simulation truth id, a barcode);
            used by ``association: known`` and to score association, never by JCBB.
        sensor_id: name of the sensor that produced it.
    """

    kind: Hashable
    z: Array
    R: Array
    time: float = 0.0
    sensor: Array = field(default_factory=lambda: np.zeros(3))
    attrs: Mapping[str, Any] = field(default_factory=dict)
    label: int | None = None
    sensor_id: str = ""

    def __post_init__(self) -> None:
        z = np.atleast_1d(np.asarray(self.z, dtype=float))
        R = np.atleast_2d(np.asarray(self.R, dtype=float))
        s = np.asarray(self.sensor, dtype=float)
        what = f"measurement ({self.kind}, t={self.time})"
        if z.ndim != 1:
            raise ShapeError(f"{what}: z must be a vector, got shape {z.shape}")
        if R.shape != (z.size, z.size):
            raise ShapeError(f"{what}: R must be {z.size}x{z.size}, got {R.shape}")
        if s.shape != (3,):
            raise ShapeError(f"{what}: sensor pose must have shape (3,), got {s.shape}")
        if not np.all(np.isfinite(z)):
            raise NonFiniteError(f"{what}: z holds non-finite values {z}")
        check_covariance(R, f"{what}: R")
        z.setflags(write=False)
        R.setflags(write=False)
        object.__setattr__(self, "z", z)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "sensor", s)

    @property
    def dim(self) -> int:
        return int(self.z.size)


def prediction_group(m: Measurement) -> tuple[Hashable, int, bytes]:
    """The key measurements are batched by for one ``FeatureType.predict`` call (the EKF
    linearization, association, multi-view fits and delayed support): the kind, the size
    and the sensor mounting."""
    return (m.kind, m.dim, m.sensor.tobytes())


@dataclass(frozen=True, eq=False)
class Odometry:
    """A pose increment in the robot frame over one step, with its covariance.

    ``delta`` is ``(dx m, dy m, dtheta rad)`` from the previous robot pose, ``cov`` its
    ``3 x 3`` covariance, ``time`` the time at the end of the increment.

    ``extra_jacobians`` (optional) makes the increment depend on other state entities
    (e.g. a steering or turn-rate bias of kind ``PARAMETER``): ``{entity id: G (3, d)}``,
    the Jacobians of the increment with respect to them. ``delta`` is the increment with
    those entities at zero; the filter predicts with ``delta + sum_k G_k x_k`` and
    propagates the cross-covariances (:meth:`cmlkernel.ekf.Ekf.predict`). A producer that
    does not know the entity's id yet may key by name and re-key before predicting.
    """

    delta: Array
    cov: Array
    time: float = 0.0
    extra_jacobians: Mapping[Any, Array] | None = None

    def __post_init__(self) -> None:
        d = np.asarray(self.delta, dtype=float)
        c = np.asarray(self.cov, dtype=float)
        if d.shape != (3,):
            raise ShapeError(
                f"odometry at t={self.time}: delta must have shape (3,), got {d.shape}")
        if c.shape != (3, 3):
            raise ShapeError(f"odometry at t={self.time}: cov must be 3x3, got {c.shape}")
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(c))):
            raise NonFiniteError(f"odometry at t={self.time}: non-finite values")
        if not np.allclose(c, c.T) or np.min(np.linalg.eigvalsh(c)) < -1e-12:
            raise CovarianceError(
                f"odometry at t={self.time}: cov is not symmetric positive semi-definite"
            )
        object.__setattr__(self, "delta", d)
        object.__setattr__(self, "cov", c)
        if self.extra_jacobians is not None:
            ex = {}
            for k, G in self.extra_jacobians.items():
                G = np.asarray(G, dtype=float)
                if G.ndim != 2 or G.shape[0] != 3:
                    raise ShapeError(f"odometry at t={self.time}: extra Jacobian for {k!r} "
                                     f"must have shape (3, d), got {G.shape}")
                if not np.all(np.isfinite(G)):
                    raise NonFiniteError(
                        f"odometry at t={self.time}: non-finite extra Jacobian for {k!r}")
                ex[k] = G
            object.__setattr__(self, "extra_jacobians", ex)


@dataclass(frozen=True, eq=False)
class Velocity:
    """Measured unicycle speeds ``v`` (m/s) and ``omega`` (rad/s) held over ``dt`` (s).

    ``cov`` is the ``2 x 2`` covariance of ``(v, omega)``; ``time`` the end of the interval.
    """

    v: float
    omega: float
    dt: float
    cov: Array
    time: float = 0.0

    def __post_init__(self) -> None:
        c = np.asarray(self.cov, dtype=float)
        if c.shape != (2, 2):
            raise ShapeError(f"velocity at t={self.time}: cov must be 2x2, got {c.shape}")
        vals = np.array([self.v, self.omega, self.dt])
        if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(c))):
            raise NonFiniteError(f"velocity at t={self.time}: non-finite values")
        if self.dt < 0:
            raise ShapeError(f"velocity at t={self.time}: dt must be >= 0, got {self.dt}")
        if not np.allclose(c, c.T) or np.min(np.linalg.eigvalsh(c)) < -1e-12:
            raise CovarianceError(
                f"velocity at t={self.time}: cov is not symmetric positive semi-definite"
            )
        object.__setattr__(self, "cov", c)


Motion = Odometry | Velocity


@dataclass(frozen=True, eq=False)
class Detections:
    """The measurements one sensor produced at one time (a scan's features, a ring's
    returns, a camera's landmarks)."""

    time: float
    measurements: tuple[Measurement, ...]
    sensor_id: str = ""


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """A true (or reference) robot pose at ``time``: ``pose`` is ``(x, y, theta)``."""

    time: float
    pose: Array


@dataclass(frozen=True, eq=False)
class Pairing:
    """A measurement explained by a feature, seen from a pose entity.

    ``pose_id`` is the robot (default) or a trajectory state the measurement was taken
    from (delayed mapping).
    """

    measurement: Measurement
    feature_id: int
    pose_id: int | None = None
