"""True robot trajectories: a waypoint loop or a circle, driven by unicycle controls.

The true motion integrates exact constant-``(v, omega)`` arcs
(:func:`cmlkernel.geometry.unicycle_increment`) over each step, so a filter fed the
measured speeds with the right noise has exactly the process model of the truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import require

Array = NDArray[np.float64]


@dataclass
class CircleConfig:
    radius: float
    center: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        require(self.radius > 0, "radius", f"must be > 0, got {self.radius}")


@dataclass
class TrajectoryConfig:
    """The scenario's ``trajectory`` key: ``waypoints`` (a closed loop through them) or
    ``circle``; ``speed`` (m/s), ``loops``, ``dt`` (s) per step. Waypoint following uses a
    proportional heading controller with gain ``turn_gain`` (1/s) and at most ``max_turn_deg``
    (deg/s); a waypoint counts as reached within ``switch_distance`` (m)."""

    waypoints: list[tuple[float, float]] | None = None
    circle: CircleConfig | None = None
    speed: float = 1.0
    loops: float = 1.0
    dt: float = 0.1
    turn_gain: float = 2.0
    max_turn_deg: float = 60.0
    switch_distance: float = 1.0
    max_steps: int | None = None

    def __post_init__(self) -> None:
        require((self.waypoints is None) != (self.circle is None), "waypoints",
                "give exactly one of waypoints or circle")
        if self.waypoints is not None:
            require(len(self.waypoints) >= 2, "waypoints",
                    f"needs at least 2 waypoints, got {len(self.waypoints)}")
        require(self.speed > 0, "speed", f"must be > 0, got {self.speed}")
        require(self.loops > 0, "loops", f"must be > 0, got {self.loops}")
        require(self.dt > 0, "dt", f"must be > 0, got {self.dt}")
        require(self.switch_distance > 0, "switch_distance", "must be > 0")
        require(self.max_steps is None or self.max_steps > 0, "max_steps", "must be > 0")


@dataclass
class Trajectory:
    """True poses ``(K + 1, 3)``, controls ``(K, 2)`` (v m/s, omega rad/s), step ``dt`` s."""

    poses: Array
    controls: Array
    dt: float

    @property
    def steps(self) -> int:
        return int(self.controls.shape[0])

    @property
    def times(self) -> Array:
        return np.arange(self.poses.shape[0], dtype=np.float64) * self.dt


def generate(config: TrajectoryConfig) -> Trajectory:
    """The true trajectory of ``config`` (deterministic)."""
    dt = config.dt
    if config.circle is not None:
        r = config.circle.radius
        cx, cy = config.circle.center
        steps = int(round(config.loops * 2 * np.pi * r / (config.speed * dt)))
        if config.max_steps is not None:
            steps = min(steps, config.max_steps)
        controls = np.tile([config.speed, config.speed / r], (steps, 1))
        start = np.array([cx, cy - r, 0.0])
        return _integrate(start, controls, dt)
    wp = np.asarray(config.waypoints, dtype=float)
    heading = np.arctan2(*(wp[1] - wp[0])[::-1])
    pose = np.array([wp[0, 0], wp[0, 1], heading])
    lap_len = float(np.sum(np.hypot(*np.diff(np.vstack([wp, wp[:1]]), axis=0).T)))
    limit = int(3 * config.loops * lap_len / (config.speed * dt)) + 100
    if config.max_steps is not None:
        limit = min(limit, config.max_steps)
    target, laps = 1, 0.0
    max_w = np.deg2rad(config.max_turn_deg)
    pose_list: list[Array] = [pose]
    control_list: list[Array] = []
    n_wp = len(wp)
    for _ in range(limit):
        d = wp[target] - pose[:2]
        if np.hypot(*d) < config.switch_distance:
            target = (target + 1) % n_wp
            laps += 1.0 / n_wp
            if laps >= config.loops - 1e-9:
                break
            d = wp[target] - pose[:2]
        err = geo.wrap_angle(np.arctan2(d[1], d[0]) - pose[2])
        w = float(np.clip(config.turn_gain * err, -max_w, max_w))
        u = np.array([config.speed, w])
        pose = geo.compose(pose, geo.unicycle_increment(u[0], u[1], dt))
        pose_list.append(pose)
        control_list.append(u)
    return Trajectory(np.array(pose_list), np.array(control_list).reshape(-1, 2), dt)


def _integrate(start: Array, controls: Array, dt: float) -> Trajectory:
    poses = np.zeros((controls.shape[0] + 1, 3))
    poses[0] = start
    inc = geo.unicycle_increment(controls[:, 0], controls[:, 1], dt)
    for k in range(controls.shape[0]):
        poses[k + 1] = geo.compose(poses[k], inc[k])
    return Trajectory(poses, controls, dt)
