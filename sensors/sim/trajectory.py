"""True robot trajectories: a waypoint loop, a circle or a family of
:mod:`sensors.sim.generator` (rectangle, lawnmower, figure eight), driven by unicycle
controls.

The true motion integrates exact constant-``(v, omega)`` arcs
(:func:`cmlkernel.geometry.unicycle_increment`) over each step, so a filter fed the
measured speeds with the right noise has exactly the process model of the truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import require
from sensors.sim.generator import FigureEightConfig, LawnmowerConfig, RectangleConfig

Array = NDArray[np.float64]


@dataclass
class CircleConfig:
    radius: float
    center: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        require(self.radius > 0, "radius", f"must be > 0, got {self.radius}")


#: the trajectory keys of which exactly one is given
SHAPES = ("waypoints", "circle", "rectangle", "lawnmower", "figure_eight")


@dataclass
class TrajectoryConfig:
    """The scenario's ``trajectory`` key: exactly one of ``waypoints`` (a closed loop
    through them), ``circle``, ``rectangle``, ``lawnmower`` or ``figure_eight``; ``speed``
    (m/s), ``loops``, ``dt`` (s) per step. Waypoint following uses a proportional heading
    controller with gain ``turn_gain`` (1/s) and at most ``max_turn_deg`` (deg/s); a
    waypoint counts as reached within ``switch_distance`` (m)."""

    waypoints: list[tuple[float, float]] | None = None
    circle: CircleConfig | None = None
    rectangle: RectangleConfig | None = None
    lawnmower: LawnmowerConfig | None = None
    figure_eight: FigureEightConfig | None = None
    speed: float = 1.0
    loops: float = 1.0
    dt: float = 0.1
    turn_gain: float = 2.0
    max_turn_deg: float = 60.0
    switch_distance: float = 1.0
    max_steps: int | None = None

    def __post_init__(self) -> None:
        given = [k for k in SHAPES if getattr(self, k) is not None]
        require(len(given) == 1, "waypoints",
                f"give exactly one of {', '.join(SHAPES)}; got {', '.join(given) or 'none'}")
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


def first_lap(trajectory: Trajectory, config: TrajectoryConfig) -> Array:
    """Positions ``(P, 2)`` of the first of ``config.loops`` laps (the whole path when
    there is at most one)."""
    n = trajectory.poses.shape[0]
    if config.loops > 1:
        n = min(n, int(math.ceil(n / config.loops)) + 1)
    return trajectory.poses[:n, :2]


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
    if config.figure_eight is not None:
        controls = config.figure_eight.controls(config.speed, config.loops, dt)
        if config.max_steps is not None:
            controls = controls[: config.max_steps]
        cx, cy = config.figure_eight.center
        return _integrate(np.array([cx, cy, 0.0]), controls, dt)
    if config.rectangle is not None:
        wp = np.asarray(config.rectangle.waypoints(), dtype=float)
    elif config.lawnmower is not None:
        wp = np.asarray(config.lawnmower.waypoints(), dtype=float)
    else:
        wp = np.asarray(config.waypoints, dtype=float)
    heading = np.arctan2(*(wp[1] - wp[0])[::-1])
    pose = np.array([wp[0, 0], wp[0, 1], heading])
    lap_len = float(np.sum(np.hypot(*np.diff(np.vstack([wp, wp[:1]]), axis=0).T)))
    limit = int(3 * config.loops * lap_len / (config.speed * dt)) + 100
    if config.max_steps is not None:
        limit = min(limit, config.max_steps)
    target, laps = 1, 0.0
    max_w = np.deg2rad(config.max_turn_deg)
    # a long step (dt up to 1 s) must not turn past the target heading: gain * dt <= 1
    gain = min(config.turn_gain, 1.0 / dt)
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
        w = float(np.clip(gain * err, -max_w, max_w))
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
