"""JCBB cost per scan versus the number of measurements, at the ambiguity of scenario (a).

Each trial builds one scan: ``m`` point landmarks in close pairs and triples (0.45 m apart,
as in ``benchmarks/scenarios/ambiguity_pairs.yaml``) in front of a range-bearing sensor
(10 m, 180 deg, sigma 0.03 m / 0.3 deg). The landmarks were mapped from an earlier, uncertain
robot pose (so the map is correlated with the robot), and the robot then moved with
odometry noise comparable to one scan interval of scenario (a) (heading std about 1.5 deg),
so a landmark's return is individually compatible with its cluster mates about as often
as in the scenario. Every landmark returns one measurement.

Reported per ``m`` (medians over the trials): features in view, individually compatible
pairs, interpretation-tree nodes, time per node of the branch and bound, the search, the
whole associate call (view pre-filter, individual compatibility, joint set-up, search) and
the worst call, all in CPU time of the benchmark thread, and the median wall time; then
stress cases (two and three times the motion noise, ``m = 40``) whose trees are large, to
show the default budgets bound every scan.

Run: ``.venv/bin/python benchmarks/bench_jcbb.py`` (under a minute).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

import features  # noqa: F401  (registers the point feature)
from cmlkernel.association import AssociationConfig, Jcbb
from cmlkernel.ekf import Ekf
from cmlkernel.feature import get_feature_type
from cmlkernel.state import EntityKind, State
from cmlkernel.types import Measurement, MeasurementKind

RB = MeasurementKind.RANGE_BEARING


@dataclass(frozen=True)
class ScanSetup:
    """One synthetic scan's parameters (units: m, rad)."""

    spacing: float = 0.45  #: distance between cluster mates (scenario (a))
    max_range: float = 10.0
    fov: float = np.pi
    sigma_range: float = 0.03
    sigma_bearing: float = np.deg2rad(0.3)
    #: robot covariance when the map was built, and the odometry noise added since
    map_robot_sigma: tuple[float, float, float] = (0.05, 0.05, np.deg2rad(0.5))
    motion_sigma: tuple[float, float, float] = (0.06, 0.06, np.deg2rad(1.5))


def clustered_landmarks(rng: np.random.Generator, m: int, setup: ScanSetup) -> np.ndarray:
    """``(m, 2)`` landmarks in pairs and triples (cycle 2, 2, 3) with at least 1.5 m between
    cluster centres, 2-9.5 m in front of the origin within the field of view."""
    pts: list[np.ndarray] = []
    centres: list[np.ndarray] = []
    sizes = (2, 2, 3)
    k = 0
    while len(pts) < m:
        r = np.sqrt(rng.uniform(2.0**2, (setup.max_range - 0.5) ** 2))
        b = rng.uniform(-setup.fov / 2 + 0.1, setup.fov / 2 - 0.1)
        c = r * np.array([np.cos(b), np.sin(b)])
        if any(np.hypot(*(c - o)) < 1.5 for o in centres):
            continue
        centres.append(c)
        size = min(sizes[k % 3], m - len(pts))
        a = rng.uniform(0, np.pi)
        if size == 1:
            pts.append(c)
        elif size == 2:
            d = 0.5 * setup.spacing * np.array([np.cos(a), np.sin(a)])
            pts += [c - d, c + d]
        else:
            rad = setup.spacing / np.sqrt(3)
            pts += [c + rad * np.array([np.cos(a + t), np.sin(a + t)])
                    for t in 2 * np.pi / 3 * np.arange(3)]
        k += 1
    return np.array(pts[:m])


def make_scan(rng: np.random.Generator, m: int, setup: ScanSetup,
              motion_scale: float = 1.0) -> tuple[Ekf, list[Measurement]]:
    """A mapped, correlated state and the scan's measurements (see the module docstring)."""
    point = get_feature_type("point")
    R = np.diag([setup.sigma_range**2, setup.sigma_bearing**2])
    truth = clustered_landmarks(rng, m, setup)
    st = State(np.zeros(3), np.diag(np.square(setup.map_robot_sigma)))
    attrs = {"max_range": setup.max_range, "fov": setup.fov}
    for k, p in enumerate(truth):
        z = point.measure(np.zeros(3), p, RB).z + rng.normal(0, [setup.sigma_range,
                                                                 setup.sigma_bearing])
        meas = Measurement(RB, z, R)
        init = point.initialize(st.robot, meas)
        st.add(EntityKind.FEATURE, init.x, {0: init.G_poses[0]}, init.noise_covariance([meas]),
               ftype="point", label=k)
    motion = np.asarray(setup.motion_sigma) * motion_scale
    st.cov[:3, :3] += np.diag(np.square(motion))
    true_pose = rng.normal(0.0, motion)
    ms = []
    for k, p in enumerate(truth):
        z = point.measure(true_pose, p, RB).z + rng.normal(0, [setup.sigma_range,
                                                                setup.sigma_bearing])
        ms.append(Measurement(RB, z, R, label=k, attrs=attrs))
    order = rng.permutation(m)
    return Ekf(st), [ms[i] for i in order]


