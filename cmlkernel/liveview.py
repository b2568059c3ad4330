"""A live view of a run with Rerun (``rerun-sdk``, the optional ``viewer`` extra).

:class:`LiveView` logs, per filter step, on the ``step`` and ``time`` timelines:

* ``map/scan``: the step's scan points in the map frame (placed at the robot's estimate),
* ``map/features``: every feature's geometry from its type (segments as line strips,
  points as points) and its 2-sigma covariance ellipse (``map/features/ellipses``),
* ``map/robot``: the estimated pose with its 2-sigma position ellipse, the estimated
  trajectory so far (``map/trajectory``) and, when known, the true one
  (``map/trajectory_true``),
* ``map/markers`` and ``map/roadmap``: free-space markers and their links (explore),
* ``plots/robot_nees``: the robot NEES against truth (simulation), with the 95 % bound.

Open a written file with ``rerun FILE.rrd``; ``connect`` streams to a running viewer
(``rerun`` started first; default address ``rerun+http://127.0.0.1:9876/proxy``).
Without ``rerun-sdk`` installed, :func:`open_live_view` refuses with one line saying what
to install.
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel.consistency import chi2_bound
from cmlkernel.errors import ConfigError
from cmlkernel.outputs import ellipse_points

Array = NDArray[np.float64]

INSTALL_HINT = "install the viewer extra: pip install 'cmlkernel[viewer]' (rerun-sdk)"
DEFAULT_CONNECT = "rerun+http://127.0.0.1:9876/proxy"


def add_options(p: argparse.ArgumentParser) -> None:
    """``--rerun FILE.rrd`` and ``--rerun-connect [URL]`` on a command."""
    p.add_argument("--rerun", type=Path, default=None, metavar="FILE.rrd",
                   help="log the run for the Rerun viewer into FILE.rrd (needs rerun-sdk)")
    p.add_argument("--rerun-connect", nargs="?", const=DEFAULT_CONNECT, default=None,
                   metavar="URL", help="stream the run to a running Rerun viewer "
                                       f"(default {DEFAULT_CONNECT}; needs rerun-sdk)")


def from_args(args: argparse.Namespace, app_id: str) -> LiveView | None:
    """The live view the command's ``--rerun`` / ``--rerun-connect`` ask for, or None."""
    path = getattr(args, "rerun", None)
    url = getattr(args, "rerun_connect", None)
    if path is None and url is None:
        return None
    return open_live_view(app_id, path=path, connect=url)


@contextlib.contextmanager
def recording(view: LiveView | None) -> Iterator[LiveView | None]:
    """Close ``view`` (if any) when the block ends: the recording is moved into place when
    the block completes and deleted when it raises, so a failed run leaves no partial
    ``.rrd`` that looks like a whole one."""
    try:
        yield view
    except BaseException:
        if view is not None:
            view.close(complete=False)
        raise
    if view is not None:
        view.close()


def open_live_view(app_id: str, path: str | Path | None = None,
                   connect: str | None = None) -> LiveView:
    """A :class:`LiveView` writing ``path`` and/or streaming to ``connect``.

    Raises:
        ConfigError: rerun-sdk is not installed (the message says what to install), or
            ``path`` does not end in ``.rrd``.
    """
    try:
        import rerun  # noqa: F401
    except ImportError:
        raise ConfigError(INSTALL_HINT, key="--rerun" if path is not None
                          else "--rerun-connect") from None
    if path is not None and Path(path).suffix != ".rrd":
        raise ConfigError(f"must name a .rrd file, got {str(path)!r}", key="--rerun")
    return LiveView(app_id, path=path, connect=connect)


