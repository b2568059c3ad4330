"""Live-view callbacks of the simulation commands (``--rerun``, :mod:`cmlkernel.liveview`).

:func:`explore_hook` is an ``on_step`` of :func:`sensors.sim.explore.explore`;
:func:`simulate_hooks` gives the ``on_sensors`` and ``on_step`` of
:func:`sensors.sim.run.simulate`. Each logs the step's scan (from a simulated laser's last
sweep), the map, the robot with its covariance, the truth and the robot NEES.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from cmlkernel.consistency import pose_nees
from cmlkernel.errors import CovarianceError
from cmlkernel.liveview import LiveView


def _log(view: LiveView, k: int, cml: Any, rep: Any, truth: Any, sensors: Sequence[Any],
         first: list[bool], markers: Any = None, links: Sequence[tuple[int, int]] = ()
         ) -> None:
    if first[0]:
        first[0] = False
        for s in sensors:
            w = getattr(s, "world", None)
            if w is not None and hasattr(w, "segments"):
                view.log_walls(w.segments, w.circles)
    scan = next((s.last_scan for s in sensors
                 if getattr(s, "last_scan", None) is not None and rep.n_measurements), None)
    robot, P = cml.state.robot, cml.state.cov[:3, :3]
    try:
        nees: float | None = pose_nees(robot, P, truth)
    except CovarianceError:
        nees = None
    view.log_step(k, cml.time, robot, P, cml.map(),
                  None if scan is None else scan.scan.points("robot"), truth, nees,
                  markers, links)


def explore_hook(view: LiveView) -> Any:
    """``on_step(k, cml, report, info)`` of :func:`sensors.sim.explore.explore`, with the
    markers and the roadmap."""
    first = [True]

    def hook(k: int, cml: Any, rep: Any, info: dict[str, Any]) -> None:
        roadmap = info["roadmap"]
        _log(view, k, cml, rep, info["truth"], info["sensors"], first,
             roadmap.positions(cml), sorted(roadmap.edges))

    return hook


def simulate_hooks(view: LiveView) -> tuple[Any, Any]:
    """``(on_sensors, on_step)`` of :func:`sensors.sim.run.simulate`."""
    first = [True]
    sensors: list[Any] = []

    def on_sensors(made: Sequence[Any]) -> None:
        sensors.extend(made)

    def on_step(k: int, cml: Any, rep: Any, truth: Any) -> None:
        _log(view, k, cml, rep, truth.pose, sensors, first)

    return on_sensors, on_step
