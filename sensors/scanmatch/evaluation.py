"""Figures that compare scan-matching runs on one log.

- relative pose errors against reference poses: the shared definition of
  :func:`cmlkernel.metrics.relative_pose_errors` (each scan paired with the first scan at
  least 1 s later, at most 10 s), and :func:`all_pair_errors` over *every* pair 1-10 s
  apart, which weighs longer spans and so shows drift more;
- :func:`overlap_residuals`, for logs without reference poses: how well scans 1-10 s apart
  overlap when placed by each run's poses (median over the pairs of the mean truncated
  distance of the later scan's returns to the earlier scan's, read from a distance
  transform of the earlier scan). It uses the distance of the DT cost and may favour
  DT-simplex somewhat, but its pairs span several matched steps, so drift shows; read it
  as a map-consistency figure, not as truth.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from sensors.scanmatch.grid import DistanceGrid, GridConfig

Array = NDArray[np.float64]


def scan_pairs(
    times: Array, min_dt: float = 1.0, max_dt: float = 10.0
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Each scan ``i`` with the first scan ``j`` at least ``min_dt`` later, when that is at
    most ``max_dt`` later (the pairing of :func:`cmlkernel.metrics.relative_pose_errors`).

    Args:
        times: increasing scan times ``(n,)`` (s).

    Returns:
        ``(i, j)`` index arrays.
    """
    t = np.asarray(times, dtype=float)
    j = np.searchsorted(t, t + min_dt)
    i = np.flatnonzero(j < t.size)
    j = j[i]
    keep = t[j] - t[i] <= max_dt
    return i[keep], j[keep]


def all_pair_errors(
    estimate: Array, reference: Array, times: Array, min_dt: float = 1.0, max_dt: float = 10.0
) -> tuple[Array, Array]:
    """Relative pose errors over every pair of poses ``min_dt``..``max_dt`` s apart.

    Args:
        estimate: estimated poses ``(n, 3)``.
        reference: reference poses ``(n, 3)`` at the same times.
        times: increasing times ``(n,)`` (s).

    Returns:
        Translational (m) and absolute rotational (rad) errors, one per pair, of
        ``(-)ref_ij (+) est_ij``.
    """
    t = np.asarray(times, dtype=float)
    lo = np.searchsorted(t, t + min_dt, side="left")
    hi = np.searchsorted(t, t + max_dt, side="right")
    counts = np.maximum(hi - lo, 0)
    i = np.repeat(np.arange(t.size), counts)
    start = np.repeat(lo - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    j = np.arange(int(counts.sum())) + start
    est = np.asarray(estimate, dtype=float)
    ref = np.asarray(reference, dtype=float)
    err = geo.relative(geo.relative(ref[i], ref[j]), geo.relative(est[i], est[j]))
    return np.hypot(err[:, 0], err[:, 1]), np.abs(err[:, 2])


def overlap_residuals(
    points: list[Array],
    times: Array,
    trajectories: Mapping[str, Array],
    truncation: float = 0.3,
    grid: GridConfig | None = None,
    min_dt: float = 1.0,
    max_dt: float = 10.0,
) -> dict[str, float]:
    """Median overlap residual (m) of each run over the same scan pairs.

    Args:
        points: robot-frame returns of each scan ``(k_i, 2)``.
        times: scan times ``(n,)`` (s).
        trajectories: run name -> robot poses ``(n, 3)`` of the same scans.
        truncation: distances above this count as this (m): returns with no partner.
        grid: raster of the distance transforms.
        min_dt, max_dt: pair span (s).

    Returns:
        run name -> median over pairs of the mean truncated distance (NaN without pairs).
    """
    cfg = grid or GridConfig(cell_size=0.05, margin=truncation)
    i_idx, j_idx = scan_pairs(times, min_dt, max_dt)
    per_run: dict[str, list[float]] = {name: [] for name in trajectories}
    for i, j in zip(i_idx, j_idx, strict=True):
        if len(points[i]) < 3 or len(points[j]) < 3:
            continue
        dt_map = DistanceGrid(points[i], cfg)
        for name, poses in trajectories.items():
            rel = geo.relative(poses[i], poses[j])
            d = dt_map.lookup(geo.transform_point(rel, points[j]))
            per_run[name].append(float(np.minimum(d, truncation).mean()))
    return {k: float(np.median(v)) if v else float("nan") for k, v in per_run.items()}
