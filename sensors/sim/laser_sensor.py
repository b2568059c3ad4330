"""The simulated laser sensor of scenarios: ray casting + the laser front end.

Scenario entry (registered as sensor type ``laser``)::

    sensors:
      - {type: laser, model: urg04lx, rate_hz: 10, sigma_range: 0.01}
      - {type: laser, model: custom, fov_deg: 180, resolution_deg: 0.5,
         min_range: 0.1, max_range: 30, sigma_range: 0.02}
      - {type: laser, model: ladar, l_d: 0.25}

The sensor ray-casts the world's ``walls``, ``pillars`` and ``polygons`` with the scanner
model (:mod:`sensors.laser`), applies the world's quasi-static ``changes`` at their steps,
and turns each scan into line segments and pillar points (:mod:`sensors.extract.frontend`)
labelled with the world objects they came from. Labels follow the world's: wall ``j`` is
``WALL_LABEL_BASE + j``, then polygon edges and pillars in order.

It also provides the truth of line features for the ideal-EKF linearization and the
scoring (:func:`true_line`), and the line figures of ``summary.json``
(:func:`line_map_summary`: ``n_line_features``, duplicates, mean endpoint error).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel.config import require
from cmlkernel.errors import ConfigError
from cmlkernel.types import Measurement
from sensors.extract.frontend import LaserFrontEnd, LaserFrontEndConfig
from sensors.extract.segments import SegmentExtractorConfig
from sensors.extract.trees import TreeExtractorConfig
from sensors.laser import ScannerModel, scanner_from_mapping
from sensors.sim.geometry_world import ChangeSchedule, GeometryWorld
from sensors.sim.people import People, people_of
from sensors.sim.raycast import LaserSimConfig, LaserSimulator, SimulatedScan
from sensors.sim.sensors import SensorConfig, SimulatedSensor
from sensors.sim.world import WALL_LABEL_BASE

Array = NDArray[np.float64]

_MODEL_KEYS = ("fov_deg", "resolution_deg", "min_range", "max_range", "l_d", "range_mode",
               "sigma_range", "relative_range")


@SensorConfig.registry.register("laser")
@dataclass
class LaserSensorConfig(SensorConfig):
    """``{type: laser, model, rate_hz, sigma_range, ...}``: a ray-cast laser scanner whose
    scans become line and pillar measurements.

    Attributes:
        model: ``urg04lx``, ``ladar``, ``sick_lms`` or ``custom``.
        sigma_range: range noise floor (m); default: the model's.
        relative_range: relative range noise; default: the model's.
        fov_deg, resolution_deg, min_range, max_range: the geometry of a ``custom``
            scanner (``resolution_deg`` also selects the SICK's 0.5 or 1 deg and the
            LADAR's resolution).
        l_d: the LADAR's offset behind the robot centre (m, paper 000), instead of
            ``mount``.
        range_mode: the SICK's ``8m`` or ``80m``.
        dropout: probability that a beam returns nothing.
        lines: extract line segments.
        trees: detect pillars as point measurements (off by default, see
            :class:`~sensors.extract.frontend.LaserFrontEndConfig`).
        breakpoint_distance: the front end's clustering gap ``D_th`` (m).
    """

    model: str = "urg04lx"
    sigma_range: float | None = None
    relative_range: float | None = None
    fov_deg: float | None = None
    resolution_deg: float | None = None
    min_range: float | None = None
    max_range: float | None = None
    l_d: float | None = None
    range_mode: str | None = None
    dropout: float = 0.0
    lines: bool = True
    trees: bool = False
    breakpoint_distance: float = 0.2

    def __post_init__(self) -> None:
        super().__post_init__()
        require(0.0 <= self.dropout < 1.0, "dropout", f"must be in [0, 1), got {self.dropout}")
        require(self.breakpoint_distance > 0, "breakpoint_distance", "must be > 0")
        self.scanner()  # refuse an impossible scanner now, with the key that is wrong

    def scanner(self) -> ScannerModel:
        """The scanner model this entry describes, mounted at ``mount``."""
        spec: dict[str, Any] = {"model": self.model, "rate_hz": self.rate_hz,
                                "sensor_id": self.name or f"laser_{self.model}"}
        for k in _MODEL_KEYS:
            v = getattr(self, k)
            if v is not None:
                spec[k] = v
        if any(self.mount):
            spec["pose"] = list(self.mount)
        try:
            return scanner_from_mapping(spec, key="")
        except ConfigError as e:
            raise ConfigError(e.message, (e.key or "").lstrip(".") or None) from None

    def make(self, world: object) -> LaserSimSensor:
        register_hooks()
        return LaserSimSensor(self, geometry_world(world), changes(world), people_of(world))


def geometry_world(world: object) -> GeometryWorld:
    """The ray-casting world of a scenario world (its config's walls, pillars, polygons),
    labelled from ``WALL_LABEL_BASE`` so that wall ``j`` has label ``WALL_LABEL_BASE + j``."""
    cfg = getattr(world, "config", world)
    return GeometryWorld.from_mapping(getattr(cfg, "walls", ()), getattr(cfg, "pillars", ()),
                                      getattr(cfg, "polygons", ()), label_base=WALL_LABEL_BASE)


def changes(world: object) -> ChangeSchedule:
    """The scenario world's quasi-static changes."""
    cfg = getattr(world, "config", world)
    return ChangeSchedule.from_mapping(list(getattr(cfg, "changes", ())))


class LaserSimSensor(SimulatedSensor):
    """A laser scanner in a scenario world: ``observe`` ray-casts one sweep at the true pose
    (after the world changes due by ``step``, among the ``people`` where they are at that
    time) and extracts its measurements."""

    def __init__(self, config: LaserSensorConfig, world: GeometryWorld,
                 schedule: ChangeSchedule, people: People | None = None):
        self.config = config
        self.people = people
        self.model = config.scanner()
        self.world = world
        self.schedule = schedule
        self.simulator = LaserSimulator(self.model, LaserSimConfig(dropout=config.dropout))
        self.front_end = LaserFrontEnd(LaserFrontEndConfig(
            lines=config.lines, trees=config.trees,
            segments=SegmentExtractorConfig(breakpoint_distance=config.breakpoint_distance),
            tree=TreeExtractorConfig(breakpoint_distance=config.breakpoint_distance)))
        self.last_scan: SimulatedScan | None = None

    def observe(self, pose: Array, time: float, rng: np.random.Generator,
                step: int = 0) -> list[Measurement]:
        self.schedule.advance(self.world, step)
        if self.people is not None:
            sim = self.simulator.simulate(self.world, pose, time, rng,
                                          self.people.circles(time), self.people.labels)
        else:
            sim = self.simulator.simulate(self.world, pose, time, rng)
        self.last_scan = sim
        return self.front_end.measurements(sim.scan, sim.labels)


# ---- truth and scoring -------------------------------------------------------------------

_TRUTH: dict[int, tuple[object, GeometryWorld]] = {}


def _truth_world(world: object) -> GeometryWorld:
    key = id(world)
    hit = _TRUTH.get(key)
    if hit is None or hit[0] is not world:
        hit = (world, geometry_world(world))
        _TRUTH.clear()  # one scenario world at a time
        _TRUTH[key] = hit
    return hit[1]


def line_of_segment(p: Array, q: Array) -> Array:
    """World line ``(rho >= 0, theta)`` through the segment ``p``-``q``."""
    d = np.asarray(q, float) - np.asarray(p, float)
    n = np.array([-d[1], d[0]]) / np.hypot(*d)
    rho = float(n @ np.asarray(p, float))
    if rho < 0:
        n, rho = -n, -rho
    return np.array([rho, np.arctan2(n[1], n[0])])


def true_line(world: object, label: int) -> Array | None:
    """True ``(rho, theta)`` of the world edge with ``label`` (its initial position)."""
    seg = _truth_world(world).labelled_segments().get(int(label))
    return None if seg is None else line_of_segment(seg[0], seg[1])


def line_map_summary(result: Any) -> dict[str, Any]:
    """Line-map figures of a simulation result for ``summary.json``.

    ``n_line_features``; ``n_line_features_labelled`` (explained by a world edge);
    ``n_line_duplicates`` (line features beyond the first for an edge);
    ``line_endpoint_error_mean_m``: mean distance from each mapped end to the matching end
    of its true edge (walls seen only in part count what was not seen);
    ``line_endpoint_error_seen_mean_m``: the same, only for mapped walls whose extent
    covers at least 90 % of the true length.
    """
    lines = [f for f in result.features if f.ftype == "line"]
    segs = _truth_world(result.world).labelled_segments()
    labels = [f.label for f in lines if f.label is not None and int(f.label) in segs]
    errs, errs_seen = [], []
    for f in lines:
        if f.label is None or int(f.label) not in segs or f.extent is None:
            continue
        t = segs[int(f.label)]
        e = np.asarray(f.extent, dtype=float)
        d1 = np.hypot(*(e - t).T).mean()
        d2 = np.hypot(*(e - t[::-1]).T).mean()
        err = float(min(d1, d2))
        errs.append(err)
        if np.hypot(*(e[1] - e[0])) >= 0.9 * np.hypot(*(t[1] - t[0])):
            errs_seen.append(err)
    return {
        "n_line_features": len(lines),
        "n_line_features_labelled": len(labels),
        "n_line_duplicates": len(labels) - len(set(labels)),
        "line_endpoint_error_mean_m": float(np.mean(errs)) if errs else float("nan"),
        "line_endpoint_error_seen_mean_m": float(np.mean(errs_seen)) if errs_seen
        else float("nan"),
    }


def _post_run(result: Any, out: Any, args: Any) -> dict[str, Any]:
    """``cml simulate`` hook: the line figures when the run mapped lines."""
    if not any(f.ftype == "line" for f in result.features):
        return {}
    return line_map_summary(result)


def register_hooks() -> None:
    """Register the line truth (ideal linearization, scoring) and the ``cml simulate``
    summary hook; idempotent. Done when a laser sensor is made, because the modules that
    hold the registries import the scenario schema, which imports this module."""
    from sensors.sim import command, run

    run.TRUE_FEATURES.setdefault("line", true_line)
    if _post_run not in command.POST_RUN_HOOKS:
        command.POST_RUN_HOOKS.append(_post_run)
