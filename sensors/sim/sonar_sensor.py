"""The simulated sonar ring of scenarios, and sonar CML in ``cml simulate``.

Scenario entry (registered as sensor type ``sonar_ring``)::

    sensors:
      - {type: sonar_ring, count: 24, beam_width_deg: 30, min_range: 0.15,
         max_range: 10.7, sigma_range_frac: 0.01, rate_hz: 10,
         incidence_tol_deg: 5, multipath_rate: 0.02, radius: 0.25,
         frontend: {every: 5, hough: {batch_positions: 20}}}
    filter: {association: jcbb, initialization: delayed,
             association_options: {unique_features: false}}

The ring fires in the world's ``walls``, ``pillars`` and ``polygons`` (the laser's
ray-casting world, :func:`sensors.sim.laser_sensor.geometry_world`, with its changes) with
the specular model of :mod:`sensors.sim.sonar`; its returns become range-only
measurements labelled with what produced them (wall edges ``WALL_LABEL_BASE + j`` and the
following edges, corners and edges ``VERTEX_LABEL_BASE + i``, None for multipath) through
the sonar front end (:mod:`sensors.extract.sonar_frontend`), the sensor's stage of the
pipeline (:meth:`SonarRingSensor.stage`, given to ``Cml`` at construction): it reviews
the association, removes what the path rules out and groups returns into candidates.

It also gives the truth of corner and edge points (:func:`true_vertex`, registered with
the point truth for scoring and the ideal linearization) and the sonar figures of
``summary.json`` and ``sonar.png`` (:func:`sonar_map_summary`, the ``cml simulate`` hook).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import require
from cmlkernel.types import Measurement
from sensors.extract.sonar_frontend import SonarFrontEnd, SonarFrontEndConfig
from sensors.sim.geometry_world import ChangeSchedule, GeometryWorld
from sensors.sim.laser_sensor import changes, geometry_world, line_of_segment, true_line
from sensors.sim.sensors import SensorConfig, SimulatedSensor
from sensors.sim.sonar import VERTEX_LABEL_BASE, SonarSimConfig, SonarSimulator, world_vertices
from sensors.sonar import SonarRing, SonarRingModel

Array = NDArray[np.float64]


@SensorConfig.registry.register("sonar_ring")
@dataclass
class SonarRingSensorConfig(SensorConfig):
    """``{type: sonar_ring, count, beam_width_deg, min_range, max_range, sigma_range_frac,
    rate_hz, incidence_tol_deg, multipath_rate, radius, ...}``: a Polaroid-style ring.

    Attributes:
        count: transducers (24 on a B21, 8 or 16 on a Pioneer).
        radius: radius of the ring around the robot centre (m).
        beam_width_deg: full beam width (deg).
        min_range: shortest reading (m); shorter ones are no returns.
        max_range: longest reading (m); readings at or beyond it are no returns.
        sigma_range_frac: range noise as a fraction of the reading.
        sigma_range_min: floor of the range noise (m).
        first_angle_deg: heading of transducer 0 on the robot (deg).
        clockwise: transducers numbered clockwise.
        incidence_tol_deg: a wall answers when some ray of the beam meets it within this
            angle of normal incidence (deg).
        multipath_rate: probability of a spurious long echo when nothing answers.
        vertices_answer: corners and wall ends answer as points.
        frontend: the sonar front end (:class:`SonarFrontEndConfig`).
    """

    rate_hz: float = 10.0
    count: int = 24
    radius: float = 0.25
    beam_width_deg: float = 30.0
    min_range: float = 0.15
    max_range: float = 10.7
    sigma_range_frac: float = 0.01
    sigma_range_min: float = 0.005
    first_angle_deg: float = 0.0
    clockwise: bool = False
    incidence_tol_deg: float = 5.0
    multipath_rate: float = 0.0
    vertices_answer: bool = True
    frontend: SonarFrontEndConfig = field(default_factory=SonarFrontEndConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        require(isinstance(self.count, int) and self.count >= 1, "count",
                f"must be an integer >= 1, got {self.count!r}")
        self.model()  # refuse an impossible ring now, with the key that is wrong
        self.sim_config()

    def model(self) -> SonarRingModel:
        """The ring model of this entry (transducer poses relative to ``mount``)."""
        # the ring keys of this entry are the model's fields, by name
        return SonarRingModel(**{f.name: getattr(self, f.name)
                                 for f in fields(SonarRingModel)})

    def sim_config(self) -> SonarSimConfig:
        return SonarSimConfig(incidence_tol_deg=self.incidence_tol_deg,
                              multipath_rate=self.multipath_rate,
                              vertices_answer=self.vertices_answer)

    def make(self, world: object) -> SonarRingSensor:
        register_hooks()
        return SonarRingSensor(self, geometry_world(world), changes(world))


class SonarRingSensor(SimulatedSensor):
    """A sonar ring in a scenario world: ``observe`` fires the ring at the true pose
    (after the world changes due by ``step``) and returns the range measurements; its
    :attr:`front_end` takes part in the pipeline (:meth:`stage`)."""

    def __init__(self, config: SonarRingSensorConfig, world: GeometryWorld,
                 schedule: ChangeSchedule):
        self.config = config
        self.model = config.model()
        self.world = world
        self.schedule = schedule
        self.simulator = SonarSimulator(self.model, config.sim_config())
        self.mount = np.asarray(config.mount, dtype=float)
        self.sensor_id = config.name or "sonar"
        self.front_end = SonarFrontEnd(self.model, config.frontend, self.sensor_id)
        self._mounts = geo.compose(self.mount, self.model.poses())

    def observe(self, pose: Array, time: float, rng: np.random.Generator,
                step: int = 0) -> list[Measurement]:
        self.schedule.advance(self.world, step)
        base = geo.compose(np.asarray(pose, dtype=float), self.mount)
        ring = self.simulator.fire(self.world, base, time, rng, self.sensor_id)
        ring = SonarRing(ring.time, ring.ranges, ring.valid, self._mounts, ring.beam_width,
                         self.sensor_id, ring.labels)
        return self.front_end.measurements(ring, step)

    def stage(self) -> SonarFrontEnd:
        """The sonar front end, a stage of the pipeline (``Cml(..., front_ends=...)``)."""
        return self.front_end


# ---- truth and scoring -------------------------------------------------------------------

_VERTICES: dict[int, tuple[object, Array]] = {}


def vertices(world: object) -> Array:
    """The corners and wall ends ``(v, 2)`` that answer as points in a scenario world, in
    the simulator's order (label ``VERTEX_LABEL_BASE + i``), at their initial positions."""
    key = id(world)
    hit = _VERTICES.get(key)
    if hit is None or hit[0] is not world:
        hit = (world, world_vertices(geometry_world(world).segments,
                                     SonarSimConfig().corner_min_angle_deg))
        _VERTICES.clear()  # one scenario world at a time
        _VERTICES[key] = hit
    return hit[1]


