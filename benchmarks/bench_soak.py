"""Soak: 10^5 filter steps in one run; memory and step time must stay flat.

Usage::

    .venv/bin/python benchmarks/bench_soak.py [--steps 100000] [--block 10000]
        [--association known|nn|jcbb] [--check-health] [--out out/bench_soak.json]

A robot circles a 20-landmark field (radius 10 m, 1 m/s, dt 0.1 s: 628 steps a lap,
about 160 laps) with a range-bearing sensor at every step; the filter
(:class:`cmlkernel.pipeline.Cml`, no run record: a record grows with the run by design)
maps the landmarks in the first lap and then re-observes them for the rest of the run.
Every block of ``--block`` steps the script prints the resident memory (RSS, from
``/proc/self/statm``), the Python heap in use (with ``--trace-heap``) and the median and
95th percentile step time, wall (``perf_counter``) and CPU (``process_time``); at the end,
the slowest block's median as a ratio to the first block's, and the last block's median
CPU step time as a ratio to the covariance-update floor measured in the same run
(``scipy.linalg.blas.dsyrk`` in place on the lower triangle of a state-sized matrix with
one update's rank). BLAS is pinned to one thread.

Flat means: RSS of the last block within 5 % (or 2 MB) of the second block's, step time
medians of every block within 25 % of the first block's. The script exits 1 when not.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.linalg import blas
from threadpoolctl import threadpool_limits

import features  # noqa: F401  - registers the built-in feature types
from cmlkernel.outputs import write_json
from cmlkernel.pipeline import Cml, FilterConfig
from sensors.sim.scenario import scenario_from_mapping
from sensors.sim.trajectory import generate
from sensors.sim.world import World


def scenario(steps: int, association: str, check_health: bool):  # noqa: ANN201
    ring = [[12 * math.cos(a), 12 * math.sin(a)] for a in np.linspace(0, 2 * math.pi, 11)[:-1]]
    inner = [[7 * math.cos(a), 7 * math.sin(a)] for a in np.linspace(0.3, 2 * math.pi + 0.3,
                                                                     11)[:-1]]
    return scenario_from_mapping({
        "name": "soak", "seed": 7,
        "world": {"landmarks": ring + inner},
        "trajectory": {"circle": {"radius": 10.0}, "speed": 1.0, "dt": 0.1,
                       "loops": steps * 0.1 / (2 * math.pi * 10) + 1, "max_steps": steps},
        "robot": {"sigma_v": 0.02, "sigma_omega_deg": 0.5},
        "sensors": [{"type": "range_bearing", "max_range": 8.0, "fov_deg": 360,
                     "rate_hz": 10, "sigma_range": 0.05, "sigma_bearing_deg": 0.5}],
        "filter": {"association": association, "check_health": check_health},
    })


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def dsyrk_floor_ms(n: int, k: int, repeats: int = 200) -> float:
    """Median time (ms, CPU) of ``C -= A A^T`` on the lower triangle of ``(n, n)``, rank
    ``k``, in place: the least a covariance update of that size costs."""
    rng = np.random.default_rng(0)
    C = np.asfortranarray(np.eye(n))
    A = np.asfortranarray(rng.standard_normal((n, k)))
    times = []
    for _ in range(repeats):
        c0 = time.process_time()
        blas.dsyrk(-1.0, A, beta=1.0, c=C, lower=1, overwrite_c=1)
        times.append(time.process_time() - c0)
    return 1e3 * float(np.median(times))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--block", type=int, default=10_000)
    ap.add_argument("--association", default="known")
    ap.add_argument("--check-health", action="store_true")
    ap.add_argument("--trace-heap", action="store_true",
                    help="also trace the Python heap (tracemalloc; slows every step)")
    ap.add_argument("--out", type=Path, default=Path("out/bench_soak.json"))
    args = ap.parse_args()
    import tracemalloc

    sc = scenario(args.steps, args.association, args.check_health)
    seq = np.random.SeedSequence(sc.seed)
    world_ss, motion_ss, sensor_ss = seq.spawn(3)
    world = World.build(sc.world, np.random.default_rng(world_ss))
    traj = generate(sc.trajectory)
    sensor = sc.sensors[0].make(world)
    motion_rng, sensor_rng = np.random.default_rng(motion_ss), np.random.default_rng(sensor_ss)
    cml = Cml(sc.filter, traj.poses[0], record=False)
    assert isinstance(cml.config, FilterConfig)
    dt = traj.dt
    rows = []
    wall, cpu = np.zeros(args.block), np.zeros(args.block)
    ranks = np.zeros(args.block, dtype=np.int64)  # per block: the script holds no per-step list
    if args.trace_heap:
        tracemalloc.start(1)
    with threadpool_limits(1):
        for k in range(traj.steps):
            t = (k + 1) * dt
            v, w = traj.controls[k]
            motion = sc.robot.odometry(v, w, dt, t, motion_rng)
            meas = sensor.observe(traj.poses[k + 1], t, sensor_rng, step=k + 1)
            w0, c0 = time.perf_counter(), time.process_time()
            rep = cml.step(motion, meas, time_s=t)
            wall[k % args.block] = time.perf_counter() - w0
            cpu[k % args.block] = time.process_time() - c0
            ranks[k % args.block] = sum(p.measurement.z.size for p in rep.pairings)
            if (k + 1) % args.block == 0:
                heap_mb = (tracemalloc.get_traced_memory()[0] / 2**20 if args.trace_heap
                           else math.nan)
                rows.append({
                    "steps": k + 1, "rss_mb": rss_mb(), "python_heap_mb": heap_mb,
                    "state_size": cml.state.n,
                    "wall_ms_median": 1e3 * float(np.median(wall)),
                    "wall_ms_p95": 1e3 * float(np.percentile(wall, 95)),
                    "cpu_ms_median": 1e3 * float(np.median(cpu)),
                    "cpu_ms_p95": 1e3 * float(np.percentile(cpu, 95)),
                })
                r = rows[-1]
                print(f"steps {r['steps']:>7}  rss {r['rss_mb']:7.1f} MB  heap "
                      f"{heap_mb:6.2f} MB  n {r['state_size']:>3}  step wall median "
                      f"{r['wall_ms_median']:.3f} ms p95 {r['wall_ms_p95']:.3f}  cpu median "
                      f"{r['cpu_ms_median']:.3f} ms p95 {r['cpu_ms_p95']:.3f}", flush=True)
        floor = dsyrk_floor_ms(cml.state.n, max(1, int(np.median(ranks))))
    first, second, last = rows[0], rows[min(1, len(rows) - 1)], rows[-1]
    rss_growth = last["rss_mb"] - second["rss_mb"]
    heap_growth = last["python_heap_mb"] - second["python_heap_mb"]
    time_ratio = max(r["cpu_ms_median"] for r in rows) / first["cpu_ms_median"]
    flat = (rss_growth <= max(2.0, 0.05 * second["rss_mb"]) and not heap_growth > 2.0
            and time_ratio <= 1.25)
    result = {
        "command": " ".join(sys.argv), "steps": traj.steps, "blocks": rows,
        "rss_growth_mb_after_first_block": rss_growth,
        "heap_growth_mb_after_first_block": heap_growth,
        "cpu_median_max_over_first": time_ratio,
        "dsyrk_floor_ms": floor,
        "cpu_median_over_floor_last_block": last["cpu_ms_median"] / floor,
        "flat": flat,
    }
    print(f"RSS growth after the first block {rss_growth:+.2f} MB, heap {heap_growth:+.3f} MB;"
          f" slowest block's median CPU step / first block's = {time_ratio:.3f}; "
          f"last block's median CPU step / dsyrk floor ({floor * 1e3:.1f} us, n = "
          f"{cml.state.n}) = {result['cpu_median_over_floor_last_block']:.0f}; "
          f"{'flat' if flat else 'NOT flat'}")
    write_json(args.out, result)
    return 0 if flat else 1


if __name__ == "__main__":
    sys.exit(main())
