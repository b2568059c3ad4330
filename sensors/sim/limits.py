"""What a scenario asks of the machine, checked before anything runs.

:func:`estimate` computes, from the scenario alone (nothing is generated), the figures
that make a run long or large: the steps (path length / (speed dt), capped by
``max_steps``), the landmarks, the detections one scan can give besides the landmarks
(clutter for point sensors, beams for lasers, transducers for sonar rings) and the runs.
:func:`check_resources` refuses a scenario whose figures exceed the stated limits, with
the figure and the limit in the message (``--force`` goes past them), and refuses a run of
no step at all (that is never valid). :func:`check_changes` refuses world changes naming a
polygon that does not exist at their step, and :func:`check_seed` a negative seed.

The limits are what a workstation runs in minutes to hours and holds in memory:

* :data:`MAX_STEPS` = 10^6 filter steps (the soak benchmark runs 10^5);
* :data:`MAX_LANDMARKS` = 5,000 (a full map's covariance, ``(3 + 2 N)^2`` doubles, is
  800 MB at 5,000);
* :data:`MAX_DETECTIONS_PER_SCAN` = 2,000 besides the landmarks in view (clutter,
  laser beams, sonar transducers);
* :data:`MAX_RUNS` = 10^4 runs of one Monte Carlo sweep (runs x variants).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from cmlkernel.errors import ConfigError, ResourceLimitError

MAX_STEPS = 1_000_000
MAX_LANDMARKS = 5_000
MAX_DETECTIONS_PER_SCAN = 2_000
MAX_RUNS = 10_000

FORCE_HINT = "--force runs it anyway"


@dataclass(frozen=True)
class ResourceEstimate:
    """The figures of a scenario that size a run.

    Attributes:
        steps: filter steps of one run (float: the estimate before rounding).
        steps_formula: how ``steps`` was computed, for messages.
        landmarks: point landmarks of the world.
        detections_per_scan: ``(key, detections)`` of the sensor giving the most per scan.
        runs: runs asked for.
    """

    steps: float
    steps_formula: str
    landmarks: int
    detections_per_scan: tuple[str, float]
    runs: int


def path_length(trajectory: Any) -> float:
    """Length (m) of one lap of the trajectory config: the closed waypoint loop or the
    circle's circumference."""
    if trajectory.circle is not None:
        return 2 * math.pi * float(trajectory.circle.radius)
    wp = [tuple(map(float, p)) for p in trajectory.waypoints or ()]
    return sum(math.dist(a, b) for a, b in zip(wp, wp[1:] + wp[:1]))


def landmark_count(landmarks: Any) -> int:
    """Landmarks of the world's ``landmarks`` key: the list's length, or the most every
    generator form given can draw (a uniform form's ``count`` or ``density`` times its
    area; clusters: ``count`` times the largest ``size``)."""
    if isinstance(landmarks, (list, tuple)):
        return len(landmarks)
    total = 0.0
    for f in dataclasses.fields(landmarks) if dataclasses.is_dataclass(landmarks) else ():
        part = getattr(landmarks, f.name)
        if part is None:
            continue
        n = getattr(part, "n", None)  # a uniform form: count, or density x area
        if isinstance(n, (int, float)):
            total += float(n)
        else:
            size = getattr(part, "size", None)
            most = max(size) if isinstance(size, (list, tuple)) and size else 1
            total += float(getattr(part, "count", 0) or 0) * float(most)
    return int(min(total, 2**62))


def sensor_detections(sensor: Any) -> float:
    """Detections of one scan of ``sensor`` beyond the landmarks it sees (those are bounded
    by :data:`MAX_LANDMARKS`): the clutter mean of point sensors, the beams of lasers, the
    transducers of sonar rings."""
    if hasattr(sensor, "clutter"):
        return float(sensor.clutter)
    if getattr(sensor, "resolution_deg", None):  # lasers: the beams
        fov = sensor.fov_deg if getattr(sensor, "fov_deg", None) else 360.0
        return float(fov) / float(sensor.resolution_deg) + 1
    return float(getattr(sensor, "count", 0) or 0)  # sonar rings: the transducers