def true_vertex(world: object, label: int) -> Array | None:
    """True position of the corner or edge with ``label`` (None for other labels)."""
    i = int(label) - VERTEX_LABEL_BASE
    v = vertices(world)
    return v[i] if 0 <= i < v.shape[0] else None


def _point_truth(previous: Any) -> Any:
    def true_point(world: object, label: int) -> Array | None:
        if int(label) >= VERTEX_LABEL_BASE:
            return true_vertex(world, label)
        return previous(world, label) if previous is not None else None

    true_point.sonar_vertices = True  # type: ignore[attr-defined]
    return true_point


def front_ends(result: Any) -> list[SonarFrontEnd]:
    """The sonar front ends of a simulation result's pipeline, in the order they run."""
    cml = getattr(result, "cml", None)
    return [fe for fe in getattr(cml, "front_ends", ()) if isinstance(fe, SonarFrontEnd)]


def true_walls(world: object, min_length: float = 1.0) -> list[tuple[Array, Array, list[int]]]:
    """The distinct true wall lines of a world: ``(line (rho, theta), end points (2, 2) of
    the span of its collinear edges, edge labels)`` for edges at least ``min_length`` long
    (m); collinear edges (a wall broken by doors) are one line."""
    gw = geometry_world(world)
    out: list[tuple[Array, Array, list[int]]] = []
    for seg, lab in zip(gw.segments, gw.segment_labels, strict=True):
        if np.hypot(*(seg[1] - seg[0])) < min_length:
            continue
        ln = line_of_segment(seg[0], seg[1])
        for k, (other, span, labs) in enumerate(out):
            if abs(other[0] - ln[0]) < 1e-3 and abs(geo.wrap_angle(other[1] - ln[1])) < 1e-4:
                pts = np.vstack([span, seg])
                a = pts @ np.array([-np.sin(ln[1]), np.cos(ln[1])])
                out[k] = (other, pts[[int(np.argmin(a)), int(np.argmax(a))]], labs + [int(lab)])
                break
        else:
            out.append((ln, seg.copy(), [int(lab)]))
    return out


