"""Iterative closest point registration, point-to-point and point-to-line.

The comparison method of paper 002 (its "ICP-SLAM", after Besl and McKay [8] and Lu and
Milios [9, 10]): repeatedly pair each current point with its nearest reference point
(``scipy.spatial.cKDTree``), reject outlying pairs, and solve for the pose that best
aligns the pairs, until the pose stops changing.

- point-to-point: the closed-form least-squares rigid motion of the pairs (2-D Horn).
- point-to-line: one Gauss-Newton step on the distances of the moved points to the lines
  through their partners (normals from the partner's neighbours), solved by Cholesky.

Outliers: pairs further than ``max_correspondence_distance`` are dropped, then pairs
further than ``outlier_factor`` times the median pair distance (never tighter than
``min_gate``). A run that reaches ``max_iterations`` without meeting the tolerances is
reported as not converged.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, unique
from typing import cast

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_factor, cho_solve
from scipy.spatial import cKDTree

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError, ShapeError
from sensors.scanmatch.result import MatchResult, MatchStatus, judge, prepare_match

Array = NDArray[np.float64]


@unique
class IcpVariant(str, Enum):
    """Error metric minimized at each ICP iteration."""

    POINT_TO_POINT = "point-to-point"
    POINT_TO_LINE = "point-to-line"


@dataclass(frozen=True)
class IcpConfig:
    """ICP parameters.

    Attributes:
        variant: point-to-point or point-to-line.
        max_iterations: iterations before the run counts as not converged.
        translation_tolerance: converged when an iteration moves the pose less than this (m)
        rotation_tolerance: ... and turns it less than this (rad).
        max_correspondence_distance: hard gate on pair distance (m).
        outlier_factor: pairs further than this times the median pair distance are dropped.
        min_gate: the adaptive gate is never tighter than this (m).
        normal_neighbours: reference neighbours (including the point) fitting each normal.
        max_normal_ratio: point-to-line only: a reference point whose neighbourhood's
            smaller/larger principal spread exceeds this has no usable line and is skipped.
        subsample_cell: keep one current point per square of this edge (m); 0 keeps all.
        min_points: fewest current points to attempt a match.
        min_correspondences: fewest accepted pairs to take a step.
        inlier_distance: a moved point closer than this to its partner is an inlier (m).
        min_inlier_fraction: below this share of inliers the result is a poor fit.
    """

    variant: IcpVariant = IcpVariant.POINT_TO_LINE
    max_iterations: int = 100
    translation_tolerance: float = 1e-4
    rotation_tolerance: float = 1e-4
    max_correspondence_distance: float = 0.5
    outlier_factor: float = 5.0
    min_gate: float = 0.1
    normal_neighbours: int = 5
    max_normal_ratio: float = 0.3
    subsample_cell: float = 0.0
    min_points: int = 20
    min_correspondences: int = 10
    inlier_distance: float = 0.1
    min_inlier_fraction: float = 0.3

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "variant", IcpVariant(self.variant))
        except ValueError:
            raise ConfigError(
                f"unknown variant {self.variant!r} (point-to-point or point-to-line)",
                key="icp.variant",
            ) from None
        for key in (
            "translation_tolerance",
            "rotation_tolerance",
            "max_correspondence_distance",
            "outlier_factor",
            "min_gate",
            "inlier_distance",
        ):
            if not getattr(self, key) > 0:
                raise ConfigError(f"must be > 0, got {getattr(self, key)}", key=f"icp.{key}")
        if self.max_iterations < 1 or self.normal_neighbours < 2 or self.min_correspondences < 3:
            raise ConfigError(
                "max_iterations >= 1, normal_neighbours >= 2, min_correspondences >= 3 required",
                key="icp.max_iterations",
            )


@dataclass(frozen=True)
class IcpReference:
    """A reference point set prepared for ICP.

    Attributes:
        points: ``(m, 2)`` (m).
        tree: k-d tree over ``points``.
        normals: unit normals ``(m, 2)`` of the local line through each point (zeros when
            not computed).
        line_ok: ``(m,)`` True where the neighbourhood is line-like enough for
            point-to-line.
    """

    points: Array
    tree: cKDTree
    normals: Array
    line_ok: NDArray[np.bool_]


def estimate_normals(points: Array, tree: cKDTree, k: int) -> tuple[Array, Array]:
    """Normals of the line through each point's ``k`` nearest neighbours.

    Args:
        points: ``(m, 2)`` (m).
        tree: k-d tree over ``points``.
        k: neighbours per point, the point included.

    Returns:
        ``(normals (m, 2), ratio (m,))``: unit normals (direction of least spread) and the
        smaller/larger principal spread ratio (0 for points on a line, 1 for a blob).
    """
    k = min(k, len(points))
    _, idx = tree.query(points, k=k)
    nb = points[idx.reshape(len(points), k)]  # (m, k, 2)
    d = nb - nb.mean(1, keepdims=True)
    sxx = (d[..., 0] ** 2).mean(1)
    syy = (d[..., 1] ** 2).mean(1)
    sxy = (d[..., 0] * d[..., 1]).mean(1)
    # principal direction angle, and the eigenvalues of [[sxx, sxy], [sxy, syy]]
    phi = 0.5 * np.arctan2(2 * sxy, sxx - syy)
    half = np.hypot(0.5 * (sxx - syy), sxy)
    mid = 0.5 * (sxx + syy)
    lam_max, lam_min = mid + half, mid - half
    normals = np.stack([-np.sin(phi), np.cos(phi)], -1)
    ratio = np.where(lam_max > 0, lam_min / np.where(lam_max > 0, lam_max, 1.0), 1.0)
    return normals, ratio


class IcpMatcher:
    """Point-to-point or point-to-line ICP.

    Args:
        config: matcher parameters.
    """

    def __init__(self, config: IcpConfig | None = None):
        self.config = config or IcpConfig()

    def prepare(self, reference: Array) -> IcpReference:
        """k-d tree (and for point-to-line the normals) of reference points ``(m, 2)``."""
        ref = np.asarray(reference, dtype=float)
        if ref.ndim != 2 or ref.shape[1] != 2 or len(ref) == 0:
            raise ShapeError(f"reference points must be (m, 2) with m > 0, got {ref.shape}")
        tree = cKDTree(ref)
        if self.config.variant is IcpVariant.POINT_TO_LINE and len(ref) >= 2:
            normals, ratio = estimate_normals(ref, tree, self.config.normal_neighbours)
            line_ok = ratio <= self.config.max_normal_ratio
        else:
            normals, line_ok = np.zeros_like(ref), np.ones(len(ref), bool)
        return IcpReference(ref, tree, normals, line_ok)

    def match(self, reference: Array | IcpReference, current: Array, initial: Array) -> MatchResult:
        """Find ``T`` with ``T (+) current`` on the reference, starting at ``initial``.

        Args:
            reference: reference points ``(m, 2)`` or their :class:`IcpReference`.
            current: current points ``(k, 2)`` in their own frame (m).
            initial: start pose ``(3,)`` (the odometry estimate).

        Returns:
            The :class:`MatchResult`; its pose is ``initial`` unless the status is OK.
        """
        cfg = self.config
        cur, x0, refused = prepare_match(current, initial, cfg.subsample_cell, cfg.min_points)
        if refused is not None:
            return refused
        ref = reference if isinstance(reference, IcpReference) else self.prepare(reference)
        line = cfg.variant is IcpVariant.POINT_TO_LINE
        T = x0.copy()
        converged = False
        note = ""
        seen: dict[int, int] = {}  # hash of a correspondence set -> iteration it was seen
        it = 0
        step = np.zeros(3)
        for it in range(1, cfg.max_iterations + 1):
            moved = geo.transform_point(T, cur)
            sel, j, _ = self._pairs(ref, moved, line)
            key = hash((sel.tobytes(), j.tobytes()))
            if key in seen:
                # the same pairs as an earlier iteration: T is already their optimum (a
                # repeat of the last set) or the pairs cycle; either way nothing new follows
                converged = True
                if seen[key] != it - 1:
                    note = f"correspondences cycle with period {it - seen[key]}"
                break
            seen[key] = it
            if sel.size < cfg.min_correspondences:
                return MatchResult(
                    x0.copy(),
                    MatchStatus.POOR_FIT,
                    f"{sel.size} pairs < min_correspondences {cfg.min_correspondences}",
                    n_points=len(cur),
                    iterations=it,
                    evaluations=it,
                )
            if line:
                new = self._point_to_line_step(
                    T, cur[sel], moved[sel], ref.points[j], ref.normals[j]
                )
            else:
                new = _rigid_fit(cur[sel], ref.points[j])
            step = geo.pose_difference(new, T)
            T = new
            if (
                np.hypot(step[0], step[1]) < cfg.translation_tolerance
                and abs(step[2]) < cfg.rotation_tolerance
            ):
                converged = True
                break
        moved = geo.transform_point(T, cur)
        dist, _ = ref.tree.query(moved, k=1, distance_upper_bound=cfg.max_correspondence_distance)
        n_in = int(np.count_nonzero(dist < cfg.inlier_distance))
        inl = dist[dist < cfg.inlier_distance]
        return judge(
            T,
            x0,
            converged,
            f"ICP still moving after {it} iterations (last step {np.hypot(*step[:2]):.2e} m, "
            f"{abs(step[2]):.2e} rad)",
            len(cur),
            n_in,
            cfg.inlier_distance,
            cfg.min_inlier_fraction,
            float(np.sqrt(np.mean(inl**2))) if inl.size else float("nan"),
            it,
            it + 1,
            note,
        )

    def _pairs(
        self, ref: IcpReference, moved: Array, line: bool
    ) -> tuple[NDArray[np.intp], NDArray[np.intp], Array]:
        """Accepted pairs: indices into the current points and their reference partners,
        and the pair distances."""
        cfg = self.config
        dist, j = ref.tree.query(moved, k=1, distance_upper_bound=cfg.max_correspondence_distance)
        ok = np.isfinite(dist)
        if line:
            jj = np.where(ok, j, 0)
            ok &= ref.line_ok[jj]
        if ok.any():
            gate = max(cfg.min_gate, cfg.outlier_factor * float(np.median(dist[ok])))
            ok &= dist <= gate
        sel = np.flatnonzero(ok)
        return sel, j[sel], dist[sel]

    @staticmethod
    def _point_to_line_step(T: Array, p: Array, moved: Array, q: Array, n: Array) -> Array:
        """One Gauss-Newton step of ``sum (n_i . (T (+) p_i - q_i))^2`` from ``T``.

        Args:
            T: current pose ``(3,)``; p: current points ``(k, 2)``; moved: ``T (+) p``;
            q: partners ``(k, 2)``; n: partner normals ``(k, 2)``.
        """
        r = np.einsum("ij,ij->i", n, moved - q)
        rp = moved - T[:2]  # R(theta) p
        J = np.column_stack([n[:, 0], n[:, 1], n[:, 1] * rp[:, 0] - n[:, 0] * rp[:, 1]])
        H = J.T @ J
        g = J.T @ r
        # a tiny damping keeps degenerate directions (a corridor's axis) at the prior pose
        H[np.diag_indices(3)] += 1e-9 * np.trace(H) + 1e-12
        delta = -cho_solve(cho_factor(H), g)
        out = T + delta
        out[2] = float(geo.wrap_angle(out[2]))
        return cast("Array", out)


def _rigid_fit(p: Array, q: Array) -> Array:
    """Closed-form least-squares ``T`` minimizing ``sum |T (+) p_i - q_i|^2`` (2-D Horn).

    Args:
        p: ``(k, 2)`` points in the current frame; q: ``(k, 2)`` partners in the reference.

    Returns:
        ``(3,)`` pose.
    """
    mp, mq = p.mean(0), q.mean(0)
    a, b = p - mp, q - mq
    s_cos = float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    s_sin = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    th = np.arctan2(s_sin, s_cos)
    t = mq - geo.rotation(th) @ mp
    return np.array([t[0], t[1], th])
