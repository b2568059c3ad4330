"""EKF update and prediction cost against the bare numpy floor.

For state sizes n = 203, 603, 2003 (robot + 100, 300, 1000 point features) and k = 2 and 20
scalar measurements (1 and 10 range-bearing measurements), times the full update (the
block-sparse Jacobian, the gain, the mean and the in-place covariance update) next to the
floor ``P -= K @ S @ K.T`` on the same n in the same run, with BLAS on one thread. Also times
prediction, which touches only the robot rows and columns (O(n)).

Run: ``.venv/bin/python benchmarks/bench_ekf.py``
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

import features  # noqa: F401
from cmlkernel.ekf import Ekf
from cmlkernel.feature import get_feature_type
from cmlkernel.state import ROBOT_ID, EntityKind, State
from cmlkernel.types import Measurement, MeasurementKind, Odometry, Pairing


def build(n_features: int, rng: np.random.Generator) -> State:
    # grown feature by feature from the default capacity, as in a run (storage padding)
    s = State(np.zeros(3), np.diag([0.01, 0.01, 0.001]))
    pt = get_feature_type("point")
    R = np.diag([0.01, 1e-4])
    for _ in range(n_features):
        r, b = rng.uniform(2, 30), rng.uniform(-np.pi, np.pi)
        m = Measurement(MeasurementKind.RANGE_BEARING, [r, b], R)
        init = pt.initialize(s.robot, m)
        s.add(
            EntityKind.FEATURE,
            init.x,
            {ROBOT_ID: init.G_poses[0]},
            init.noise_covariance([m]),
            ftype="point",
        )
    return s


def median_time(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=41)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with threadpool_limits(1):
        blas = {i["internal_api"]: i.get("architecture") for i in threadpool_info()}
        print(f"BLAS (1 thread): {blas}")
        print(
            f"{'n':>6} {'k':>4} {'update ms':>10} {'floor ms':>9} {'ratio':>6} {'predict us':>10}"
        )
        for nf in (100, 300, 1000):
            s = build(nf, rng)
            n = s.n
            ekf = Ekf(s)
            feats = [e.id for e in s.features()]
            P0 = s.cov.copy()
            x0 = s.mean.copy()
            for k in (2, 20):
                chosen = rng.choice(feats, size=k // 2, replace=False)
                pairs = []
                for fid in chosen:
                    z = (
                        get_feature_type("point")
                        .predict(s.robot, s.x(int(fid)), MeasurementKind.RANGE_BEARING)
                        .z
                    )
                    pairs.append(
                        Pairing(
                            Measurement(
                                MeasurementKind.RANGE_BEARING,
                                z + [0.05, 0.005],
                                np.diag([0.01, 1e-4]),
                            ),
                            int(fid),
                        )
                    )

                def full_update():
                    s.cov[:] = P0
                    s.mean[:] = x0
                    t0 = time.perf_counter()
                    ekf.update(pairs)
                    return time.perf_counter() - t0

                Pf = P0.copy()
                K = rng.normal(size=(n, k)) * 1e-3
                S = np.eye(k)

                def floor():
                    Pf[:] = P0
                    t0 = time.perf_counter()
                    Pf[:] -= K @ S @ K.T
                    return time.perf_counter() - t0

                up = statistics.median(full_update() for _ in range(args.repeat))
                fl = statistics.median(floor() for _ in range(args.repeat))
                odo = Odometry(np.array([0.1, 0.0, 0.01]), np.eye(3) * 1e-4)
                pr = median_time(lambda: ekf.predict(odo), args.repeat)
                print(
                    f"{n:>6} {k:>4} {up * 1e3:>10.3f} {fl * 1e3:>9.3f} {up / fl:>6.2f} "
                    f"{pr * 1e6:>10.1f}"
                )


if __name__ == "__main__":
    main()
