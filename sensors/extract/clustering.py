"""Breakpoint clustering of successive scan points.

Successive valid returns belong to one cluster while the distance between neighbours is
below ``d_th`` (m); clusters with fewer than ``n_min`` points are dropped (the paper's D_th
and n_l, paper 000 section 2.2).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def breakpoint_clusters(
    points: NDArray[np.float64], d_th: float, n_min: int = 1
) -> list[NDArray[np.intp]]:
    """Split ordered points ``(k, 2)`` at gaps larger than ``d_th``.

    Returns the index arrays (into ``points``) of clusters of at least ``n_min`` points,
    in scan order.
    """
    pts = np.asarray(points, dtype=float)
    k = pts.shape[0]
    if k == 0:
        return []
    gaps = np.hypot(*(pts[1:] - pts[:-1]).T) > d_th
    starts = np.concatenate([[0], np.flatnonzero(gaps) + 1])
    ends = np.concatenate([starts[1:], [k]])
    return [np.arange(s, e) for s, e in zip(starts, ends) if e - s >= n_min]
