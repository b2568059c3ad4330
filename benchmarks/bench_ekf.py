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
capacity, as in a run (its storage has padding beyond n), and each timed update starts, as
in a run, with only the covariance's upper triangle current (the state of the storage
after an update).

Columns: ``update`` (``Ekf.update``), ``cov`` (``State.subtract_outer`` alone on the same
gain), ``lin`` (``linearize_pairings``), ``fixed`` (``update - cov``: everything but the
covariance update, the per-update cost that does not grow with n^2), ``floor`` (dsyrk), and
the ratios ``update / floor`` and ``cov / floor``.

A second table (``--step``) times one whole step of a 1000-landmark map (n = 2003): the
prediction, JCBB association of the landmarks in view (the view pre-filter through the
spatial index, individual and joint compatibility) and the update, on a map of 1 landmark
per 40 m^2 (a 200 x 200 m square) seen by a 15 m, 180 deg range-bearing sensor from a robot
driving 0.6 m a step, with dsyrk at the same n beside it; medians over the steps.

A third (``--view``) times the view pre-filter of association
(``candidate_features``, every feature of the map as the candidates) on maps of 500 to
2000 landmarks at the same density, from 60 robot poses inside the map: its cost follows
the features near the sensor, not the map.

Run: ``.venv/bin/python benchmarks/bench_ekf.py`` (``--step`` / ``--view`` for those tables
only)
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
from cmlkernel import geometry as geo
from cmlkernel.association import AssociationConfig, Jcbb
from cmlkernel.ekf import Ekf, linearize_pairings
from cmlkernel.feature import get_feature_type
from cmlkernel.state import ROBOT_ID, EntityKind, State
from cmlkernel.types import Measurement, MeasurementKind, Odometry, Pairing

Array = np.ndarray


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


def landmark_map(n_landmarks: int, density: float, rng: np.random.Generator
                 ) -> tuple[State, Array]:
    """A state of ``n_landmarks`` points uniform over a square at ``density`` per m^2, each
    initialized from a range-bearing measurement 5-12 m away through the robot entity (so
    the map carries cross-covariances), and the landmarks' true positions."""
    side = float(np.sqrt(n_landmarks / density))
    s = State(np.array([side / 2, side / 2, 0.0]), np.diag([0.01, 0.01, 0.0005]))
    pt = get_feature_type("point")
    R = np.diag([0.1**2, np.radians(1.0) ** 2])
    truth = rng.uniform(0, side, (n_landmarks, 2))
    for k, p in enumerate(truth):
        r, b = rng.uniform(5, 12), rng.uniform(-np.pi, np.pi)
        view = np.array([p[0] - r * np.cos(b), p[1] - r * np.sin(b), b])
        z = pt.measure(view, p, MeasurementKind.RANGE_BEARING).z + rng.normal(0, [0.1, 0.017])
        m = Measurement(MeasurementKind.RANGE_BEARING, z, R)
        init = pt.initialize(view, m)
        s.add(EntityKind.FEATURE, init.x, {ROBOT_ID: init.G_poses[0]},
              init.noise_covariance([m]), ftype="point", label=k)
    return s, truth


def step_table(steps: int, rng: np.random.Generator) -> None:
    """Median CPU of predict + JCBB + update on a 1000-landmark map (n = 2003)."""
    s, truth = landmark_map(1000, 1.0 / 40.0, rng)
    ekf = Ekf(s)
    jcbb = Jcbb(AssociationConfig(max_range=15.0, fov=np.pi, view_margin=0.5))
    pt = get_feature_type("point")
    R = np.diag([0.1**2, np.radians(1.0) ** 2])
    true_pose = s.robot.copy()
    odo = Odometry(np.array([0.6, 0.0, 0.02]), np.diag([0.03**2, 0.03**2, 0.01**2]))
    cpu: dict[str, list[float]] = {"predict": [], "associate": [], "update": [], "step": []}
    seen = []
    for _ in range(steps):
        true_pose = geo.compose(true_pose, odo.delta)
        d = truth - true_pose[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        b = geo.wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - true_pose[2])
        vis = np.flatnonzero((r > 1.0) & (r < 15.0) & (np.abs(b) < np.pi / 2))
        meas = [Measurement(MeasurementKind.RANGE_BEARING,
                            pt.measure(true_pose, truth[i], MeasurementKind.RANGE_BEARING).z
                            + rng.normal(0, [0.1, 0.017]), R) for i in vis]
        c0 = time.process_time()
        ekf.predict(odo)
        c1 = time.process_time()
        hyp = jcbb.associate(ekf, meas)
        c2 = time.process_time()
        ekf.update(list(hyp.pairings))
        c3 = time.process_time()
        for key, v in zip(cpu, (c1 - c0, c2 - c1, c3 - c2, c3 - c0), strict=True):
            cpu[key].append(v)
        seen.append(len(hyp.pairings))
    n = s.n
    W = np.asfortranarray(rng.normal(size=(n, 2 * int(np.median(seen)))) * 1e-3)
    C = np.asfortranarray(s.cov)
    fl = timed(lambda: blas.dsyrk(-1.0, W, beta=1.0, c=C, lower=1, overwrite_c=1), None, 21)
    med = {k: statistics.median(v) * 1e3 for k, v in cpu.items()}
    print(f"1000-landmark step, n = {n}, {steps} steps, median {np.median(seen):.0f} pairings "
          f"(mirrors of the covariance: {getattr(s, 'mirrors', '-')})")
    print(f"  predict {med['predict']:.3f} ms  associate {med['associate']:.3f} ms  "
          f"update {med['update']:.3f} ms  step {med['step']:.3f} ms  "
          f"(p90 {np.percentile(cpu['step'], 90) * 1e3:.3f} ms)  dsyrk {fl[0] * 1e3:.3f} ms")


