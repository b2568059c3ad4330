"""Explore and return (paper 001, section 2): markers, a roadmap and homing on the estimate.

:func:`explore` drives a scenario's ``trajectory`` as the teleoperated exploration (the
operator's commands), with the filter mapping as it goes. While exploring, the robot
drops a free-space *marker* whenever its estimate is more than ``markers.spacing`` from
every marker; a marker is a trajectory state of the filter (a copy of the robot pose
entity, :meth:`cmlkernel.state.State.add_pose_copy`), so it moves with the map as the
filter corrects it. The *roadmap* links markers along the driven path: each time the
nearest marker changes, the previous and the new one are joined (the robot drove between
them, so the link is free space). The first marker is the start pose.

On the ``home`` step the robot plans over the roadmap (Dijkstra on the markers' current
estimates) from the marker nearest its estimate back to the start, and steers marker by
marker with :func:`steer`, a controller fed only the filter's estimate, never the truth.
At the last marker it parks: a slow approach to ``park_tolerance`` (the tightened
tolerance), a turn to the start heading, a pause of ``settle_s`` with the laser still
updating, and a re-approach when the estimate has moved out of tolerance.

Truth enters only the simulation (the true motion, the sensors) and the scoring:
``true_final_error_m`` is the distance from the true final pose to the true start,
``estimated_final_error_m`` the distance the filter believes is left (robot estimate to
the start marker's estimate).
"""

from __future__ import annotations

import heapq
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.consistency import pose_nees
from cmlkernel.errors import CovarianceError
from cmlkernel.pipeline import Cml, MappedFeature, StepReport
from cmlkernel.types import Measurement, Velocity
from sensors.sim.explore_config import ExploreConfig, FloorConfig, HomingConfig
from sensors.sim.people import is_person
from sensors.sim.scenario import Scenario
from sensors.sim.trajectory import generate
from sensors.sim.world import World

Array = NDArray[np.float64]


@unique
class Phase(str, Enum):
    EXPLORE = "explore"
    HOME = "home"
    PARK = "park"
    DONE = "done"


@unique
class ParkStage(str, Enum):
    """Stages of parking on the start marker."""

    APPROACH = "approach"  #: drive to within ``park_tolerance``
    ALIGN = "align"  #: turn on the spot to the start heading
    SETTLE = "settle"  #: stand still while the laser updates, then check again


class Roadmap:
    """Markers (trajectory states of the filter) and the links between them.

    ``markers[i]`` is the state entity id of marker ``i``; ``edges`` holds index pairs.
    """

    def __init__(self, spacing: float):
        self.spacing = spacing
        self.markers: list[int] = []
        self.true_poses: list[Array] = []  #: truth at the drop (scoring and plots only)
        self.edges: set[tuple[int, int]] = set()
        self.current: int | None = None

    def positions(self, cml: Cml) -> Array:
        """Current estimates ``(M, 3)`` of the markers' poses."""
        return np.array([cml.state.x(eid) for eid in self.markers]).reshape(-1, 3)

    def nearest(self, cml: Cml, xy: Array) -> tuple[int, float]:
        p = self.positions(cml)
        d = np.hypot(*(p[:, :2] - xy[:2]).T)
        i = int(np.argmin(d))
        return i, float(d[i])

    def visit(self, cml: Cml, true_pose: Array) -> bool:
        """Drop a marker at the robot's estimate when it is farther than ``spacing`` from
        all, and link the marker the robot is now nearest to; True when one was dropped."""
        robot = cml.state.robot
        if self.markers:
            i, d = self.nearest(cml, robot)
            if d <= self.spacing:
                self._link(i)
                return False
        self.markers.append(cml.state.add_pose_copy(step=cml.step_index, time=cml.time))
        cml.state.entity(self.markers[-1]).info["marker"] = len(self.markers) - 1
        self.true_poses.append(np.asarray(true_pose, dtype=float).copy())
        self._link(len(self.markers) - 1)
        return True

    def _link(self, i: int) -> None:
        if self.current is not None and self.current != i:
            self.edges.add((min(self.current, i), max(self.current, i)))
        self.current = i

    def plan(self, cml: Cml, start: int, goal: int = 0) -> list[int]:
        """Marker indices from ``start`` to ``goal`` over the links, shortest by the
        markers' current estimates (Dijkstra)."""
        p = self.positions(cml)
        adj: dict[int, list[int]] = {i: [] for i in range(len(self.markers))}
        for a, b in self.edges:
            adj[a].append(b)
            adj[b].append(a)
        dist = {start: 0.0}
        prev: dict[int, int] = {}
        heap = [(0.0, start)]
        while heap:
            d, u = heapq.heappop(heap)
            if u == goal:
                break
            if d > dist.get(u, np.inf):
                continue
            for v in adj[u]:
                nd = d + float(np.hypot(*(p[u, :2] - p[v, :2])))
                if nd < dist.get(v, np.inf):
                    dist[v], prev[v] = nd, u
                    heapq.heappush(heap, (nd, v))
        if goal not in dist:
            return [goal]
        path = [goal]
        while path[-1] != start:
            path.append(prev[path[-1]])
        return path[::-1]


