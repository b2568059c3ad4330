"""Smoothing cross-check cost, iSAM2 per-step cost beside the EKF's, and the verdicts on
consistent and deliberately inconsistent runs.

1. Cost: the demo loop (100 landmarks) and the same loop among 500 landmarks are simulated
   once each; the cross-check of the run record is timed ``--repeat`` times (median):
   graph building, batch LM, marginals, residual tests, iSAM2 and the total. From the same
   run, iSAM2's cost per update (update + current pose) is reported beside the EKF's step
   cost at the same steps.
2. Verdicts: the demo loop filtered consistently, with the measurement noise and with the
   odometry noise under-stated 3x (``measurement_noise_scale: 0.333``,
   ``robot.filter_noise_scale: 0.333``), and a harsh variant (heading noise 5 deg/s,
   bearing noise 5 deg, 8 m range, measurement noise under-stated 3x) where the EKF
   diverges.

Run: ``.venv/bin/python benchmarks/bench_smoothing.py`` (``--quick`` skips the 500-landmark
loop and the verdict runs).
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

import features  # noqa: F401  - registers the built-in feature types
from cmlkernel.smoothing import SmoothingConfig, cross_check
from sensors.sim.run import simulate
from sensors.sim.scenario import Scenario, load_scenario

SCENARIO = Path(__file__).parent / "scenarios" / "demo_loop.yaml"
TIMED = ("build_s", "solve_s", "marginals_s", "residual_test_s", "isam2_s", "total_s")


def with_landmarks(sc: Scenario, count: int) -> Scenario:
    out = copy.deepcopy(sc)
    out.name = f"{sc.name}_{count}"
    out.world.landmarks.random.count = count  # type: ignore[union-attr]
    return out


def timed_check(sc: Scenario, repeat: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    res = simulate(sc)
    sim_s = time.perf_counter() - t0
    rec = res.cml.record
    runs = [cross_check(rec, SmoothingConfig(), ekf_step_ms=res.step_ms).figures
            for _ in range(repeat)]
    f = runs[-1]
    row = {k: statistics.median(r[k] for r in runs) for k in TIMED}
    row.update(
        name=sc.name, steps=len(rec.steps), poses=f["poses"], landmarks=f["landmarks"],
        factors=f["odometry_factors"] + f["measurement_factors"] + 1, sim_s=sim_s,
        isam2_ms=statistics.median(r["isam2_update_ms_median"] for r in runs),
        isam2_p95=statistics.median(r["isam2_update_ms_p95"] for r in runs),
        ekf_ms_at=f["ekf_step_ms_median_at_isam2_updates"], ekf_ms=f["ekf_step_ms_median"],
        ekf_p95=float(np.percentile(res.step_ms, 95)), lm_iter=f["lm_iterations"],
        isam2_vs_batch=f["isam2_vs_batch_final_pose_mahalanobis"])
    return row


def verdict(label: str, sc: Scenario) -> dict[str, Any]:
    res = simulate(sc)
    f = cross_check(res.cml.record, SmoothingConfig(isam2=False)).figures
    return {"label": label, "nees": res.summary()["robot_nees_mean"], **f}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="timed cross-checks per run")
    ap.add_argument("--quick", action="store_true", help="demo loop cost only")
    args = ap.parse_args()
    base = load_scenario(SCENARIO)
    with threadpool_limits(1):
        rows = [timed_check(base, args.repeat)]
        if not args.quick:
            rows.append(timed_check(with_landmarks(base, 500), args.repeat))
        print(f"\ncross-check cost (s, median of {args.repeat})")
        print("| run | steps | poses | landmarks | factors | build | LM | marginals | residual "
              "test | iSAM2 | total | LM iters |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['name']} | {r['steps']} | {r['poses']} | {r['landmarks']} | "
                  f"{r['factors']} | {r['build_s']:.2f} | {r['solve_s']:.2f} | "
                  f"{r['marginals_s']:.2f} | {r['residual_test_s']:.2f} | {r['isam2_s']:.2f} | "
                  f"{r['total_s']:.2f} | {r['lm_iter']} |")
        print("\nper-step cost in the same run (ms)")
        print("| run | EKF step, all steps (median / p95) | EKF step at keyframes (median) | "
              "iSAM2 update (median / p95) | iSAM2 vs batch final pose (Mahalanobis) |")
        print("|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['name']} | {r['ekf_ms']:.2f} / {r['ekf_p95']:.2f} | "
                  f"{r['ekf_ms_at']:.2f} | {r['isam2_ms']:.2f} / {r['isam2_p95']:.2f} | "
                  f"{r['isam2_vs_batch']:.4f} |")
        if args.quick:
            return
        runs = []
        sc = copy.deepcopy(base)
        runs.append(verdict("consistent", sc))
        sc = copy.deepcopy(base)
        sc.measurement_noise_scale = 0.333
        runs.append(verdict("measurement noise under-stated 3x", sc))
        sc = copy.deepcopy(base)
        sc.robot.filter_noise_scale = 0.333
        runs.append(verdict("odometry noise under-stated 3x", sc))
        sc = copy.deepcopy(base)
        sc.robot.sigma_omega_deg = 5.0
        sc.sensors[0].sigma_bearing_deg = 5.0  # type: ignore[attr-defined]
        sc.sensors[0].max_range = 8.0  # type: ignore[attr-defined]
        sc.measurement_noise_scale = 0.333
        runs.append(verdict("harsh: 5 deg/s, 5 deg bearing, 8 m, noise under-stated 3x", sc))
        print("\nverdicts (demo loop)")
        print("| run | EKF NEES mean | EKF / smoother ATE (m) | final pose Mahalanobis | "
              "landmark Mahalanobis median / p95 | motion chi2/dof | measurement chi2/dof | "
              "outside 99% | consistent |")
        print("|---|---|---|---|---|---|---|---|---|")
        for f in runs:
            print(f"| {f['label']} | {f['nees']:.2f} | {f['ekf_ate_rmse_m']:.3f} / "
                  f"{f['smoother_ate_rmse_m']:.3f} | {f['final_pose_mahalanobis']:.3g} | "
                  f"{f['landmark_mahalanobis_median']:.3g} / {f['landmark_mahalanobis_p95']:.3g}"
                  f" | {f['motion_chi2_per_dof']:.2f} | {f['measurement_chi2_per_dof']:.2f} | "
                  f"{f['final_pose_outside_99']} | {f['consistent']} |")


if __name__ == "__main__":
    main()