def estimate(scenario: Any, runs: int = 1, max_steps: int | None = None) -> ResourceEstimate:
    """The :class:`ResourceEstimate` of ``scenario`` run ``runs`` times, each capped at
    ``max_steps`` steps when given (a command's ``--max-steps``)."""
    tr = scenario.trajectory
    length = path_length(tr)
    steps = tr.loops * length / (tr.speed * tr.dt)
    formula = (f"loops x length / (speed x dt) = {tr.loops:g} x {length:.6g} m / "
               f"({tr.speed:g} m/s x {tr.dt:g} s)")
    if tr.max_steps is not None and steps > tr.max_steps:
        steps, formula = float(tr.max_steps), "trajectory.max_steps"
    if max_steps is not None and steps > max_steps:
        steps, formula = float(max_steps), "--max-steps"
    n = landmark_count(scenario.world.landmarks)
    per_scan = [(f"sensors[{i}]", sensor_detections(s)) for i, s in
                enumerate(scenario.sensors)]
    worst = max(per_scan, key=lambda kv: kv[1], default=("sensors", 0.0))
    return ResourceEstimate(steps, formula, n, worst, runs)


def check_resources(scenario: Any, runs: int = 1, force: bool = False,
                    source: str | None = None, max_steps: int | None = None
                    ) -> ResourceEstimate:
    """Refuse ``scenario`` (run ``runs`` times, each capped at ``max_steps``) above the
    stated limits unless ``force``, and always when a run would have no step.

    Raises:
        ConfigError: no step at all, naming ``source`` and the key.
        ResourceLimitError: a figure above its limit, with the figure, the limit and
            :data:`FORCE_HINT`.
    """
    est = estimate(scenario, runs, max_steps)
    if not est.steps >= 1:
        raise ConfigError(f"a run of 0 steps: {est.steps_formula} = {est.steps:.3g} < 1 "
                          "(a longer path, a lower speed or a smaller dt)", "trajectory",
                          source)
    if force:
        return est
    where = f"{source}: " if source else ""
    checks = [
        ("trajectory", est.steps, MAX_STEPS, f"steps ({est.steps_formula})"),
        ("world.landmarks", est.landmarks, MAX_LANDMARKS, "landmarks"),
        (est.detections_per_scan[0], est.detections_per_scan[1], MAX_DETECTIONS_PER_SCAN,
         "detections per scan (clutter, beams or transducers)"),
        ("--runs", est.runs, MAX_RUNS, "runs"),
    ]
    for key, value, limit, what in checks:
        if value > limit:
            raise ResourceLimitError(f"{where}{key}: about {value:,.0f} {what}, above the "
                                     f"limit of {limit:,}; {FORCE_HINT}")
    return est


def add_force_option(parser: Any) -> None:
    """The ``--force`` option of the commands that check these limits."""
    parser.add_argument("--force", action="store_true",
                        help="run even above the resource limits (steps, landmarks, "
                        "detections per scan, runs)")


def check_runs(runs: int, force: bool = False, key: str = "--runs") -> None:
    """Refuse more than :data:`MAX_RUNS` Monte Carlo runs unless ``force``."""
    if runs > MAX_RUNS and not force:
        raise ResourceLimitError(f"{key}: {runs:,} runs, above the limit of {MAX_RUNS:,}; "
                                 f"{FORCE_HINT}")


def check_seed(seed: int | None, key: str = "--seed") -> None:
    """Refuse a negative seed (random streams are seeded by non-negative integers)."""
    if seed is not None and seed < 0:
        raise ConfigError(f"must be >= 0, got {seed}", key)


def check_changes(polygon_ids: Sequence[str], changes: Sequence[Any]) -> None:
    """Refuse world changes that name no polygon at their step: ``move`` and ``remove``
    need a polygon present then (given in ``polygons`` or added by an earlier change),
    ``add`` a new id. Changes apply in step order (ties in file order).

    Raises:
        ConfigError: keyed ``changes[i].id`` (relative to the world), listing the
            polygons present.
    """
    present = list(polygon_ids)
    order = sorted(range(len(changes)), key=lambda i: changes[i].step)
    for i in order:
        c = changes[i]
        cid = c.polygon.id if c.action == "add" and c.polygon is not None else c.id
        if c.action == "add":
            if cid in present:
                raise ConfigError(f"add: polygon {cid!r} already exists at step {c.step}",
                                  f"changes[{i}].polygon.id")
            present.append(cid)
            continue
        if cid not in present:
            known = ", ".join(map(repr, present)) or "none"
            raise ConfigError(f"{c.action}: no polygon {cid!r} at step {c.step} "
                              f"(polygons then: {known})", f"changes[{i}].id")
        if c.action == "remove":
            present.remove(cid)
