"""Smoothing cross-check: the problem the EKF solved, solved again by GTSAM.

A :class:`~cmlkernel.record.RunRecord` holds, per step, the motion increment with its
covariance, every pairing the filter accepted and every feature it initialized. From it
this module builds the full SLAM factor graph -- the same measurements, the same noise,
the same associations (the check is about estimation, not association) -- and solves it
with batch Levenberg-Marquardt (initialized from the EKF's trajectory and map) and with
incremental iSAM2 fed step by step. The EKF's final pose and map are then compared with
the smoother's: their difference and its Mahalanobis distance under the smoother's
marginal covariance (``gtsam.Marginals``), and both trajectories' ATE against truth.

For a linear-Gaussian problem the EKF's final estimate *is* the smoother's final marginal;
for SLAM the two differ by the EKF's linearization errors, which stay well inside the
smoother's uncertainty while the filter is consistent and grow past it when it is not
(the classical EKF-SLAM inconsistency; Huang, Mourikis & Roumeliotis 2010; and paper 001,
section 4, for the stochastic map being cross-checked).

The graph (:class:`SmoothingProblem`):

* a ``Pose2`` per keyframe -- every step with a pairing or an initialization, the first
  and the last step -- or per step (:class:`PoseSelection`); increments between keyframes
  are compounded with first-order covariance propagation (``geometry.compose``);
* a ``PriorFactorPose2`` on the first pose with the filter's initial covariance;
* a ``BetweenFactorPose2`` per (compounded) increment with its covariance;
* a measurement factor per pairing and per measurement a feature was initialized from:
  ``BearingRangeFactor2D`` for range-bearing measurements of a point-state type on an
  unmounted sensor, otherwise a ``gtsam.CustomFactor`` evaluating the feature type's own
  measurement model and Jacobians (lines, regions, mounted sensors, range- or
  bearing-only, user types).

Verdicts (``smoothing.json``). ``final_pose_outside_99`` flags an EKF final pose outside
the smoother's 99% ellipse; ``ekf_agrees_with_smoother`` also asks that at most 5% of the
features be outside theirs. Since the smoother uses the noise the filter assumed, an
under-stated noise misleads both alike and the estimates may still agree; the residual
test (:func:`residual_tests`) catches it: the chi-square of the motion and of the
measurement residuals at the solution, per degree of freedom left after fitting, is ~1
for a correct noise model and ~9 for one whose standard deviations are 3x too small.
``noise_model_consistent`` requires both inside their two-sided 99% bounds, and
``consistent`` both verdicts.

Coordinates. GTSAM perturbs a ``Pose2`` on the right, ``x (+) Exp(d)``, so covariances in
its tangent space are body-frame; the filter's are world-frame ``(x, y, theta)``. An
odometry covariance ``C`` of the increment ``u`` becomes ``A C A^T`` with ``A =
diag(R(u_theta)^T, 1)``, the prior and the marginals are mapped the same way at their
pose (:func:`tangent_to_world`). Feature states are plain vectors.

Regularization. A unicycle increment's covariance has rank 2 and an anchored start a zero
initial covariance; GTSAM needs a positive definite noise. Eigenvalues of odometry and
prior covariances below :attr:`SmoothingConfig.min_variance` (default ``1e-10``, a
standard deviation of 1e-5 m or rad) or below ``min_relative_variance`` (1e-8) times the
largest eigenvalue are raised to the larger floor; the count of regularized covariances
is reported. Such a factor is nearly a hard constraint, as in the filter; iSAM2's
Cholesky factorization may then meet a nearly indeterminate system (one pose per step of
a unicycle), and the incremental run falls back to QR (:func:`solve_isam2`). Measurement
covariances must be positive definite as recorded.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from enum import Enum, unique
from functools import cache
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import coerce_enum, require
from cmlkernel.consistency import chi2_bound, mahalanobis2, mean_chi2_bounds
from cmlkernel.errors import (
    CmlError,
    CovarianceError,
    DataFormatError,
    NonFiniteError,
    ShapeError,
    UnknownFeatureTypeError,
)
from cmlkernel.feature import FeatureType, get_feature_type
from cmlkernel.g2o import EdgeSE2, EdgeSE2XY, G2oGraph, PriorSE2, write_g2o
from cmlkernel.linalg import symmetrized
from cmlkernel.metrics import ate_rmse
from cmlkernel.outputs import save_figure
from cmlkernel.record import RecordedMeasurement, RunRecord
from cmlkernel.types import Measurement, MeasurementKind, check_covariance

Array = NDArray[np.float64]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


# ---- options -------------------------------------------------------------------------------
@unique
class PoseSelection(str, Enum):
    """Which steps get a pose variable in the graph."""

    KEYFRAMES = "keyframes"  #: steps with measurements, the first and the last
    EVERY_STEP = "every_step"  #: every recorded step (with motion)


#: default threshold of the robust kernels (standard deviations): Huber's 95 % efficiency
#: under Gaussian noise
ROBUST_THRESHOLD = 1.345


@unique
class RobustKernel(str, Enum):
    """M-estimator on the measurement factors (GTSAM ``noiseModel.mEstimator``)."""

    NONE = "none"  #: Gaussian: the filter's own model
    HUBER = "huber"  #: quadratic up to the threshold, linear beyond
    CAUCHY = "cauchy"  #: logarithmic: large residuals barely count


@unique
class FactorOrigin(str, Enum):
    """Where a measurement factor comes from in the record."""

    PAIRING = "pairing"  #: a pairing the filter updated with
    INITIALIZATION = "initialization"  #: a measurement a feature was initialized from


@unique
class FactorGroup(str, Enum):
    """Groups of factors whose residuals are tested against their noise models."""

    MOTION = "motion"  #: the prior and the odometry factors
    MEASUREMENT = "measurement"  #: pairings and initialization measurements


@dataclass
class SmoothingConfig:
    """Options of the cross-check.

    Attributes:
        poses: a pose per keyframe or per step.
        min_variance: eigenvalue floor (m^2, rad^2) of odometry and prior covariances.
        min_relative_variance: eigenvalue floor relative to the covariance's largest
            eigenvalue (the larger of the two floors applies).
        psd_tolerance: negative eigenvalues down to ``-psd_tolerance * max|C|`` count as
            round-off of a positive semi-definite covariance; below, the record is refused.
        max_iterations: Levenberg-Marquardt iteration limit.
        relative_error_tol: LM stops when the relative decrease of the error is below this.
        absolute_error_tol: LM stops when the absolute decrease is below this.
        isam2: also run incremental iSAM2 step by step.
        relinearize_threshold: iSAM2 relinearization threshold (tangent-space units).
        relinearize_skip: iSAM2 checks relinearization every this many updates.
        probability: probability mass of the confidence ellipse of the agreement test
            and of the two-sided bounds of the residual test.
        residual_test: test each factor group's residuals against its noise model (needs
            a joint marginal per odometry factor).
        max_fraction_outside: the EKF agrees with the smoother when its final pose is
            inside the smoother's ellipse and at most this share of its features are
            outside theirs.
        marginal_chunk: keys per joint-marginal computation (:func:`block_marginals`).
        robust: :class:`RobustKernel` on the measurement factors, to see how much a few
            wrong pairings of the filter pull the solution. With a kernel the factor errors
            are no longer chi-square, so the residual test is not run.
        robust_threshold: the kernel's threshold in whitened units (standard deviations).
    """

    poses: PoseSelection = PoseSelection.KEYFRAMES
    min_variance: float = 1e-10
    min_relative_variance: float = 1e-8
    psd_tolerance: float = 1e-9
    max_iterations: int = 100
    relative_error_tol: float = 1e-10
    absolute_error_tol: float = 1e-10
    isam2: bool = True
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 10
    probability: float = 0.99
    residual_test: bool = True
    max_fraction_outside: float = 0.05
    marginal_chunk: int = 128
    robust: RobustKernel = RobustKernel.NONE
    robust_threshold: float = ROBUST_THRESHOLD

    def __post_init__(self) -> None:
        self.poses = PoseSelection(self.poses)
        self.robust = coerce_enum(RobustKernel, self.robust, "robust", "robust kernel")
        require(self.robust_threshold > 0, "robust_threshold", "must be > 0")
        require(self.min_variance > 0, "min_variance", "must be > 0")
        require(0 <= self.min_relative_variance < 1, "min_relative_variance",
                "must be in [0, 1)")
        require(self.psd_tolerance >= 0, "psd_tolerance", "must be >= 0")
        require(self.max_iterations >= 1, "max_iterations", "must be >= 1")
        require(self.relinearize_skip >= 1, "relinearize_skip", "must be >= 1")
        require(self.marginal_chunk >= 1, "marginal_chunk", "must be >= 1")
        require(0 < self.probability < 1, "probability", "must be in (0, 1)")
        require(0 <= self.max_fraction_outside <= 1, "max_fraction_outside",
                "must be in [0, 1]")


# ---- the problem ---------------------------------------------------------------------------
@dataclass
class GraphPose:
    """A pose variable: its record step, time (s), the EKF's estimate ``(3,)`` and
    covariance ``(3, 3)`` at that step (world frame) and the true pose when known."""

    index: int
    step: int
    time: float
    ekf: Array
    ekf_cov: Array
    truth: Array | None


@dataclass
class OdometryFactor:
    """Increment ``delta`` ``(3,)`` (robot frame of pose ``i``) from pose ``i`` to ``j``
    with covariance ``cov`` ``(3, 3)`` in increment coordinates (regularized)."""

    i: int
    j: int
    delta: Array
    cov: Array


@dataclass
class MeasurementFactor:
    """A measurement of feature ``feature_id`` from graph pose ``pose``, recorded at
    ``step`` (when the filter used it)."""

    pose: int
    feature_id: int
    ftype: str
    measurement: Measurement
    step: int
    origin: FactorOrigin


@dataclass
class Landmark:
    """A feature variable: type, initial state ``init`` ``(dim,)`` (the filter's value when
    it was created, at ``step``), label, and the filter's final mean and covariance."""

    feature_id: int
    ftype: str
    init: Array
    step: int
    label: int | None = None
    ekf: Array | None = None
    ekf_cov: Array | None = None