def steer(estimate: Array, target: Array, cfg: HomingConfig, approach: bool) -> tuple[float,
                                                                                        float]:
    """Speed (m/s) and turn rate (rad/s) towards ``target`` ``(2,)`` from the estimated
    pose ``estimate`` ``(3,)``: turn on the spot beyond ``turn_in_place_deg``, otherwise
    drive at ``speed`` (``approach``: ``approach_gain * distance``, at least ``min_speed``)
    scaled by the cosine of the heading error."""
    d = np.asarray(target, dtype=float)[:2] - estimate[:2]
    dist = float(np.hypot(*d))
    err = float(geo.wrap_angle(np.arctan2(d[1], d[0]) - estimate[2]))
    w_max = np.deg2rad(cfg.max_turn_deg)
    w = float(np.clip(cfg.turn_gain * err, -w_max, w_max))
    if abs(err) > np.deg2rad(cfg.turn_in_place_deg):
        return 0.0, w
    v = cfg.speed if not approach else float(np.clip(cfg.approach_gain * dist, cfg.min_speed,
                                                     cfg.speed))
    return v * float(np.cos(err)), w


def turn_to(estimate: Array, heading: float, cfg: HomingConfig) -> float:
    """Turn rate (rad/s) towards ``heading`` (rad) from the estimated pose."""
    err = float(geo.wrap_angle(heading - estimate[2]))
    w_max = np.deg2rad(cfg.max_turn_deg)
    return float(np.clip(cfg.turn_gain * err, -w_max, w_max))


class Homing:
    """The return: marker by marker over the roadmap, then parking on the start.

    ``command(cml, dt)`` gives the next ``(v, omega)`` from the filter's estimate and the
    markers' estimates only; ``phase`` tells where it is.
    """

    def __init__(self, roadmap: Roadmap, cfg: HomingConfig, cml: Cml):
        self.roadmap = roadmap
        self.cfg = cfg
        start, _ = roadmap.nearest(cml, cml.state.robot)
        self.plan = roadmap.plan(cml, start, 0)
        self.index = 0
        self.phase = Phase.HOME if len(self.plan) > 1 else Phase.PARK
        self.park_stage = ParkStage.APPROACH
        self.settled = 0.0
        self.retries = 0

    def command(self, cml: Cml, dt: float) -> tuple[float, float]:
        c, est = self.cfg, cml.state.robot
        if self.phase is Phase.HOME:
            target = cml.state.x(self.roadmap.markers[self.plan[self.index]])
            if np.hypot(*(target[:2] - est[:2])) < c.switch_distance:
                self.index += 1
                if self.index >= len(self.plan) - 1:
                    self.phase = Phase.PARK
                else:
                    target = cml.state.x(self.roadmap.markers[self.plan[self.index]])
            if self.phase is Phase.HOME:
                return steer(est, target, c, approach=False)
        if self.phase is not Phase.PARK:
            return 0.0, 0.0
        goal = cml.state.x(self.roadmap.markers[0])
        dist = float(np.hypot(*(goal[:2] - est[:2])))
        if self.park_stage is ParkStage.APPROACH:
            if dist <= c.park_tolerance:
                self.park_stage = ParkStage.ALIGN
            else:
                return steer(est, goal, c, approach=True)
        if self.park_stage is ParkStage.ALIGN:
            if abs(geo.wrap_angle(goal[2] - est[2])) <= np.deg2rad(c.heading_tolerance_deg):
                self.park_stage, self.settled = ParkStage.SETTLE, 0.0
            else:
                return 0.0, turn_to(est, goal[2], c)
        # settle: stand still while the laser keeps updating, then check again
        self.settled += dt
        if self.settled + 1e-9 >= c.settle_s:
            heading_ok = abs(geo.wrap_angle(goal[2] - est[2])) <= 2 * np.deg2rad(
                c.heading_tolerance_deg)
            if (dist <= 2 * c.park_tolerance and heading_ok) or self.retries >= c.retries:
                self.phase = Phase.DONE
            else:
                self.retries += 1
                self.park_stage = (ParkStage.APPROACH if dist > c.park_tolerance
                                   else ParkStage.ALIGN)
        return 0.0, 0.0


