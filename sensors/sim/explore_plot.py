"""``homing.png`` of ``cml explore``: the map, the markers and their roadmap, the outbound
and return paths, and a close-up of the final pose against the start."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cmlkernel.outputs import ellipse_points, save_figure


def plot_homing(path: str | Path, res: Any) -> Path:
    """Two panels: the whole run (true walls and pillars in grey, mapped features in red,
    markers and roadmap in green, estimated and true paths split at the ``home`` step)
    and the parking close-up (cm) with the start, the final true pose and estimate.

    The filter's map frame is its estimate of the start, known only up to the initial
    uncertainty; estimates are drawn in the true frame by the rigid motion that takes the
    start marker's final estimate onto the true start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    from cmlkernel import geometry as geo
    from sensors.sim.explore import Phase

    align = geo.compose(res.truth[0], geo.inverse(res.markers[0]))
    rot = geo.rotation(align[2])

    def pts(xy: Any) -> Any:
        return geo.transform_point(align, np.asarray(xy, dtype=float).reshape(-1, 2))

    def poses(p: Any) -> Any:
        return np.array([geo.compose(align, q) for q in np.asarray(p, dtype=float)])

    fig, (ax, az) = plt.subplots(1, 2, figsize=(14, 6.5),
                                 gridspec_kw={"width_ratios": [1.6, 1]})
    cfg = res.world.config
    for seg in np.asarray(cfg.walls, dtype=float).reshape(-1, 2, 2):
        ax.plot(seg[:, 0], seg[:, 1], color="0.6", lw=2, zorder=1)
    for x, y, r in np.asarray(cfg.pillars, dtype=float).reshape(-1, 3):
        ax.add_patch(Circle((x, y), r, color="0.75", zorder=1))
    shown = False
    for f in res.features:
        geom = f.feature_type().geometry(f.x, f.extent)
        label = None if shown else "mapped features (2 sigma)"
        if geom.geom_type == "Point":
            e = ellipse_points(pts(f.x[:2])[0], rot @ f.cov[:2, :2] @ rot.T)
            ax.plot(e[:, 0], e[:, 1], color="tab:red", lw=0.7, zorder=4, label=label)
        elif hasattr(geom, "coords"):
            xy = pts(np.asarray(geom.coords)[:, :2])
            ax.plot(xy[:, 0], xy[:, 1], color="tab:red", lw=1.5, zorder=4, label=label)
        shown = True
    est = poses(res.estimate)
    out = np.array([p == Phase.EXPLORE.value for p in res.phase])
    ret = ~out
    ret[np.argmax(ret) - 1 if ret.any() else 0] = ret.any()  # join the two legs
    ax.plot(*res.truth[out, :2].T, color="k", lw=0.8, label="outbound (true)", zorder=2)
    ax.plot(*est[out, :2].T, color="tab:blue", lw=0.8, ls="--",
            label="outbound (estimate)", zorder=3)
    if ret.any():
        ax.plot(*res.truth[ret, :2].T, color="tab:orange", lw=1.5, label="return (true)",
                zorder=3)
        ax.plot(*est[ret, :2].T, color="tab:purple", lw=1.0, ls="--",
                label="return (estimate)", zorder=3)
    m = poses(res.markers)
    for a, b in res.edges:
        ax.plot(m[[a, b], 0], m[[a, b], 1], color="tab:green", lw=0.6, zorder=2)
    ax.plot(m[:, 0], m[:, 1], "o", color="tab:green", ms=3, label="markers and roadmap",
            zorder=5)
    if res.plan:
        ax.plot(m[res.plan, 0], m[res.plan, 1], color="tab:green", lw=2.5, alpha=0.5,
                label="planned return", zorder=2)
    ax.plot(*res.truth[0, :2], "k*", ms=12, label="start", zorder=6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    h = res.homing
    ax.set_title(f"{res.scenario.name or 'explore'}: {h['path_length_m']:.0f} m, "
                 f"{h['duration_s']:.0f} s, {h['markers']} markers")
    ax.legend(loc="upper right", fontsize=7)
    ax.grid(True, lw=0.3)

    # close-up around the true start, in cm
    s0 = res.truth[0]
    az.plot(0, 0, "k*", ms=14, label="start (true)")
    tf = (res.truth[-1, :2] - s0[:2]) * 100
    ef = (est[-1, :2] - s0[:2]) * 100
    az.plot(*tf, "o", color="tab:orange", label=f"final, true ({h['true_final_error_m']*100:.2f}"
                                                   " cm)")
    az.plot(*ef, "x", color="tab:purple", ms=9,
            label=f"final, estimate ({h['estimated_final_error_m']*100:.2f} cm)")
    for pose, color in ((s0, "k"), (res.truth[-1], "tab:orange")):
        xy = (pose[:2] - s0[:2]) * 100
        az.arrow(xy[0], xy[1], 1.5 * np.cos(pose[2]), 1.5 * np.sin(pose[2]), color=color,
                 width=0.05, head_width=0.3)
    near = np.hypot(*(res.truth[ret, :2] - s0[:2]).T) < 0.1 if ret.any() else None
    if near is not None and near.any():
        tr = (res.truth[ret][near, :2] - s0[:2]) * 100
        az.plot(tr[:, 0], tr[:, 1], color="tab:orange", lw=0.6)
    lim = max(2.5, 1.3 * float(np.max(np.abs(np.concatenate([tf, ef])))))
    az.add_patch(Circle((0, 0), 2.0, fill=False, ls=":", color="0.4"))
    az.set_xlim(-lim, lim)
    az.set_ylim(-lim, lim)
    az.set_aspect("equal")
    az.set_xlabel("x - x_start [cm]")
    az.set_ylabel("y - y_start [cm]")
    az.set_title(f"parking: heading error {h['final_heading_error_deg']:.2f} deg "
                 "(dotted: 2 cm)")
    az.legend(loc="upper right", fontsize=7)
    az.grid(True, lw=0.3)
    return save_figure(fig, path, dpi=110)
