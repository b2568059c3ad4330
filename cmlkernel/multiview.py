"""Multi-view inverse models: a feature from measurements taken at several poses.

Delayed stochastic mapping (paper 001, section 4, equation 11) initializes a feature that
one measurement cannot determine -- a range-only return fixes only a circle, a bearing
only a ray -- from measurements taken at several trajectory states:

    x_f = g(x_t1, x_t2, ..., [z_1^T z_2^T ...]^T).

The new feature's covariance and cross-covariances then follow equations 5-6 with a
Jacobian ``G_x`` that has a non-zero block for *every* trajectory state used and a ``G_z``
with one block per measurement. This module gives

* :func:`two_circle_intersection` -- range-only pair (the paper's sonar example): both
  intersection points of two circles, each with its Jacobians;
* :func:`two_ray_intersection` -- bearing-only pair: the intersection of two rays;
* :func:`least_squares_initialization` -- any feature type, many measurements: the
  weighted non-linear least-squares estimate through the type's ``predict``, with the
  Jacobians from the implicit-function theorem;
* :func:`conditioning` -- the condition number of an initialization's whitened
  measurement Jacobian, the paper's "well-conditioned" test.

The explicit solvers work on *sensor* poses in the world frame and return Jacobians w.r.t.
those poses (``(dim, 3)``) and the scalar measurements (``(dim, 1)``); feature types call
them from :meth:`~cmlkernel.feature.FeatureType.invert_multi_solutions` and the kernel
chains them through the sensor mounting. They name no feature type: they are plane
geometry on points.

When there is no solution the result is an empty :class:`Solutions` whose ``reason`` says
why (:class:`Refusal`); nothing non-finite is ever returned.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Sequence
from enum import Enum, unique
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import least_squares
from scipy.special import chdtri

from cmlkernel.feature import Initialization
from cmlkernel.types import Measurement, prediction_group

if TYPE_CHECKING:
    from cmlkernel.feature import FeatureType

Array = NDArray[np.float64]


@unique
class Refusal(str, Enum):
    """Why a feature was not initialized (counted in the diagnostics)."""

    NO_INTERSECTION = "no_intersection"  #: circles apart or nested, rays meeting behind
    DEGENERATE = "degenerate"  #: tangent circles, parallel rays, singular normal equations
    ILL_CONDITIONED = "ill_conditioned"  #: condition number above the threshold
    SHORT_BASELINE = "short_baseline"  #: sensor positions closer than the minimum baseline
    AMBIGUOUS = "ambiguous"  #: several solutions equally supported (mirror points)
    INCONSISTENT = "inconsistent"  #: least-squares residual outside its chi-square gate
    NOT_CONVERGED = "not_converged"  #: the least-squares solver failed
    UNDERDETERMINED = "underdetermined"  #: fewer measurement rows than state dimensions
    NO_INITIAL_GUESS = "no_initial_guess"  #: least squares needs a starting point
    TOO_FEW = "too_few"  #: fewer measurements than the minimum for a new feature
    DUPLICATE = "duplicate"  #: the new feature would be compatible with a mapped one
    BATCH_REJECTED = "batch_rejected"  #: a buffered measurement failed the batch gate
    EVICTED = "evicted"  #: dropped with its trajectory state (window full)
    CAPPED = "capped"  #: dropped: too many buffered measurements for one candidate
    AGED = "aged"  #: dropped: taken longer ago than the buffer's travel limit
    THINNED = "thinned"  #: not buffered: the robot had not moved the minimum spacing
    UNLABELED = "unlabeled"  #: not buffered: label grouping needs a label
    NO_FEATURE_TYPE = "no_feature_type"  #: not buffered: no registered type explains it


class Solutions(list[Initialization]):
    """A list of :class:`~cmlkernel.feature.Initialization` (the solutions of a multi-view
    inverse model); when empty, ``reason`` (a :class:`Refusal`) says why."""

    def __init__(self, inits: Iterable[Initialization] = (), reason: Refusal | None = None):
        super().__init__(inits)
        self.reason = reason


def _finite(*arrays: Array) -> bool:
    return all(bool(np.all(np.isfinite(a))) for a in arrays)


# ---------------------------------------------------------------------------------------
# explicit solutions
# ---------------------------------------------------------------------------------------
def two_circle_intersection(
    sensor_poses: ArrayLike, ranges: ArrayLike, min_sine: float = 1e-9
) -> Solutions:
    """Both intersections of the circles ``|p - c_i| = r_i`` of two range-only returns.

    With ``d = |c_2 - c_1|``, ``a = (r_1^2 - r_2^2 + d^2) / 2d`` and ``h = sqrt(r_1^2 - a^2)``
    the points are ``c_1 + a e +- h e_perp``. Their Jacobians come from differentiating the
    two constraints ``|p - c_i| - r_i = 0``: with unit vectors ``u_i = (p - c_i) / r_i`` and
    ``A = [u_1^T; u_2^T]``, ``A dp = [u_1^T dc_1 + dr_1; u_2^T dc_2 + dr_2]``, so
    ``G_z = A^-1`` (a 2x2 solve) and ``G_ci = G_z[:, i] u_i^T``; the sensor heading does not
    enter (paper 001, section 4, equation 11, "the intersection of two circles").

    Args:
        sensor_poses: ``(2, 3)`` world poses of the sensor (x m, y m, theta rad).
        ranges: ``(2,)`` measured ranges (m).
        min_sine: circles meeting at an angle whose sine is below this are tangent
            (degenerate: the two points merge and the Jacobian is singular).

    Returns:
        :class:`Solutions` with 0 or 2 initializations of a point ``(2,)``: ``G_poses``
        ``(2, 3)`` w.r.t. each sensor pose, ``G_measurements`` ``(2, 1)`` per range.
    """
    s = np.asarray(sensor_poses, dtype=float).reshape(2, 3)
    r = np.asarray(ranges, dtype=float).reshape(2)
    if not _finite(s, r) or np.any(r <= 0.0):
        return Solutions(reason=Refusal.DEGENERATE)
    c1, c2 = s[0, :2], s[1, :2]
    dv = c2 - c1
    d = float(np.hypot(dv[0], dv[1]))
    if d <= 1e-12 * (r[0] + r[1]):
        return Solutions(reason=Refusal.DEGENERATE)  # concentric: no baseline at all
    if d > r[0] + r[1] or d < abs(r[0] - r[1]):
        return Solutions(reason=Refusal.NO_INTERSECTION)
    a = (r[0] ** 2 - r[1] ** 2 + d * d) / (2.0 * d)
    h = float(np.sqrt(max(r[0] ** 2 - a * a, 0.0)))
    e = dv / d
    e_perp = np.array([-e[1], e[0]])
    out = []
    for sign in (1.0, -1.0):
        p = c1 + a * e + sign * h * e_perp
        u1 = (p - c1) / r[0]
        u2 = (p - c2) / r[1]
        sine = u1[0] * u2[1] - u1[1] * u2[0]
        if abs(sine) < min_sine:
            return Solutions(reason=Refusal.DEGENERATE)
        A = np.vstack([u1, u2])
        Gz = np.linalg.solve(A, np.eye(2))  # the Jacobian w.r.t. (r_1, r_2) is A^-1 itself
        G1 = np.zeros((2, 3))
        G2 = np.zeros((2, 3))
        G1[:, :2] = np.outer(Gz[:, 0], u1)
        G2[:, :2] = np.outer(Gz[:, 1], u2)
        if not _finite(p, Gz):
            return Solutions(reason=Refusal.DEGENERATE)
        out.append(Initialization(p, (G1, G2), (Gz[:, :1].copy(), Gz[:, 1:].copy())))
    return Solutions(out)


def two_ray_intersection(
    sensor_poses: ArrayLike, bearings: ArrayLike, min_sine: float = 1e-9
) -> Solutions:
    """The intersection of the rays of two bearing-only measurements.

    Ray ``i`` leaves ``c_i`` in direction ``d_i = (cos a_i, sin a_i)``, ``a_i = theta_i +
    b_i``, with normal ``n_i = (-sin a_i, cos a_i)``; the point ``p = c_i + t_i d_i`` needs
    ``t_i > 0`` for both. Differentiating ``n_i^T (p - c_i) = 0`` gives ``N dp =
    [n_1^T dc_1 + t_1 da_1; n_2^T dc_2 + t_2 da_2]`` with ``N = [n_1^T; n_2^T]``, so with
    ``M = N^-1`` (a 2x2 solve) ``G_si = M[:, i] [n_i^T, t_i]`` and ``G_bi = t_i M[:, i]``
    (paper 001, section 4, equation 11).

    Args:
        sensor_poses: ``(2, 3)`` world poses of the sensor.
        bearings: ``(2,)`` measured bearings (rad, sensor frame).
        min_sine: rays whose directions' cross product is below this are parallel.

    Returns:
        :class:`Solutions` with 0 or 1 initialization of a point ``(2,)``.
    """
    s = np.asarray(sensor_poses, dtype=float).reshape(2, 3)
    b = np.asarray(bearings, dtype=float).reshape(2)
    if not _finite(s, b):
        return Solutions(reason=Refusal.DEGENERATE)
    a = s[:, 2] + b
    d = np.column_stack([np.cos(a), np.sin(a)])  # (2, 2) ray directions
    n = np.column_stack([-d[:, 1], d[:, 0]])  # (2, 2) ray normals
    cross = d[0, 0] * d[1, 1] - d[0, 1] * d[1, 0]
    if abs(cross) < min_sine:
        return Solutions(reason=Refusal.DEGENERATE)
    t = np.linalg.solve(np.column_stack([d[0], -d[1]]), s[1, :2] - s[0, :2])
    if t[0] <= 0.0 or t[1] <= 0.0:
        return Solutions(reason=Refusal.NO_INTERSECTION)  # the rays meet behind a sensor
    p = s[0, :2] + t[0] * d[0]
    M = np.linalg.solve(n, np.eye(2))
    G = []
    Gz = []
    for i in range(2):
        G.append(np.outer(M[:, i], np.array([n[i, 0], n[i, 1], t[i]])))
        Gz.append((t[i] * M[:, i]).reshape(2, 1))
    if not _finite(p, M):
        return Solutions(reason=Refusal.DEGENERATE)
    return Solutions([Initialization(p, tuple(G), tuple(Gz))])


# ---------------------------------------------------------------------------------------
# least squares for any feature type
# ---------------------------------------------------------------------------------------
class _Stacked:
    """Measurements grouped by (kind, sensor mounting) so that ``predict`` runs batched
    over the poses of a group; ``order`` maps groups back to measurement order."""

    def __init__(self, ft: FeatureType, poses: Array, measurements: Sequence[Measurement]):
        self.ft = ft
        self.poses = poses
        self.ms = list(measurements)
        groups: dict[tuple[Hashable, int, bytes], list[int]] = {}
        for i, m in enumerate(self.ms):
            groups.setdefault(prediction_group(m), []).append(i)
        self.groups = [(self.ms[idx[0]].kind, self.ms[idx[0]].sensor, np.array(idx))
                       for idx in groups.values()]
        sizes = np.array([m.dim for m in self.ms])
        self.starts = np.concatenate([[0], np.cumsum(sizes)])
        self.M = int(self.starts[-1])
        # whitening: R_i = L_i L_i^T, residual L_i^-1 nu_i
        self.Linv = [np.linalg.solve(np.linalg.cholesky(m.R), np.eye(m.dim)) for m in self.ms]
        self.Z = {gi: np.stack([self.ms[i].z for i in idx])
                  for gi, (_, _, idx) in enumerate(self.groups)}

    def evaluate(self, x: Array) -> tuple[Array, Array, list[Array]]:
        """Innovations ``(M,)`` (angles wrapped), ``H_feature`` ``(M, dim)`` and the list of
        ``H_pose`` ``(m_i, 3)`` per measurement, at feature state ``x``."""
        ft = self.ft
        nu = np.zeros(self.M)
        Hf = np.zeros((self.M, ft.dim))
        Hp: list[Array] = [np.zeros((0, 3))] * len(self.ms)
        for gi, (kind, sensor, idx) in enumerate(self.groups):
            pred = ft.predict(self.poses[idx], x, kind, sensor)
            v = ft.innovation(self.Z[gi], pred.z, kind)
            H_pose = np.broadcast_to(pred.H_pose, (idx.size,) + pred.H_pose.shape[-2:])
            H_f = np.broadcast_to(pred.H_feature, (idx.size,) + pred.H_feature.shape[-2:])
            for a, i in enumerate(idx):
                sl = slice(self.starts[i], self.starts[i + 1])
                nu[sl] = v[a]
                Hf[sl] = H_f[a]
                Hp[i] = H_pose[a]
        return nu, Hf, Hp

    def whiten(self, v: Array) -> Array:
        out = np.empty_like(v)
        for i, Li in enumerate(self.Linv):
            sl = slice(self.starts[i], self.starts[i + 1])
            out[sl] = Li @ v[sl]
        return out


def least_squares_initialization(
    ft: FeatureType,
    poses: Array,
    measurements: Sequence[Measurement],
    x0: Array,
    max_evaluations: int = 50,
    gate_probability: float | None = 0.99,
) -> Solutions:
    """Weighted non-linear least-squares feature state from many measurements.

    Minimizes ``sum_i nu_i^T R_i^-1 nu_i`` with ``nu_i = z_i - h(x_i, x_f)`` (angles
    wrapped) through the feature type's robot-frame ``predict`` (``scipy.optimize.
    least_squares`` on the whitened residuals with the analytic Jacobian). At the optimum
    ``F = H^T W nu = 0``; the implicit-function theorem with the Gauss-Newton Hessian
    ``H^T W H`` gives the initializer's Jacobians (paper 001, section 4: initialization "by
    non-linear least squares performed on many measurements"):

        dx_f = (H^T W H)^-1 H^T W (dz - H_pose dx_pose),
        G_z,i = (H^T W H)^-1 H_i^T W_i,    G_pose,i = -G_z,i H_pose,i,

    computed with a Cholesky solve. For an exactly determined problem (two range-only or
    two bearing-only returns of a point) the residual vanishes and this equals the explicit
    intersection and its Jacobians.

    Args:
        ft: the feature type.
        poses: ``(k, 3)`` world poses of the *robot* (or trajectory states) at which the
            measurements were taken (the sensor mounting is in each measurement).
        measurements: the ``k`` measurements.
        x0: starting feature state ``(dim,)``.
        max_evaluations: residual evaluations allowed to the solver.
        gate_probability: when the problem is over-determined, refuse (``inconsistent``)
            a solution whose weighted residual exceeds this chi-square quantile (dof =
            rows - dim); ``None`` skips the test.

    Returns:
        :class:`Solutions` with 0 or 1 initialization; ``G_poses`` ``(dim, 3)`` w.r.t. each
        robot pose, ``G_measurements`` ``(dim, m_i)``.
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    x0 = np.asarray(x0, dtype=float).reshape(ft.dim)
    if len(measurements) != poses.shape[0] or not _finite(poses, x0):
        return Solutions(reason=Refusal.DEGENERATE)
    st = _Stacked(ft, poses, measurements)
    if st.M < ft.dim:
        return Solutions(reason=Refusal.UNDERDETERMINED)

    def fun(x: Array) -> Array:
        nu, _, _ = st.evaluate(x)
        return -st.whiten(nu)  # residual of h(x) - z, whitened

    def jac(x: Array) -> Array:
        _, Hf, _ = st.evaluate(x)
        return st.whiten(Hf)

    try:
        sol = least_squares(fun, x0, jac=jac, method="lm", max_nfev=max_evaluations,
                            xtol=1e-12, ftol=1e-12, gtol=1e-12)
    except (ValueError, np.linalg.LinAlgError):
        return Solutions(reason=Refusal.NOT_CONVERGED)
    if sol.status <= 0 or not _finite(sol.x):
        return Solutions(reason=Refusal.NOT_CONVERGED)
    x = ft.wrap_state(np.array(sol.x, dtype=float))
    nu, Hf, Hp = st.evaluate(x)
    dof = st.M - ft.dim
    if gate_probability is not None and dof > 0:
        chi2 = float(np.sum(st.whiten(nu) ** 2))
        if chi2 > float(chdtri(dof, 1.0 - gate_probability)):
            return Solutions(reason=Refusal.INCONSISTENT)
    Hw = st.whiten(Hf)
    try:
        fac = cho_factor(Hw.T @ Hw, lower=True)
    except np.linalg.LinAlgError:
        return Solutions(reason=Refusal.DEGENERATE)
    G_z = []
    G_p = []
    for i, Li in enumerate(st.Linv):
        sl = slice(st.starts[i], st.starts[i + 1])
        HtW = (Li @ Hf[sl]).T @ Li  # H_i^T R_i^-1  (dim, m_i)
        Gzi = cho_solve(fac, HtW)
        G_z.append(Gzi)
        G_p.append(-Gzi @ Hp[i])
    if not _finite(x, *G_z, *G_p):
        return Solutions(reason=Refusal.DEGENERATE)
    return Solutions([Initialization(x, tuple(G_p), tuple(G_z))])