def odometry(v: float, w: float, dt: float, t: float, sigma_v: float, sigma_w: float,
             slip: float, slip_assumed: float, noise_scale: float,
             rng: np.random.Generator) -> Velocity:
    """Wheel odometry of one step: true ``(v, w)`` plus Gaussian errors of std
    ``sqrt(sigma^2 + (slip * true)^2)`` per component, with the covariance the filter
    assumes (``slip_assumed``; stds times ``noise_scale``)."""
    true = np.array([v, w])
    base = np.array([sigma_v, sigma_w])
    sig = np.sqrt(base**2 + (slip * true) ** 2)
    n = rng.standard_normal(2) * sig
    assumed = np.sqrt(base**2 + (slip_assumed * true) ** 2) * noise_scale
    return Velocity(v + n[0], w + n[1], dt, np.diag(assumed**2), time=t)


@dataclass
class ExploreResult:
    """Everything an exploration and return produced; arrays per step ``k = 0..K``."""

    scenario: Scenario
    world: World
    times: Array
    truth: Array  #: (K+1, 3)
    estimate: Array  #: (K+1, 3)
    covariance: Array  #: (K+1, 3, 3)
    robot_nees: Array  #: (K+1,)
    phase: list[str]  #: per step k >= 1 (index 0: the start)
    markers: Array  #: (M, 3) final estimates of the markers
    markers_true: Array  #: (M, 3) true poses where they were dropped
    edges: list[tuple[int, int]]
    plan: list[int]
    features: list[MappedFeature]
    homing: dict[str, Any]
    summary: dict[str, Any]
    step_ms: Array
    people_refused_labels: list[int] = field(default_factory=list)


def explore(scenario: Scenario, *, progress: bool = False,
            on_step: Callable[[int, Cml, StepReport, dict[str, Any]], None] | None = None
            ) -> ExploreResult:
    """Explore ``scenario``'s trajectory, then home on the estimate; see the module doc.

    ``on_step(k, cml, report, info)`` runs after each filter step (``info``: ``truth``
    pose, ``phase``, ``roadmap``, ``scans`` of the step's simulated sensors).
    """
    cfg = scenario.explore or ExploreConfig()
    seq = np.random.SeedSequence(scenario.seed)
    world_ss, motion_ss, start_ss, *sensor_ss = seq.spawn(3 + len(scenario.sensors))
    world = World.build(scenario.world, np.random.default_rng(world_ss))
    outbound = generate(scenario.trajectory)
    dt = outbound.dt
    sensors = [c.make(world) for c in scenario.sensors]
    sensor_rngs = [np.random.default_rng(s) for s in sensor_ss]
    periods = [max(1, int(round(1.0 / (c.rate_hz * dt)))) for c in scenario.sensors]
    motion_rng = np.random.default_rng(motion_ss)
    floor: FloorConfig | None = cfg.floor
    robot = scenario.robot
    sigma_w = np.deg2rad(robot.sigma_omega_deg)

    true_pose = outbound.poses[0].copy()
    P0 = scenario.filter.initial_cov()
    # the start is known to the filter only up to its initial covariance
    start_err = np.random.default_rng(start_ss).multivariate_normal(np.zeros(3), P0) \
        if np.any(P0) else np.zeros(3)
    est0 = true_pose + start_err
    est0[2] = geo.wrap_angle(est0[2])
    cml = Cml(scenario.filter, est0, P0, record=False)
    roadmap = Roadmap(cfg.markers.spacing)
    roadmap.visit(cml, true_pose)
    homing: Homing | None = None
    h = cfg.homing
    max_steps = outbound.steps + int(np.ceil(h.max_time_s / dt))

    truth, est, cov, nees, phases, step_ms = [true_pose.copy()], [cml.state.robot.copy()], \
        [cml.state.cov[:3, :3].copy()], [np.nan], [Phase.EXPLORE.value], []
    phase = Phase.EXPLORE
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=outbound.steps, desc=scenario.name or "explore", unit="step",
                   leave=False)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for k in range(max_steps):
        if phase is Phase.EXPLORE and k >= outbound.steps:
            homing = Homing(roadmap, h, cml)  # the "home" step
            phase = homing.phase
        if phase is Phase.EXPLORE:
            v, w = (float(u) for u in outbound.controls[k])
        else:
            assert homing is not None
            v, w = homing.command(cml, dt)
            phase = homing.phase
            if phase is Phase.DONE:
                break
        t = (k + 1) * dt
        slip = floor.slip_at(true_pose) if floor is not None else 0.0
        motion = odometry(v, w, dt, t, robot.sigma_v, sigma_w, slip,
                          floor.mat_slip if floor is not None else 0.0,
                          robot.filter_noise_scale, motion_rng)
        true_pose = geo.compose(true_pose, geo.unicycle_increment(v, w, dt))
        meas: list[Measurement] = []
        for s, per, rng in zip(sensors, periods, sensor_rngs):
            if (k + 1) % per == 0:
                meas.extend(s.observe(true_pose, t, rng, step=k + 1))
        t0 = time.perf_counter()
        rep = cml.step(motion, meas, None, time_s=t)
        step_ms.append((time.perf_counter() - t0) * 1e3)
        if phase is Phase.EXPLORE:
            roadmap.visit(cml, true_pose)
        truth.append(true_pose.copy())
        est.append(cml.state.robot.copy())
        cov.append(cml.state.cov[:3, :3].copy())
        try:
            nees.append(pose_nees(est[-1], cov[-1], true_pose))
        except CovarianceError:
            nees.append(np.nan)
        phases.append(phase.value)
        if on_step is not None:
            on_step(k + 1, cml, rep, {"truth": true_pose, "phase": phase.value,
                                      "roadmap": roadmap, "sensors": sensors})
        if bar is not None and phase is Phase.EXPLORE:
            bar.update(1)
    if bar is not None:
        bar.close()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    fin = getattr(cml.initializer, "finish", None)
    if callable(fin):
        fin()
    return _result(scenario, world, cml, roadmap, homing, np.array(truth), np.array(est),
                   np.array(cov), np.array(nees), phases, np.array(step_ms), dt, wall, cpu)


