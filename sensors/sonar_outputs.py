"""Plots of raw sonar returns over the estimated map (paper 001, Figs. 17-18).

Each valid return is drawn from the *estimated* robot pose of the step it was taken at:
as a point on its transducer's axis at the measured range (Fig. 17) and as the arc of that
range across the beam (Fig. 18). Returns the filter matched to a feature -- paired by the
association, used in a batch update or in a feature's initialization, as the run record
tells -- are coloured by the type of that feature; the others are grey.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel import geometry as geo
from cmlkernel.outputs import save_figure
from cmlkernel.record import RecordedMeasurement, RunRecord
from sensors.extract.sonar_frontend import RingRecord

Array = NDArray[np.float64]

#: colours of matched returns by feature type; unmatched returns are grey
COLOURS = {"line": "tab:blue", "point": "tab:orange"}
UNMATCHED = "0.75"


def _key(step: int, sensor: ArrayLike, r: float) -> tuple[int, tuple[float, ...], float]:
    return (int(step), tuple(np.round(np.asarray(sensor, dtype=float), 9).tolist()),
            round(float(r), 9))


def matched_returns(record: RunRecord | None) -> dict[tuple[Any, ...], str]:
    """Sonar returns the filter explained, keyed by (step taken, transducer pose on the
    robot, range) -> the type of the feature that explained them, from a run record."""
    if record is None:
        return {}
    types = {f.feature_id: f.ftype for f in record.final_map}
    for s in record.steps:
        for init in s.inits:
            types.setdefault(init.feature_id, init.ftype)
    out: dict[tuple[Any, ...], str] = {}

    def add(m: RecordedMeasurement, step: int, fid: int) -> None:
        if m.kind == "range" and len(m.z) == 1:
            out[_key(step, m.sensor, m.z[0])] = types.get(fid, "?")

    for s in record.steps:
        for p in s.pairings:
            step = s.step if p.pose_id is None else s.pose_steps.get(p.pose_id, s.step)
            add(p.measurement, step, p.feature_id)
        for init in s.inits:
            for m, st in zip(init.measurements, init.steps):
                add(m, st, init.feature_id)
    return out


def return_geometry(poses: Array, rings: Sequence[RingRecord], n_arc: int = 9
                    ) -> tuple[Array, Array, list[int], list[int]]:
    """World points ``(k, 2)`` on the transducer axes, arcs ``(k, n_arc, 2)`` across the
    beams, and the (ring, return) index of each, from robot poses ``(K + 1, 3)`` indexed
    by step."""
    pts, arcs, ring_i, ret_i = [], [], [], []
    u = np.linspace(-0.5, 0.5, n_arc)
    for a, ring in enumerate(rings):
        if not 0 <= ring.step < poses.shape[0]:
            continue
        sp = geo.compose(poses[ring.step], ring.mounts)  # (k, 3)
        th = sp[:, 2:3] + u[None, :] * ring.beam_width  # (k, n_arc)
        r = ring.ranges[:, None]
        arcs.append(np.stack([sp[:, :1] + r * np.cos(th), sp[:, 1:2] + r * np.sin(th)], -1))
        pts.append(sp[:, :2] + ring.ranges[:, None] * np.column_stack(
            [np.cos(sp[:, 2]), np.sin(sp[:, 2])]))
        ring_i += [a] * ring.ranges.size
        ret_i += list(range(ring.ranges.size))
    if not pts:
        return np.zeros((0, 2)), np.zeros((0, n_arc, 2)), [], []
    return np.vstack(pts), np.concatenate(arcs), ring_i, ret_i


def plot_sonar_returns(
    path: str | Path,
    poses: ArrayLike,
    rings: Sequence[RingRecord],
    features: Sequence[Any] = (),
    matched: Mapping[tuple[Any, ...], str] | None = None,
    true_segments: ArrayLike | None = None,
    title: str = "",
    max_arcs: int = 20000,
) -> Path:
    """Two panels: the returns as points (Fig. 17) and as arcs (Fig. 18), over the
    estimated map (features drawn from their types' geometry) and trajectory.

    Args:
        path: the PNG to write.
        poses: estimated robot poses ``(K + 1, 3)`` by step.
        rings: the rings the front end turned into measurements.
        features: mapped features (``ftype``, ``x``, ``cov``, ``extent``).
        matched: :func:`matched_returns` of the run (None: every return grey).
        true_segments: true walls ``(m, 2, 2)`` drawn thin for reference (simulation).
        title: the figure title.
        max_arcs: at most this many arcs per class are drawn (evenly thinned).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from cmlkernel.outputs import ellipse_points

    P = np.asarray(poses, dtype=float)
    pts, arcs, ring_i, ret_i = return_geometry(P, rings)
    matched = matched or {}
    cls = np.array([matched.get(_key(rings[a].step, rings[a].mounts[j], rings[a].ranges[j]),
                                "") for a, j in zip(ring_i, ret_i)], dtype=object)
    fig, axes = plt.subplots(2, 1, figsize=(14, 7.5), sharex=True, sharey=True)
    for ax, mode in zip(axes, ("points", "arcs")):
        if true_segments is not None:
            for seg in np.asarray(true_segments, dtype=float).reshape(-1, 2, 2):
                ax.plot(seg[:, 0], seg[:, 1], color="0.85", lw=3, zorder=0)
        for name, colour in [("", UNMATCHED), *COLOURS.items()]:
            sel = np.flatnonzero(cls == name)
            if sel.size == 0:
                continue
            label = "unmatched returns" if name == "" else f"returns matched to {name}s"
            if mode == "points":
                ax.plot(pts[sel, 0], pts[sel, 1], ".", ms=1.5, color=colour, label=label,
                        zorder=1 if name == "" else 2)
            else:
                sel = sel[:: max(1, sel.size // max_arcs)]
                ax.add_collection(LineCollection(list(arcs[sel]), colors=colour, lw=0.4,
                                                 label=label, zorder=1 if name == "" else 2))
        ax.plot(P[:, 0], P[:, 1], color="k", lw=0.8, label="estimated trajectory", zorder=3)
        for f in features:
            geom = f.feature_type().geometry(f.x, f.extent)
            if geom.geom_type == "Point":
                e = ellipse_points(f.x[:2], f.cov[:2, :2], nsigma=3.0)
                ax.plot(e[:, 0], e[:, 1], color="tab:red", lw=0.8, zorder=4)
                ax.plot(f.x[0], f.x[1], "+", color="tab:red", ms=4, zorder=4)
            else:
                xy = np.asarray(geom.coords)
                ax.plot(xy[:, 0], xy[:, 1], color="tab:red", lw=1.6, zorder=4)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x [m]")
        ax.set_title(f"sonar returns as {mode}" + (f" ({title})" if title else ""))
        ax.grid(True, lw=0.3)
        # the view: the trajectory and the matched returns (multipath and far echoes that
        # nothing explains are not allowed to shrink the map)
        keep = np.vstack([P[:, :2], pts[cls != ""]]) if pts.size else P[:, :2]
        lo, hi = keep.min(axis=0), keep.max(axis=0)
        ax.set_xlim(lo[0] - 1.0, hi[0] + 1.0)
        ax.set_ylim(lo[1] - 1.0, hi[1] + 1.0)
    axes[0].set_ylabel("y [m]")
    axes[0].legend(loc="upper right", fontsize=7, markerscale=6)
    return save_figure(fig, path, dpi=120)
