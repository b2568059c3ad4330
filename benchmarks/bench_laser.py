"""Laser front end timings: segment extraction per scan and ray casting per scan.

Worlds: an office of 200 segments (a 40 x 15 m hall, inner walls and 45 boxes) and, as
the worst case for ray casting, 200 random long segments crossing the field of view.
Scans are simulated along a path through the office with the URG-04LX (682 beams) and
the SICK LMS at 0.5 deg (361 beams, 8 m mode), with the models' range noise.

Timed per scan, BLAS on one thread, medians and 90th percentiles:

* ``segments``: clustering + split-and-merge + robust fit + covariances + endpoints
  (:meth:`SegmentExtractor.segments`); goal under 2 ms;
* ``extract``: the same plus building the LINE measurements (validated dataclasses);
* ``front end``: tree detection + segments + measurements (:class:`LaserFrontEnd`);
* ``ray cast``: one scan of the world (:func:`cast_rays`, 682 beams); goal under 5 ms.

Run: ``.venv/bin/python benchmarks/bench_laser.py [--scans 100]``
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from threadpoolctl import threadpool_limits

from sensors.extract.frontend import LaserFrontEnd
from sensors.extract.segments import SegmentExtractor
from sensors.laser import SickLmsConfig, sick_lms, urg04lx
from sensors.sim.geometry_world import GeometryWorld
from sensors.sim.raycast import LaserSimulator, cast_rays


def office(rng: np.random.Generator) -> GeometryWorld:
    """A 40 x 15 m hall (4 segments), 7 inner walls with a door (14), one two-segment
    partition (2) and 45 boxes (180): 200 segments."""
    w = GeometryWorld()
    w.add_polygon("hall", [(0, 0), (40, 0), (40, 15), (0, 15)])
    for i, x in enumerate(range(5, 40, 5)):
        w.add_wall(f"inner{i}a", (x, 0), (x, 6.0))
        w.add_wall(f"inner{i}b", (x, 7.5), (x, 15))
    w.add("partition", np.array([(37.0, 2.0), (39.0, 2.0), (39.0, 4.0)]), "wall")
    i = 0
    while i < 45:  # boxes away from the walls and the robot's path
        cx, cy = rng.uniform(1, 39), rng.uniform(1, 14)
        if min(abs(cx - x) for x in range(0, 41, 5)) < 1.0 or abs(cy - 6.75) < 1.2:
            continue
        h = rng.uniform(0.2, 0.5)
        w.add_polygon(f"box{i}", [(cx - h, cy - h), (cx + h, cy - h), (cx + h, cy + h),
                                  (cx - h, cy + h)])
        i += 1
    assert w.segments.shape[0] == 200
    return w


def path(n: int) -> np.ndarray:
    """Poses along the hall's door line (y = 6.75 m), turning slowly."""
    t = np.linspace(0.0, 1.0, n)
    return np.column_stack([1.0 + 38.0 * t, 6.75 + 0.5 * np.sin(6 * t), 0.6 * np.sin(9 * t)])


def stats(times: list[float]) -> str:
    a = np.asarray(times) * 1e3
    return f"{np.median(a):8.3f} {np.percentile(a, 90):8.3f}"


def time_calls(fn, items, repeat: int) -> tuple[list[float], list[float]]:
    """Per item: the median wall time and the median CPU time of this process over
    ``repeat`` calls (CPU time is what the call costs when the machine is shared)."""
    wall, cpu = [], []
    for item in items:
        w, c = [], []
        for _ in range(repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            fn(item)
            c.append(time.process_time() - c0)
            w.append(time.perf_counter() - t0)
        wall.append(float(np.median(w)))
        cpu.append(float(np.median(c)))
    return wall, cpu


def row(name: str, stage: str, t: tuple[list[float], list[float]], extra: str = "") -> None:
    print(f"{name:<22} {stage:<10} {stats(t[0])} {stats(t[1])} {extra}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=5, help="timings per scan (median kept)")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    world = office(rng)
    poses = path(args.scans)
    print(f"world: {world.segments.shape[0]} segments; {args.scans} scans; "
          f"load average {os.getloadavg()[0]:.1f}")
    with threadpool_limits(1):
        print(f"{'':<33} {'wall time':^17} {'CPU time':^17}")
        print(f"{'scanner':<22} {'stage':<10} {'median ms':>8} {'p90 ms':>8} {'median ms':>8} "
              f"{'p90 ms':>8} {'segs/scan':>9}")
        for name, model in (("URG-04LX, 682 beams", urg04lx()),
                            ("SICK LMS, 361 beams", sick_lms(SickLmsConfig(resolution_deg=0.5)))):
            sim = LaserSimulator(model)
            scans = [sim.simulate(world, p, 0.0, rng).scan for p in poses]
            ex = SegmentExtractor()
            fe = LaserFrontEnd()
            n_seg = np.mean([len(ex.segments(s)) for s in scans])
            for stage, fn in (("segments", ex.segments), ("extract", ex.extract),
                              ("front end", fe.measurements)):
                row(name, stage, time_calls(fn, scans, args.repeat), f"{n_seg:9.1f}")
        model = urg04lx()
        segs = world.segments
        row("ray cast, office", "682 beams",
            time_calls(lambda p: cast_rays(p[:2], p[2] + model.angles, segs, None,
                                           model.max_range), poses, args.repeat))
        row("ray cast, no range cap", "682 beams",
            time_calls(lambda p: cast_rays(p[:2], p[2] + model.angles, segs), poses,
                       args.repeat))
        rand = rng.uniform(-10, 10, (200, 2, 2))
        row("ray cast, random 200", "682 beams",
            time_calls(lambda p: cast_rays(np.zeros(2), p[2] + model.angles, rand), poses,
                       args.repeat))


if __name__ == "__main__":
    main()