@dataclass
class SmoothingProblem:
    """The factor graph of a run, independent of any solver.

    Attributes:
        poses: pose variables in time order.
        prior_mean: mean ``(3,)`` of the prior on pose 0 (world frame).
        prior_cov: its covariance ``(3, 3)`` (world frame, regularized).
        odometry: one factor between consecutive poses.
        measurements: measurement factors in record order.
        landmarks: feature id -> variable.
        landmarks_true: true landmark positions by label (simulation).
        n_regularized: number of covariances raised to the eigenvalue floor.
        source: where the record came from (for messages).
        robust: the measurement factors' :class:`RobustKernel` (from the config).
        robust_threshold: its threshold (standard deviations).
    """

    poses: list[GraphPose]
    prior_mean: Array
    prior_cov: Array
    odometry: list[OdometryFactor]
    measurements: list[MeasurementFactor]
    landmarks: dict[int, Landmark]
    landmarks_true: dict[int, Array] = field(default_factory=dict)
    n_regularized: int = 0
    source: str = "run record"
    robust: RobustKernel = RobustKernel.NONE
    robust_threshold: float = ROBUST_THRESHOLD

    @staticmethod
    def pose_key(i: int) -> int:
        return int(gtsam.symbol("x", i))

    @staticmethod
    def landmark_key(feature_id: int) -> int:
        return int(gtsam.symbol("l", feature_id))


def regularize_covariance(
    cov: Any, n: int, what: str, min_variance: float, psd_tolerance: float,
    min_relative_variance: float = 0.0,
) -> tuple[Array, bool]:
    """A positive definite version of a positive semi-definite covariance.

    Eigenvalues below ``max(min_variance, min_relative_variance * largest eigenvalue)``
    are raised to it (eigenvectors kept).

    Args:
        cov: ``(n, n)`` covariance.
        n: expected size.
        what: description for error messages (names the step).
        min_variance: absolute eigenvalue floor.
        psd_tolerance: relative tolerance for negative eigenvalues and asymmetry.
        min_relative_variance: eigenvalue floor relative to the largest eigenvalue.

    Returns:
        ``(covariance, regularized)``.

    Raises:
        ShapeError, NonFiniteError, CovarianceError: naming ``what``.
    """
    C = np.asarray(cov, dtype=float)
    if C.shape != (n, n):
        raise ShapeError(f"{what} must be {n}x{n}, got shape {C.shape}")
    if not np.all(np.isfinite(C)):
        raise NonFiniteError(f"{what} holds non-finite values")
    scale = max(float(np.max(np.abs(C))), min_variance)
    if not np.allclose(C, C.T, rtol=0.0, atol=max(psd_tolerance, 1e-15) * scale):
        raise CovarianceError(f"{what} is not symmetric: {C.tolist()}")
    C = symmetrized(C)
    w, V = np.linalg.eigh(C)
    if w[0] < -psd_tolerance * scale:
        raise CovarianceError(f"{what} is not positive semi-definite (smallest eigenvalue "
                              f"{w[0]:.3g}): {C.tolist()}")
    floor = max(min_variance, min_relative_variance * float(w[-1]))
    if w[0] >= floor:
        return C, False
    w = np.maximum(w, floor)
    C = (V * w) @ V.T
    return symmetrized(C), True


