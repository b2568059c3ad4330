"""Outputs of a region map: ``regions.json``, ``changes.json`` and the map plot.

Each region is drawn as the paper draws it (paper 000, section 4): "a line or a circle
according to its size" -- below ``circle_below`` a circle, otherwise a segment along the
major axis (:meth:`features.region.RegionFeature.geometry`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel.outputs import atomic_write, ellipse_points, save_figure, write_json
from features.region import RegionDrawConfig, RegionFeature, RegionShape
from sensors.regionmap import ChangeRecord, Region, RegionMap

Array = NDArray[np.float64]


def region_geometry(region: Region, draw: RegionDrawConfig | None = None) -> Any:
    """The shapely circle or segment of a region (world frame, m)."""
    ft = RegionFeature(draw=draw)
    return ft.geometry(region.mean, RegionShape((float(region.lam[0]), float(region.lam[1])),
                                                region.theta, region.n))


def regions_json(rmap: RegionMap, draw: RegionDrawConfig | None = None) -> list[dict[str, Any]]:
    """Every region (``id``, ``mean``, ``cov``, ``lambda``, ``theta``, ``n``, steps) with its
    drawn ``geometry``: ``{type: circle, center, radius}`` or ``{type: segment, points}``."""
    out = []
    for r in rmap.regions():
        d = r.to_dict()
        g = region_geometry(r, draw)
        if g.geom_type == "LineString":
            d["geometry"] = {"type": "segment", "points": [list(p) for p in g.coords]}
        else:
            c = g.centroid
            d["geometry"] = {"type": "circle", "center": [c.x, c.y],
                             "radius": float(np.sqrt(g.area / np.pi))}
        out.append(d)
    return out


def write_regions(path: str | Path, rmap: RegionMap,
                  draw: RegionDrawConfig | None = None) -> Path:
    """Write ``regions.json``."""
    return write_json(path, regions_json(rmap, draw))


def write_changes(path: str | Path, records: Sequence[ChangeRecord]) -> Path:
    """Write the change log as a JSON list of ``{step, kind, region_id, position}``
    (``from`` for moves, ``merged_into`` for merged duplicates)."""
    return write_json(path, [r.to_dict() for r in records])


def plot_regions(
    path: str | Path,
    rmap: RegionMap,
    world_segments: ArrayLike | None = None,
    initial_segments: ArrayLike | None = None,
    trajectory: ArrayLike | None = None,
    estimate: ArrayLike | None = None,
    draw: RegionDrawConfig | None = None,
    title: str = "",
    ellipse_sigmas: float = 0.0,
) -> Path:
    """Plot the region map over the true layout (dotted, as the paper's figures).

    Args:
        path: the PNG to write.
        rmap: the map.
        world_segments: ``(m, 2, 2)`` edges of the world at the end (dotted grey).
        initial_segments: edges before the changes, drawn fainter where they differ.
        trajectory: ``(K, 2+)`` true path; estimate: ``(K, 2+)`` estimated path.
        draw: how regions are drawn.
        title: plot title.
        ellipse_sigmas: also draw each region's covariance ellipse at this many sigmas
            (0: none).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 7))
    if initial_segments is not None:
        for (x0, y0), (x1, y1) in np.asarray(initial_segments, dtype=float).reshape(-1, 2, 2):
            ax.plot([x0, x1], [y0, y1], color="0.85", lw=0.8, ls=":")
    if world_segments is not None:
        for (x0, y0), (x1, y1) in np.asarray(world_segments, dtype=float).reshape(-1, 2, 2):
            ax.plot([x0, x1], [y0, y1], color="0.55", lw=0.8, ls=":")
    if trajectory is not None:
        t = np.asarray(trajectory, dtype=float)
        ax.plot(t[:, 0], t[:, 1], color="tab:green", lw=0.8, alpha=0.7, label="true path")
    if estimate is not None:
        e = np.asarray(estimate, dtype=float)
        ax.plot(e[:, 0], e[:, 1], color="tab:orange", lw=0.8, alpha=0.7, label="estimate")
    n_lines = n_circles = 0
    for r in rmap.regions():
        g = region_geometry(r, draw)
        if g.geom_type == "LineString":
            xs, ys = g.xy
            ax.plot(xs, ys, color="tab:blue", lw=2.0, solid_capstyle="round")
            n_lines += 1
        else:
            xs, ys = g.exterior.xy
            ax.plot(xs, ys, color="tab:red", lw=1.2)
            n_circles += 1
        if ellipse_sigmas > 0:
            e = ellipse_points(r.mean, r.cov, ellipse_sigmas)
            ax.plot(e[:, 0], e[:, 1], color="tab:blue", lw=0.4, alpha=0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"{len(rmap)} obstacle regions ({n_lines} lines, {n_circles} circles)")
    if trajectory is not None or estimate is not None:
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110, bbox_inches=None)


__all__ = ["atomic_write", "plot_regions", "region_geometry", "regions_json", "write_changes",
           "write_regions"]
