"""Scenario mappings (ordinary scenario schema, explicit landmark lists) for the
association and delayed-initialization stress benchmarks.

Each function draws one world from ``seed`` and returns the plain mapping that
:func:`sensors.sim.scenario.scenario_from_mapping` validates; the scenario's own seed
(noise) is the same ``seed``. Keyword arguments vary the family (spacing, range, noise).

* :func:`clustered_loop`: a square loop (two laps) among landmarks in close pairs and
  triples on both sides of the path;
* :func:`uniform_lawnmower`: landmarks uniform at a density, a lawnmower path;
* :func:`rectangle_point_sensor`: landmarks around a rectangle, the robot starting along
  a long straight side (range-only or bearing-only delayed mapping).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _cluster(rng: np.random.Generator, centre: np.ndarray, size: int,
             spacing: tuple[float, float]) -> list[list[float]]:
    s = rng.uniform(*spacing)
    a = rng.uniform(0, 2 * np.pi)
    if size == 1:
        return [centre.tolist()]
    if size == 2:
        d = 0.5 * s * np.array([np.cos(a), np.sin(a)])
        return [(centre - d).tolist(), (centre + d).tolist()]
    rad = s / np.sqrt(3)
    return [(centre + rad * np.array([np.cos(a + t), np.sin(a + t)])).tolist()
            for t in 2 * np.pi / 3 * np.arange(3)]


def _perimeter_point(wp: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """Point at arc length ``s`` along the closed polygon ``wp`` and its unit tangent."""
    seg = np.diff(np.vstack([wp, wp[:1]]), axis=0)
    lens = np.hypot(*seg.T)
    s = s % lens.sum()
    k = int(np.searchsorted(np.cumsum(lens), s, side="right"))
    t = seg[k] / lens[k]
    return wp[k] + t * (s - lens[:k].sum()), t


def clustered_loop(
    seed: int,
    *,
    side: float = 40.0,
    n_landmarks: int = 56,
    spacing: tuple[float, float] = (0.5, 0.8),
    offset: tuple[float, float] = (2.0, 5.0),
    max_range: float = 12.0,
    sigma_range: float = 0.08,
    sigma_bearing_deg: float = 1.0,
    clutter: float = 0.0,
    laps: float = 2.0,
    association: str = "jcbb",
    linearization: str = "standard",
    speed: float = 1.0,
    dt: float = 0.1,
    rate_hz: float = 5.0,
    sigma_v: float = 0.05,
    sigma_omega_deg: float = 2.0,
    association_options: dict[str, Any] | None = None,
    initialization: str = "immediate",
) -> dict[str, Any]:
    """A square loop of ``side`` m, ``laps`` laps, landmarks in pairs and triples (cycle
    2, 2, 3) ``spacing`` m apart, cluster centres evenly along the loop, alternately
    ``offset`` m left and right of it; range-bearing, 180 deg."""
    rng = np.random.default_rng(seed)
    wp = np.array([[0.0, 0.0], [side, 0.0], [side, side], [0.0, side]])
    sizes = []
    while sum(sizes) < n_landmarks:
        sizes.append(min((2, 2, 3)[len(sizes) % 3], n_landmarks - sum(sizes)))
    perim = 4 * side
    pts: list[list[float]] = []
    for c, size in enumerate(sizes):
        p, t = _perimeter_point(wp, (c + rng.uniform(0.2, 0.8)) * perim / len(sizes))
        normal = np.array([-t[1], t[0]]) * (1 if c % 2 == 0 else -1)
        pts += _cluster(rng, p + normal * rng.uniform(*offset), size, spacing)
    return {
        "name": "clustered_loop", "seed": int(seed),
        "world": {"landmarks": pts},
        "trajectory": {"waypoints": wp.tolist(), "speed": speed, "loops": laps, "dt": dt,
                       "switch_distance": 1.5},
        "robot": {"sigma_v": sigma_v, "sigma_omega_deg": sigma_omega_deg},
        "sensors": [{"type": "range_bearing", "max_range": max_range, "fov_deg": 180,
                     "rate_hz": rate_hz, "sigma_range": sigma_range,
                     "sigma_bearing_deg": sigma_bearing_deg, "clutter": clutter}],
        "filter": {"linearization": linearization, "association": association,
                   "association_options": dict(association_options or {}),
                   "initialization": initialization},
    }


def uniform_lawnmower(
    seed: int,
    *,
    n_landmarks: int = 200,
    area_per_landmark: float = 40.0,
    lane: float = 15.0,
    max_range: float = 15.0,
    sigma_range: float = 0.08,
    sigma_bearing_deg: float = 1.0,
    clutter: float = 0.0,
    association: str = "jcbb",
    speed: float = 2.0,
    dt: float = 0.2,
    rate_hz: float = 2.5,
    sigma_v: float = 0.05,
    sigma_omega_deg: float = 2.0,
) -> dict[str, Any]:
    """``n_landmarks`` uniform in a square of ``n * area_per_landmark`` m^2, a lawnmower
    path with lanes ``lane`` m apart (one pass); range-bearing, 180 deg."""
    rng = np.random.default_rng(seed)
    L = float(np.sqrt(n_landmarks * area_per_landmark))
    pts = rng.uniform(0, L, (n_landmarks, 2)).tolist()
    n_lanes = max(2, int(L // lane))
    ys = np.linspace(lane / 2, L - lane / 2, n_lanes)
    wp = []
    for k, y in enumerate(ys):
        xs = (lane / 2, L - lane / 2) if k % 2 == 0 else (L - lane / 2, lane / 2)
        wp += [[xs[0], float(y)], [xs[1], float(y)]]
    return {
        "name": "uniform_lawnmower", "seed": int(seed),
        "world": {"landmarks": pts},
        "trajectory": {"waypoints": wp, "speed": speed, "loops": (len(wp) - 1) / len(wp),
                       "dt": dt, "switch_distance": 1.5},
        "robot": {"sigma_v": sigma_v, "sigma_omega_deg": sigma_omega_deg},
        "sensors": [{"type": "range_bearing", "max_range": max_range, "fov_deg": 180,
                     "rate_hz": rate_hz, "sigma_range": sigma_range,
                     "sigma_bearing_deg": sigma_bearing_deg, "clutter": clutter}],
        "filter": {"linearization": "standard", "association": association},
    }


def rectangle_point_sensor(
    seed: int,
    *,
    sensor: str = "range_only",
    width: float = 30.0,
    height: float = 20.0,
    n_landmarks: int = 25,
    offset: tuple[float, float] = (1.5, 5.0),
    max_range: float = 12.0,
    sigma_range: float = 0.05,
    sigma_bearing_deg: float = 1.0,
    rate_hz: float = 2.0,
    speed: float = 1.0,
    dt: float = 0.1,
    laps: float = 1.0,
    sigma_v: float = 0.05,
    sigma_omega_deg: float = 1.0,
    window: int = 40,
) -> dict[str, Any]:
    """A ``width x height`` m rectangle driven from a corner along the long side, landmarks
    spread along it, inside and outside, ``offset`` m from the path; range-only or
    bearing-only (360 deg), known association, delayed initialization."""
    rng = np.random.default_rng(seed)
    wp = np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])
    perim = 2 * (width + height)
    pts = []
    for c in range(n_landmarks):
        p, t = _perimeter_point(wp, (c + rng.uniform(0.1, 0.9)) * perim / n_landmarks)
        normal = np.array([-t[1], t[0]]) * rng.choice([-1.0, 1.0])
        pts.append((p + normal * rng.uniform(*offset)).tolist())
    s: dict[str, Any] = {"type": sensor, "max_range": max_range, "fov_deg": 360,
                         "rate_hz": rate_hz, "clutter": 0.0}
    if sensor == "range_only":
        s["sigma_range"] = sigma_range
    else:
        s["sigma_bearing_deg"] = sigma_bearing_deg
    return {
        "name": f"rectangle_{sensor}", "seed": int(seed),
        "world": {"landmarks": pts},
        "trajectory": {"waypoints": wp.tolist(), "speed": speed, "loops": laps, "dt": dt,
                       "switch_distance": 1.0},
        "robot": {"sigma_v": sigma_v, "sigma_omega_deg": sigma_omega_deg},
        "sensors": [s],
        "filter": {"linearization": "standard", "association": "known",
                   "initialization": "delayed",
                   "delayed": {"window": window}},
    }