def view_table(sizes: list[int], rng: np.random.Generator) -> None:
    """Median CPU of ``candidate_features`` over the whole map against the map size."""
    from cmlkernel.association import candidate_features

    cfg = AssociationConfig(view_margin=0.5)
    R = np.diag([0.1**2, np.radians(1.0) ** 2])
    print(f"{'landmarks':>9} {'n':>6} {'view ms':>8} {'candidates':>10}")
    for size in sizes:
        s, _ = landmark_map(size, 1.0 / 40.0, rng)
        ekf = Ekf(s)
        side = float(np.sqrt(size * 40.0))
        meas = [Measurement(MeasurementKind.RANGE_BEARING, [5.0, 0.1 * i], R,
                            attrs={"max_range": 15.0, "fov": np.pi}) for i in range(10)]
        cpu, found = [], []
        for _ in range(60):
            s.robot[:] = [*rng.uniform(0.1 * side, 0.9 * side, 2), rng.uniform(-np.pi, np.pi)]
            c0 = time.process_time()
            got = candidate_features(ekf, meas, None, cfg)
            cpu.append(time.process_time() - c0)
            found.append(len(got))
        print(f"{size:>9} {s.n:>6} {statistics.median(cpu) * 1e3:>8.3f} "
              f"{statistics.median(found):>10.0f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=31)
    ap.add_argument("--features", type=int, nargs="+", default=[100, 300, 1000, 2000])
    ap.add_argument("--step", action="store_true", help="the 1000-landmark step table only")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--view", action="store_true", help="the view pre-filter table only")
    ap.add_argument("--view-sizes", type=int, nargs="+", default=[500, 1000, 2000])
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with threadpool_limits(1):
        info = {i["internal_api"]: i.get("architecture") for i in threadpool_info()}
        print(f"BLAS (1 thread): {info}")
        if args.step:
            step_table(args.steps, rng)
            return
        if args.view:
            view_table(args.view_sizes, rng)
            return
        print(f"{'n':>6} {'k':>3} {'update ms':>10} {'cov ms':>8} {'lin ms':>7} "
              f"{'fixed ms':>9} {'floor ms':>9} {'upd/floor':>9} {'cov/floor':>9} "
              f"{'predict us':>10} {'wall upd/floor':>14}")
        for nf in args.features:
            s = build(nf, rng)
            n = s.n
            ekf = Ekf(s)
            P0, x0 = s.cov.copy(), s.mean.copy()

            def restore() -> None:
                s.cov[:] = P0
                s.mean[:] = x0
                # as after an update: only the upper triangle current (an empty rank
                # update marks the lower one stale)
                s.subtract_outer(np.zeros((n, 1)))

            for k in (2, 20):
                pairs = pairings_for(s, k, rng)
                up = timed(lambda: ekf.update(pairs), restore, args.repeat)
                lin = linearize_pairings(s, pairs)
                lin_t = timed(lambda: linearize_pairings(s, pairs), None, args.repeat)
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
                      f"{lin_t[0] * 1e3:>7.3f} {(up[0] - cov[0]) * 1e3:>9.3f} "
                      f"{fl[0] * 1e3:>9.3f} {up[0] / fl[0]:>9.2f} "
                      f"{cov[0] / fl[0]:>9.2f} {pr[0] * 1e6:>10.1f} {up[1] / fl[1]:>14.2f}",
                      flush=True)


if __name__ == "__main__":
    main()
