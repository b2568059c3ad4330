"""Peak memory of the full-map filter per element of the final covariance.

Each case runs in a fresh process (``--child``) so that its peak resident set size
(``VmHWM`` of ``/proc/self/status``) is its own. The figure is the peak resident memory the
case added over the process after its imports and inputs, divided by the ``n^2`` elements
of the final covariance (a dense n x n covariance alone is 8 bytes per element).

Cases:

* ``grow N`` -- a state grown feature by feature to N point features (n = 2N + 3) from the
  default capacity, with a 10-measurement EKF update after every 10 features (as a run
  interleaves them), then the map read out once through ``State.cov``;
* ``run N`` -- ``sensors.sim.run.simulate`` of the scale loop world of N landmarks
  (``sensors.sim.scale.scale_scenario(N, "loop", seed=1)``), full map, no record kept.

Run: ``.venv/bin/python benchmarks/bench_memory.py --grow 1000 2000 4000 --run 2000``
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np
from threadpoolctl import threadpool_limits


def _status_kb(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"no {key} in /proc/self/status")


def _grow(n_features: int) -> tuple[int, float, float]:
    import features  # noqa: F401
    from cmlkernel.ekf import Ekf
    from cmlkernel.feature import get_feature_type
    from cmlkernel.state import ROBOT_ID, EntityKind, State
    from cmlkernel.types import Measurement, MeasurementKind, Pairing

    rng = np.random.default_rng(0)
    pt = get_feature_type("point")
    R = np.diag([0.01, 1e-4])
    rb = MeasurementKind.RANGE_BEARING
    zs = np.column_stack([rng.uniform(2, 30, n_features), rng.uniform(-np.pi, np.pi,
                                                                      n_features)])
    base = _status_kb("VmRSS")
    c0 = time.process_time()
    s = State(np.zeros(3), np.diag([0.01, 0.01, 0.001]))
    ekf = Ekf(s)
    for i, z in enumerate(zs):
        m = Measurement(rb, z, R)
        init = pt.initialize(s.robot, m)
        s.add(EntityKind.FEATURE, init.x, {ROBOT_ID: init.G_poses[0]},
              init.noise_covariance([m]), ftype="point")
        if i % 10 == 9:
            ids = [e.id for e in s.features()]
            pairs = []
            for fid in rng.choice(ids, size=min(10, len(ids)), replace=False):
                zz = pt.predict(s.robot, s.x(int(fid)), rb).z + rng.normal(0, [0.05, 0.005])
                pairs.append(Pairing(Measurement(rb, zz, R), int(fid)))
            ekf.update(pairs)
    float(s.cov[-1, 0])  # the whole matrix read once (mirrors the triangle)
    cpu = time.process_time() - c0
    return s.n, (_status_kb("VmHWM") - base) * 1024.0, cpu


def _run(n_landmarks: int) -> tuple[int, float, float]:
    from sensors.sim.run import simulate
    from sensors.sim.scale import scale_scenario

    sc = scale_scenario(n_landmarks, "loop", seed=1)
    base = _status_kb("VmRSS")
    c0 = time.process_time()
    res = simulate(sc, record=False, keep_cml=True)
    cpu = time.process_time() - c0
    assert res.cml is not None
    return res.cml.state.n, (_status_kb("VmHWM") - base) * 1024.0, cpu


def child(case: str, size: int) -> None:
    with threadpool_limits(1):
        n, added, cpu = (_grow if case == "grow" else _run)(size)
    print(f"{case:>5} {size:>6} {n:>7} {added / 2**20:>10.1f} {8.0 * n * n / 2**20:>10.1f} "
          f"{added / (n * n):>8.2f} {cpu:>7.2f}", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grow", type=int, nargs="*", default=[1000, 2000, 4000],
                    help="feature counts of the grow cases")
    ap.add_argument("--run", type=int, nargs="*", default=[],
                    help="landmark counts of the simulated loop runs")
    ap.add_argument("--child", nargs=2, metavar=("CASE", "SIZE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], int(args.child[1]))
        return 0
    print(f"{'case':>5} {'size':>6} {'final n':>7} {'added MiB':>10} {'dense MiB':>10} "
          f"{'B/elem':>8} {'cpu s':>7}", flush=True)
    for case, sizes in (("grow", args.grow), ("run", args.run)):
        for size in sizes:
            subprocess.run([sys.executable, __file__, "--child", case, str(size)], check=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