def tangent_to_world(theta: float) -> Array:
    """``d (x (+) delta) / d delta`` at ``delta = 0`` ``(3, 3)`` for a pose of heading
    ``theta`` (rad): maps GTSAM's body-frame ``Pose2`` tangent to world ``(x, y, theta)``."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _matrix(v: Any, n: int, what: str) -> Array:
    a = np.asarray(v, dtype=float)
    if a.shape != (n, n):
        raise ShapeError(f"{what} must be {n}x{n}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise NonFiniteError(f"{what} holds non-finite values")
    return a


def _vector(v: Any, n: int, what: str) -> Array:
    a = np.asarray(v, dtype=float)
    if a.shape != (n,):
        raise ShapeError(f"{what} must have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise NonFiniteError(f"{what} holds non-finite values")
    return a


def _measurement(rm: RecordedMeasurement, what: str) -> Measurement:
    """A recorded measurement as a :class:`Measurement`, validated with errors naming
    ``what`` (the step and pairing)."""
    try:
        z = np.atleast_1d(np.asarray(rm.z, dtype=float))
        R = np.atleast_2d(np.asarray(rm.R, dtype=float))
    except (TypeError, ValueError):
        raise DataFormatError(f"{what}: measurement value or covariance is not numeric") from None
    if z.ndim != 1 or R.shape != (z.size, z.size):
        raise ShapeError(f"{what}: measurement z has shape {z.shape} and R {R.shape}")
    if not np.all(np.isfinite(z)):
        raise NonFiniteError(f"{what}: measurement holds non-finite values")
    check_covariance(R, f"{what}: measurement covariance")
    _vector(rm.sensor, 3, f"{what}: sensor pose")
    return rm.to_measurement()


def _compound(acc: tuple[Array, Array] | None, u: Array, Q: Array) -> tuple[Array, Array]:
    """Increment ``acc (+) u`` and its first-order covariance."""
    if acc is None:
        return u.copy(), Q.copy()
    d, C = acc
    out, Ja, Jb = geo.compose(d, u, jacobians=True)
    return out, Ja @ C @ Ja.T + Jb @ Q @ Jb.T


def build_problem(
    record: RunRecord, config: SmoothingConfig | None = None, source: str | None = None
) -> SmoothingProblem:
    """The factor graph of ``record`` (see the module docstring).

    Args:
        record: the run record.
        config: options (keyframes or every step, regularization).
        source: name of the record (its path) for error messages.

    Returns:
        The :class:`SmoothingProblem`.

    Raises:
        DataFormatError: steps out of order, a pairing with a feature no step up to it
            initialized, a reference to a pose or step the record does not hold, a
            feature initialized twice, a missing robot estimate.
        CovarianceError: a covariance that is not positive (semi-)definite.
        UnknownFeatureTypeError: an initialization of an unregistered type.
        Each message names the step.
    """
    cfg = config or SmoothingConfig()
    where = source or "run record"
    floor, tol, rel = cfg.min_variance, cfg.psd_tolerance, cfg.min_relative_variance
    prior_mean = _vector(record.initial_pose, 3, f"{where}: initial pose")
    raw_cov0 = np.asarray(record.initial_cov, dtype=float)
    prior_cov, reg = regularize_covariance(raw_cov0, 3, f"{where}: initial covariance", floor,
                                           tol, rel)
    n_reg = int(reg)

    # pass 1: order of steps, and the steps that need a pose of their own
    needed: set[int] = set()
    prev = 0
    for s in record.steps:
        if s.step <= prev:
            raise DataFormatError(f"step {s.step}: step numbers must increase (previous step "
                                  f"{prev})", where)
        prev = s.step
        if cfg.poses is PoseSelection.EVERY_STEP or s.pairings or s.inits:
            needed.add(s.step)
        needed.update(int(v) for v in s.pose_steps.values())
        for init in s.inits:
            needed.update(int(v) for v in init.steps)
    if record.steps:
        needed.add(record.steps[-1].step)

    # pass 2: poses and odometry
    poses = [GraphPose(0, 0, 0.0, prior_mean, _matrix(raw_cov0, 3, f"{where}: initial covariance"),
                       None)]
    odometry: list[OdometryFactor] = []
    step_pose: dict[int, int] = {0: 0}
    acc: tuple[Array, Array] | None = None
    for s in record.steps:
        what = f"{where}: step {s.step}"
        if s.delta is not None:
            u = _vector(s.delta, 3, f"{what}: odometry increment")
            if s.delta_cov is None:
                raise DataFormatError(f"step {s.step}: odometry increment without covariance",
                                      where)
            Q, _ = regularize_covariance(s.delta_cov, 3, f"{what}: odometry covariance", 0.0,
                                         tol)
            acc = _compound(acc, u, Q)
        if s.step in needed and acc is not None:
            if s.robot is None or s.robot_cov is None:
                raise DataFormatError(f"step {s.step}: no robot estimate recorded", where)
            ekf = _vector(s.robot, 3, f"{what}: robot estimate")
            ekf_cov = _matrix(s.robot_cov, 3, f"{what}: robot covariance")
            truth = None if s.truth is None else _vector(s.truth, 3, f"{what}: true pose")
            cov, reg = regularize_covariance(acc[1], 3, f"{what}: odometry covariance",
                                             floor, tol, rel)
            n_reg += int(reg)
            j = len(poses)
            odometry.append(OdometryFactor(j - 1, j, acc[0], cov))
            poses.append(GraphPose(j, s.step, float(s.time), ekf, ekf_cov, truth))
            acc = None
        if acc is None:
            # the step's pose is the latest graph pose: keep the filter's latest estimate of it
            idx = len(poses) - 1
            step_pose[s.step] = idx
            if s.robot is not None and s.robot_cov is not None:
                poses[idx].ekf = _vector(s.robot, 3, f"{what}: robot estimate")
                poses[idx].ekf_cov = _matrix(s.robot_cov, 3, f"{what}: robot covariance")

    # pass 3: landmarks and measurement factors
    landmarks: dict[int, Landmark] = {}
    measurements: list[MeasurementFactor] = []

    def pose_of(step: int, what: str) -> int:
        idx = step_pose.get(step)
        if idx is None:
            raise DataFormatError(f"{what} refers to step {step}, which the record does not "
                                  "hold", where)
        return idx

    for s in record.steps:
        for init in s.inits:
            what = f"step {s.step}: initialization of feature {init.feature_id}"
            if init.feature_id in landmarks:
                raise DataFormatError(f"{what}: the feature was already initialized at step "
                                      f"{landmarks[init.feature_id].step}", where)
            try:
                ft = get_feature_type(init.ftype)
            except UnknownFeatureTypeError as e:
                raise UnknownFeatureTypeError(f"{where}: {what}: {e}") from None
            x = _vector(init.x, ft.dim, f"{where}: {what}: state")
            if len(init.steps) != len(init.measurements) or not init.measurements:
                raise DataFormatError(f"{what}: {len(init.measurements)} measurements but "
                                      f"{len(init.steps)} steps", where)
            label = next((m.label for m in init.measurements if m.label is not None), None)
            landmarks[init.feature_id] = Landmark(init.feature_id, ft.name, x, s.step, label)
            for k, (rm, st) in enumerate(zip(init.measurements, init.steps, strict=True)):
                wk = f"{what}, measurement {k}"
                m = _measurement(rm, f"{where}: {wk}")
                _check_kind(ft, m.kind, wk, where)
                measurements.append(MeasurementFactor(pose_of(int(st), wk), init.feature_id,
                                                      ft.name, m, s.step,
                                                      FactorOrigin.INITIALIZATION))
        for k, p in enumerate(s.pairings):
            what = f"step {s.step}: pairing {k} (feature {p.feature_id})"
            lm = landmarks.get(p.feature_id)
            if lm is None:
                raise DataFormatError(f"{what}: the feature is unknown (no initialization "
                                      "up to this step)", where)
            if p.pose_id is None:
                st = s.step
            elif p.pose_id in s.pose_steps:
                st = int(s.pose_steps[p.pose_id])
            else:
                raise DataFormatError(f"{what}: trajectory pose {p.pose_id} has no step in "
                                      "the record", where)
            m = _measurement(p.measurement, f"{where}: {what}")
            ft = get_feature_type(lm.ftype)
            _check_kind(ft, m.kind, what, where)
            measurements.append(MeasurementFactor(pose_of(st, what), p.feature_id, lm.ftype, m,
                                                  s.step, FactorOrigin.PAIRING))

    for f in record.final_map:
        lm = landmarks.get(f.feature_id)
        what = f"{where}: final map feature {f.feature_id}"
        if lm is None:
            raise DataFormatError(f"final map feature {f.feature_id} was never initialized",
                                  where)
        ft = get_feature_type(lm.ftype)
        lm.ekf = _vector(f.x, ft.dim, f"{what}: state")
        lm.ekf_cov = _matrix(f.cov, ft.dim, f"{what}: covariance")
        if f.label is not None:
            lm.label = f.label
    lm_truth = {int(k): np.asarray(v, dtype=float) for k, v in record.landmarks_true.items()}
    return SmoothingProblem(poses, prior_mean, prior_cov, odometry, measurements, landmarks,
                            lm_truth, n_reg, where, cfg.robust, cfg.robust_threshold)


def _check_kind(ft: FeatureType, kind: Hashable, what: str, where: str) -> None:
    if kind not in ft.measurement_kinds:
        raise DataFormatError(f"{what}: a {ft.name} feature cannot explain measurements of "
                              f"kind {kind!r}", where)


# ---- factors -------------------------------------------------------------------------------
def _pose_array(p: Any) -> Array:
    return np.array([p.x(), p.y(), p.theta()])


@cache
def _is_point_range_bearing(name: str) -> bool:
    """Whether feature type ``name`` has a point state measured by the standard
    range-bearing model (so GTSAM's ``BearingRangeFactor2D`` is the same factor):
    checked numerically on a few configurations."""
    ft = get_feature_type(name)
    if ft.dim != 2 or MeasurementKind.RANGE_BEARING not in ft.measurement_kinds:
        return False
    pose = np.array([[0.3, -0.2, 0.4], [-1.0, 2.0, -2.5], [4.0, 1.0, 3.0]])
    x = np.array([[2.0, 1.5], [-3.0, -1.0], [1.0, 6.0]])
    try:
        pred = ft.measure(pose, x, MeasurementKind.RANGE_BEARING)
    except (ValueError, TypeError, CmlError):
        return False
    d = x - pose[:, :2]
    ref = np.stack([np.hypot(d[:, 0], d[:, 1]),
                    geo.wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - pose[:, 2])], -1)
    z = np.asarray(pred.z, dtype=float)
    return z.shape == ref.shape and bool(np.allclose(
        np.stack([z[:, 0] - ref[:, 0], geo.wrap_angle(z[:, 1] - ref[:, 1])], -1), 0.0,
        atol=1e-9))


def custom_measurement_factor(
    ft: FeatureType, measurement: Measurement, pose_key: int, feature_key: int,
    robust: RobustKernel = RobustKernel.NONE, threshold: float = ROBUST_THRESHOLD,
) -> Any:
    """A ``gtsam.CustomFactor`` for ``measurement`` of a feature of type ``ft``.

    The error is ``h(pose, x) - z`` with the type's angle wrapping (``-innovation``), the
    noise the measurement's covariance. Jacobians come from :meth:`FeatureType.predict`
    (sensor mounting included): w.r.t. the pose they are mapped to GTSAM's body-frame
    tangent by :func:`tangent_to_world`; the feature is a plain vector.

    Args:
        ft: feature type.
        measurement: the measurement (kind, z, R, sensor pose on the robot).
        pose_key: key of the ``Pose2`` it was taken from.
        feature_key: key of the feature's vector ``(dim,)``.
        robust, threshold: an M-estimator on the factor and its threshold (standard
            deviations).
    """
    z = np.asarray(measurement.z, dtype=float)
    kind = measurement.kind
    sensor = np.asarray(measurement.sensor, dtype=float)
    mounted = sensor if np.any(sensor) else None

    def error(this: Any, values: Any, jacobians: Any) -> Array:
        pose = _pose_array(values.atPose2(pose_key))
        x = np.asarray(values.atVector(feature_key), dtype=float)
        pred = ft.predict(pose, x, kind, mounted)
        e = -np.asarray(ft.innovation(z, pred.z, kind), dtype=float)
        if jacobians is not None:
            jacobians[0] = np.asarray(pred.H_pose, dtype=float) @ tangent_to_world(pose[2])
            jacobians[1] = np.asarray(pred.H_feature, dtype=float)
        return e

    noise = _measurement_noise(np.asarray(measurement.R, dtype=float), robust, threshold)
    return gtsam.CustomFactor(noise, [pose_key, feature_key], error)


def _measurement_noise(R: Array, robust: RobustKernel, threshold: float) -> Any:
    noise = gtsam.noiseModel.Gaussian.Covariance(R)
    if robust is RobustKernel.NONE:
        return noise
    m = gtsam.noiseModel.mEstimator
    est: Any = m.Huber if robust is RobustKernel.HUBER else m.Cauchy
    return gtsam.noiseModel.Robust.Create(est.Create(threshold), noise)


_SWAP = np.array([[0.0, 1.0], [1.0, 0.0]])


def measurement_factor(
    ft: FeatureType, measurement: Measurement, pose_key: int, feature_key: int,
    robust: RobustKernel = RobustKernel.NONE, threshold: float = ROBUST_THRESHOLD,
) -> Any:
    """The GTSAM factor of one measurement: ``BearingRangeFactor2D`` for a range-bearing
    measurement of a point-state type from an unmounted sensor, else a
    :func:`custom_measurement_factor`; with the M-estimator ``robust``, if any."""
    if (measurement.kind == MeasurementKind.RANGE_BEARING and not np.any(measurement.sensor)
            and _is_point_range_bearing(ft.name)):
        r, b = measurement.z
        noise = _measurement_noise(_SWAP @ measurement.R @ _SWAP, robust, threshold)
        return gtsam.BearingRangeFactor2D(pose_key, feature_key, gtsam.Rot2(float(b)), float(r),
                                          noise)
    return custom_measurement_factor(ft, measurement, pose_key, feature_key, robust,
                                     threshold)


def _pose_noise(cov: Array, theta: float) -> Any:
    """Gaussian noise of a world-frame (or increment-frame) covariance at heading ``theta``,
    in GTSAM's body-frame tangent."""
    A = tangent_to_world(theta).T
    return gtsam.noiseModel.Gaussian.Covariance(A @ cov @ A.T)


@dataclass
class _Batch:
    """Factors and new variables that became available at one record step."""

    step: int
    factors: list[tuple[Any, FactorGroup]] = field(default_factory=list)
    poses: dict[int, Array] = field(default_factory=dict)  #: graph index -> initial value
    landmarks: list[int] = field(default_factory=list)  #: feature ids created
    last_pose: int = 0


def _batches(problem: SmoothingProblem) -> list[_Batch]:
    """The problem's factors grouped by the record step that made them available."""
    P = problem
    X, L = P.pose_key, P.landmark_key
    out: dict[int, _Batch] = {}

    def batch(step: int) -> _Batch:
        b = out.get(step)
        if b is None:
            b = out[step] = _Batch(step)
        return b

    b0 = batch(0)
    b0.factors.append((gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*P.prior_mean),
                                              _pose_noise(P.prior_cov, P.prior_mean[2])),
                       FactorGroup.MOTION))
    b0.poses[0] = P.prior_mean
    for o in P.odometry:
        pj = P.poses[o.j]
        b = batch(pj.step)
        b.factors.append((gtsam.BetweenFactorPose2(X(o.i), X(o.j), gtsam.Pose2(*o.delta),
                                                   _pose_noise(o.cov, o.delta[2])),
                          FactorGroup.MOTION))
        b.poses[o.j] = pj.ekf
    for lm in P.landmarks.values():
        batch(lm.step).landmarks.append(lm.feature_id)
    for mf in P.measurements:
        ft = get_feature_type(mf.ftype)
        batch(mf.step).factors.append((measurement_factor(ft, mf.measurement, X(mf.pose),
                                                          L(mf.feature_id), P.robust,
                                                          P.robust_threshold),
                                       FactorGroup.MEASUREMENT))
    last = 0
    ordered = [out[k] for k in sorted(out)]
    for b in ordered:
        last = max([last, *b.poses])
        b.last_pose = last
    return ordered


