"""Region-map scenarios: simulate a laser in a quasi-static world and build the obstacle-
region map (paper 000), along the true trajectory or the one CML estimates with region
features.

A region scenario file reuses the simulator's ``world`` (walls, pillars, polygons and
``changes``), ``trajectory`` and ``robot`` keys and adds::

    laser: {model: ladar, rate_hz: 5, sigma_range: 0.02, dropout: 0.0}   # any scanner model
    regions: {d_th: 0.20, n_l: 5, d_c: 6.0, gate: {lambda_th: 0.06}}      # RegionMapConfig
    noise: {shape_fraction: 0.1}                                         # RegionNoiseConfig
    filter: {association: nn}                                            # CML mode
    landmarks: {max_lambda1: 0.25, min_points: 5}                        # CML landmarks
    draw: {circle_below: 0.20, length_scale: 1.0}                        # RegionDrawConfig
    mode: map                                                            # or cml

Random draws come from streams spawned from ``seed`` (motion noise, laser), so the two
modes of one scenario see the same scans.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import Enum, unique
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import from_mapping, load
from cmlkernel.errors import ConfigError
from cmlkernel.metrics import ate_rmse
from cmlkernel.pipeline import Cml, FilterConfig
from cmlkernel.types import Velocity
from features.region import RegionDrawConfig
from sensors.extract.regions import RegionNoiseConfig, region_measurements, within_range
from sensors.laser import Scan, ScannerModel, scanner_from_mapping
from sensors.regionmap import ChangeRecord, Region, RegionMap, RegionMapConfig
from sensors.sim.geometry_world import ChangeSchedule, GeometryWorld, WorldChange
from sensors.sim.raycast import LaserSimConfig, LaserSimulator
from sensors.sim.scenario import RobotConfig
from sensors.sim.trajectory import Trajectory, TrajectoryConfig, generate
from sensors.sim.world import WorldConfig

Array = NDArray[np.float64]

#: keys of the ``laser`` mapping that configure the simulation rather than the model
LASER_SIM_KEYS = ("dropout", "noise_scale")


@unique
class RegionMode(str, Enum):
    """Which poses the region map is built from."""

    MAP = "map"  #: the true trajectory (map building alone, as in the paper)
    CML = "cml"  #: the CML estimate with region features in the EKF


@dataclass
class LandmarkConfig:
    """Which clustered regions become EKF measurements in ``cml`` mode.

    The mean of a compact obstacle (a box, a chair, a table leg) stays put as the robot
    moves; the mean of a long wall follows the part of it in view, so walls make poor
    point landmarks and are left to the region map.

    Attributes:
        max_lambda1: largest major principal deviation (m) of a landmark region.
        min_points: fewest points of a landmark region.
    """

    max_lambda1: float = 0.25
    min_points: int = 5

    def __post_init__(self) -> None:
        if not self.max_lambda1 > 0:
            raise ConfigError(f"must be > 0, got {self.max_lambda1}", "max_lambda1")
        if self.min_points < 1:
            raise ConfigError(f"must be >= 1, got {self.min_points}", "min_points")

    def select(self, measurements: list) -> list:
        """The measurements of ``measurements`` that qualify as landmarks."""
        return [m for m in measurements if float(m.attrs["lam"][0]) <= self.max_lambda1
                and int(m.attrs["n"]) >= self.min_points]


def _default_filter() -> FilterConfig:
    return FilterConfig(association="nn")


@dataclass
class RegionScenario:
    """A region-map experiment (the whole scenario file)."""

    trajectory: TrajectoryConfig
    name: str = ""
    seed: int = 1
    world: WorldConfig = field(default_factory=WorldConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    laser: dict[str, Any] = field(default_factory=lambda: {"model": "ladar"})
    regions: RegionMapConfig = field(default_factory=RegionMapConfig)
    noise: RegionNoiseConfig = field(default_factory=RegionNoiseConfig)
    filter: FilterConfig = field(default_factory=_default_filter)
    landmarks: LandmarkConfig = field(default_factory=LandmarkConfig)
    draw: RegionDrawConfig = field(default_factory=RegionDrawConfig)
    mode: RegionMode = RegionMode.MAP

    def __post_init__(self) -> None:
        self.scanner()  # validates the laser keys now, naming the key on error
        self.sim_config()

    def scanner(self) -> ScannerModel:
        """The scanner model of the ``laser`` key."""
        return scanner_from_mapping(self.laser, key="laser", ignore=LASER_SIM_KEYS)

    def sim_config(self) -> LaserSimConfig:
        try:
            return LaserSimConfig(**{k: float(self.laser[k]) for k in LASER_SIM_KEYS
                                     if k in self.laser})
        except ConfigError as e:
            raise ConfigError(e.message, f"laser.{e.key}") from None


def load_region_scenario(path: str | Path) -> RegionScenario:
    """Load and validate a region scenario file (YAML or TOML); errors name file and key."""
    return load(RegionScenario, path)


def region_scenario_from_mapping(data: Mapping[str, Any]) -> RegionScenario:
    return from_mapping(RegionScenario, data)


def build_world(config: WorldConfig) -> tuple[GeometryWorld, ChangeSchedule]:
    """The ray-casting world and its change schedule from the ``world`` key."""
    world = GeometryWorld.from_mapping(config.walls, config.pillars, config.polygons)
    return world, ChangeSchedule.from_mapping(config.changes)


@dataclass
class RegionRun:
    """What a region-map run produced.

    Attributes:
        scenario: the scenario.
        mode: the mode it ran in.
        map: the final region map (its ``changes`` hold the whole change log).
        trajectory: the true trajectory.
        estimate: ``(K + 1, 3)`` poses the map was built from (truth in ``map`` mode).
        odometry: ``(K + 1, 3)`` dead reckoning of the noisy odometry (for comparison).
        scan_steps: steps at which a scan was taken.
        world_changes: ``(step, change)`` applied to the world.
        world: the world at the end (after every change).
        initial_segments: the world's edges ``(m, 2, 2)`` before any change.
        cycle_ms: time of each region-map cycle (clustering + map update, ms).
        cml: the pipeline in ``cml`` mode.
    """

    scenario: RegionScenario
    mode: RegionMode
    map: RegionMap
    trajectory: Trajectory
    estimate: Array
    odometry: Array
    scan_steps: list[int]
    world_changes: list[tuple[int, WorldChange]]
    world: GeometryWorld
    initial_segments: Array
    cycle_ms: Array
    cml: Cml | None = None

    def summary(self) -> dict[str, Any]:
        """Figures for ``summary.json``."""
        kinds: dict[str, int] = {}
        for r in self.map.changes:
            kinds[r.kind.value] = kinds.get(r.kind.value, 0) + 1
        truth = self.trajectory.poses[: self.estimate.shape[0]]
        out: dict[str, Any] = {
            "scenario": self.scenario.name,
            "mode": self.mode.value,
            "seed": self.scenario.seed,
            "scans": len(self.scan_steps),
            "n_regions": len(self.map),
            "changes": kinds,
            "world_changes": [{"step": s, "action": c.action.value, "id": c.id}
                              for s, c in self.world_changes],
            "cycle_ms_median": float(np.median(self.cycle_ms)) if self.cycle_ms.size else 0.0,
            "cycle_ms_p95": float(np.percentile(self.cycle_ms, 95)) if self.cycle_ms.size
            else 0.0,
            "d_th": self.scenario.regions.d_th,
            "n_l": self.scenario.regions.n_l,
        }
        if self.mode is RegionMode.CML:
            out["ate_rmse_m"] = ate_rmse(self.estimate, truth)
            out["ate_rmse_odometry_m"] = ate_rmse(self.odometry, truth)
            out["final_position_error_m"] = float(np.hypot(*(self.estimate[-1, :2]
                                                             - truth[-1, :2])))
            assert self.cml is not None
            out["n_region_features"] = len(self.cml.state.features())
        return out


#: ``on_scan(step, scan, pose, world, region_map, records, before)``: after each map update,
#: with the robot pose used, the world as scanned and the regions just before the update
ScanHook = Callable[[int, Scan, Array, GeometryWorld, RegionMap, list[ChangeRecord],
                     dict[int, Region]], None]


def run_regions(sc: RegionScenario, mode: RegionMode | None = None, *,
                progress: bool = False, on_scan: ScanHook | None = None) -> RegionRun:
    """Simulate ``sc`` and build its region map (see :class:`RegionMode`).

    Every step applies the world changes due, then (at the laser's rate) simulates a scan
    from the true pose; in ``cml`` mode the filter steps with the noisy odometry and, at
    scans, the region measurements of the scan; the region map is updated from each scan
    at the true (``map``) or estimated (``cml``) pose, with the estimate's covariance
    widening the association gates (paper 000, section 3.4).
    """
    mode = RegionMode(mode or sc.mode)
    seq = np.random.SeedSequence(sc.seed)
    motion_ss, laser_ss = seq.spawn(2)
    motion_rng = np.random.default_rng(motion_ss)
    laser_rng = np.random.default_rng(laser_ss)
    world, schedule = build_world(sc.world)
    initial = world.segments.copy()
    traj = generate(sc.trajectory)
    dt = traj.dt
    model = sc.scanner()
    sim = LaserSimulator(model, sc.sim_config())
    period = max(1, int(round(1.0 / (model.rate_hz * dt))))
    rmap = RegionMap(sc.regions)
    rmap_range = min(sc.regions.d_c, model.max_range)
    rc = sc.robot
    sig = np.array([rc.sigma_v, np.deg2rad(rc.sigma_omega_deg)])
    Q = np.diag((sig * rc.filter_noise_scale) ** 2)
    cml = Cml(sc.filter, traj.poses[0], record=False) if mode is RegionMode.CML else None
    K = traj.steps
    est = np.zeros((K + 1, 3))
    est[0] = traj.poses[0]
    odo = est.copy()
    applied: list[tuple[int, WorldChange]] = []
    scan_steps: list[int] = []
    cycle: list[float] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=K, desc=sc.name or "regions", unit="step", leave=False)
    for k in range(K):
        step = k + 1
        t = step * dt
        applied.extend((step, c) for c in schedule.advance(world, step))
        v, w = traj.controls[k]
        n = motion_rng.standard_normal(2) * sig
        odo[step] = geo.compose(odo[k], geo.unicycle_increment(v + n[0], w + n[1], dt))
        scan = None
        if step % period == 0:
            scan = sim.simulate(world, traj.poses[step], t, laser_rng).scan
        if cml is not None:
            meas = sc.landmarks.select(region_measurements(
                within_range(scan, rmap_range), sc.regions.extraction, sc.noise)) if scan else []
            cml.step(Velocity(v + n[0], w + n[1], dt, Q, time=t), meas, time_s=t)
            est[step] = cml.state.robot
        else:
            est[step] = traj.poses[step]
        if scan is not None:
            pose = est[step]
            pose_cov = cml.state.cov[:3, :3] if cml is not None else None
            before = {r.id: r for r in rmap.regions()} if on_scan is not None else {}
            t0 = time.perf_counter()
            recs = rmap.update(scan, pose, step=step, pose_cov=pose_cov)
            cycle.append((time.perf_counter() - t0) * 1e3)
            scan_steps.append(step)
            if on_scan is not None:
                on_scan(step, scan, pose, world, rmap, recs, before)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return RegionRun(sc, mode, rmap, traj, est, odo, scan_steps, applied, world, initial,
                     np.asarray(cycle), cml)
