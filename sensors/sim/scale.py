"""Scale scenarios: uniform random point landmarks at a density, a loop or a lawnmower path
through them, a range-bearing sensor; for the full-map versus local-map comparisons.

The world is a square of side ``sqrt(n / density)`` (m) holding ``n`` landmarks drawn
uniformly (1 per 40 m^2 by default). The ``loop`` path is the square inset by ``margin``
and driven ``loops`` times (a little over once by default, so the start is seen again and
the loop closes); the ``lawnmower`` path sweeps the square in lanes ``lane`` m apart and
returns along the edge to the start. The sensor is blind within ``min_range`` (1 m), as
a laser is: at zero range a bearing is undefined and its Jacobian unbounded, so a robot
driving over a landmark would otherwise update with a singular model.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cmlkernel.config import require
from sensors.sim.scenario import Scenario, scenario_from_mapping

#: landmarks per square metre of the scale worlds (1 per 40 m^2)
DENSITY = 1.0 / 40.0


def path_waypoints(side: float, path: str, margin: float, lane: float) -> list[list[float]]:
    """Waypoints ``[[x, y], ...]`` (m) of a ``loop`` or ``lawnmower`` path in a square of
    ``side`` m."""
    lo, hi = margin, side - margin
    if path == "loop":
        return [[lo, lo], [hi, lo], [hi, hi], [lo, hi]]
    lanes = max(2, int(np.floor((hi - lo) / lane)) + 1)
    ys = np.linspace(lo, hi, lanes)
    pts: list[list[float]] = []
    for k, y in enumerate(ys):
        xs = (lo, hi) if k % 2 == 0 else (hi, lo)
        pts += [[xs[0], float(y)], [xs[1], float(y)]]
    # back to the start along the left edge
    if pts[-1][0] != lo:
        pts.append([lo, float(hi)])
    return pts


def scale_mapping(n_landmarks: int, path: str = "loop", *, seed: int = 1,
                  density: float = DENSITY, max_range: float = 15.0, min_range: float = 1.0,
                  margin: float = 20.0,
                  lane: float = 25.0, speed: float = 3.0, dt: float = 0.2, loops: float = 1.1,
                  association: str = "known",
                  submaps: dict[str, Any] | None = None) -> dict[str, Any]:
    """The scenario mapping (as a scenario file would hold it) of a scale world."""
    require(n_landmarks > 0, "n_landmarks", "must be > 0")
    require(density > 0, "density", "must be > 0")
    require(path in ("loop", "lawnmower"), "path", f"must be loop or lawnmower; got {path!r}")
    side = float(np.sqrt(n_landmarks / density))
    require(side > 2 * margin, "margin", f"must be under half the world's side ({side:.1f} m)")
    filt: dict[str, Any] = {"association": association}
    if submaps is not None:
        filt["submaps"] = dict(submaps)
    return {
        "name": f"scale_{path}_{n_landmarks}",
        "seed": seed,
        "world": {"landmarks": {"random": {"count": n_landmarks,
                                           "region": [0.0, 0.0, side, side]}}},
        "trajectory": {"waypoints": path_waypoints(side, path, margin, lane), "speed": speed,
                       "loops": loops if path == "loop" else 1.0, "dt": dt,
                       "switch_distance": 2.0},
        "robot": {"sigma_v": 0.05, "sigma_omega_deg": 1.0},
        "sensors": [{"type": "range_bearing", "max_range": max_range, "min_range": min_range,
                     "fov_deg": 180,
                     "rate_hz": 1.0 / dt, "sigma_range": 0.1, "sigma_bearing_deg": 1.0}],
        "filter": filt,
    }


def scale_scenario(n_landmarks: int, path: str = "loop", **options: Any) -> Scenario:
    """:func:`scale_mapping` validated as a :class:`Scenario`."""
    return scenario_from_mapping(scale_mapping(n_landmarks, path, **options))