def build_graph(
    problem: SmoothingProblem, use_ekf_map: bool = True, batches: list[_Batch] | None = None
) -> tuple[Any, Any, list[FactorGroup]]:
    """The whole ``NonlinearFactorGraph`` and initial ``Values`` of ``problem``, and the
    group of each factor (by factor index).

    Poses start at the EKF's estimates; features at the EKF's final map when
    ``use_ekf_map`` and the record holds it, else at their initial estimates. ``batches``
    (the factors grouped by step) are built when not given.
    """
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    groups: list[FactorGroup] = []
    for b in batches if batches is not None else _batches(problem):
        for f, grp in b.factors:
            graph.add(f)
            groups.append(grp)
    for p in problem.poses:
        values.insert(problem.pose_key(p.index), gtsam.Pose2(*p.ekf))
    for lm in problem.landmarks.values():
        x = lm.ekf if (use_ekf_map and lm.ekf is not None) else lm.init
        values.insert(problem.landmark_key(lm.feature_id), np.array(x, dtype=float))
    return graph, values, groups


# ---- solvers -------------------------------------------------------------------------------
@dataclass
class BatchSolution:
    """Levenberg-Marquardt result: the ``Values``, wall time (s), iterations, the error
    ``0.5 sum |r|^2_Sigma`` before and after."""

    values: Any
    solve_s: float
    iterations: int
    initial_error: float
    final_error: float


