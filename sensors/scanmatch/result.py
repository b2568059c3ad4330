"""What a scan matcher returns, and why it may refuse to answer.

Every matcher solves the same problem: find the pose ``T`` ``(3,)`` of the current scan's
frame in the reference frame such that ``T (+) P_current`` overlaps the reference points
(paper 002, eq. 5). A result that did not converge, or that fits too few points, says so
with a :class:`MatchStatus`; the caller decides (the SLAM loop then falls back to
odometry and counts the reason).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, unique

import numpy as np
from numpy.typing import NDArray

from cmlkernel.errors import ShapeError

Array = NDArray[np.float64]


@unique
class MatchStatus(str, Enum):
    """Outcome of one match."""

    OK = "ok"  #: converged with enough inliers
    TOO_FEW_POINTS = "too_few_points"  #: not enough valid points to match
    NOT_CONVERGED = "not_converged"  #: the optimizer hit its iteration limit
    POOR_FIT = "poor_fit"  #: converged, but too few points lie near the reference


@dataclass(frozen=True)
class MatchResult:
    """One registration.

    Attributes:
        pose: estimated ``T`` ``(3,)`` (current frame in the reference frame); the
            initial guess when the match was refused.
        status: why the match is (not) trusted.
        reason: human-readable detail of a non-OK status.
        n_points: points of the current scan used.
        n_inliers: of those, points within the inlier distance of the reference.
        residual: mean cost (DT) or RMS inlier residual (ICP) at ``pose`` (m).
        iterations: optimizer iterations (Nelder-Mead) or ICP iterations.
        evaluations: cost evaluations (Nelder-Mead) or correspondence searches (ICP).
    """

    pose: Array
    status: MatchStatus
    reason: str = ""
    n_points: int = 0
    n_inliers: int = 0
    residual: float = float("nan")
    iterations: int = 0
    evaluations: int = 0

    @property
    def ok(self) -> bool:
        return self.status is MatchStatus.OK

    @property
    def inlier_fraction(self) -> float:
        return self.n_inliers / self.n_points if self.n_points else 0.0


def judge(
    pose: Array,
    initial: Array,
    converged: bool,
    not_converged_reason: str,
    n_points: int,
    n_inliers: int,
    inlier_distance: float,
    min_inlier_fraction: float,
    residual: float,
    iterations: int,
    evaluations: int,
    note: str = "",
) -> MatchResult:
    """The verdict shared by the matchers: refuse a non-converged run, then a fit with
    fewer than ``min_inlier_fraction`` of the ``n_points`` within ``inlier_distance``;
    a refused result carries ``initial`` as its pose."""
    stats = {
        "n_points": n_points,
        "n_inliers": n_inliers,
        "residual": residual,
        "iterations": iterations,
        "evaluations": evaluations,
    }
    if not converged:
        return MatchResult(
            initial.copy(), MatchStatus.NOT_CONVERGED, not_converged_reason, **stats  # type: ignore[arg-type]
        )
    if n_inliers < min_inlier_fraction * n_points:
        reason = (
            f"{n_inliers} of {n_points} points within {inlier_distance} m "
            f"(< {min_inlier_fraction:.0%})"
        )
        return MatchResult(initial.copy(), MatchStatus.POOR_FIT, reason, **stats)  # type: ignore[arg-type]
    return MatchResult(pose, MatchStatus.OK, note, **stats)  # type: ignore[arg-type]


def voxel_subsample(points: Array, cell: float) -> NDArray[np.intp]:
    """Indices of one point per ``cell``-sized square (the first in input order), sorted.

    Args:
        points: ``(k, 2)`` (m).
        cell: square edge (m); ``<= 0`` keeps every point.
    """
    p = np.asarray(points, dtype=float)
    if cell <= 0 or len(p) == 0:
        return np.arange(len(p))
    k = np.floor(p / cell).astype(np.int64)
    k -= k.min(0)
    key = k[:, 0] * (int(k[:, 1].max()) + 1) + k[:, 1]
    _, first = np.unique(key, return_index=True)
    return np.sort(first)


def prepare_match(
    current: Array, initial: Array, subsample_cell: float, min_points: int
) -> tuple[Array, Array, MatchResult | None]:
    """Validate and thin a matcher's input: current points ``(k, 2)`` (voxel-subsampled at
    ``subsample_cell`` m) and the initial pose ``(3,)``. The third item is the refusal to
    return (pose = initial, ``TOO_FEW_POINTS``) when fewer than ``min_points`` remain."""
    cur = np.asarray(current, dtype=float)
    if cur.ndim != 2 or cur.shape[1] != 2:
        raise ShapeError(f"current points must be (k, 2), got {cur.shape}")
    x0 = np.asarray(initial, dtype=float)
    if x0.shape != (3,):
        raise ShapeError(f"initial pose must have shape (3,), got {x0.shape}")
    cur = cur[voxel_subsample(cur, subsample_cell)]
    if len(cur) < min_points:
        return cur, x0, MatchResult(x0.copy(), MatchStatus.TOO_FEW_POINTS,
                                    f"{len(cur)} current points < min_points {min_points}",
                                    n_points=len(cur))
    return cur, x0, None
