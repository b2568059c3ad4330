"""Explore and return on the hall scenario (paper 001, section 2), over seeds.

Each seed changes the sensor and odometry noise, the filter's start error (drawn from the
0.35 m initial uncertainty), the crowd (``world.people.seed``) and the floor's mats
(``explore.floor.seed``). Per seed: the true final error (true final pose to the true
start), the error the filter believes is left, the heading error, the path length,
people refused and people mapped, and the time: CPU seconds (``time.process_time``) and
wall seconds of the whole run (simulation included) against the simulated duration
(``real_time_factor`` = simulated s / CPU s; above 1 is faster than real time), and the
median filter step. BLAS is pinned to one thread.

``--vary-world`` also generates a different hall per seed: every pillar moved by up to
0.8 m in x and y, radii 0.25-0.45 m, 6-10 people at 0.5-1.5 m/s (the exploration path
stays; the pillars keep at least 0.7 m off it).

Goals (issue "explore and return"): median true final error under 2 cm and every seed
under 5 cm; no person mapped; faster than real time.

Run: ``.venv/bin/python benchmarks/bench_explore.py [--seeds 1-10] [--vary-world]
[--out out/bench_explore]``
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

import features  # noqa: F401  - registers the feature types
from cmlkernel.outputs import write_json
from sensors.sim.explore import explore
from sensors.sim.scenario import load_scenario

HALL = Path(__file__).resolve().parents[1] / "sensors" / "sim" / "scenarios" / "hall.yaml"


def seeds(spec: str) -> list[int]:
    if "-" in spec:
        a, b = spec.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in spec.split(",")]


def vary_world(sc: object, rng: np.random.Generator) -> None:
    """Move each pillar by up to 0.8 m, draw radii in 0.25-0.45 m and 6-10 people."""
    world = sc.world  # type: ignore[attr-defined]
    world.pillars = [(x + rng.uniform(-0.8, 0.8), y + rng.uniform(-0.8, 0.8),
                      rng.uniform(0.25, 0.45)) for x, y, _ in world.pillars]
    if world.people is not None:
        world.people.count = int(rng.integers(6, 11))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--scenario", type=Path, default=HALL)
    ap.add_argument("--out", type=Path, default=Path("out/bench_explore"))
    ap.add_argument("--vary-world", action="store_true",
                    help="a generated hall per seed (pillars moved, 6-10 people)")
    args = ap.parse_args()
    rows = []
    print(f"{'seed':>4} {'true cm':>8} {'est cm':>7} {'head deg':>8} {'path m':>7} "
          f"{'dur s':>6} {'refused':>7} {'mapped':>6} {'cpu s':>6} {'wall s':>6} "
          f"{'RT(cpu)':>7} {'step ms':>7}")
    for seed in seeds(args.seeds):
        sc = load_scenario(args.scenario)
        sc.seed = seed
        if sc.world.people is not None:
            sc.world.people.seed = 1000 + seed
        if sc.explore is not None and sc.explore.floor is not None:
            sc.explore.floor.seed = 2000 + seed
        if args.vary_world:
            vary_world(sc, np.random.default_rng(3000 + seed))
        with threadpool_limits(limits=1):
            c0, w0 = time.process_time(), time.perf_counter()
            res = explore(sc)
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        h = res.homing
        row = {"seed": seed, **h, "cpu_total_s": cpu, "wall_total_s": wall,
               "real_time_factor_cpu": h["duration_s"] / cpu,
               "step_ms_median": res.summary["step_ms_median"],
               "robot_nees_mean": res.summary["robot_nees_mean"]}
        rows.append(row)
        print(f"{seed:>4} {100 * h['true_final_error_m']:>8.2f} "
              f"{100 * h['estimated_final_error_m']:>7.2f} {h['final_heading_error_deg']:>8.2f} "
              f"{h['path_length_m']:>7.1f} {h['duration_s']:>6.0f} {h['people_refused']:>7} "
              f"{h['people_mapped']:>6} {cpu:>6.1f} {wall:>6.1f} "
              f"{row['real_time_factor_cpu']:>7.1f} {row['step_ms_median']:>7.2f}", flush=True)
    err = np.array([r["true_final_error_m"] for r in rows])
    summary = {
        "seeds": [r["seed"] for r in rows],
        "true_final_error_median_m": float(np.median(err)),
        "true_final_error_max_m": float(err.max()),
        "people_mapped_total": int(sum(r["people_mapped"] for r in rows)),
        "real_time_factor_cpu_min": float(min(r["real_time_factor_cpu"] for r in rows)),
        "all_parked": all(r["parked"] for r in rows),
        "runs": rows,
    }
    write_json(args.out / "bench_explore.json", summary)
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=1))


if __name__ == "__main__":
    main()