def solve_batch(graph: Any, initial: Any, config: SmoothingConfig | None = None) -> BatchSolution:
    """Batch Levenberg-Marquardt on ``graph`` from ``initial``."""
    cfg = config or SmoothingConfig()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    params.setRelativeErrorTol(cfg.relative_error_tol)
    params.setAbsoluteErrorTol(cfg.absolute_error_tol)
    e0 = graph.error(initial)
    t0 = time.perf_counter()
    try:
        opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
        values = opt.optimize()
    except RuntimeError as e:
        raise CmlError(f"the smoothing problem could not be solved: {e}") from None
    dt = time.perf_counter() - t0
    return BatchSolution(values, dt, int(opt.iterations()), float(e0), float(graph.error(values)))


@dataclass
class IncrementalSolution:
    """iSAM2 result: the final ``Values``, per-update wall time (ms) and the record step of
    each update, the total time (s) and the factorization used."""

    values: Any
    update_ms: Array
    update_steps: NDArray[np.int64]
    total_s: float
    factorization: str = "cholesky"


def solve_isam2(problem: SmoothingProblem, config: SmoothingConfig | None = None,
                batches: list[_Batch] | None = None) -> IncrementalSolution:
    """Incremental iSAM2 fed step by step, in record order.

    At each step with new factors, iSAM2 gets them with the new poses (initialized at the
    EKF's estimate of that step) and the new features (at their initial estimates), and
    the current pose is read back; the time of update plus read-back is the step's cost.
    iSAM2 factorizes with Cholesky; should it meet a nearly indeterminate system, the run
    is repeated with QR (slower, better conditioned), reported in ``factorization``.
    """
    cfg = config or SmoothingConfig()
    batches = [b for b in (batches if batches is not None else _batches(problem)) if b.factors]
    try:
        return _run_isam2(problem, batches, cfg, "CHOLESKY")
    except RuntimeError as e:
        log.warning("iSAM2 with Cholesky failed (%s); repeating with QR",
                    next((ln for ln in str(e).splitlines() if ln.strip()), "indeterminate system"))
    try:
        return _run_isam2(problem, batches, cfg, "QR")
    except RuntimeError as e:
        raise CmlError(f"iSAM2 failed on the smoothing problem of {problem.source}: {e}"
                       ) from None


def _run_isam2(problem: SmoothingProblem, batches: list[_Batch], cfg: SmoothingConfig,
               factorization: str) -> IncrementalSolution:
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(cfg.relinearize_threshold)
    params.relinearizeSkip = cfg.relinearize_skip
    params.setFactorization(factorization)
    isam = gtsam.ISAM2(params)
    X, L = problem.pose_key, problem.landmark_key
    times, steps = [], []
    t_all = time.perf_counter()
    for b in batches:
        graph = gtsam.NonlinearFactorGraph()
        for f, _ in b.factors:
            graph.add(f)
        values = gtsam.Values()
        for i, x in b.poses.items():
            values.insert(X(i), gtsam.Pose2(*x))
        for fid in b.landmarks:
            values.insert(L(fid), np.array(problem.landmarks[fid].init, dtype=float))
        t0 = time.perf_counter()
        isam.update(graph, values)
        isam.calculateEstimatePose2(X(b.last_pose))
        times.append((time.perf_counter() - t0) * 1e3)
        steps.append(b.step)
    isam.update()
    est = isam.calculateEstimate()
    return IncrementalSolution(est, np.asarray(times), np.asarray(steps, dtype=np.int64),
                               time.perf_counter() - t_all, factorization.lower())


def _marginals(graph: Any, values: Any) -> Any:
    try:
        return gtsam.Marginals(graph, values)
    except RuntimeError as e:
        raise CmlError(f"marginal covariances of the smoothing problem failed "
                       f"(under-constrained variable?): {e}") from None


# ---- residual test -------------------------------------------------------------------------
@dataclass
class ResidualTest:
    """Residuals of one factor group against its noise model at the smoother's solution.

    ``chi2 = sum |r|^2_Sigma`` over the group's ``dims`` residual components. Fitting
    absorbs ``leverage`` of them (the trace of the group's block of the hat matrix
    ``A (A^T A)^-1 A^T`` of the whitened Jacobian ``A``; the leverages of all groups sum to
    the number of unknowns), so a consistent noise model gives ``E[chi2] = dof = dims -
    leverage`` and ``chi2 / dof`` near 1, inside the two-sided ``bounds``.
    """

    group: FactorGroup
    chi2: float
    dims: int
    leverage: float
    dof: float
    bounds: tuple[float, float]

    @property
    def per_dof(self) -> float:
        return self.chi2 / self.dof if self.dof > 0 else float("nan")

    @property
    def inside(self) -> bool:
        return bool(self.dof <= 0 or self.bounds[0] <= self.per_dof <= self.bounds[1])


def block_marginals(marginals: Any, keys: Sequence[int], chunk: int = 128) -> dict[int, Array]:
    """Marginal covariance of each key, from joint marginals over chunks of ``chunk`` keys
    (one ``jointMarginalCovariance`` per chunk is much cheaper than one
    ``marginalCovariance`` per key on a SLAM Bayes tree)."""
    out: dict[int, Array] = {}
    for s0 in range(0, len(keys), chunk):
        part = list(keys[s0:s0 + chunk])
        jm = marginals.jointMarginalCovariance(gtsam.KeyVector(part))
        for k in part:
            out[k] = np.asarray(jm.at(k, k))
    return out


def pair_marginals(marginals: Any, keys: Sequence[int], chunk: int = 128
                   ) -> dict[tuple[int, int], Array]:
    """Joint marginal covariance of each pair of consecutive ``keys`` ``(k_i, k_i+1)``, from
    joint marginals over overlapping chunks of ``chunk + 1`` keys."""
    out: dict[tuple[int, int], Array] = {}
    for s0 in range(0, len(keys) - 1, chunk):
        part = list(keys[s0:s0 + chunk + 1])
        jm = marginals.jointMarginalCovariance(gtsam.KeyVector(part))
        for a, b in zip(part[:-1], part[1:], strict=True):
            out[(a, b)] = np.block([[np.asarray(jm.at(a, a)), np.asarray(jm.at(a, b))],
                                    [np.asarray(jm.at(b, a)), np.asarray(jm.at(b, b))]])
    return out