class LiveView:
    """Rerun logging of a run (see the module docstring).

    Args:
        app_id: the recording's application id (the command's name).
        path: write the recording to this ``.rrd`` file (through a ``.part`` file renamed
            into place by :meth:`close`, so an interrupted run leaves no file that looks
            complete).
        connect: stream to the viewer at this gRPC URL.
    """

    def __init__(self, app_id: str, path: str | Path | None = None,
                 connect: str | None = None):
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream(app_id)
        self.path = None if path is None else Path(path)
        self._part: Path | None = None
        sinks: list[rr.FileSink | rr.GrpcSink] = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._part = self.path.with_name(f".{self.path.name}.part")
            sinks.append(rr.FileSink(str(self._part)))
        if connect is not None:
            sinks.append(rr.GrpcSink(connect))
        if sinks:
            self.rec.set_sinks(*sinks)
        self._trajectory: list[Array] = []
        self._truth: list[Array] = []
        self.bound = chi2_bound(3, 0.95)
        self.rec.log("plots/robot_nees_bound95", rr.SeriesLines(colors=[[200, 60, 60]]),
                     static=True)

    def log_walls(self, segments: ArrayLike, circles: ArrayLike | None = None) -> None:
        """The true world (simulation): wall segments ``(m, 2, 2)`` and pillars
        ``(c, 3)``, static."""
        rr = self.rr
        segs = np.asarray(segments, dtype=float).reshape(-1, 2, 2)
        if segs.size:
            self.rec.log("world/walls", rr.LineStrips2D(segs, colors=[[150, 150, 150]]),
                         static=True)
        if circles is not None and len(np.asarray(circles)):
            c = np.asarray(circles, dtype=float).reshape(-1, 3)
            self.rec.log("world/pillars", rr.Ellipses2D(centers=c[:, :2],
                                                        half_sizes=np.repeat(c[:, 2:], 2, 1),
                                                        colors=[[150, 150, 150]]),
                         static=True)

    def log_step(self, step: int, time_s: float, robot: ArrayLike, robot_cov: ArrayLike,
                 features: Sequence[Any] = (), scan_xy: ArrayLike | None = None,
                 truth: ArrayLike | None = None, nees: float | None = None,
                 markers: ArrayLike | None = None,
                 links: Sequence[tuple[int, int]] = ()) -> None:
        """One step. ``robot`` ``(3,)`` and ``robot_cov`` ``(3, 3)`` the estimate;
        ``features`` :class:`~cmlkernel.pipeline.MappedFeature`-like (``ftype``, ``x``,
        ``cov``, ``extent``); ``scan_xy`` ``(n, 2)`` scan points in the robot frame (m);
        ``truth`` the true pose; ``markers`` ``(M, 3)`` marker estimates, ``links`` index
        pairs between them."""

        rr, rec = self.rr, self.rec
        rec.set_time("step", sequence=int(step))
        rec.set_time("time", duration=float(time_s))
        pose = np.asarray(robot, dtype=float)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        self._trajectory.append(pose[:2].copy())
        rec.log("map/robot", rr.Points2D([pose[:2]], radii=0.15, colors=[[30, 110, 220]]))
        rec.log("map/robot/heading", rr.Arrows2D(origins=[pose[:2]],
                                                 vectors=[[0.4 * c, 0.4 * s]]))
        rec.log("map/robot/ellipse", rr.LineStrips2D([ellipse_points(pose[:2], robot_cov)],
                                                     colors=[[30, 110, 220]]))
        rec.log("map/trajectory", rr.LineStrips2D([np.array(self._trajectory)],
                                                  colors=[[30, 110, 220]]))
        if truth is not None:
            self._truth.append(np.asarray(truth, dtype=float)[:2].copy())
            rec.log("map/trajectory_true", rr.LineStrips2D([np.array(self._truth)],
                                                           colors=[[40, 40, 40]]))
        if scan_xy is not None:
            p = np.asarray(scan_xy, dtype=float).reshape(-1, 2)
            world = p @ np.array([[c, s], [-s, c]]) + pose[:2]
            rec.log("map/scan", rr.Points2D(world, radii=0.02, colors=[[240, 160, 40]]))
        strips, points, ellipses = [], [], []
        for f in features:
            geom = f.feature_type().geometry(f.x, f.extent)
            if geom.geom_type == "Point":
                points.append(np.asarray(f.x[:2], dtype=float))
                ellipses.append(ellipse_points(f.x[:2], f.cov[:2, :2]))
            elif hasattr(geom, "coords"):
                strips.append(np.asarray(geom.coords, dtype=float)[:, :2])
        rec.log("map/features/lines", rr.LineStrips2D(strips, colors=[[210, 40, 40]]))
        rec.log("map/features/points", rr.Points2D(np.array(points).reshape(-1, 2),
                                                   radii=0.08, colors=[[210, 40, 40]]))
        rec.log("map/features/ellipses", rr.LineStrips2D(ellipses, colors=[[210, 40, 40]]))
        if markers is not None:
            m = np.asarray(markers, dtype=float).reshape(-1, 3)
            rec.log("map/markers", rr.Points2D(m[:, :2], radii=0.1, colors=[[40, 170, 60]]))
            rec.log("map/roadmap", rr.LineStrips2D([m[[a, b], :2] for a, b in links],
                                                   colors=[[40, 170, 60]]))
        if nees is not None and np.isfinite(nees):
            rec.log("plots/robot_nees", rr.Scalars(float(nees)))
            rec.log("plots/robot_nees_bound95", rr.Scalars(self.bound))

    def close(self, complete: bool = True) -> None:
        """Flush and move the written recording into place; ``complete`` False (the run
        failed) deletes it instead, so no partial recording looks like a whole one."""
        self.rec.flush()
        self.rec.disconnect()
        if self._part is not None and self.path is not None and self._part.exists():
            if complete:
                self._part.replace(self.path)
            else:
                self._part.unlink()


def run_hook(view: LiveView) -> Any:
    """An ``on_step(cml, report, event)`` for runs on logs: the event's scan points when
    it is a scan (anything with ``points(frame)``), the map and the robot; no truth."""

    def hook(cml: Any, rep: Any, event: Any) -> None:
        points = getattr(event, "points", None)
        scan = points("robot") if callable(points) else None
        view.log_step(cml.step_index, cml.time, cml.state.robot, cml.state.cov[:3, :3],
                      cml.map(), scan)

    return hook