def line_errors(x: Array, extent: Array | None, line: Array) -> tuple[float, float, float]:
    """Errors of a mapped line ``x = (rho, theta)`` against a true ``line`` (world frame):
    the angle error (rad), the offset error ``|rho - rho_true|`` (m, the lines' distances
    from the map origin, with both normals in the same branch) and the distance (m) from
    the middle of the mapped wall (its extent, or the foot of its perpendicular) to the
    true line (which also carries the angle error times the distance from the origin)."""
    rho, th = float(x[0]), float(x[1])
    d = float(geo.wrap_angle(th - line[1]))
    if abs(d) > np.pi / 2:  # the same line with the opposite normal
        rho, th, d = -rho, th + np.pi, float(geo.wrap_angle(d + np.pi))
    mid = (np.asarray(extent, dtype=float).mean(axis=0) if extent is not None
           else rho * np.array([np.cos(th), np.sin(th)]))
    mid_off = abs(float(mid @ np.array([np.cos(line[1]), np.sin(line[1])])) - float(line[0]))
    return abs(d), abs(rho - float(line[0])), mid_off


def sonar_map_summary(result: Any, angle_tol_deg: float = 2.0, offset_tol: float = 0.05,
                      min_returns: int | None = None) -> dict[str, Any]:
    """Sonar-map figures of a simulation result.

    A true wall (a distinct line of edges at least 1 m long) counts as *seen* when at
    least ``min_returns`` returns came from it (default: the Hough line vote threshold),
    and as *mapped* when some line feature is within ``angle_tol_deg`` and ``offset_tol``
    of it in angle and offset (:func:`line_errors`). Corners and edges seen by at least
    the point vote threshold count as mapped when a point feature lies within 0.1 m.

    Returns:
        ``n_line_features``, ``n_point_features``, ``n_walls_seen``, ``n_walls_mapped``,
        ``wall_angle_error_max_deg``, ``wall_offset_error_max_m`` and
        ``wall_mid_offset_error_max_m`` over the seen walls (their best line),
        ``n_line_features_unmatched`` (no true wall within 5 deg and 0.3 m),
        ``n_line_duplicates`` (extra lines within the tolerances of one wall),
        ``n_corners_seen``, ``n_corners_mapped``, per-wall ``walls``, and the front end's
        figures.
    """
    feats = result.features
    lines = [f for f in feats if f.ftype == "line"]
    points = [f for f in feats if f.ftype == "point"]
    fes = front_ends(result)
    hough = fes[0].config.hough if fes else None
    need_l = min_returns if min_returns is not None else (hough.line_votes if hough else 8)
    need_p = min_returns if min_returns is not None else (hough.point_votes if hough else 6)
    counts: dict[int, int] = {}
    for fe in fes:
        for ring in fe.rings:
            for lab in ring.labels:
                if lab is not None:
                    counts[int(lab)] = counts.get(int(lab), 0) + 1
    tol = np.deg2rad(angle_tol_deg)
    walls = []
    claimed: set[int] = set()
    for ln, _, labs in true_walls(result.world):
        seen = sum(counts.get(lab, 0) for lab in labs)
        errs = [line_errors(f.x, f.extent, ln) for f in lines]
        good = [k for k, (a, o, _) in enumerate(errs) if a < tol and o < offset_tol]
        best = min(range(len(errs)), key=lambda k: errs[k][1] + errs[k][0]) if errs else None
        walls.append({
            "line": ln.tolist(), "returns": seen, "seen": seen >= need_l,
            "mapped": bool(good), "n_matching_lines": len(good),
            "angle_error_deg": float(np.rad2deg(errs[best][0])) if best is not None else None,
            "offset_error_m": errs[best][1] if best is not None else None,
            "mid_offset_error_m": errs[best][2] if best is not None else None,
        })
        claimed.update(k for k, (a, _, o) in enumerate(errs) if a < np.deg2rad(5) and o < 0.3)
    seen_w = [w for w in walls if w["seen"]]
    verts = vertices(result.world)
    n_c_seen = n_c_mapped = 0
    P = np.array([f.x for f in points]).reshape(-1, 2)
    for i, v in enumerate(verts):
        if counts.get(VERTEX_LABEL_BASE + i, 0) < need_p:
            continue
        n_c_seen += 1
        if P.size and float(np.min(np.hypot(*(P - v).T))) < 0.1:
            n_c_mapped += 1
    out: dict[str, Any] = {
        "n_line_features": len(lines),
        "n_point_features": len(points),
        "n_walls_seen": len(seen_w),
        "n_walls_mapped": sum(w["mapped"] for w in seen_w),
        "wall_angle_error_max_deg": max((w["angle_error_deg"] for w in seen_w
                                         if w["angle_error_deg"] is not None), default=None),
        "wall_offset_error_max_m": max((w["offset_error_m"] for w in seen_w
                                        if w["offset_error_m"] is not None), default=None),
        "wall_mid_offset_error_max_m": max((w["mid_offset_error_m"] for w in seen_w
                                            if w["mid_offset_error_m"] is not None),
                                           default=None),
        "n_line_features_unmatched": len(lines) - len(claimed),
        "n_line_duplicates": sum(max(w["n_matching_lines"] - 1, 0) for w in walls),
        "n_corners_seen": n_c_seen,
        "n_corners_mapped": n_c_mapped,
        "walls": walls,
    }
    for fe in fes:
        out.update(fe.summary())
    return out


