"""Cost per filter step with and without delayed initialization on the range-only loop.

On the world and trajectory of ``benchmarks/scenarios/range_only_loop.yaml`` (30 point
landmarks, a 10 m circle, one and a tenth loops, a 360 deg sensor of 12 m range at 5 Hz),
four filters run side by side on the same seeds, interleaved:

* ``rb immediate`` -- the same sensor with bearings too (1 deg), each new landmark
  initialized from one measurement: the filter without delayed initialization;
* ``rb delayed`` -- that sensor through the delayed initializer (buffering, trajectory
  states, three measurements before a landmark is initialized, batch update): the cost of
  the machinery itself on the same data;
* ``range-only delayed`` -- the range-only sensor, where every landmark needs the delayed
  path (two circles, disambiguation, batch update);
* ``range-only immediate`` -- the range-only sensor without it: it maps nothing (a single
  range cannot initialize a point), the cost floor of predict and association.

Per-step cost is the CPU time of the benchmark thread spent in ``Cml.step``
(``time.thread_time``), so other work on a shared machine does not count: the mean over
all steps of all seeds, the median over the steps with measurements (the sensor reads
every other step, so the median over all steps would fall between the two kinds), the
95th percentile and the maximum, with the ratios to ``rb immediate``. BLAS runs on one
thread.

Run: ``.venv/bin/python benchmarks/bench_delayed.py`` (about 15 s; ``--seeds N``)
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

import features  # noqa: F401
from cmlkernel.pipeline import InitializationMode
from sensors.sim.run import simulate
from sensors.sim.scenario import Scenario, load_scenario
from sensors.sim.sensors import RangeBearingConfig

SCENARIO = Path(__file__).resolve().parent / "scenarios" / "range_only_loop.yaml"


def variant(base: Scenario, name: str, seed: int) -> Scenario:
    """The range-only scenario with the sensor and initialization of ``name``."""
    sc = dataclasses.replace(base, seed=seed, filter=dataclasses.replace(base.filter))
    ro = base.sensors[0]
    if name.startswith("rb"):
        sc.sensors = [RangeBearingConfig(rate_hz=ro.rate_hz, mount=ro.mount,
                                         max_range=ro.max_range, fov_deg=ro.fov_deg,
                                         sigma_range=ro.sigma_range, sigma_bearing_deg=1.0)]
    delayed = name.endswith("delayed")
    sc.filter.initialization = (InitializationMode.DELAYED if delayed
                                else InitializationMode.IMMEDIATE)
    return sc


def run(sc: Scenario) -> dict[str, Any]:
    """Simulate ``sc`` and return the thread CPU time (ms) of every ``Cml.step`` after the
    first, the initialize stage's wall time per step and the run's summary."""
    cpu: list[float] = []
    sensed: list[bool] = []

    def on_step(k, cml, rep, truth):
        if k == 1:  # time every later step on the benchmark thread's CPU clock
            step = cml.step

            def timed(*a, **kw):
                t0 = time.thread_time()
                out = step(*a, **kw)
                cpu.append((time.thread_time() - t0) * 1e3)
                sensed.append(out.n_measurements > 0)
                return out

            cml.step = timed  # type: ignore[method-assign]

    res = simulate(sc, record=False, on_step=on_step)
    return {"cpu_ms": np.array(cpu), "sensed": np.array(sensed), "summary": res.summary()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    base = load_scenario(SCENARIO)
    names = ["rb immediate", "rb delayed", "range-only delayed", "range-only immediate"]
    acc: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    with threadpool_limits(1):
        for seed in range(args.seeds):
            for n in names:
                acc[n].append(run(variant(base, n, seed)))
    ref_med = ref_mean = 1.0
    print(f"{args.seeds} seeds x {acc[names[0]][0]['cpu_ms'].size + 1} steps "
          "(the sensor reads every other step)")
    print(f"{'filter':<22} {'mean ms':>8} {'x mean':>6} {'sensing med':>11} {'x med':>6} "
          f"{'p95 ms':>7} {'max ms':>7} {'mapped':>7} {'ATE m':>6} {'traj max':>8}")
    for n in names:
        cpu = np.concatenate([r["cpu_ms"] for r in acc[n]])
        sensed = np.concatenate([r["sensed"] for r in acc[n]])
        mean, med = cpu.mean(), np.median(cpu[sensed])
        if n == names[0]:
            ref_med, ref_mean = med, mean
        sums = [r["summary"] for r in acc[n]]
        mapped = np.mean([s["n_features_mapped"] for s in sums])
        ate = np.mean([s["ate_rmse_m"] for s in sums])
        tmax = max(s["trajectory_states_max"] for s in sums)
        print(f"{n:<22} {mean:8.3f} {mean / ref_mean:6.2f} {med:11.3f} {med / ref_med:6.2f} "
              f"{np.percentile(cpu, 95):7.2f} {cpu.max():7.1f} {mapped:7.1f} {ate:6.3f} "
              f"{tmax:8d}")


if __name__ == "__main__":
    main()
