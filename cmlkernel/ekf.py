"""Extended Kalman filter on the SPMap state.

Prediction compounds an odometry increment (or a unicycle ``(v, omega)`` arc) onto the
robot pose and touches only the robot's rows and columns: O(n). The update takes a list of
pairings, builds the Jacobian only over the entities involved (block-sparse: never a dense
``m x n`` matrix of zeros), factors the innovation covariance with Cholesky and updates the
covariance in place as ``P -= W W^T`` with ``W = P H^T L^{-T}``: one BLAS ``dsyrk`` on the
upper triangle the state keeps (:meth:`State.subtract_outer`), so the covariance stays exactly
symmetric. Only the touched columns ``P H^T`` are read (:meth:`State.cov_rows`), never the
whole matrix. An optional Joseph form is available for ill-conditioned problems.

Linearization points (``Linearization``):

* ``standard`` -- Jacobians at the current estimate;
* ``ideal`` -- Jacobians at the true state (simulation only; the reference filter of
  consistency studies);
* ``fej`` -- first-estimate Jacobians (Huang, Mourikis & Roumeliotis): measurement
  Jacobians at the robot's prior (predicted) estimate and the feature's first estimate,
  and the propagation Jacobian built from successive prior positions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import blas, solve_triangular

from cmlkernel import geometry as geo
from cmlkernel.errors import CmlError, CovarianceError, ShapeError
from cmlkernel.feature import FeatureType
from cmlkernel.linalg import symmetrized, whitened
from cmlkernel.state import ROBOT_ID, Entity, EntityKind, State
from cmlkernel.types import Motion, Odometry, Pairing, Velocity, prediction_group

if TYPE_CHECKING:
    from cmlkernel.stages import StateReader

Array = NDArray[np.float64]

#: ``truth(entity) -> true block or None``; supplied by simulations for ``ideal``.
TruthFn = Callable[[Entity], "Array | None"]


@unique
class Linearization(str, Enum):
    STANDARD = "standard"
    IDEAL = "ideal"
    FEJ = "fej"


def motion_increment(motion: Motion) -> tuple[Array, Array]:
    """Robot-frame increment ``(3,)`` and its covariance ``(3, 3)`` for an odometry or
    velocity event (the unicycle arc's covariance mapped through its Jacobian)."""
    if isinstance(motion, Odometry):
        return motion.delta, motion.cov
    if isinstance(motion, Velocity):
        u, J = geo.unicycle_increment(motion.v, motion.omega, motion.dt, jacobians=True)
        return u, J @ motion.cov @ J.T
    raise TypeError(f"unsupported motion event {type(motion).__name__}")


@dataclass
class Linearized:
    """Stacked innovation and block-sparse Jacobian of a set of pairings.

    ``nu`` ``(M,)`` innovations (angles wrapped), ``H`` ``(M, C)`` Jacobian over the state
    indices ``cols`` ``(C,)`` only, ``R`` ``(M, M)`` block-diagonal measurement noise,
    ``rows`` the slice of ``nu`` belonging to each pairing.
    """

    nu: Array
    H: Array
    cols: NDArray[np.intp]
    R: Array
    rows: list[slice]


@dataclass
class UpdateResult:
    """Diagnostics of one update: innovation ``(M,)``, its covariance ``S`` ``(M, M)``,
    ``nis = nu^T S^-1 nu`` with ``dof = M``, and the pairings applied."""

    innovation: Array
    S: Array
    nis: float
    dof: int
    pairings: Sequence[Pairing] = field(default_factory=tuple)


class Ekf:
    """EKF operations on a :class:`State`.

    Args:
        state: the state to filter (modified in place).
        linearization: where Jacobians are evaluated.
        joseph: use the Joseph-form covariance update.
        truth: for ``ideal``, a function returning the true block of an entity.
    """

    def __init__(
        self,
        state: State,
        linearization: Linearization | str = Linearization.STANDARD,
        joseph: bool = False,
        truth: TruthFn | None = None,
    ):
        self.state = state
        self.linearization = Linearization(linearization)
        self.joseph = joseph
        self.truth = truth
        # FEJ: the robot's prior (predicted) estimate at the current step, and the prior
        # position of the step before (propagation Jacobian).
        self.robot_prior = state.robot.copy()
        self._prev_prior_xy = state.robot[:2].copy()

    # ---- prediction ----------------------------------------------------------------
    def predict(self, motion: Motion, true_pose_before: Array | None = None) -> None:
        """Compound ``motion`` onto the robot pose; O(n) in the state size.

        ``true_pose_before`` is the true robot pose at the start of the increment, needed
        (only) by ``ideal`` linearization.

        With ``motion.extra_jacobians`` ``{b: G (3, d)}`` the increment is
        ``u = delta + G x_b`` and, with ``G' = J_u G``, ``P_rr' = F P_rr F^T + F P_rb G'^T
        + G' P_br F^T + G' P_bb G'^T + Q``, ``P_rx' = F P_rx + G' P_bx`` for every other
        entity ``x`` (``b`` included).
        """
        s = self.state
        u, Qu = motion_increment(motion)
        extra = motion.extra_jacobians if isinstance(motion, Odometry) else None
        bidx: NDArray[np.intp] | None = None
        if extra:
            # the increment depends on other entities b: u(b) = delta + G b
            ents = [s.entity(k) for k in extra]
            bidx = np.concatenate([np.arange(e.offset, e.offset + e.dim) for e in ents])
            Gb = np.concatenate([np.asarray(extra[e.id], dtype=float) for e in ents], axis=1)
            if Gb.shape[1] != bidx.size:
                raise CmlError("extra Jacobians do not match the entities' dimensions")
            u = u + Gb @ s.mean[bidx]
        x_r = s.robot.copy()
        new, F, Ju = geo.compose(x_r, u, jacobians=True)
        lin = self.linearization
        if lin is Linearization.IDEAL:
            if true_pose_before is None:
                raise CmlError("linearization 'ideal' needs the true pose (simulation only)")
            _, F, Ju = geo.compose(true_pose_before, u, jacobians=True)
        elif lin is Linearization.FEJ:
            F = np.eye(3)
            dxy = new[:2] - self._prev_prior_xy
            F[0, 2] = -dxy[1]
            F[1, 2] = dxy[0]
        Q = Ju @ Qu @ Ju.T
        if bidx is None:
            rows = s.cov_rows(np.arange(3))  # the robot rows, contiguous in the upper triangle
            cross = F @ rows[:, 3:]
            Prr = F @ rows[:, :3] @ F.T + Q
        else:
            # x_r' = f(x_r, u(b)): the robot rows are [F G'] applied to the (r, b) rows,
            # G' = Ju G the pose's Jacobian w.r.t. b; still O(n)
            Gw = Ju @ Gb
            rows = F @ s.cov_rows(np.arange(3)) + Gw @ s.cov_rows(bidx)  # new P_r*
            Prr = rows[:, :3] @ F.T + rows[:, bidx] @ Gw.T + Q
            cross = rows[:, 3:]
        s.set_robot_rows(cross, symmetrized(Prr))
        s.robot[:] = new
        self._prev_prior_xy = new[:2].copy()
        self.robot_prior = new.copy()

    def diffuse(self, eid: int, Q: Array) -> None:
        """Random-walk process noise on one entity: ``P_ee += Q`` (``Q`` ``(d, d)``,
        symmetric positive semi-definite), e.g. a slowly drifting bias."""
        ent = self.state.entity(eid)
        Q = np.asarray(Q, dtype=float)
        if Q.shape != (ent.dim, ent.dim):
            raise ShapeError(f"diffuse: Q must be {ent.dim}x{ent.dim}, got {Q.shape}")
        self.state.add_to_block(np.arange(ent.offset, ent.offset + ent.dim), symmetrized(Q))

    def reset_priors(self) -> None:
        """Take the current robot estimate as the FEJ priors (a new local map's base)."""
        self.robot_prior = self.state.robot.copy()
        self._prev_prior_xy = self.state.robot[:2].copy()

    def mark_prior(self) -> None:
        """Record the current robot estimate as this step's prior (FEJ) without predicting."""
        self.robot_prior = self.state.robot.copy()

    # ---- linearization -------------------------------------------------------------
    def _true(self, ent: Entity) -> Array:
        if self.truth is None:
            raise CmlError("linearization 'ideal' needs the true state (simulation only)")
        val = self.truth(ent)
        if val is None:
            raise CmlError(f"no true state for entity {ent.id} ({ent.kind.value})")
        return np.asarray(val, dtype=float)

    def lin_point(self, ent: Entity) -> Array:
        """Where Jacobians of ``ent`` are evaluated: the estimate (``standard``), the truth
        (``ideal``) or the first estimate (``fej``; the robot's prior for the robot)."""
        lin = self.linearization
        if lin is Linearization.STANDARD:
            return self.state.x(ent.id)
        if lin is Linearization.IDEAL:
            return self._true(ent)
        if ent.kind is EntityKind.ROBOT:
            return cast(Array, self.robot_prior)
        assert ent.first_estimate is not None
        return ent.first_estimate

    def feature_type(self, ent: Entity) -> FeatureType:
        assert ent.ftype is not None, f"entity {ent.id} is not a feature"
        return ent.feature_type()

    def linearize(self, pairings: Sequence[Pairing]) -> Linearized:
        """Innovations and the block-sparse Jacobian of ``pairings`` at the configured
        linearization point (innovations always at the current estimate); see
        :func:`linearize_pairings`."""
        standard = self.linearization is Linearization.STANDARD
        return linearize_pairings(self.state, pairings, None if standard else self.lin_point)

    def innovation_covariance(self, lin: Linearized) -> tuple[Array, Array]:
        """``P H^T`` ``(n, M)`` and ``S = H P H^T + R`` ``(M, M)`` for a linearization."""
        # P symmetric: P H^T = (H P[cols, :])^T over the touched rows only; the transpose
        # is the Fortran-ordered array the triangular solve works on in place
        PHt = (lin.H @ self.state.cov_rows(lin.cols)).T
        S = lin.H @ PHt[lin.cols] + lin.R
        return PHt, symmetrized(S)

    def innovation_cov(self, lin: Linearized) -> Array:
        """``S = H P_cc H^T + R`` ``(M, M)`` alone, from the block of the covariance over
        the touched columns ``c`` (O(C^2), not O(n M)): for gates and joint NIS tests."""
        S = lin.H @ self.state.cov_block(lin.cols) @ lin.H.T + lin.R
        return symmetrized(S)

    # ---- update ----------------------------------------------------------------------
    def update(self, pairings: Sequence[Pairing]) -> UpdateResult:
        """One EKF update with every pairing (a joint update, not sequential)."""
        if not pairings:
            return UpdateResult(np.zeros(0), np.zeros((0, 0)), 0.0, 0, ())
        lin = self.linearize(pairings)
        return self.update_linearized(lin, pairings)

    def update_linearized(self, lin: Linearized, pairings: Sequence[Pairing] = ()) -> UpdateResult:
        s = self.state
        PHt, S = self.innovation_covariance(lin)
        w = whitened(S, lin.nu)  # LAPACK dpotrf / BLAS dtrsv directly
        if w is None:
            raise CovarianceError(
                f"innovation covariance of {len(pairings)} pairing(s) is not positive definite")
        L, v = w
        # W = P H^T L^-T  (n x M);  K = W L^-1;  dx = W L^-1 nu
        PHt_kept = PHt.copy() if self.joseph else PHt
        # L in Fortran order: dtrsm on a C-ordered factor is ~100x slower (OpenBLAS)
        W = blas.dtrsm(1.0, L, PHt, side=1, lower=1, trans_a=1, overwrite_b=not self.joseph)
        nis = float(v @ v)
        s.mean[:] += W @ v
        s.wrap_angles()
        if not self.joseph:
            s.subtract_outer(W)
        else:
            P = s.cov
            # Joseph form (I - K H) P (I - K H)^T + K R K^T with the sparse H:
            # P - K (H P) - (P H^T) K^T + K (H P H^T + R) K^T, each term a low-rank product.
            K = solve_triangular(L, W.T, lower=True, trans="T", check_finite=False).T
            A = K @ PHt_kept.T
            P -= A
            P -= A.T
            P += K @ S @ K.T
            P[:] = symmetrized(P)
        return UpdateResult(lin.nu, S, nis, lin.nu.size, tuple(pairings))





def linearize_pairings(state: StateReader, pairings: Sequence[Pairing],
                       lin_point: Callable[[Entity], Array] | None = None,
                       mean: Array | None = None) -> Linearized:
    """Innovations (at the current estimate) and the block-sparse Jacobian of ``pairings``.

    Columns: each pose and feature entity once, in order of first use. Pairings of one
    feature type, measurement kind and sensor mounting are predicted in one batched call
    of the feature type, across all their pose entities (a batch update pairs a new
    feature with measurements from many trajectory states).

    Args:
        state: the state.
        pairings: the pairings ``(measurement, feature_id, pose_id)``.
        lin_point: where to evaluate the Jacobians, per entity (FEJ, ideal); None: at the
            current estimate.
        mean: the state mean ``(n,)`` to predict at instead of ``state.mean`` (an iterate
            of the iterated EKF); the state is not written.
    """
    # one pass over the pairings: entities, their columns in order of first use, rows
    ents = state.entity_map  # direct lookups: the per-update cost must not grow with M
    x_all = state.mean if mean is None else mean
    order: dict[int, int] = {}
    col_off: list[int] = []
    col_dim: list[int] = []
    width = 0
    starts: list[int] = []
    M = 0
    groups: dict[tuple[Any, ...], list[int]] = {}
    pose_of: list[Entity] = []
    feat_of: list[Entity] = []
    for i, p in enumerate(pairings):
        pid = ROBOT_ID if p.pose_id is None else p.pose_id
        pe = ents.get(pid) or state.entity(pid)
        fe = ents.get(p.feature_id) or state.entity(p.feature_id)
        pose_of.append(pe)
        feat_of.append(fe)
        if pid not in order:
            order[pid] = width
            col_off.append(pe.offset)
            col_dim.append(pe.dim)
            width += pe.dim
        if fe.id not in order:
            order[fe.id] = width
            col_off.append(fe.offset)
            col_dim.append(fe.dim)
            width += fe.dim
        m = p.measurement
        starts.append(M)
        M += m.dim
        groups.setdefault((fe.ftype, *prediction_group(m)), []).append(i)
    H = np.zeros((M, width))
    nu = np.zeros(M)
    R = np.zeros((M, M))
    for (_, kind, k, _), idx in groups.items():
        fents = [feat_of[i] for i in idx]
        ft = fents[0].feature_type()
        pents = [pose_of[i] for i in idx]
        meas = [pairings[i].measurement for i in idx]
        sensor = meas[0].sensor
        d = fents[0].dim
        foff = np.fromiter((e.offset for e in fents), dtype=np.intp, count=len(idx))
        poff = np.fromiter((e.offset for e in pents), dtype=np.intp, count=len(idx))
        X = x_all[foff[:, None] + np.arange(d)]
        poses = x_all[poff[:, None] + np.arange(3)]
        est = ft.predict(poses, X, kind, sensor)
        jac = est if lin_point is None else ft.predict(
            np.stack([lin_point(e) for e in pents]), np.stack([lin_point(e) for e in fents]),
            kind, sensor)
        g = len(idx)
        rows = np.fromiter((starts[i] for i in idx), dtype=np.intp, count=g)[:, None] \
            + np.arange(k)  # (g, k)
        Z = np.array([m.z for m in meas], dtype=float).reshape(g, k)
        nu[rows] = ft.innovation(Z, est.z, kind)
        cp = np.fromiter((order[e.id] for e in pents), dtype=np.intp, count=g)[:, None] \
            + np.arange(3)  # (g, 3)
        cf = np.fromiter((order[e.id] for e in fents), dtype=np.intp, count=g)[:, None] \
            + np.arange(d)  # (g, d)
        H[rows[:, :, None], cp[:, None, :]] = jac.H_pose
        H[rows[:, :, None], cf[:, None, :]] = jac.H_feature
        R[rows[:, :, None], rows[:, None, :]] = np.array([m.R for m in meas]).reshape(g, k, k)
    if col_off:
        dims = np.asarray(col_dim, dtype=np.intp)
        cols = np.repeat(np.asarray(col_off, dtype=np.intp) - np.cumsum(dims) + dims, dims) \
            + np.arange(width)
    else:
        cols = np.zeros(0, dtype=np.intp)
    slices = [slice(st, st + p.measurement.dim) for st, p in zip(starts, pairings, strict=True)]
    return Linearized(nu, H, cols, R, slices)