def _result(scenario: Scenario, world: World, cml: Cml, roadmap: Roadmap,
            homing: Homing | None, truth: Array, est: Array, cov: Array, nees: Array,
            phases: list[str], step_ms: Array, dt: float, wall: float, cpu: float
            ) -> ExploreResult:
    times = np.arange(truth.shape[0], dtype=float) * dt
    start_true = truth[0]
    start_est = cml.state.x(roadmap.markers[0])
    steps_out = sum(p == Phase.EXPLORE.value for p in phases[1:])
    seg = np.hypot(*np.diff(truth[:, :2], axis=0).T)
    features = cml.map()
    refused = list(getattr(cml.initializer, "refused_labels", lambda: [])())
    people_refused = sum(is_person(lab) for lab in refused)
    people_mapped = sum(is_person(f.label) for f in features)
    duration = float(times[-1])
    done = homing is not None and homing.phase is Phase.DONE
    home: dict[str, Any] = {
        "true_final_error_m": float(np.hypot(*(truth[-1, :2] - start_true[:2]))),
        "estimated_final_error_m": float(np.hypot(*(est[-1, :2] - start_est[:2]))),
        "final_heading_error_deg": float(np.rad2deg(abs(geo.wrap_angle(truth[-1, 2]
                                                                       - start_true[2])))),
        "path_length_m": float(seg.sum()),
        "exploration_length_m": float(seg[:steps_out].sum()),
        "return_length_m": float(seg[steps_out:].sum()),
        "duration_s": duration,
        "markers": len(roadmap.markers),
        "roadmap_links": len(roadmap.edges),
        "return_markers": len(homing.plan) if homing is not None else 0,
        "people_refused": int(people_refused),
        "people_mapped": int(people_mapped),
        "parked": bool(done),
        "park_retries": homing.retries if homing is not None else 0,
        "wall_s": wall,
        "cpu_s": cpu,
        "real_time_factor": duration / wall if wall > 0 else float("inf"),
    }
    finite = nees[np.isfinite(nees)]
    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "seed": scenario.seed,
        "steps": int(step_ms.size),
        "n_features_mapped": len(features),
        "robot_nees_mean": float(finite.mean()) if finite.size else float("nan"),
        "step_ms_median": float(np.median(step_ms)) if step_ms.size else 0.0,
        "step_ms_p95": float(np.percentile(step_ms, 95)) if step_ms.size else 0.0,
        "people_refused": int(people_refused),
        "people_mapped": int(people_mapped),
    }
    fn = getattr(cml.initializer, "summary", None)
    if callable(fn):
        summary.update(fn())
    summary["homing"] = home
    return ExploreResult(scenario, world, times, truth, est, cov, nees, phases,
                         roadmap.positions(cml), np.array(roadmap.true_poses).reshape(-1, 3),
                         sorted(roadmap.edges), list(homing.plan) if homing else [],
                         features, home, summary, step_ms,
                         [int(lab) for lab in refused if is_person(lab)])