# ---------------------------------------------------------------------------------------
# conditioning
# ---------------------------------------------------------------------------------------
def conditioning(init: Initialization, measurements: Sequence[Measurement],
                 frame: Array | None = None) -> float:
    """Condition number of the whitened initialization Jacobian ``[G_z,1 R_1^1/2 ...]``.

    For an exactly determined initializer ``G_z = H_f^-1`` (stacked measurement Jacobian
    w.r.t. the feature), and for least squares ``G_z R^1/2 = pinv(R^-1/2 H_f)``, so this is
    ``cond(R^-1/2 H_f)``: 1 when the measurements constrain every direction of the feature
    equally (circles crossing at right angles, rays at 90 deg), growing without bound as
    the geometry degenerates (tangent circles, parallel rays, a short baseline). Paper 001,
    section 4: "the addition of new features ... delayed to occur only when the
    initializing Jacobians indicate that the new feature estimate is well-conditioned".

    ``frame`` (the feature type's :meth:`~cmlkernel.feature.FeatureType.conditioning_frame`,
    ``(dim, dim)``) re-expresses the feature in a frame local to the views first
    (``T G``): a line's ``(rho, theta)`` would otherwise grow ill conditioned with its
    distance from the map origin alone.

    Returns:
        the ratio of the largest to the smallest singular value (``inf`` when rank
        deficient or non-finite).
    """
    blocks = [G * np.sqrt(m.R[0, 0]) if m.dim == 1 else G @ np.linalg.cholesky(m.R)
              for G, m in zip(init.G_measurements, measurements, strict=True)]
    if not blocks:
        return float("inf")
    A = np.hstack(blocks)
    if frame is not None:
        A = np.asarray(frame, dtype=float) @ A
    if not _finite(A) or A.shape[1] < A.shape[0]:
        return float("inf")
    sv = np.linalg.svd(A, compute_uv=False)
    if sv[-1] <= sv[0] * 1e-14:
        return float("inf")
    return float(sv[0] / sv[-1])