def residual_tests(
    graph: Any, groups: Sequence[FactorGroup], values: Any, marginals: Any, n_unknowns: int,
    probability: float = 0.99, joints: dict[tuple[int, int], Array] | None = None,
) -> dict[FactorGroup, ResidualTest]:
    """Per-group residual chi-square tests at ``values`` (see :class:`ResidualTest`).

    The leverage of each motion factor is ``trace(A_f Sigma_f A_f^T)`` with its whitened
    Jacobian ``A_f`` and the joint marginal ``Sigma_f`` of its poses; the measurements'
    leverage is the rest of ``n_unknowns``.

    Args:
        graph: the factor graph.
        groups: the group of each factor.
        values: the solution.
        marginals: ``gtsam.Marginals`` at the solution.
        n_unknowns: number of scalar unknowns of the graph.
        probability: mass of the two-sided bounds.
        joints: precomputed joint marginals of key pairs (:func:`pair_marginals`); other
            pairs are computed here.
    """
    joints = joints or {}
    chi = {g: 0.0 for g in FactorGroup}
    dims = {g: 0 for g in FactorGroup}
    lev_motion = 0.0
    for i, grp in enumerate(groups):
        f = graph.at(i)
        chi[grp] += 2.0 * float(f.error(values))
        dims[grp] += int(f.dim())
        if grp is not FactorGroup.MOTION:
            continue
        A, _ = f.linearize(values).jacobian()
        keys = list(f.keys())
        if len(keys) == 1:
            S = np.asarray(marginals.marginalCovariance(keys[0]))
        elif (keys[0], keys[1]) in joints and len(keys) == 2:
            S = joints[(keys[0], keys[1])]
        else:
            jm = marginals.jointMarginalCovariance(gtsam.KeyVector(keys))
            S = np.block([[np.asarray(jm.at(a, b)) for b in keys] for a in keys])
        lev_motion += float(np.trace(A @ S @ A.T))
    lev = {FactorGroup.MOTION: lev_motion, FactorGroup.MEASUREMENT: n_unknowns - lev_motion}
    out = {}
    for g in FactorGroup:
        dof = dims[g] - lev[g]
        bounds = mean_chi2_bounds(dof, dof, probability)
        out[g] = ResidualTest(g, chi[g], dims[g], lev[g], dof, bounds)
    return out


# ---- comparison ----------------------------------------------------------------------------
@dataclass
class CrossCheck:
    """Everything the cross-check found.

    Arrays over graph poses ``(P, 3)`` (world frame): ``ekf_poses``, ``smoother_poses``,
    ``isam2_poses`` (or None), ``truth`` (NaN rows where unknown). ``final_cov`` is the
    smoother's marginal covariance ``(3, 3)`` of the final pose in world coordinates;
    ``landmarks`` maps feature id -> (smoother mean ``(dim,)``, marginal covariance).
    ``figures`` is the content of ``smoothing.json``.
    """

    problem: SmoothingProblem
    config: SmoothingConfig
    ekf_poses: Array
    smoother_poses: Array
    isam2_poses: Array | None
    truth: Array
    final_cov: Array
    landmarks: dict[int, tuple[Array, Array]]
    batch: BatchSolution
    incremental: IncrementalSolution | None
    figures: dict[str, Any]


def smoothed_at(check: CrossCheck, times: Array, ekf_at: Array) -> Array:
    """The smoother's poses ``(q, 3)`` at any ``times`` ``(q,)``, given the filter's
    estimates ``ekf_at`` ``(q, 3)`` at them (e.g. at GPS fixes or reference poses, which
    need not be graph poses).

    Each time takes the last graph pose ``k`` strictly before it (the first for earlier
    times) and carries the smoother's pose on by the filter's motion since then,
    ``s_k (+) ((-)e_k (+) e(t))``. Strictly: at equal times a log run sees the reference
    before the observations (:func:`sensors.logs.common.merge_by_time`), so an estimate at
    a step's own time is the one before that step's update. Graph poses include every
    step with a pairing or an initialization, so between two of them the filter only
    predicted and that motion is the compounded odometry the smoother's factor between
    them holds. A rigid displacement of the whole trajectory carries over exactly.
    """
    t = np.asarray(times, dtype=float)
    e = np.asarray(ekf_at, dtype=float).reshape(-1, 3)
    if t.shape != (e.shape[0],):
        raise ShapeError(f"times {t.shape} and estimates {e.shape} do not match")
    tk = np.array([p.time for p in check.problem.poses])
    k = np.clip(np.searchsorted(tk, t, side="left") - 1, 0, tk.size - 1)
    return geo.compose(check.smoother_poses[k], geo.relative(check.ekf_poses[k], e))


def _poses_of(problem: SmoothingProblem, values: Any) -> Array:
    return np.stack([_pose_array(values.atPose2(problem.pose_key(p.index)))
                     for p in problem.poses])


def _safe_mahalanobis(diff: Array, cov: Array) -> float:
    try:
        return float(np.sqrt(mahalanobis2(diff, cov)))
    except CovarianceError:
        return float("inf")


def _landmark_diff(ft: FeatureType, a: Array, b: Array) -> Array:
    d = np.asarray(a, dtype=float) - b
    return ft.wrap_state(d)


def cross_check(
    record: RunRecord,
    config: SmoothingConfig | None = None,
    *,
    source: str | None = None,
    ekf_step_ms: Sequence[float] | None = None,
) -> CrossCheck:
    """Build the factor graph of ``record``, solve it in batch and incrementally, and
    compare the smoother with the EKF.

    Args:
        record: the run record (with its final map for the landmark comparison).
        config: options.
        source: the record's name for error messages.
        ekf_step_ms: the filter's per-step wall times (ms), indexed by step - 1, to report
            beside iSAM2's per-step cost.

    Returns:
        A :class:`CrossCheck`; ``figures`` holds ``ekf_ate_rmse_m``,
        ``smoother_ate_rmse_m``, ``final_pose_mahalanobis``, ``final_pose_outside_99``,
        ``landmark_mahalanobis_median`` / ``_p95``, ``solve_s`` and more.
    """
    cfg = config or SmoothingConfig()
    t_start = time.perf_counter()
    problem = build_problem(record, cfg, source)
    batches = _batches(problem)
    graph, initial, groups = build_graph(problem, batches=batches)
    build_s = time.perf_counter() - t_start
    batch = solve_batch(graph, initial, cfg)
    t0 = time.perf_counter()
    marg = _marginals(graph, batch.values)
    X, L = problem.pose_key, problem.landmark_key
    P = problem.poses
    smoother = _poses_of(problem, batch.values)
    final_cov_local = np.asarray(marg.marginalCovariance(X(P[-1].index)))
    T = tangent_to_world(smoother[-1, 2])
    final_cov = T @ final_cov_local @ T.T
    lm_cov = block_marginals(marg, [L(fid) for fid in problem.landmarks], cfg.marginal_chunk)
    landmarks: dict[int, tuple[Array, Array]] = {}
    for fid, lm in problem.landmarks.items():
        x = np.asarray(batch.values.atVector(L(fid)), dtype=float).copy()
        get_feature_type(lm.ftype).wrap_state(x)
        landmarks[fid] = (x, lm_cov[L(fid)])
    marginals_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    tests = None
    if cfg.residual_test and cfg.robust is RobustKernel.NONE:
        n = 3 * len(P) + sum(get_feature_type(lm.ftype).dim for lm in problem.landmarks.values())
        joints = pair_marginals(marg, [X(p.index) for p in P], cfg.marginal_chunk)
        tests = residual_tests(graph, groups, batch.values, marg, n, cfg.probability, joints)
    residual_s = time.perf_counter() - t0
    inc = solve_isam2(problem, cfg, batches) if cfg.isam2 else None
    isam_poses = None if inc is None else _poses_of(problem, inc.values)

    ekf = np.stack([p.ekf for p in P])
    truth = np.stack([p.truth if p.truth is not None else np.full(3, np.nan) for p in P])
    figures = _figures(problem, cfg, graph, batch, inc, ekf, smoother, isam_poses, truth,
                       final_cov, landmarks, tests, ekf_step_ms)
    figures["build_s"] = build_s
    figures["marginals_s"] = marginals_s
    figures["residual_test_s"] = residual_s
    figures["total_s"] = time.perf_counter() - t_start
    return CrossCheck(problem, cfg, ekf, smoother, isam_poses, truth, final_cov, landmarks,
                      batch, inc, figures)


