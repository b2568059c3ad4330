"""Sonar benchmarks: Hough grouping per batch, sonar CML on the corridor against real time,
and the sonar map of the corridor compared with the laser map of the same world.

* ``hough``: one batch = the returns of 20 robot positions (0.1 m apart) of the 24-ring in
  the corridor world of ``scenarios/sonar_corridor.yaml`` (door recesses, pilasters, end
  walls), at positions spread along the corridor, grouped by
  :func:`sensors.extract.hough.hough_group`. Goal: under 20 ms per batch. Wall and thread
  CPU times (the machine is shared).
* ``cml``: ``scenarios/sonar_corridor.yaml`` end to end (simulation + filter), per seed:
  filter time per step (``Cml.step``), total time against the simulated duration (the
  pings run at 10 Hz: faster than real time when the ratio is below 1), robot NEES inside
  the 95 % bound, the wall and corner figures of the sonar map.
* ``laser``: ``scenarios/laser_corridor_same_world.yaml`` (same world and path, a SICK LMS)
  and, per true wall, the angle and offset errors of the sonar and laser lines and the
  difference between the two maps' lines (paper 001, Figs. 13-14).

Run: ``.venv/bin/python benchmarks/bench_sonar.py [--batches 40] [--seeds 1,2,3]
[--skip-cml] [--skip-laser] [--out out/bench_sonar]`` (writes ``sonar.png`` and
``map_laser.png`` of the first seed to ``--out``).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

import features  # noqa: F401  - registers the feature types
from cmlkernel import geometry as geo
from cmlkernel.consistency import chi2_bound
from sensors.extract.hough import HoughConfig, hough_group
from sensors.sim.laser_sensor import geometry_world
from sensors.sim.run import simulate
from sensors.sim.scenario import load_scenario
from sensors.sim.sonar import SonarSimulator
from sensors.sim.sonar_sensor import front_ends, line_errors, sonar_map_summary, true_walls

HERE = Path(__file__).resolve().parent
SONAR = HERE / "scenarios" / "sonar_corridor.yaml"
LASER = HERE / "scenarios" / "laser_corridor_same_world.yaml"


def bench_hough(n_batches: int) -> None:
    sc = load_scenario(SONAR)
    cfg = sc.sensors[0]
    world = geometry_world(sc.world)
    sim = SonarSimulator(cfg.model(), cfg.sim_config())
    hough = HoughConfig(**{**cfg.frontend.hough.__dict__})
    rng = np.random.default_rng(0)
    wall, cpu, sizes, nh = [], [], [], []
    for b in range(n_batches):
        x0 = 1.5 + (26.0 - 2.0) * b / max(n_batches - 1, 1)
        lane = 0.3 if b % 2 == 0 else -0.3
        P, R, pos = [], [], []
        for k in range(20):
            pose = np.array([x0 + 0.1 * k, lane, 0.0 if lane > 0 else np.pi])
            ring = sim.fire(world, pose, 0.0, rng)
            sp = geo.compose(pose, ring.sensors)
            for i in np.flatnonzero(ring.valid):
                P.append(sp[i]), R.append(ring.ranges[i]), pos.append(k)
        P, R, pos = np.array(P), np.array(R), np.array(pos)
        sig = cfg.model().sigma(R)
        hough_group(P, R, cfg.model().beam_width, pos, hough, sigma=sig)  # warm
        t0, c0 = time.perf_counter(), time.thread_time()
        hyps = hough_group(P, R, cfg.model().beam_width, pos, hough, sigma=sig)
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
        sizes.append(R.size)
        nh.append(len(hyps))
    print(f"Hough grouping, {n_batches} batches of 20 positions x 24 transducers "
          f"({np.median(sizes):.0f} valid returns median, {min(sizes)}-{max(sizes)}; "
          f"{np.median(nh):.0f} hypotheses median)")
    print(f"  wall ms: median {np.median(wall):.2f}  p90 {np.percentile(wall, 90):.2f}  "
          f"max {np.max(wall):.2f}")
    print(f"  CPU ms:  median {np.median(cpu):.2f}  p90 {np.percentile(cpu, 90):.2f}")


def _wall_rows(res):
    """Per seen true wall: (line, angle error deg, offset error m) of its best line."""
    s = sonar_map_summary(res)
    return [w for w in s["walls"] if w["seen"]], s


def bench_cml(seeds: list[int], out: Path | None) -> list:
    results = []
    bound = chi2_bound(3, 0.95)
    pooled = []
    print("Sonar CML, scenarios/sonar_corridor.yaml")
    print("| seed | steps | step ms median | step ms p95 | run s | sim s | x real time | "
          "NEES in 95% | walls mapped | max angle err deg | max offset err m | lines | "
          "points | corners mapped | ATE m |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for seed in seeds:
        sc = load_scenario(SONAR)
        sc.seed = seed
        t0 = time.perf_counter()
        res = simulate(sc, record=out is not None and seed == seeds[0])
        run_s = time.perf_counter() - t0
        sim_s = res.times[-1]
        walls, s = _wall_rows(res)
        summ = res.summary()
        n = res.robot_nees[1:]
        n = n[np.isfinite(n)]
        pooled.append(n)
        print(f"| {seed} | {summ['steps']} | {summ['step_ms_median']:.1f} | "
              f"{summ['step_ms_p95']:.1f} | {run_s:.1f} | {sim_s:.0f} | {run_s / sim_s:.2f} | "
              f"{np.mean(n <= bound):.3f} | {s['n_walls_mapped']}/{s['n_walls_seen']} | "
              f"{s['wall_angle_error_max_deg']:.2f} | {s['wall_offset_error_max_m']:.3f} | "
              f"{s['n_line_features']} | {s['n_point_features']} | "
              f"{s['n_corners_mapped']}/{s['n_corners_seen']} | {summ['ate_rmse_m']:.3f} |",
              flush=True)
        if out is not None and seed == seeds[0]:
            from sensors.sonar_outputs import matched_returns, plot_sonar_returns

            out.mkdir(parents=True, exist_ok=True)
            plot_sonar_returns(out / "sonar.png", res.estimate,
                               [r for fe in front_ends(res) for r in fe.rings], res.features,
                               matched_returns(res.cml.record),
                               geometry_world(res.world).segments, title="sonar_corridor")
        results.append(res)
    p = np.concatenate(pooled)
    print(f"  pooled robot NEES inside the 95% bound: {np.mean(p <= bound):.3f} "
          f"of {p.size} steps")
    return results


def bench_laser(sonar_results: list, seeds: list[int], out: Path | None) -> None:
    print("Laser CML on the same world, scenarios/laser_corridor_same_world.yaml, and the")
    print("sonar map against the laser map (per true wall: errors of the best line of each")
    print("map; difference = sonar line - laser line)")
    print("| seed | wall (rho, theta) | sonar angle deg | sonar offset m | laser angle deg | "
          "laser offset m | sonar-laser angle deg | sonar-laser offset m |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    for seed, sres in zip(seeds, sonar_results):
        sc = load_scenario(LASER)
        sc.seed = seed
        t0 = time.perf_counter()
        lres = simulate(sc, record=False)
        lt = time.perf_counter() - t0
        if out is not None and seed == seeds[0]:
            from cmlkernel.outputs import plot_map

            plot_map(out / "map_laser.png", est_traj=lres.estimate,
                     true_traj=lres.trajectory.poses[: lres.times.size],
                     features=lres.features, true_segments=geometry_world(lres.world).segments,
                     title="laser_corridor_same_world")
        slines = [f for f in sres.features if f.ftype == "line"]
        llines = [f for f in lres.features if f.ftype == "line"]
        for ln, _, _ in true_walls(sres.world):
            if not slines or not llines:
                continue
            se = [line_errors(f.x, f.extent, ln) for f in slines]
            le = [line_errors(f.x, f.extent, ln) for f in llines]
            i = int(np.argmin([a + o for a, o, _ in se]))
            j = int(np.argmin([a + o for a, o, _ in le]))
            d = line_errors(slines[i].x, slines[i].extent,
                            _branch(llines[j].x))
            print(f"| {seed} | ({ln[0]:.2f}, {ln[1]:.3f}) | {np.rad2deg(se[i][0]):.2f} | "
                  f"{se[i][1]:.3f} | {np.rad2deg(le[j][0]):.2f} | {le[j][1]:.3f} | "
                  f"{np.rad2deg(d[0]):.2f} | {d[1]:.3f} |")
        ls = lres.summary()
        print(f"  laser run seed {seed}: {ls['steps']} steps, {lt:.1f} s, "
              f"{sum(f.ftype == 'line' for f in lres.features)} lines, "
              f"NEES in 95% {ls['robot_nees_fraction_in_95']:.3f}, ATE {ls['ate_rmse_m']:.3f} m")


def _branch(x: np.ndarray) -> np.ndarray:
    """A mapped line as a true-line argument (rho >= 0)."""
    rho, th = float(x[0]), float(x[1])
    if rho < 0:
        rho, th = -rho, th + np.pi
    return np.array([rho, float(geo.wrap_angle(th))])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", type=int, default=40)
    p.add_argument("--seeds", default="1,2,3")
    p.add_argument("--skip-cml", action="store_true")
    p.add_argument("--skip-laser", action="store_true")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    print(f"load average {os.getloadavg()[0]:.1f} (2 cores)")
    with threadpool_limits(1):
        bench_hough(a.batches)
        if not a.skip_cml:
            res = bench_cml(seeds, a.out)
            if not a.skip_laser:
                bench_laser(res, seeds, a.out)


if __name__ == "__main__":
    main()
