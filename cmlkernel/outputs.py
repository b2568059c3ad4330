"""Run outputs: ``summary.json``, TUM trajectories, the resolved configuration, map plots.

Files are written to a temporary name and renamed into place, so an interrupted or failed
run never leaves a file that looks complete.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def atomic_write(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.part")
    mode = "wb" if isinstance(data, bytes) else "w"
    with open(tmp, mode) as f:
        f.write(data)
    os.replace(tmp, path)
    return path


def save_figure(fig: Any, path: str | Path, dpi: int = 110,
                bbox_inches: str | None = "tight") -> Path:
    """Save a matplotlib figure to ``path`` through a temporary file and an atomic rename
    (a reader never sees half a PNG), then close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    tmp = path.with_name(f".{path.stem}.part{path.suffix}")
    fig.savefig(tmp, dpi=dpi, bbox_inches=bbox_inches)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_json(path: str | Path, data: Any) -> Path:
    """Write JSON atomically; NaN and infinities become ``null``."""
    return atomic_write(path, json.dumps(_jsonable(data), indent=2) + "\n")


def write_tum(path: str | Path, times: ArrayLike, poses: ArrayLike) -> Path:
    """Write a TUM trajectory: ``t x y z qx qy qz qw`` per line (z = 0, yaw quaternion).

    Time stamps are written at full double precision (the shortest text that reads back
    to the same float, never fewer than six decimals): epoch stamps such as
    ``1248272272.841`` keep their milliseconds, which nine significant digits would round
    to tens of seconds. The pose values keep nine significant digits.
    """
    t = np.asarray(times, dtype=float)
    p = np.asarray(poses, dtype=float)
    half = p[:, 2] / 2
    rows = np.column_stack([t, p[:, 0], p[:, 1], np.zeros_like(t), np.zeros_like(t),
                            np.zeros_like(t), np.sin(half), np.cos(half)])
    lines = "\n".join(
        _tum_time(r[0]) + " " + " ".join(f"{v:.9g}" for v in r[1:]) for r in rows
    )
    return atomic_write(path, lines + "\n")


def _tum_time(t: float) -> str:
    """A time stamp as ``%.6f`` or, when that does not read back exactly, the shortest
    round-trip decimal text (finer than a microsecond)."""
    fixed = f"{t:.6f}"
    return fixed if float(fixed) == t else repr(float(t))


def read_tum(path: str | Path) -> tuple[Array, Array]:
    """Read a TUM trajectory back into times ``(K,)`` and planar poses ``(K, 3)``."""
    data = np.loadtxt(path, ndmin=2)
    yaw = 2 * np.arctan2(data[:, 6], data[:, 7])
    heading = (yaw + np.pi) % (2 * np.pi) - np.pi
    return data[:, 0], np.column_stack([data[:, 1], data[:, 2], heading])


def ellipse_points(mean: ArrayLike, cov: ArrayLike, nsigma: float = 2.0, n: int = 48) -> Array:
    """Points ``(n, 2)`` of the ``nsigma`` ellipse of a 2-D Gaussian."""
    c = np.asarray(cov, dtype=float)[:2, :2]
    w, V = np.linalg.eigh(0.5 * (c + c.T))
    w = np.sqrt(np.maximum(w, 0.0)) * nsigma
    a = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(a), np.sin(a)], -1) * w
    return np.asarray(mean, dtype=float)[:2] + circle @ V.T


def plot_map(
    path: str | Path,
    *,
    est_traj: ArrayLike | None = None,
    true_traj: ArrayLike | None = None,
    features: Sequence[Any] = (),
    true_points: ArrayLike | None = None,
    true_segments: ArrayLike | None = None,
    title: str = "",
    extra_points: Iterable[tuple[ArrayLike, str, str]] = (),
    true_label: str = "true trajectory",
) -> Path:
    """Map plot: true and estimated landmarks (estimates with 2-sigma ellipses), true and
    estimated trajectories, feature geometries (segments, regions) from their types.

    ``features`` are :class:`cmlkernel.pipeline.MappedFeature`-like objects (``ftype``,
    ``x``, ``cov``, ``extent``). ``true_label`` names ``true_traj`` in the legend (a log's
    run passes "reference trajectory": corrected poses or Vicon are a reference, not the
    truth).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cmlkernel.feature import get_feature_type

    fig, ax = plt.subplots(figsize=(8, 7))
    if true_segments is not None:
        for seg in np.asarray(true_segments, dtype=float).reshape(-1, 2, 2):
            ax.plot(seg[:, 0], seg[:, 1], color="0.6", lw=2, zorder=1)
    if true_points is not None and len(np.asarray(true_points)):
        tp = np.asarray(true_points, dtype=float).reshape(-1, 2)
        ax.scatter(tp[:, 0], tp[:, 1], marker="+", color="k", s=40, label="true landmarks",
                   zorder=2)
    if true_traj is not None:
        tt = np.asarray(true_traj, dtype=float)
        ax.plot(tt[:, 0], tt[:, 1], color="k", lw=1, label=true_label, zorder=2)
    if est_traj is not None:
        et = np.asarray(est_traj, dtype=float)
        ax.plot(et[:, 0], et[:, 1], color="tab:blue", lw=1, label="estimated trajectory",
                zorder=3)
    shown = False
    for f in features:
        ft = get_feature_type(f.ftype)
        geom = ft.geometry(f.x, f.extent)
        if geom.geom_type == "Point":
            e = ellipse_points(f.x[:2], f.cov[:2, :2])
            ax.plot(e[:, 0], e[:, 1], color="tab:red", lw=0.7, zorder=4)
            ax.plot(f.x[0], f.x[1], ".", color="tab:red", ms=3, zorder=4,
                    label=None if shown else "estimated features (2 sigma)")
            shown = True
        else:
            xs, ys = _geom_xy(geom)
            for x, y in zip(xs, ys):
                ax.plot(x, y, color="tab:red", lw=1.5, zorder=4,
                        label=None if shown else "estimated features")
                shown = True
    for pts, style, label in extra_points:
        p = np.asarray(pts, dtype=float).reshape(-1, 2)
        ax.plot(p[:, 0], p[:, 1], style, ms=1, label=label, zorder=1)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, lw=0.3)
    return save_figure(fig, path, dpi=110)


def _geom_xy(geom: Any) -> tuple[list[Any], list[Any]]:
    if hasattr(geom, "geoms"):
        xs, ys = [], []
        for g in geom.geoms:
            a, b = _geom_xy(g)
            xs += a
            ys += b
        return xs, ys
    if geom.geom_type == "Polygon":
        x, y = geom.exterior.xy
    else:
        x, y = geom.xy
    return [list(x)], [list(y)]
