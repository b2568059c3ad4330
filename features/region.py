"""Stochastic obstacle regions (paper 000): the region feature type and its pure formulas.

An obstacle region is a set of laser points summarised by its stochastic parameters
(paper 000, section 2.2): the mean ``m`` (world frame, m), the covariance ``C`` of the
points, the vector ``lambda = (lambda_1, lambda_2)`` with ``lambda_1 >= lambda_2`` and the
angle ``theta`` of the major eigenvector from the world x axis (rad, an axis angle defined
modulo pi, kept in ``[-pi/2, pi/2)``).

The paper's section 2.2 gives ``lambda_1^2`` and ``lambda_2^2`` as the eigenvalues of ``C``
and tests ``theta = atan((lambda_1^2 - sigma_x^2) / sigma_xy)``, and every later use
compares ``lambda`` with distances (``d_i < lambda_2``, ``|phi . dm| < lambda_1 +
lambda_1i``). So ``lambda`` is the vector of principal standard deviations (metres): the
square roots of the eigenvalues of ``C``. The paper calls these numbers "eigenvalues"; in
this module ``lam`` always means the square roots and ``lam**2`` the eigenvalues.

This module holds only the feature type and pure, vectorized formulas:

* :func:`principal_axes` -- ``lambda`` and ``theta`` of covariances (section 2.2),
* :func:`shape_covariance` -- back from ``(lambda, theta)`` to ``C``,
* :func:`merge_shapes` -- the update of a fixed region (section 3.3, derived),
* :func:`lambda_d` -- the span of a region toward the robot (section 3.2, local map),
* :func:`association` -- conditions (1), (2), (3.i)-(3.iii) over all pairs (section 3.3,
  widened by the pose uncertainty of section 3.4),
* :func:`angle_intervals` -- the angle interval ``[angle s_k, angle e_k]`` (section 3.3,
  Fig. 10).

The map builder that runs the five steps of section 3.2 over scans is
``sensors.regionmap.RegionMap``.

As a feature of the EKF map the region's state is its mean (``dim = 2``, world frame); the
shape ``(lambda, theta, n)`` is kept outside the filter as the entity's extent
(:class:`RegionShape`), merged with the paper's rule when a re-observation passes the
association conditions, which serve as the pre-gate before the Mahalanobis test.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum, IntEnum, unique
from typing import Any, ClassVar, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import from_mapping
from cmlkernel.errors import ConfigError, ShapeError
from cmlkernel.feature import Array, FeatureType, Initialization, Prediction, register_feature
from cmlkernel.types import Measurement, MeasurementKind

_REGION = MeasurementKind.REGION


def _require(condition: bool, key: str, message: str) -> None:
    """Raise :class:`ConfigError` for ``key`` unless ``condition`` holds."""
    if not condition:
        raise ConfigError(message, key)


# ---- enums and configuration -------------------------------------------------------------
@unique
class RegionCase(IntEnum):
    """Outcome of the association test of an obstacle region M_k with a clustered region
    R_i (paper 000, section 3.3)."""

    NONE = 0  #: conditions (1)-(3) do not all hold: not associated
    FIXED = 1  #: (3.i) the obstacles of M_k are detected again: merge
    RESIZED = 2  #: (3.ii) obstacles added to or removed from M_k: replace
    MOVED = 3  #: (3.iii) the obstacles of M_k moved along its major axis: replace


@unique
class MergeWeighting(str, Enum):
    """Weights of the two point sets when a fixed region is merged (section 3.3).

    ``equal`` is the paper's rule (``m <- (m_k + m_i) / 2``: the union of two point sets
    of the same size, so the map follows slow drifts). ``count`` weights by the point
    counts (``n_k / (n_k + n_i)``), which gives the exact moments of the union of every
    point ever merged into the region.
    """

    EQUAL = "equal"
    COUNT = "count"


@dataclass(frozen=True)
class RegionGateConfig:
    """Thresholds of the association conditions (paper 000, sections 3.3-3.4).

    The paper gives no numbers for these; the defaults suit a scanner with about 1 cm of
    range noise and a robot localized to a few centimetres.

    Attributes:
        lambda_th: lambda_th (m), section 3.3: the largest change ``|lambda_1k -
            lambda_1i|`` of the major principal deviation still taken as the same size
            (fixed or moved rather than resized).
        delta_l_max: Delta L_max (rad), section 3.4: widening of condition (1) for the
            heading error of the robot.
        delta_p_max: Delta p_max (m), section 3.4: widening of condition (2) for the
            position error of the robot.
        lambda_floor: floor (m) on every ``lambda`` used in a gate, so that collinear
            clusters (``lambda_2 = 0``) and single points (``lambda = 0``) give finite
            ``sigma_theta``, ``lambda_d`` and gates (about the range noise of the scanner).
        sigma_theta_floor: floor (rad) on ``sigma_theta = atan(lambda_2 / lambda_1)``.
    """

    lambda_th: float = 0.06
    delta_l_max: float = float(np.deg2rad(3.0))
    delta_p_max: float = 0.05
    lambda_floor: float = 0.01
    sigma_theta_floor: float = float(np.deg2rad(1.0))

    def __post_init__(self) -> None:
        _require(self.lambda_th > 0, "lambda_th", f"must be > 0, got {self.lambda_th}")
        _require(self.delta_l_max >= 0, "delta_l_max", f"must be >= 0, got {self.delta_l_max}")
        _require(self.delta_p_max >= 0, "delta_p_max", f"must be >= 0, got {self.delta_p_max}")
        _require(self.lambda_floor > 0, "lambda_floor", f"must be > 0, got {self.lambda_floor}")
        _require(0 <= self.sigma_theta_floor < np.pi / 2, "sigma_theta_floor",
                f"must be in [0, pi/2), got {self.sigma_theta_floor}")


@dataclass(frozen=True)
class RegionDrawConfig:
    """How a region is drawn (paper 000, section 4: "a line or a circle according to its
    size").

    Attributes:
        circle_below: size (m) under which a region is drawn as a circle (paper: 20 cm).
        length_scale: the size of a region is ``length_scale * lambda_1``; the paper sets
            the drawn line's length "to the value of its major eigenvalue" (1.0). A uniform
            segment of length L has ``lambda_1 = L / sqrt(12)``, so ``sqrt(12)`` draws walls
            at their true length.
        min_radius: smallest drawn circle radius (m), so single points stay visible.
    """

    circle_below: float = 0.20
    length_scale: float = 1.0
    min_radius: float = 0.02

    def __post_init__(self) -> None:
        _require(self.circle_below >= 0, "circle_below", f"must be >= 0, got {self.circle_below}")
        _require(self.length_scale > 0, "length_scale", f"must be > 0, got {self.length_scale}")
        _require(self.min_radius > 0, "min_radius", f"must be > 0, got {self.min_radius}")


@dataclass(frozen=True)
class RegionFeatureConfig:
    """Options of the region feature type (``filter.feature_types.region``).

    Attributes:
        gate: association thresholds of the pre-gate (conditions (1)-(3)).
        weighting: how two point sets are weighted when merged.
        draw: how a region is drawn.
    """

    gate: RegionGateConfig = field(default_factory=RegionGateConfig)
    weighting: MergeWeighting = MergeWeighting.EQUAL
    draw: RegionDrawConfig = field(default_factory=RegionDrawConfig)


@dataclass(frozen=True)
class RegionShape:
    """The non-stochastic shape of a region (the entity's extent), world frame.

    Attributes:
        lam: principal standard deviations ``(lambda_1, lambda_2)`` (m), larger first.
        theta: major-axis angle (rad, in ``[-pi/2, pi/2)``).
        n: number of points summarised (weights of the ``count`` merge).
    """

    lam: tuple[float, float]
    theta: float
    n: int

    @property
    def cov(self) -> Array:
        """The point covariance ``C`` ``(2, 2)`` (m^2)."""
        return shape_covariance(np.asarray(self.lam), self.theta)


# ---- pure formulas -----------------------------------------------------------------------
def axis_angle(theta: ArrayLike) -> Array:
    """Axis angles (rad, any shape) reduced modulo pi to ``[-pi/2, pi/2)``."""
    return geo.wrap_angle(2.0 * np.asarray(theta, dtype=float)) / 2.0


def axis_angle_difference(a: ArrayLike, b: ArrayLike) -> Array:
    """``|a - b|`` of axis angles modulo pi, in ``[0, pi/2]`` (rad)."""
    return np.abs(axis_angle(np.asarray(a, dtype=float) - np.asarray(b, dtype=float)))


def principal_axes(cov: ArrayLike) -> tuple[Array, Array]:
    """``lambda`` and ``theta`` of point covariances (paper 000, section 2.2).

    ``lambda_{1,2}^2 = (sigma_x^2 + sigma_y^2 +- sqrt((sigma_x^2 - sigma_y^2)^2 +
    4 sigma_xy^2)) / 2`` and ``theta = atan((lambda_1^2 - sigma_x^2) / sigma_xy)``, written
    as ``theta = atan2(2 sigma_xy, sigma_x^2 - sigma_y^2) / 2``, the same axis but defined
    also for ``sigma_xy = 0`` (isotropic and single-point clusters give ``theta = 0``).

    Args:
        cov: covariances ``(..., 2, 2)`` (m^2).

    Returns:
        ``lam`` ``(..., 2)`` (m, larger first, never NaN: negative round-off is clipped) and
        ``theta`` ``(...)`` (rad, in ``[-pi/2, pi/2)``).
    """
    c = np.asarray(cov, dtype=float)
    if c.shape[-2:] != (2, 2):
        raise ShapeError(f"covariances must have shape (..., 2, 2), got {c.shape}")
    sxx, syy, sxy = c[..., 0, 0], c[..., 1, 1], 0.5 * (c[..., 0, 1] + c[..., 1, 0])
    tr = sxx + syy
    nrm = np.hypot(sxx - syy, 2.0 * sxy)  # ||Lambda||, Lambda = (sxx - syy, 2 sxy)
    e1 = np.maximum(0.5 * (tr + nrm), 0.0)
    e2 = np.maximum(0.5 * (tr - nrm), 0.0)
    lam = np.stack([np.sqrt(e1), np.sqrt(e2)], -1)
    theta = axis_angle(0.5 * np.arctan2(2.0 * sxy, sxx - syy))
    return lam, theta


def shape_covariance(lam: ArrayLike, theta: ArrayLike) -> Array:
    """Covariances ``(..., 2, 2)`` with principal deviations ``lam`` ``(..., 2)`` (m) along
    the axis at ``theta`` ``(...)`` (rad) and its normal."""
    lam = np.asarray(lam, dtype=float)
    th = np.asarray(theta, dtype=float)
    c, s = np.cos(th), np.sin(th)
    e1, e2 = lam[..., 0] ** 2, lam[..., 1] ** 2
    sxx = e1 * c * c + e2 * s * s
    syy = e1 * s * s + e2 * c * c
    sxy = (e1 - e2) * c * s
    return np.stack([np.stack([sxx, sxy], -1), np.stack([sxy, syy], -1)], -2)


def merge_shapes(
    m_k: ArrayLike,
    lam_k: ArrayLike,
    theta_k: ArrayLike,
    m_i: ArrayLike,
    lam_i: ArrayLike,
    theta_i: ArrayLike,
    w_k: ArrayLike = 0.5,
) -> tuple[Array, Array, Array]:
    """Update of a fixed obstacle region M_k with the clustered region R_i (paper 000,
    section 3.3, case (3.i)), vectorized over leading axes.

    The printed formulas are garbled; they are derived here as the moments of the union of
    the two point sets, M_k's with weight ``w = w_k`` and R_i's with ``1 - w`` (the paper
    takes ``w = 1/2``). With ``dm = m_i - m_k``, ``Q2 = diag(1, -1)``, ``Q3 = [[0, 1],
    [1, 0]]``:

    * mean: ``m <- w m_k + (1 - w) m_i`` (paper: ``(m_k + m_i) / 2``);
    * ``sigma_x^2 + sigma_y^2 <- w ||lam_k||^2 + (1 - w) ||lam_i||^2 + w (1 - w) ||dm||^2``
      (paper: the factors 1/2, 1/2, 1/4);
    * ``Lambda = (sigma_x^2 - sigma_y^2, 2 sigma_xy) <- w (lam_k Q2 lam_k^T) (cos 2 theta_k,
      sin 2 theta_k) + (1 - w) (lam_i Q2 lam_i^T) (cos 2 theta_i, sin 2 theta_i) +
      w (1 - w) (dm Q2 dm^T, dm Q3 dm^T)``: each region contributes ``(lambda_1^2 -
      lambda_2^2)(cos 2 theta, sin 2 theta)``, so with ``w = 1/2`` the shape terms carry
      1/2 and the ``dm`` term 1/4 (the print shows 1/4 before both);
    * ``lambda_{1,2}^2 <- (sigma_x^2 + sigma_y^2 +- ||Lambda||) / 2``: the eigenvalues of
      the merged covariance (the print drops the 1/2, which section 2.2 has);
    * ``theta <- atan2(2 sigma_xy, sigma_x^2 - sigma_y^2) / 2``: the print's ``(1/2) asin(2
      sigma_xy / (lam Q2 lam^T))`` is the same angle (``lam Q2 lam^T = ||Lambda||``) but
      loses the quadrant of ``2 theta``.

    Args:
        m_k, m_i: means ``(..., 2)`` (m), world frame.
        lam_k, lam_i: principal deviations ``(..., 2)`` (m).
        theta_k, theta_i: major-axis angles ``(...)`` (rad).
        w_k: weight of M_k in ``[0, 1]`` ``(...)``; 0.5 is the paper's rule.

    Returns:
        ``(m, lam, theta)`` of the merged region: ``(..., 2)``, ``(..., 2)``, ``(...)``.
    """
    m_k = np.asarray(m_k, dtype=float)
    m_i = np.asarray(m_i, dtype=float)
    lam_k = np.asarray(lam_k, dtype=float)
    lam_i = np.asarray(lam_i, dtype=float)
    w = np.asarray(w_k, dtype=float)
    v = 1.0 - w
    dm = m_i - m_k
    dx, dy = dm[..., 0], dm[..., 1]
    tr = (w * np.sum(lam_k**2, -1) + v * np.sum(lam_i**2, -1) + w * v * (dx * dx + dy * dy))
    a_k = lam_k[..., 0] ** 2 - lam_k[..., 1] ** 2  # lam Q2 lam^T
    a_i = lam_i[..., 0] ** 2 - lam_i[..., 1] ** 2
    t2k = 2.0 * np.asarray(theta_k, dtype=float)
    t2i = 2.0 * np.asarray(theta_i, dtype=float)
    big_x = w * a_k * np.cos(t2k) + v * a_i * np.cos(t2i) + w * v * (dx * dx - dy * dy)
    big_y = w * a_k * np.sin(t2k) + v * a_i * np.sin(t2i) + w * v * (2.0 * dx * dy)
    nrm = np.hypot(big_x, big_y)
    lam = np.stack([np.sqrt(np.maximum(0.5 * (tr + nrm), 0.0)),
                    np.sqrt(np.maximum(0.5 * (tr - nrm), 0.0))], -1)
    theta = axis_angle(0.5 * np.arctan2(big_y, big_x))
    m = w[..., None] * m_k + v[..., None] * m_i if w.ndim else w * m_k + v * m_i
    return m, lam, theta


def floored(lam: ArrayLike, floor: float) -> Array:
    """``lambda`` ``(..., 2)`` with both components at least ``floor`` (m)."""
    return cast(Array, np.maximum(np.asarray(lam, dtype=float), floor))


def sigma_theta(lam: ArrayLike, gate: RegionGateConfig) -> Array:
    """``sigma_theta = atan(lambda_2 / lambda_1)`` (rad, ``(...)``) of regions ``(..., 2)``
    (paper 000, section 3.3, condition (1)), on floored ``lambda``."""
    lf = floored(lam, gate.lambda_floor)
    return np.maximum(np.arctan2(lf[..., 1], lf[..., 0]), gate.sigma_theta_floor)


def lambda_d(
    m_k: ArrayLike, lam_k: ArrayLike, theta_k: ArrayLike, p_c: ArrayLike, floor: float
) -> Array:
    """Span ``lambda_d`` (m) of regions from their mean toward the robot (paper 000,
    section 3.2, the local map).

    With ``Delta theta = |theta_k - angle(m_k - p_c)|`` (an axis angle difference, folded
    to ``[0, pi/2]``): ``lambda_d = lambda_1k / cos(Delta theta)`` when ``Delta theta <
    atan(lambda_2k / lambda_1k)``, else ``lambda_2k / sin(Delta theta)`` -- the distance
    from the mean to the border of the ``2 lambda_1 x 2 lambda_2`` rectangle of the region
    along the direction of the robot (the printed rule is garbled; this is its geometry:
    ``lambda_1`` at 0 deg, ``lambda_2`` at 90 deg, as the text says).

    Args:
        m_k: means ``(L, 2)`` (m, world); lam_k ``(L, 2)``; theta_k ``(L,)``.
        p_c: robot (sensor) position ``(2,)`` (m, world).
        floor: floor (m) on ``lambda`` (no division by zero).

    Returns:
        ``(L,)`` spans (m).
    """
    m_k = np.asarray(m_k, dtype=float)
    d = m_k - np.asarray(p_c, dtype=float)
    lf = floored(lam_k, floor)
    dth = axis_angle_difference(theta_k, np.arctan2(d[..., 1], d[..., 0]))
    along = dth < np.arctan2(lf[..., 1], lf[..., 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(along, lf[..., 0] / np.cos(dth), lf[..., 1] / np.sin(dth))
    return out


@dataclass(frozen=True)
class Association:
    """Association conditions over all pairs (obstacle region k, clustered region i).

    Attributes:
        case: ``(L, N)`` :class:`RegionCase` values (ints).
        proj: ``|phi_k . dm|`` ``(L, N)`` (m): offset of ``m_i`` along M_k's major axis.
        dist: ``d_i = |phi_k Q1 dm^T|`` ``(L, N)`` (m): distance of ``m_i`` to the axis.
        dlam: ``|lambda_1k - lambda_1i|`` ``(L, N)`` (m).
        dtheta: axis-angle difference ``|theta_k - theta_i|`` ``(L, N)`` (rad).
    """

    case: NDArray[np.int_]
    proj: Array
    dist: Array
    dlam: Array
    dtheta: Array

    @property
    def associated(self) -> NDArray[np.bool_]:
        return cast(NDArray[np.bool_], self.case != RegionCase.NONE)


def association(
    m_k: ArrayLike,
    lam_k: ArrayLike,
    theta_k: ArrayLike,
    m_i: ArrayLike,
    lam_i: ArrayLike,
    theta_i: ArrayLike,
    gate: RegionGateConfig,
    delta_l_max: float | None = None,
    delta_p_max: float | None = None,
) -> Association:
    """Conditions (1)-(3) of paper 000, section 3.3, for every pair of ``L`` obstacle
    regions and ``N`` clustered regions (world frame), widened as in section 3.4.

    (1) ``|theta_k - theta_i| < sigma_theta + Delta L_max`` with ``sigma_theta =
    atan(lambda_2k / lambda_1k)`` (axis angles compared modulo pi);
    (2) ``d_i = |phi_k Q1 dm^T| < lambda_2k + Delta p_max`` with ``phi_k = (cos theta_k,
    sin theta_k)``, ``Q1 = [[0, -1], [1, 0]]``, ``dm = m_i - m_k``;
    (3) ``|phi_k . dm| < lambda_1k + lambda_1i``, split into
    (3.i) ``|phi_k . dm| < lambda_1k + Delta p_max`` and ``|lambda_1k - lambda_1i| <
    lambda_th``: fixed;
    (3.ii) ``|lambda_1k - lambda_1i| >= lambda_th``: reduced or enlarged;
    (3.iii) ``lambda_1k + Delta p_max <= |phi_k . dm|`` and ``|lambda_1k - lambda_1i| <
    lambda_th``: moved.
    The paper widens only (1) and (2); the position error moves R_i along the axis as
    well, so the (3.i)/(3.iii) boundary gets the same ``Delta p_max`` (with
    ``delta_p_max = 0`` the rule is the paper's). Every ``lambda`` in a gate is floored at
    ``gate.lambda_floor``.

    Args:
        m_k, lam_k, theta_k: obstacle regions ``(L, 2)``, ``(L, 2)``, ``(L,)``.
        m_i, lam_i, theta_i: clustered regions ``(N, 2)``, ``(N, 2)``, ``(N,)``.
        gate: thresholds.
        delta_l_max, delta_p_max: override ``gate.delta_l_max`` / ``gate.delta_p_max``
            (rad, m), e.g. from the current pose covariance.

    Returns:
        :class:`Association` with ``(L, N)`` arrays.
    """
    dl = gate.delta_l_max if delta_l_max is None else float(delta_l_max)
    dp = gate.delta_p_max if delta_p_max is None else float(delta_p_max)
    m_k = np.asarray(m_k, dtype=float).reshape(-1, 2)
    m_i = np.asarray(m_i, dtype=float).reshape(-1, 2)
    lk = floored(np.asarray(lam_k, dtype=float).reshape(-1, 2), gate.lambda_floor)
    li = floored(np.asarray(lam_i, dtype=float).reshape(-1, 2), gate.lambda_floor)
    th_k = np.asarray(theta_k, dtype=float).reshape(-1)
    th_i = np.asarray(theta_i, dtype=float).reshape(-1)
    dm = m_i[None, :, :] - m_k[:, None, :]  # (L, N, 2)
    c, s = np.cos(th_k)[:, None], np.sin(th_k)[:, None]
    proj = np.abs(c * dm[..., 0] + s * dm[..., 1])
    dist = np.abs(c * dm[..., 1] - s * dm[..., 0])  # phi_k Q1 dm^T
    dtheta = axis_angle_difference(th_k[:, None], th_i[None, :])
    l1k = lk[:, 0][:, None]
    l1i = li[:, 0][None, :]
    dlam = np.abs(l1k - l1i)
    cond1 = dtheta < sigma_theta(lk, gate)[:, None] + dl
    cond2 = dist < lk[:, 1][:, None] + dp
    cond3 = proj < l1k + l1i
    ok = cond1 & cond2 & cond3
    same_size = dlam < gate.lambda_th
    case = np.full(proj.shape, int(RegionCase.NONE), dtype=int)
    # the robot's position error shifts R_i along the axis as much as across it (section
    # 3.4: "Delta p_c causes a proportional effect on all of the object positions"), so
    # the fixed/moved boundary of (3.i)/(3.iii) is widened by Delta p_max like (2)
    fixed_zone = proj < l1k + dp
    case[ok & same_size & fixed_zone] = RegionCase.FIXED
    case[ok & same_size & ~fixed_zone] = RegionCase.MOVED
    case[ok & ~same_size] = RegionCase.RESIZED
    return Association(case, proj, dist, dlam, dtheta)


def classify_pair(
    m_k: tuple[float, float], lam_k: tuple[float, float], theta_k: float,
    m_i: tuple[float, float], lam_i: tuple[float, float], theta_i: float,
    gate: RegionGateConfig, delta_l_max: float | None = None,
    delta_p_max: float | None = None,
) -> RegionCase:
    """:func:`association` for one pair, in scalar arithmetic (:meth:`RegionFeature.pregate`
    tests one pair, where array overhead would dominate; association in the EKF tests all
    pairs at once with :meth:`RegionFeature.pregate_batch`).

    Args:
        m_k, lam_k, theta_k: the obstacle region (m, m, rad), world frame.
        m_i, lam_i, theta_i: the clustered region (m, m, rad), world frame.
        gate: thresholds; delta_l_max, delta_p_max: overrides (rad, m).
    """
    dl = gate.delta_l_max if delta_l_max is None else float(delta_l_max)
    dp = gate.delta_p_max if delta_p_max is None else float(delta_p_max)
    f = gate.lambda_floor
    l1k, l2k = max(float(lam_k[0]), f), max(float(lam_k[1]), f)
    l1i = max(float(lam_i[0]), f)
    c, s = math.cos(theta_k), math.sin(theta_k)
    dx, dy = float(m_i[0]) - float(m_k[0]), float(m_i[1]) - float(m_k[1])
    proj = abs(c * dx + s * dy)
    dist = abs(c * dy - s * dx)
    d2 = (2.0 * (theta_k - theta_i) + math.pi) % (2.0 * math.pi) - math.pi
    sig = max(math.atan2(l2k, l1k), gate.sigma_theta_floor)
    if not (abs(d2) / 2.0 < sig + dl and dist < l2k + dp and proj < l1k + l1i):
        return RegionCase.NONE
    if abs(l1k - l1i) >= gate.lambda_th:
        return RegionCase.RESIZED
    return RegionCase.FIXED if proj < l1k + dp else RegionCase.MOVED


def segment_ends(m: ArrayLike, lam: ArrayLike, theta: ArrayLike) -> tuple[Array, Array]:
    """The ends ``s_k = m_k + lambda_1k phi_k`` and ``e_k = m_k - lambda_1k phi_k`` of the
    major axes ``(..., 2)`` (paper 000, section 3.3, Fig. 10), in the frame of ``m``."""
    m = np.asarray(m, dtype=float)
    th = np.asarray(theta, dtype=float)
    l1 = np.asarray(lam, dtype=float)[..., 0]
    phi = np.stack([np.cos(th), np.sin(th)], -1)
    return m + l1[..., None] * phi, m - l1[..., None] * phi


def angle_intervals(
    m: ArrayLike, lam: ArrayLike, theta: ArrayLike, sensor_pose: ArrayLike
) -> tuple[Array, Array, Array]:
    """Angle intervals of regions seen from a sensor (paper 000, section 3.3, Fig. 10).

    The interval is ``[angle s_k, angle e_k]`` with ``s_k``, ``e_k`` the ends of the major
    axis (:func:`segment_ends`) relative to the sensor, as bearings in the sensor frame.
    It is returned around the bearing of the mean, so it never breaks at +-pi.

    Args:
        m, lam, theta: regions in the world frame ``(L, 2)``, ``(L, 2)``, ``(L,)``.
        sensor_pose: world pose of the sensor ``(3,)``.

    Returns:
        ``(centre, lo, hi)`` each ``(L,)`` (rad): the bearing of the mean in the sensor
        frame and the offsets ``lo <= 0 <= hi`` of the interval from it.
    """
    sp = np.asarray(sensor_pose, dtype=float)
    s, e = segment_ends(m, lam, theta)
    ms = geo.inverse_transform_point(sp, np.asarray(m, dtype=float))
    ss = geo.inverse_transform_point(sp, s)
    es = geo.inverse_transform_point(sp, e)
    centre = np.arctan2(ms[..., 1], ms[..., 0])
    ws = geo.wrap_angle(np.arctan2(ss[..., 1], ss[..., 0]) - centre)
    we = geo.wrap_angle(np.arctan2(es[..., 1], es[..., 0]) - centre)
    lo = np.minimum(np.minimum(ws, we), 0.0)
    hi = np.maximum(np.maximum(ws, we), 0.0)
    return centre, lo, hi


# ---- the feature type --------------------------------------------------------------------
@register_feature
class RegionFeature(FeatureType):
    """An obstacle region as a map feature: state = its mean ``(x, y)`` (m, world frame).

    Measured as :attr:`MeasurementKind.REGION`: the mean of a clustered region in the
    sensor frame ``z = (x, y)`` (m), with ``R`` the covariance of that mean. The
    measurement's ``attrs`` carry the cluster's shape in the sensor frame: ``lam``
    ``(2,)`` (m), ``theta`` (rad) and ``n`` (points); the extent is a
    :class:`RegionShape` in the world frame.

    Attributes:
        gate: association thresholds used by :meth:`pregate` (conditions (1)-(3)).
        weighting: how :meth:`update_extent` weights the two point sets.
        draw: how :meth:`geometry` draws the region.
    """

    name: ClassVar[str] = "region"
    dim: ClassVar[int] = 2
    measurement_kinds: ClassVar[frozenset[Hashable]] = frozenset({_REGION})
    new_feature_kinds: ClassVar[frozenset[Hashable] | None] = frozenset({_REGION})

    def __init__(
        self,
        gate: RegionGateConfig | None = None,
        weighting: MergeWeighting = MergeWeighting.EQUAL,
        draw: RegionDrawConfig | None = None,
    ):
        self.gate = gate or RegionGateConfig()
        self.weighting = weighting
        self.draw = draw or RegionDrawConfig()
        # world-frame shape of each live measurement (the pre-gate meets every measurement
        # once per candidate feature)
        self._shapes: weakref.WeakKeyDictionary[
            Measurement, tuple[bytes, tuple[Array, Array, float, int]]
        ] = weakref.WeakKeyDictionary()

    @classmethod
    def from_options(cls, options: Mapping[str, object]) -> RegionFeature:
        """A region type configured by :class:`RegionFeatureConfig` keys (``gate``,
        ``weighting``, ``draw``; ``filter.feature_types.region``)."""
        cfg = from_mapping(RegionFeatureConfig, options)
        return cls(cfg.gate, cfg.weighting, cfg.draw)

    def __getstate__(self) -> dict[str, object]:
        # the shape cache holds weak references: a pickled copy starts without it
        state = dict(self.__dict__)
        state.pop("_shapes", None)
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._shapes = weakref.WeakKeyDictionary()

    def __repr__(self) -> str:
        return f"RegionFeature(gate={self.gate}, weighting={self.weighting.value})"

    # ---- measurement model -------------------------------------------------------------
    def measure(self, sensor_pose: Array, x: Array, kind: Hashable) -> Prediction:
        """The region mean ``x`` ``(..., 2)`` seen from ``sensor_pose`` ``(..., 3)``:
        ``z = (-) sensor_pose (+) x`` ``(..., 2)``, with ``H_pose`` ``(..., 2, 3)`` and
        ``H_feature`` ``(..., 2, 2)``."""
        if kind != _REGION:
            raise ValueError(f"region feature cannot explain measurements of kind {kind!r}")
        z, j_pose, j_x = geo.inverse_transform_point(sensor_pose, x, jacobians=True)
        shape = z.shape[:-1]
        return Prediction(z, np.broadcast_to(j_pose, shape + (2, 3)),
                          np.broadcast_to(j_x, shape + (2, 2)))

    def invert(self, sensor_pose: Array, measurement: Measurement) -> Initialization | None:
        """The region mean in the world: ``x = sensor_pose (+) z``, with ``G_pose``
        ``(2, 3)`` and ``G_z`` ``(2, 2)``."""
        if measurement.kind != _REGION:
            return None
        x, g_pose, g_z = geo.transform_point(np.asarray(sensor_pose, dtype=float),
                                             measurement.z, jacobians=True)
        return Initialization(x, (g_pose,), (g_z,))

    # ---- extent: the shape ---------------------------------------------------------------
    def measured_shape(
        self, measurement: Measurement, sensor_pose: Array
    ) -> tuple[Array, Array, float, int]:
        """World-frame ``(mean (2,), lam (2,), theta, n)`` of a region measurement taken
        from the world sensor pose ``sensor_pose`` ``(3,)``."""
        sp = np.asarray(sensor_pose, dtype=float)[:3]
        key = sp.tobytes()
        hit = self._shapes.get(measurement)
        if hit is not None and hit[0] == key:
            return hit[1]
        attrs = measurement.attrs
        try:
            lam = attrs["lam"]
            theta = float(attrs["theta"])
        except KeyError as e:
            raise ShapeError(f"region measurement at t={measurement.time} lacks attribute "
                             f"{e.args[0]!r} (needs lam, theta, n)") from None
        lam = np.asarray(lam, dtype=float).reshape(2)
        n = int(attrs.get("n", 1))
        sx, sy, st = float(sp[0]), float(sp[1]), float(sp[2])
        zx, zy = float(measurement.z[0]), float(measurement.z[1])
        c, s = math.cos(st), math.sin(st)
        mean = np.array([sx + c * zx - s * zy, sy + s * zx + c * zy])
        wrapped = (2.0 * (theta + st) + math.pi) % (2.0 * math.pi) - math.pi
        out = (mean, lam, wrapped / 2.0, n)
        self._shapes[measurement] = (key, out)
        return out

    def new_extent(self, x: Array, measurement: Measurement, sensor_pose: Array) -> RegionShape:
        _, lam, theta, n = self.measured_shape(measurement, sensor_pose)
        return RegionShape((float(lam[0]), float(lam[1])), theta, n)

    def classify(self, x: Array, extent: RegionShape | None, measurement: Measurement,
                 sensor_pose: Array) -> RegionCase:
        """The association case (section 3.3) of a region (mean ``x``, shape ``extent``)
        with a region measurement."""
        if extent is None:
            return RegionCase.NONE
        mean, lam, theta, _ = self.measured_shape(measurement, sensor_pose)
        return classify_pair((float(x[0]), float(x[1])), extent.lam, extent.theta,
                             (float(mean[0]), float(mean[1])), (float(lam[0]), float(lam[1])),
                             theta, self.gate)

    def update_extent(self, extent: Any, x: Array, measurement: Measurement,
                      sensor_pose: Array) -> RegionShape:
        """Shape after a paired re-observation: merged by the section 3.3 rule when the
        region is fixed (3.i), replaced by the observed shape otherwise (3.ii, 3.iii)."""
        if extent is None:
            return self.new_extent(x, measurement, sensor_pose)
        mean, lam, theta, n = self.measured_shape(measurement, sensor_pose)
        case = self.classify(x, extent, measurement, sensor_pose)
        if case is not RegionCase.FIXED:
            return RegionShape((float(lam[0]), float(lam[1])), theta, n)
        w = 0.5 if self.weighting is MergeWeighting.EQUAL else extent.n / (extent.n + n)
        _, lam_m, th_m = merge_shapes(np.asarray(x, dtype=float)[:2], np.asarray(extent.lam),
                                      extent.theta, mean, lam, theta, w)
        return RegionShape((float(lam_m[0]), float(lam_m[1])), float(th_m), extent.n + n)

    def pregate(self, x: Array, extent: Any, measurement: Measurement, sensor_pose: Array) -> bool:
        """Conditions (1)-(3) of section 3.3 (any of the cases 3.i-3.iii) before the
        Mahalanobis test; a moved region then fails the Mahalanobis test on its mean."""
        if measurement.kind != _REGION:
            return False
        if extent is None:
            return True
        return self.classify(x, extent, measurement, sensor_pose) is not RegionCase.NONE

    def pregate_batch(
        self,
        X: Array,
        extents: Sequence[Any],
        measurements: Sequence[Measurement],
        sensor_poses: Array,
    ) -> NDArray[np.bool_]:
        """:meth:`pregate` of ``m`` measurements against ``f`` regions at once: conditions
        (1)-(3) of section 3.3 by :func:`association` over every pair, the regions' means
        ``X`` ``(f, 2)`` (m, world frame) with their shapes ``extents`` ``(f)``
        (:class:`RegionShape`, or ``None``, which passes), measurement ``i`` taken from the
        world sensor pose ``sensor_poses[i]`` (``(m, 3)``). Returns ``(m, f)`` bool; rows
        of measurements of another kind are all ``False``."""
        f, n = len(extents), len(measurements)
        X = np.asarray(X, dtype=float).reshape(f, 2)
        sps = np.asarray(sensor_poses, dtype=float).reshape(n, 3)
        rows = [a for a, m in enumerate(measurements) if m.kind == _REGION]
        out = np.zeros((n, f), dtype=bool)
        out[rows] = True
        cols = [j for j, e in enumerate(extents) if e is not None]
        if not rows or not cols:
            return out
        shapes = [self.measured_shape(measurements[a], sps[a]) for a in rows]
        case = association(X[cols], np.array([extents[j].lam for j in cols], dtype=float),
                           np.array([extents[j].theta for j in cols], dtype=float),
                           np.array([s[0] for s in shapes]), np.array([s[1] for s in shapes]),
                           np.array([s[2] for s in shapes]), self.gate).case  # (cols, rows)
        out[np.ix_(rows, cols)] = (case != RegionCase.NONE).T
        return out

    def in_view(
        self, sensor_pose: Array, x: Array, max_range: float, fov: float, margin: float = 0.0
    ) -> NDArray[np.bool_]:
        """Regions ``(f, 2)`` whose mean is within ``max_range + margin`` (m) and inside the
        field of view ``fov`` (rad, centred on the sensor axis) widened by ``margin``."""
        x = np.asarray(x, dtype=float).reshape(-1, 2)
        sp = np.asarray(sensor_pose, dtype=float)
        d = x - sp[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        ok = r <= max_range + margin
        if fov < 2 * np.pi:
            b = geo.wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - sp[2])
            ok &= np.abs(b) <= fov / 2 + np.arctan2(margin, np.maximum(r, 1e-9))
        return cast(NDArray[np.bool_], ok)

    def geometry(self, x: Array, extent: Any = None) -> Any:
        """Draw the region as "a line or a circle according to its size" (paper 000,
        section 4): a size ``length_scale * lambda_1`` below ``circle_below`` gives a circle
        of that diameter around the mean, otherwise a segment of that length along the
        major axis (world frame, m)."""
        from shapely.geometry import LineString, Point

        m = np.asarray(x, dtype=float)[:2]
        if extent is None:
            return Point(float(m[0]), float(m[1])).buffer(self.draw.min_radius)
        size = self.draw.length_scale * float(extent.lam[0])
        if size < self.draw.circle_below:
            return Point(float(m[0]), float(m[1])).buffer(max(size / 2, self.draw.min_radius))
        half = 0.5 * size * np.array([np.cos(extent.theta), np.sin(extent.theta)])
        return LineString([tuple(m - half), tuple(m + half)])
