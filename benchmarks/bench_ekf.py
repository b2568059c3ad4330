"""EKF update and prediction cost against the floor of one covariance update.

For state sizes n = 203, 603, 2003, 4003 (robot + 100, 300, 1000, 2000 point features) and
k = 2 and 20 scalar measurements (1 and 10 range-bearing measurements), times one full
update (the block-sparse Jacobian, the gain, the mean and the in-place covariance update),
its parts, and the floor: ``scipy.linalg.blas.dsyrk`` updating the lower triangle of a
contiguous n x n array in place with a rank-k product (``C -= W W^T``), the least work a
symmetric covariance update can do. Also prediction, which touches only the robot rows and
columns (O(n)).

CPU time (``time.process_time``) with wall time beside it, BLAS pinned to one thread,
medians over ``--repeat`` repeats; the state is grown feature by feature from the default
capacity, as in a run (its storage has padding beyond n).

Columns: ``update`` (``Ekf.update``), ``cov`` (``State.subtract_outer`` alone on the same
gain), ``fixed`` (``linearize_pairings``: the per-update cost that does not grow with n),
``floor`` (dsyrk), and the ratios ``update / floor`` and ``cov / floor``.

Run: ``.venv/bin/python benchmarks/bench_ekf.py``
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
from scipy.linalg import blas
from threadpoolctl import threadpool_info, threadpool_limits

import features  # noqa: F401
from cmlkernel.ekf import Ekf, linearize_pairings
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
        s.add(EntityKind.FEATURE, init.x, {ROBOT_ID: init.G_poses[0]},
              init.noise_covariance([m]), ftype="point")
    return s


def timed(fn: Callable[[], None], prepare: Callable[[], None] | None,
          repeat: int) -> tuple[float, float]:
    """Median CPU and wall seconds of ``fn`` (``prepare`` run before each, untimed)."""
    cpu, wall = [], []
    for _ in range(repeat):
        if prepare is not None:
            prepare()
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    return statistics.median(cpu), statistics.median(wall)


def pairings_for(s: State, k: int, rng: np.random.Generator) -> list[Pairing]:
    feats = [e.id for e in s.features()]
    pt = get_feature_type("point")
    out = []
    for fid in rng.choice(feats, size=k // 2, replace=False):
        z = pt.predict(s.robot, s.x(int(fid)), MeasurementKind.RANGE_BEARING).z
        out.append(Pairing(Measurement(MeasurementKind.RANGE_BEARING, z + [0.05, 0.005],
                                       np.diag([0.01, 1e-4])), int(fid)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=31)
    ap.add_argument("--features", type=int, nargs="+", default=[100, 300, 1000, 2000])
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with threadpool_limits(1):
        info = {i["internal_api"]: i.get("architecture") for i in threadpool_info()}
        print(f"BLAS (1 thread): {info}")
        print(f"{'n':>6} {'k':>3} {'update ms':>10} {'cov ms':>8} {'fixed ms':>9} "
              f"{'floor ms':>9} {'upd/floor':>9} {'cov/floor':>9} {'predict us':>10} "
              f"{'wall upd/floor':>14}")
        for nf in args.features:
            s = build(nf, rng)
            n = s.n
            ekf = Ekf(s)
            P0, x0 = s.cov.copy(), s.mean.copy()

            def restore() -> None:
                s.cov[:] = P0
                s.mean[:] = x0

            for k in (2, 20):
                pairs = pairings_for(s, k, rng)
                up = timed(lambda: ekf.update(pairs), restore, args.repeat)
                lin = linearize_pairings(s, pairs)
                fixed = timed(lambda: linearize_pairings(s, pairs), None, args.repeat)
                PHt, S = ekf.innovation_covariance(lin)
                L = np.linalg.cholesky(S)
                W = np.linalg.solve(L, PHt.T).T  # (n, k): P -= W W^T is the update
                cov = timed(lambda: s.subtract_outer(W), restore, args.repeat)
                # the floor: dsyrk on the lower triangle of a contiguous n x n array
                C = np.asfortranarray(P0)
                Wf = np.asfortranarray(W)

                def floor() -> None:
                    blas.dsyrk(-1.0, Wf, beta=1.0, c=C, lower=1, overwrite_c=1)

                def reset_floor() -> None:
                    C[:] = P0

                fl = timed(floor, reset_floor, args.repeat)
                odo = Odometry(np.array([0.1, 0.0, 0.01]), np.eye(3) * 1e-4)
                pr = timed(lambda: ekf.predict(odo), None, args.repeat)
                restore()
                print(f"{n:>6} {k:>3} {up[0] * 1e3:>10.3f} {cov[0] * 1e3:>8.3f} "
                      f"{fixed[0] * 1e3:>9.3f} {fl[0] * 1e3:>9.3f} {up[0] / fl[0]:>9.2f} "
                      f"{cov[0] / fl[0]:>9.2f} {pr[0] * 1e6:>10.1f} {up[1] / fl[1]:>14.2f}",
                      flush=True)


if __name__ == "__main__":
    main()