def _figures(
    problem: SmoothingProblem, cfg: SmoothingConfig, graph: Any, batch: BatchSolution,
    inc: IncrementalSolution | None, ekf: Array, smoother: Array, isam_poses: Array | None,
    truth: Array, final_cov: Array, landmarks: dict[int, tuple[Array, Array]],
    tests: dict[FactorGroup, ResidualTest] | None, ekf_step_ms: Sequence[float] | None,
) -> dict[str, Any]:
    P = problem.poses
    prob = cfg.probability
    pct = int(round(prob * 100))
    # final pose: EKF minus smoother under the smoother's marginal
    diff = geo.pose_difference(ekf[-1], smoother[-1])
    d_final = _safe_mahalanobis(diff, final_cov)
    bound3 = float(np.sqrt(chi2_bound(3, prob)))
    # landmarks
    rows = []
    d_lm = []
    outside = 0
    for fid, lm in problem.landmarks.items():
        if lm.ekf is None:
            continue
        ft = get_feature_type(lm.ftype)
        xs, Cs = landmarks[fid]
        dl = _landmark_diff(ft, lm.ekf, xs)
        d = _safe_mahalanobis(dl, Cs)
        d_lm.append(d)
        outside += int(d > np.sqrt(chi2_bound(ft.dim, prob)))
        rows.append({"feature_id": fid, "ftype": lm.ftype, "label": lm.label,
                     "ekf": lm.ekf, "smoother": xs, "ekf_minus_smoother": dl,
                     "mahalanobis": d,
                     "smoother_sigma": np.sqrt(np.maximum(np.diag(Cs), 0.0))})
    d_lm_a = np.asarray(d_lm, dtype=float)
    # truth
    has_truth = np.all(np.isfinite(truth), axis=1)
    nan = float("nan")
    ekf_ate = ate_rmse(ekf[has_truth], truth[has_truth]) if has_truth.any() else nan
    sm_ate = ate_rmse(smoother[has_truth], truth[has_truth]) if has_truth.any() else nan
    ekf_nees = sm_nees = nan
    if has_truth[-1]:
        e_ekf = geo.pose_difference(ekf[-1], truth[-1])
        e_sm = geo.pose_difference(smoother[-1], truth[-1])
        ekf_nees = _safe_mahalanobis(e_ekf, P[-1].ekf_cov) ** 2
        sm_nees = _safe_mahalanobis(e_sm, final_cov) ** 2
    map_err_ekf, map_err_sm, lm_nees_ekf, lm_nees_sm = [], [], [], []
    for fid, lm in problem.landmarks.items():
        tru = problem.landmarks_true.get(lm.label) if lm.label is not None else None
        ft = get_feature_type(lm.ftype)
        if tru is None or lm.ekf is None or ft.dim != tru.size or ft.state_angles:
            continue
        xs, Cs = landmarks[fid]
        map_err_ekf.append(float(np.hypot(*(lm.ekf[:2] - tru[:2]))))
        map_err_sm.append(float(np.hypot(*(xs[:2] - tru[:2]))))
        assert lm.ekf_cov is not None
        lm_nees_ekf.append(_safe_mahalanobis(lm.ekf - tru, lm.ekf_cov) ** 2)
        lm_nees_sm.append(_safe_mahalanobis(xs - tru, Cs) ** 2)
    fig: dict[str, Any] = {
        "source": problem.source,
        "poses": len(P),
        "pose_selection": cfg.poses.value,
        "landmarks": len(problem.landmarks),
        "landmarks_compared": int(d_lm_a.size),
        "odometry_factors": len(problem.odometry),
        "measurement_factors": len(problem.measurements),
        "regularized_covariances": problem.n_regularized,
        "ekf_ate_rmse_m": ekf_ate,
        "smoother_ate_rmse_m": sm_ate,
        "isam2_ate_rmse_m": (ate_rmse(isam_poses[has_truth], truth[has_truth])
                             if isam_poses is not None and has_truth.any() else nan),
        "ekf_final_pose": ekf[-1],
        "smoother_final_pose": smoother[-1],
        "final_pose_difference": diff,
        "final_pose_mahalanobis": d_final,
        f"final_pose_mahalanobis_{pct}": bound3,
        f"final_pose_outside_{pct}": bool(d_final > bound3),
        "final_pose_sigma_ekf": np.sqrt(np.maximum(np.diag(P[-1].ekf_cov), 0.0)),
        "final_pose_sigma_smoother": np.sqrt(np.maximum(np.diag(final_cov), 0.0)),
        "ekf_final_pose_nees": ekf_nees,
        "smoother_final_pose_nees": sm_nees,
        "landmark_mahalanobis_median": float(np.median(d_lm_a)) if d_lm_a.size else nan,
        "landmark_mahalanobis_p95": float(np.percentile(d_lm_a, 95)) if d_lm_a.size else nan,
        "landmark_mahalanobis_max": float(np.max(d_lm_a)) if d_lm_a.size else nan,
        f"landmark_fraction_outside_{pct}": (outside / d_lm_a.size) if d_lm_a.size else nan,
        "ekf_map_rmse_m": _rms(map_err_ekf),
        "smoother_map_rmse_m": _rms(map_err_sm),
        "ekf_landmark_nees_mean": float(np.mean(lm_nees_ekf)) if lm_nees_ekf else nan,
        "smoother_landmark_nees_mean": float(np.mean(lm_nees_sm)) if lm_nees_sm else nan,
        "lm_iterations": batch.iterations,
        "lm_initial_error": batch.initial_error,
        "lm_final_error": batch.final_error,
        "solve_s": batch.solve_s,
    }
    # verdicts: the EKF inside the smoother's ellipses, the noise model the filter
    # assumed consistent with the smoother's residuals
    lm_ok = not d_lm_a.size or fig[f"landmark_fraction_outside_{pct}"] <= cfg.max_fraction_outside
    fig["ekf_agrees_with_smoother"] = bool(not fig[f"final_pose_outside_{pct}"] and lm_ok)
    if tests is not None:
        for g, t in tests.items():
            fig[f"{g.value}_chi2_per_dof"] = t.per_dof
            fig[f"{g.value}_chi2_bounds_{pct}"] = list(t.bounds)
            fig[f"{g.value}_chi2_dof"] = t.dof
        fig["noise_model_consistent"] = all(t.inside for t in tests.values())
        fig["consistent"] = bool(fig["ekf_agrees_with_smoother"] and
                                 fig["noise_model_consistent"])
    else:
        fig["consistent"] = fig["ekf_agrees_with_smoother"]
    if inc is not None and isam_poses is not None:
        d_inc = _safe_mahalanobis(geo.pose_difference(isam_poses[-1], smoother[-1]), final_cov)
        fig.update({
            "isam2_s": inc.total_s,
            "isam2_updates": int(inc.update_ms.size),
            "isam2_update_ms_median": float(np.median(inc.update_ms)) if inc.update_ms.size
            else nan,
            "isam2_update_ms_p95": float(np.percentile(inc.update_ms, 95)) if inc.update_ms.size
            else nan,
            "isam2_vs_batch_final_pose_mahalanobis": d_inc,
            "isam2_factorization": inc.factorization,
        })
        if ekf_step_ms is not None and inc.update_ms.size:
            ms = np.asarray(ekf_step_ms, dtype=float)
            idx = inc.update_steps - 1
            idx = idx[(idx >= 0) & (idx < ms.size)]
            fig["ekf_step_ms_median"] = float(np.median(ms)) if ms.size else nan
            fig["ekf_step_ms_median_at_isam2_updates"] = (float(np.median(ms[idx])) if idx.size
                                                          else nan)
    fig["landmark_comparison"] = rows
    return fig


def _rms(v: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(v)))) if v else float("nan")


