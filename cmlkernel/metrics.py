"""Trajectory and map error metrics: ATE, heading error, relative pose error, alignment."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel import geometry as geo

Array = NDArray[np.float64]


def ate_rmse(estimate: ArrayLike, truth: ArrayLike) -> float:
    """Root-mean-square position error (m) of poses or points ``(K, >=2)`` in one frame."""
    e = np.asarray(estimate, dtype=float)[:, :2] - np.asarray(truth, dtype=float)[:, :2]
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1)))) if e.size else float("nan")


def heading_rmse(estimate: ArrayLike, truth: ArrayLike) -> float:
    """Root-mean-square heading error (rad), wrapped, of poses ``(K, 3)``."""
    d = geo.wrap_angle(np.asarray(estimate, float)[:, 2] - np.asarray(truth, float)[:, 2])
    return float(np.sqrt(np.mean(d * d))) if d.size else float("nan")


def align_rigid(source: ArrayLike, target: ArrayLike) -> tuple[Array, Array]:
    """Least-squares rigid transform (rotation + translation, no scale) mapping 2-D points
    ``source (K, 2)`` onto ``target (K, 2)`` (Umeyama / Kabsch).

    Returns ``(pose, aligned)``: the transform as a pose ``(3,)`` and the aligned source.
    """
    src = np.asarray(source, dtype=float)[:, :2]
    dst = np.asarray(target, dtype=float)[:, :2]
    ms, md = src.mean(0), dst.mean(0)
    H = (src - ms).T @ (dst - md)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    Rm = Vt.T @ D @ U.T
    t = md - Rm @ ms
    pose = np.array([t[0], t[1], np.arctan2(Rm[1, 0], Rm[0, 0])])
    return pose, geo.transform_point(pose, src)


def relative_pose_errors(
    estimate: ArrayLike, reference: ArrayLike, times: ArrayLike,
    min_dt: float = 1.0, max_dt: float = 10.0, max_pairs: int = 20000,
) -> tuple[Array, Array]:
    """Relative pose errors over pose pairs ``min_dt``..``max_dt`` seconds apart.

    For each pair ``(i, j)`` the error of the estimated relative motion against the
    reference one, ``(-)ref_ij (+) est_ij``. Returns translational (m) and rotational
    (rad, absolute) errors, one per pair. Pairs are taken from each pose ``i`` to the first
    pose at least ``min_dt`` later (and at most ``max_dt``).
    """
    est = np.asarray(estimate, dtype=float)
    ref = np.asarray(reference, dtype=float)
    t = np.asarray(times, dtype=float)
    j = np.searchsorted(t, t + min_dt)
    ok = (j < t.size)
    i = np.flatnonzero(ok)
    j = j[ok]
    keep = t[j] - t[i] <= max_dt
    i, j = i[keep], j[keep]
    if i.size > max_pairs:
        sel = np.linspace(0, i.size - 1, max_pairs).astype(int)
        i, j = i[sel], j[sel]
    de = geo.relative(est[i], est[j])
    dr = geo.relative(ref[i], ref[j])
    err = geo.relative(dr, de)
    return np.hypot(err[:, 0], err[:, 1]), np.abs(err[:, 2])
