"""Region maps of scenarios: simulate a laser in a quasi-static world and build the
obstacle-region map (paper 000), along the true trajectory or the one CML estimates with
region features.

A region run reads an ordinary scenario (:class:`sensors.sim.scenario.Scenario`): its
``world`` (walls, pillars, polygons and quasi-static ``changes``), ``trajectory``,
``robot`` noise, ``filter`` (``cml`` mode), ``seed``, its first ``{type: laser, ...}``
sensor and the optional ``regions`` key (:class:`sensors.regions_config.RegionsConfig`,
defaults when absent). Other sensors of the scenario are not simulated.

The pieces are the simulator's: the trajectory (:func:`sensors.sim.trajectory.generate`),
the world and its change schedule as the scenario's laser sensor builds them
(:meth:`sensors.sim.laser_sensor.LaserSensorConfig.make`), its ray-casting simulator, and
the odometry noise (:meth:`sensors.sim.scenario.RobotConfig.odometry`). Random draws come
from the streams :func:`sensors.sim.run.simulate` spawns from ``seed`` (world, motion,
one per sensor), so the laser sees the same noise as in ``cml simulate`` of the scenario
and the two modes of one scenario see the same scans.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError
from cmlkernel.metrics import ate_rmse
from cmlkernel.pipeline import Cml, StepReport
from cmlkernel.runner import Observation, Runner
from cmlkernel.types import Measurement, Motion, Odometry, Velocity
from sensors.extract.regions import region_measurements, within_range
from sensors.laser import Scan
from sensors.regionmap import ChangeRecord, Region, RegionMap
from sensors.regions_config import LandmarkConfig, RegionMode, RegionsConfig
from sensors.sim.geometry_world import GeometryWorld, WorldChange
from sensors.sim.laser_sensor import LaserSensorConfig
from sensors.sim.scenario import Scenario
from sensors.sim.trajectory import Trajectory, generate
from sensors.sim.world import World

Array = NDArray[np.float64]


def laser_sensor(sc: Scenario) -> tuple[int, LaserSensorConfig]:
    """Index and config of the scenario's first laser sensor.

    Raises:
        ConfigError: (key ``sensors``) the scenario has no ``{type: laser, ...}`` sensor.
    """
    for i, s in enumerate(sc.sensors):
        if isinstance(s, LaserSensorConfig):
            return i, s
    types = ", ".join(sorted({str(getattr(s, "type_name", type(s).__name__))
                              for s in sc.sensors})) or "none"
    raise ConfigError("a region map needs a laser sensor ({type: laser, model: ...}); "
                      f"this scenario has {types}", "sensors")


def regions_config(sc: Scenario) -> RegionsConfig:
    """The scenario's ``regions`` key, or the defaults when it has none."""
    return sc.regions if sc.regions is not None else RegionsConfig()