# ---- outputs -------------------------------------------------------------------------------
def to_g2o(check: CrossCheck) -> tuple[G2oGraph, int]:
    """The cross-check's graph in g2o form, at the smoother's estimates.

    Poses are vertices ``0..P-1``; a feature whose state is a world point (``dim == 2``,
    no angle components) becomes ``VERTEX_XY`` ``P + rank`` (features in id order) and
    each of its measurements that determines it alone (the type's inverse model) an
    ``EDGE_SE2_XY`` holding the point in the robot frame with the first-order covariance
    of the inverse model. Other measurements (lines, range-only, ...) have no g2o SE2
    counterpart and are left out.

    Returns:
        ``(graph, n_left_out)``.
    """
    pb = check.problem
    g = G2oGraph()
    for p, x in zip(pb.poses, check.smoother_poses, strict=True):
        g.poses[p.index] = x.copy()
    A0 = tangent_to_world(pb.prior_mean[2]).T
    g.priors.append(PriorSE2(0, pb.prior_mean.copy(), _information(A0 @ pb.prior_cov @ A0.T)))
    for o in pb.odometry:
        A = tangent_to_world(o.delta[2]).T
        g.edges.append(EdgeSE2(o.i, o.j, o.delta.copy(), _information(A @ o.cov @ A.T)))
    base = len(pb.poses)
    vid: dict[int, int] = {}
    for fid in sorted(pb.landmarks):
        lm = pb.landmarks[fid]
        ft = get_feature_type(lm.ftype)
        if ft.dim == 2 and not ft.state_angles:
            vid[fid] = base + len(vid)
            g.points[vid[fid]] = check.landmarks[fid][0][:2].copy()
    left_out = 0
    for mf in pb.measurements:
        v = vid.get(mf.feature_id)
        init = (None if v is None
                else get_feature_type(mf.ftype).initialize(np.zeros(3), mf.measurement))
        if v is None or init is None:
            left_out += 1
            continue
        G = init.G_measurements[0]
        cov = G @ mf.measurement.R @ G.T
        g.landmark_edges.append(EdgeSE2XY(mf.pose, v, np.asarray(init.x[:2], float),
                                          _information(cov)))
    return g, left_out


def _information(cov: Array) -> Array:
    """``cov^-1`` by a Cholesky solve (symmetrized)."""
    from scipy.linalg import cho_factor, cho_solve

    f = cho_factor(cov, lower=True)
    I = cho_solve(f, np.eye(cov.shape[0]))
    return symmetrized(I)


def write_cross_check(check: CrossCheck, out: str | Path, plot: bool = True) -> dict[str, Path]:
    """Write ``smoothing.json``, ``smoothing.png`` (with ``plot``), ``smoothing.g2o`` and
    ``smoothing_trajectory.tum`` (the smoother's poses) into ``out``."""
    from cmlkernel.outputs import write_json, write_tum

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    g, left_out = to_g2o(check)
    paths["g2o"] = write_g2o(out / "smoothing.g2o", g)
    times = np.array([p.time for p in check.problem.poses])
    paths["tum"] = write_tum(out / "smoothing_trajectory.tum", times, check.smoother_poses)
    figures = dict(check.figures)
    figures["g2o_measurements_left_out"] = left_out
    figures["g2o_first_point_vertex"] = len(check.problem.poses)
    if plot:
        paths["png"] = plot_cross_check(out / "smoothing.png", check)
    paths["json"] = write_json(out / "smoothing.json", figures)
    return paths


def plot_cross_check(path: str | Path, check: CrossCheck) -> Path:
    """Two panels: trajectories and maps of the EKF and the smoother (with truth), and a
    close-up of the final pose with the EKF's and the smoother's ellipses."""

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cmlkernel.outputs import ellipse_points

    pb = check.problem
    fig, (ax, az) = plt.subplots(1, 2, figsize=(14, 6.5),
                                 gridspec_kw={"width_ratios": [1.7, 1.0]})
    prob = check.config.probability
    k2 = float(np.sqrt(chi2_bound(2, prob)))
    ok = np.all(np.isfinite(check.truth), axis=1)
    if ok.any():
        ax.plot(check.truth[ok, 0], check.truth[ok, 1], color="k", lw=1, label="truth")
    ax.plot(check.ekf_poses[:, 0], check.ekf_poses[:, 1], color="tab:blue", lw=1, label="EKF")
    ax.plot(check.smoother_poses[:, 0], check.smoother_poses[:, 1], color="tab:green", lw=1,
            ls="--", label="smoother (LM)")
    if pb.landmarks_true:
        tp = np.array(list(pb.landmarks_true.values()), dtype=float).reshape(-1, 2)
        ax.scatter(tp[:, 0], tp[:, 1], marker="+", color="k", s=30, label="true landmarks")
    first_e = first_s = True
    for fid, lm in pb.landmarks.items():
        ft = get_feature_type(lm.ftype)
        xs, Cs = check.landmarks[fid]
        ps = ft.position(xs)
        ax.plot(ps[0], ps[1], "x", color="tab:green", ms=4,
                label="smoother map" if first_s else None)
        first_s = False
        if ft.dim == 2 and not ft.state_angles:
            e = ellipse_points(xs, Cs, nsigma=k2)
            ax.plot(e[:, 0], e[:, 1], color="tab:green", lw=0.5)
        if lm.ekf is not None:
            pe = ft.position(lm.ekf)
            ax.plot(pe[0], pe[1], ".", color="tab:red", ms=4, label="EKF map" if first_e else None)
            first_e = False
    ax.set_title(f"EKF vs smoother: ATE {check.figures['ekf_ate_rmse_m']:.3g} m vs "
                 f"{check.figures['smoother_ate_rmse_m']:.3g} m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    # final pose close-up
    ekf_f, sm_f = check.ekf_poses[-1], check.smoother_poses[-1]
    es = ellipse_points(sm_f, check.final_cov, nsigma=k2)
    ee = ellipse_points(ekf_f, pb.poses[-1].ekf_cov, nsigma=k2)
    az.plot(es[:, 0], es[:, 1], color="tab:green", label=f"smoother {prob:.0%} (x, y)")
    az.plot(ee[:, 0], ee[:, 1], color="tab:blue", ls="--", label=f"EKF {prob:.0%} (x, y)")
    az.plot(*sm_f[:2], "x", color="tab:green", ms=8)
    az.plot(*ekf_f[:2], "o", color="tab:blue", ms=5, mfc="none")
    if ok[-1]:
        az.plot(*check.truth[-1, :2], "+", color="k", ms=10, label="truth")
    pct = int(round(prob * 100))
    flag = "OUTSIDE" if check.figures[f"final_pose_outside_{pct}"] else "inside"
    az.set_title(f"final pose: Mahalanobis {check.figures['final_pose_mahalanobis']:.2f} "
                 f"({flag} {pct}%)")
    az.set_aspect("equal", adjustable="datalim")
    az.set_xlabel("x [m]")
    az.grid(True, lw=0.3)
    az.legend(loc="best", fontsize=8)
    return save_figure(fig, path, dpi=100)


#: figures of ``smoothing.json`` repeated in a run's ``summary.json``
SUMMARY_KEYS = ("ekf_ate_rmse_m", "smoother_ate_rmse_m", "final_pose_mahalanobis",
                "final_pose_outside_99", "landmark_mahalanobis_median",
                "landmark_mahalanobis_p95", "motion_chi2_per_dof", "measurement_chi2_per_dof",
                "ekf_agrees_with_smoother", "noise_model_consistent", "consistent", "solve_s",
                "total_s")


def summary_figures(check: CrossCheck) -> dict[str, Any]:
    """The main figures, for a run's ``summary.json``."""
    return {k: check.figures[k] for k in SUMMARY_KEYS if k in check.figures}