def time_scan(jcbb: Jcbb, ekf: Ekf, ms: list[Measurement]) -> dict[str, float]:
    """Time one associate call and, separately, its tree search, in CPU time of this
    thread (``time.thread_time``: unaffected by other processes on a shared machine) and,
    for the whole call, in wall time."""
    w0, t0 = time.perf_counter(), time.thread_time()
    h = jcbb.associate(ekf, ms)
    total, wall = time.thread_time() - t0, time.perf_counter() - w0
    compat = jcbb.compatibility(ekf, ms, None)
    jc = jcbb.joint(ekf, compat)
    t1 = time.thread_time()
    res = jcbb.search(jc)
    search = time.thread_time() - t1
    wrong = sum(p.measurement.label != ekf.state.entity(p.feature_id).label for p in h.pairings)
    return {"total_ms": total * 1e3, "wall_ms": wall * 1e3, "search_ms": search * 1e3,
            "nodes": res.nodes, "us_per_node": search * 1e6 / max(res.nodes, 1),
            "features": len(compat.features), "pairs": int(compat.gate.sum()),
            "pairings": len(h.pairings), "wrong": wrong, "budget_hit": float(h.budget_hit)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=60, help="scans per size")
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    setup = ScanSetup()
    jcbb = Jcbb(AssociationConfig(gate_probability=0.999))
    rng = np.random.default_rng(args.seed)
    warm = make_scan(rng, 10, setup)
    time_scan(jcbb, *warm)  # first-call imports and caches
    print(f"{'m':>3} {'feat':>5} {'pairs':>6} {'nodes':>6} {'us/node':>8} {'search ms':>10} "
          f"{'total ms':>9} {'max ms':>7} {'wall ms':>8} {'wrong':>6} {'budget':>6}")
    for m in (5, 10, 20, 40):
        rows = [time_scan(jcbb, *make_scan(rng, m, setup)) for _ in range(args.trials)]
        med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
        worst = max(r["total_ms"] for r in rows)
        wrong = sum(r["wrong"] for r in rows)
        hits = sum(r["budget_hit"] for r in rows)
        print(f"{m:>3} {med['features']:>5.0f} {med['pairs']:>6.0f} {med['nodes']:>6.0f} "
              f"{med['us_per_node']:>8.1f} {med['search_ms']:>10.2f} {med['total_ms']:>9.2f} "
              f"{worst:>7.2f} {med['wall_ms']:>8.2f} {wrong:>6.0f} {hits:>6.0f}")
    # stress: larger motion noise, 40 returns: trees the default budget must cut
    for scale in (2.0, 3.0):
        rows = [time_scan(jcbb, *make_scan(rng, 40, setup, motion_scale=scale))
                for _ in range(args.trials)]
        nodes = [r["nodes"] for r in rows]
        deep = [r["us_per_node"] for r in rows if r["nodes"] >= 500]
        print(f"stress m=40, {scale:.0f}x motion noise: nodes median {np.median(nodes):.0f} "
              f"max {max(nodes)}, total ms median "
              f"{np.median([r['total_ms'] for r in rows]):.2f} "
              f"max {max(r['total_ms'] for r in rows):.2f}, budget hits "
              f"{sum(r['budget_hit'] for r in rows):.0f}/{len(rows)}; us/node in trees of "
              f">= 500 nodes: median {np.median(deep) if deep else float('nan'):.1f} "
              f"({len(deep)} trees)")
    print(f"(gate probability {jcbb.config.gate_probability}, node budget "
          f"{jcbb.config.node_budget}, time budget {jcbb.config.time_budget * 1e3:.0f} ms)")
    return 0


if __name__ == "__main__":
    with threadpool_limits(1):
        raise SystemExit(main())
