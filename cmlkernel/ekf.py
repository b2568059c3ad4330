"""Extended Kalman filter on the SPMap state.

Prediction compounds an odometry increment (or a unicycle ``(v, omega)`` arc) onto the
robot pose and touches only the robot's rows and columns: O(n). The update takes a list of
pairings, builds the Jacobian only over the entities involved (block-sparse: never a dense
``m x n`` matrix of zeros), factors the innovation covariance with Cholesky and updates the
covariance in place as ``P -= W W^T`` with ``W = P H^T L^{-T}``, which keeps it exactly
symmetric. An optional Joseph form is available for ill-conditioned problems.

Linearization points (``Linearization``):

* ``standard`` -- Jacobians at the current estimate;
* ``ideal`` -- Jacobians at the true state (simulation only; the reference filter of
  consistency studies);
* ``fej`` -- first-estimate Jacobians (Huang, Mourikis & Roumeliotis): measurement
  Jacobians at the robot's prior (predicted) estimate and the feature's first estimate,
  and the propagation Jacobian built from successive prior positions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum, unique
from typing import Callable, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cholesky, solve_triangular

from cmlkernel import geometry as geo
from cmlkernel.errors import CmlError, CovarianceError
from cmlkernel.feature import FeatureType, get_feature_type
from cmlkernel.state import ROBOT_ID, Entity, EntityKind, State
from cmlkernel.types import Motion, Odometry, Pairing, Velocity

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
        """
        s = self.state
        u, Qu = motion_increment(motion)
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
        n = s.n
        P = s.cov
        P[:3, 3:n] = F @ P[:3, 3:n]
        P[3:n, :3] = P[:3, 3:n].T
        Prr = F @ P[:3, :3] @ F.T + Q
        P[:3, :3] = 0.5 * (Prr + Prr.T)
        s.robot[:] = new
        self._prev_prior_xy = new[:2].copy()
        self.robot_prior = new.copy()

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

    def _lin_point(self, ent: Entity) -> Array:
        lin = self.linearization
        if lin is Linearization.STANDARD:
            return self.state.x(ent.id)
        if lin is Linearization.IDEAL:
            return self._true(ent)
        if ent.kind is EntityKind.ROBOT:
            return self.robot_prior
        assert ent.first_estimate is not None
        return ent.first_estimate

    def feature_type(self, ent: Entity) -> FeatureType:
        assert ent.ftype is not None, f"entity {ent.id} is not a feature"
        return get_feature_type(ent.ftype)

    def linearize(self, pairings: Sequence[Pairing]) -> Linearized:
        """Innovations and the block-sparse Jacobian of ``pairings`` at the configured
        linearization point (innovations always at the current estimate)."""
        s = self.state
        order: dict[int, int] = {}
        col_parts: list[NDArray[np.intp]] = []
        width = 0
        entries = []
        for p in pairings:
            pose_ent = s.entity(ROBOT_ID if p.pose_id is None else p.pose_id)
            feat_ent = s.entity(p.feature_id)
            for e in (pose_ent, feat_ent):
                if e.id not in order:
                    order[e.id] = width
                    col_parts.append(np.arange(e.offset, e.offset + e.dim))
                    width += e.dim
            entries.append((p, pose_ent, feat_ent))
        M = sum(p.measurement.dim for p in pairings)
        H = np.zeros((M, width))
        nu = np.zeros(M)
        R = np.zeros((M, M))
        rows: list[slice] = []
        r = 0
        standard = self.linearization is Linearization.STANDARD
        for p, pe, fe in entries:
            m = p.measurement
            ft = self.feature_type(fe)
            pose_est, feat_est = s.x(pe.id), s.x(fe.id)
            est = ft.predict(pose_est, feat_est, m.kind, m.sensor)
            if standard:
                jac = est
            else:
                jac = ft.predict(self._lin_point(pe), self._lin_point(fe), m.kind, m.sensor)
            k = m.dim
            sl = slice(r, r + k)
            nu[sl] = ft.innovation(m.z, est.z, m.kind)
            cp, cf = order[pe.id], order[fe.id]
            H[sl, cp : cp + 3] = jac.H_pose
            H[sl, cf : cf + fe.dim] = jac.H_feature
            R[sl, sl] = m.R
            rows.append(sl)
            r += k
        cols = np.concatenate(col_parts) if col_parts else np.zeros(0, dtype=np.intp)
        return Linearized(nu, H, cols, R, rows)

    def innovation_covariance(self, lin: Linearized) -> tuple[Array, Array]:
        """``P H^T`` ``(n, M)`` and ``S = H P H^T + R`` ``(M, M)`` for a linearization."""
        P = self.state.cov
        PHt = P[:, lin.cols] @ lin.H.T
        S = lin.H @ PHt[lin.cols] + lin.R
        return PHt, 0.5 * (S + S.T)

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
        try:
            L = cholesky(S, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            raise CovarianceError(
                f"innovation covariance of {len(pairings)} pairing(s) is not positive definite"
            ) from None
        # W = P H^T L^-T  (n x M);  K = W L^-1;  dx = W L^-1 nu
        W = solve_triangular(L, PHt.T, lower=True, check_finite=False).T
        v = solve_triangular(L, lin.nu, lower=True, check_finite=False)
        nis = float(v @ v)
        s.mean[:] += W @ v
        s.wrap_angles()
        P = s.cov
        if not self.joseph:
            P -= W @ W.T
        else:
            # Joseph form (I - K H) P (I - K H)^T + K R K^T with the sparse H:
            # P - K (H P) - (P H^T) K^T + K (H P H^T + R) K^T, each term a low-rank product.
            K = solve_triangular(L, W.T, lower=True, trans="T", check_finite=False).T
            A = K @ PHt.T
            P -= A
            P -= A.T
            P += K @ S @ K.T
            P[:] = 0.5 * (P + P.T)
        return UpdateResult(lin.nu, S, nis, lin.nu.size, tuple(pairings))