def _post_run(result: Any, out: Any, args: Any) -> dict[str, Any]:
    """``cml simulate`` hook: ``sonar.png`` and the sonar figures when a sonar ring ran."""
    fes = front_ends(result)
    if not fes:
        return {}
    if not getattr(args, "no_plot", False):
        from sensors.sonar_outputs import matched_returns, plot_sonar_returns

        record = getattr(result.cml, "record", None)
        plot_sonar_returns(out / "sonar.png", result.estimate,
                           [r for fe in fes for r in fe.rings], result.features,
                           matched_returns(record),
                           geometry_world(result.world).segments,
                           title=result.scenario.name or "sonar")
    summary = sonar_map_summary(result)
    summary.pop("walls")
    return summary


def register_hooks() -> None:
    """Register the corner/edge truth (with the point truth), the line truth and the
    ``cml simulate`` hook; idempotent. Done when a ring is made, because the modules that
    hold the registries import the scenario schema, which imports this module."""
    from sensors.sim import command, run

    if not getattr(run.TRUE_FEATURES.get("point"), "sonar_vertices", False):
        run.TRUE_FEATURES["point"] = _point_truth(run.TRUE_FEATURES.get("point"))
    run.TRUE_FEATURES.setdefault("line", true_line)
    if _post_run not in command.POST_RUN_HOOKS:
        command.POST_RUN_HOOKS.append(_post_run)