@dataclass
class RegionRun:
    """What a region-map run produced.

    Attributes:
        scenario: the scenario.
        config: its region-map parameters (the ``regions`` key or the defaults).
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

    scenario: Scenario
    config: RegionsConfig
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
            "d_th": self.config.d_th,
            "n_l": self.config.n_l,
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


def region_events(
    sc: Scenario, cfg: RegionsConfig, traj: Trajectory, world: GeometryWorld, schedule: Any,
    sim: Any, laser_rng: np.random.Generator, motion_rng: np.random.Generator,
    applied: list[tuple[int, WorldChange]], measure: bool = True,
) -> Iterator[Motion | Observation]:
    """The event stream of a region run: per step ``k`` (1-based) the world changes due at
    ``k`` (appended to ``applied``), the noisy odometry, then one
    :class:`~cmlkernel.runner.Observation` whose ``data`` is the scan simulated from the
    true pose at the laser's rate (``None`` between scans) and whose measurements are the
    scan's landmark regions (:func:`sensors.extract.regions.region_measurements` of the
    returns within the region map's range, ``measurement_noise_scale`` applied; none
    without ``measure``)."""
    dt = traj.dt
    _, laser = laser_sensor(sc)
    period = max(1, int(round(1.0 / (laser.rate_hz * dt))))
    rmap_range = min(cfg.d_c, sim.model.max_range)
    r_scale2 = sc.measurement_noise_scale**2
    for k in range(traj.steps):
        step = k + 1
        t = step * dt
        applied.extend((step, c) for c in schedule.advance(world, step))
        v, w = traj.controls[k]
        yield sc.robot.odometry(v, w, dt, t, motion_rng)
        scan = None
        meas: list[Measurement] = []
        if step % period == 0:
            scan = sim.simulate(world, traj.poses[step], t, laser_rng).scan
        if scan is not None and measure:
            meas = cfg.landmarks.select(region_measurements(
                within_range(scan, rmap_range), cfg.extraction, cfg.noise))
            if r_scale2 != 1.0:
                meas = [dataclasses.replace(m, R=m.R * r_scale2) for m in meas]
        yield Observation(t, tuple(meas), data=scan)


def run_regions(sc: Scenario, mode: RegionMode | None = None, *,
                progress: bool = False, on_scan: ScanHook | None = None) -> RegionRun:
    """Simulate ``sc`` and build its region map (see :class:`RegionMode`).

    The events come from :func:`region_events`. In ``cml`` mode they drive the filter
    through :class:`cmlkernel.runner.Runner` (the odometry, and at scans the region
    measurements); the region map is updated from each scan at the true (``map``) or
    estimated (``cml``) pose, with the estimate's covariance widening the association
    gates (paper 000, section 3.4).

    Raises:
        ConfigError: the scenario has no laser sensor (key ``sensors``).
    """
    index, laser = laser_sensor(sc)
    cfg = regions_config(sc)
    mode = RegionMode(mode or cfg.mode)
    seq = np.random.SeedSequence(sc.seed)
    world_ss, motion_ss, *sensor_ss = seq.spawn(2 + len(sc.sensors))  # as simulate()
    motion_rng = np.random.default_rng(motion_ss)
    laser_rng = np.random.default_rng(sensor_ss[index])
    sensor = laser.make(World.build(sc.world, np.random.default_rng(world_ss)))
    world, schedule, sim = sensor.world, sensor.schedule, sensor.simulator
    initial = world.segments.copy()
    traj = generate(sc.trajectory)
    dt = traj.dt
    rmap = RegionMap(cfg)
    K = traj.steps
    est = np.zeros((K + 1, 3))
    est[0] = traj.poses[0]
    odo = est.copy()
    applied: list[tuple[int, WorldChange]] = []
    scan_steps: list[int] = []
    cycle: list[float] = []
    events = region_events(sc, cfg, traj, world, schedule, sim, laser_rng, motion_rng, applied,
                           measure=mode is RegionMode.CML)

    def map_scan(step: int, scan: Scan, pose: Array, pose_cov: Array | None) -> None:
        before = {r.id: r for r in rmap.regions()} if on_scan is not None else {}
        t0 = time.perf_counter()
        recs = rmap.update(scan, pose, step=step, pose_cov=pose_cov)
        cycle.append((time.perf_counter() - t0) * 1e3)
        scan_steps.append(step)
        if on_scan is not None:
            on_scan(step, scan, pose, world, rmap, recs, before)

    def dead_reckon(ev: Motion, step: int) -> None:
        assert isinstance(ev, Velocity)
        odo[step] = geo.compose(odo[step - 1], geo.unicycle_increment(ev.v, ev.omega, dt))

    def counted(stream: Iterator[Motion | Observation]) -> Iterator[Motion | Observation]:
        step = 0
        for ev in stream:
            if isinstance(ev, (Odometry, Velocity)):
                step += 1
                dead_reckon(ev, step)
            yield ev

    cml: Cml | None = None
    if mode is RegionMode.CML:
        def on_step(c: Cml, rep: StepReport, ev: Any) -> None:
            est[rep.step] = c.state.robot
            if ev is not None and ev.data is not None:
                map_scan(rep.step, ev.data, est[rep.step], c.state.cov[:3, :3])

        runner = Runner(lambda _: Cml(cfg.filter_config(sc.filter), traj.poses[0], record=False),
                        on_step=on_step, progress="steps" if progress else None,
                        progress_total=K, progress_label=sc.name or "regions")
        runner.run(counted(events))
        cml = runner.cml
    else:
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=K, desc=sc.name or "regions", unit="step", leave=False)
        step = 0
        for ev in counted(events):
            if not isinstance(ev, Observation):
                continue
            step += 1
            est[step] = traj.poses[step]
            if ev.data is not None:
                map_scan(step, ev.data, est[step], None)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
    return RegionRun(sc, cfg, mode, rmap, traj, est, odo, scan_steps, applied, world, initial,
                     np.asarray(cycle), cml)


__all__ = ["LandmarkConfig", "RegionMode", "RegionRun", "RegionsConfig", "ScanHook",
           "laser_sensor", "region_events", "regions_config", "run_regions"]
