"""Per-scan time of the scan matchers on 682-beam scans (URG-04LX geometry).

Cases:
- ``room``: a simulated 10 x 7 m room, 1 cm range noise, pairs of sweeps cast from poses
  0.1-0.3 m and 2-10 degrees apart, started 5 cm / 2 degrees off (odometry-like error);
- ``urg``: real URG-04LX scans of ``urg04lx/exp1.dat`` (when the data is present),
  scan ``k`` against scan ``k - 3`` started from the odometry of the log.

Each case reports the median time of one match including the reference preparation
(distance transform or k-d tree + normals) and of the match alone, plus the median
error against the simulated truth (room case). BLAS is pinned to one thread. Times are
wall clock and, as ``cpu``, the process's CPU time per match, which does not count the
time spent waiting for a core on a shared machine.

Run: ``.venv/bin/python benchmarks/bench_scanmatch.py [--pairs N] [--json FILE]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from cmlkernel import geometry as geo
from sensors.scanmatch.dt_simplex import DtSimplexMatcher
from sensors.scanmatch.icp import IcpConfig, IcpMatcher, IcpVariant
from sensors.sim.raycast import cast_rays

ROOM = np.array(
    [
        [[0, 0], [10, 0]], [[10, 0], [10, 7]], [[10, 7], [0, 7]], [[0, 7], [0, 0]],
        [[2, 2], [3.2, 2]], [[3.2, 2], [3.2, 3.5]],
        [[6.5, 4.8], [7.6, 5.5]], [[7.0, 1.0], [7.8, 1.6]],
        [[5.0, 3.0], [5.4, 3.0]], [[5.4, 3.0], [5.4, 3.4]], [[5.4, 3.4], [5.0, 3.4]],
        [[5.0, 3.4], [5.0, 3.0]],
    ],
    dtype=float,
)
ANGLES = (np.arange(44, 726) - 384) * 2 * np.pi / 1024  # 682 beams over 240 degrees


def room_points(pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    r = cast_rays(pose[:2], ANGLES + pose[2], ROOM, max_range=5.6).ranges
    ok = np.isfinite(r)
    r = r[ok] + rng.normal(0.0, 0.01, int(ok.sum()))
    a = ANGLES[ok]
    return np.stack([r * np.cos(a), r * np.sin(a)], -1)


def _blocked(pose: np.ndarray, clearance: float = 0.2) -> bool:
    """Whether a pose is inside the pillar box or within ``clearance`` of any wall."""
    if 5.0 <= pose[0] <= 5.4 and 3.0 <= pose[1] <= 3.4:
        return True
    p, e = ROOM[:, 0], ROOM[:, 1] - ROOM[:, 0]
    s = np.clip(np.einsum("ij,ij->i", pose[:2] - p, e) / np.einsum("ij,ij->i", e, e), 0, 1)
    return bool(np.min(np.hypot(*(p + s[:, None] * e - pose[:2]).T)) < clearance)


def room_pairs(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        p0 = np.array([rng.uniform(1.0, 9.0), rng.uniform(1.0, 6.0), rng.uniform(-np.pi, np.pi)])
        step = rng.uniform(0.1, 0.3)
        turn = np.deg2rad(rng.uniform(2.0, 10.0)) * rng.choice([-1, 1])
        T = np.array([step, rng.normal(0, 0.02), turn])
        if _blocked(p0) or _blocked(geo.compose(p0, T)):
            continue
        ref, cur = room_points(p0, rng), room_points(geo.compose(p0, T), rng)
        if len(ref) < 400 or len(cur) < 400:  # inside an obstacle or facing out of range
            continue
        a = rng.uniform(0, 2 * np.pi)
        init = T + np.array([0.05 * np.cos(a), 0.05 * np.sin(a), np.deg2rad(2.0)])
        out.append((ref, cur, init, T))
    return out


def urg_pairs(n: int):
    default = Path(__file__).resolve().parents[1].parent / "shared" / "data"
    root = Path(os.environ.get("CML_DATA", default))
    path = root / "urg04lx" / "exp1.dat"
    if not path.exists():
        return None
    from cmlkernel.types import Odometry
    from sensors.laser import Scan
    from sensors.logs.urg import UrgReader

    scans, poses, odo = [], [], np.zeros(3)
    for ev in UrgReader(path):
        if isinstance(ev, Odometry):
            odo = geo.compose(odo, ev.delta)
        elif isinstance(ev, Scan):
            scans.append(ev.points("robot"))
            poses.append(odo.copy())
    idx = np.linspace(3, len(scans) - 1, n).astype(int)
    return [(scans[k - 3], scans[k], geo.relative(poses[k - 3], poses[k]), None) for k in idx]


def bench(name, matcher, pairs):
    total, match_only, cpu, errs, ok = [], [], [], [], 0
    for ref, cur, init, truth in pairs:
        c0 = time.process_time()
        t0 = time.perf_counter()
        prepared = matcher.prepare(ref)
        t1 = time.perf_counter()
        res = matcher.match(prepared, cur, init)
        t2 = time.perf_counter()
        cpu.append(time.process_time() - c0)
        total.append(t2 - t0)
        match_only.append(t2 - t1)
        ok += res.ok
        if truth is not None:
            e = geo.pose_difference(res.pose, truth)
            errs.append((np.hypot(e[0], e[1]), np.rad2deg(abs(e[2]))))
    row = {
        "matcher": name,
        "pairs": len(pairs),
        "ok": ok,
        "ms_median": 1e3 * float(np.median(total)),
        "ms_match_median": 1e3 * float(np.median(match_only)),
        "ms_p90": 1e3 * float(np.percentile(total, 90)),
        "cpu_ms_median": 1e3 * float(np.median(cpu)),
        "points_median": int(np.median([len(c) for _, c, _, _ in pairs])),
    }
    if errs:
        e = np.asarray(errs)
        row["err_mm_median"] = 1e3 * float(np.median(e[:, 0]))
        row["err_deg_median"] = float(np.median(e[:, 1]))
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=60, help="scan pairs per case")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")
    args = ap.parse_args(argv)
    matchers = [
        ("dt-simplex", DtSimplexMatcher()),
        ("icp point-to-line", IcpMatcher(IcpConfig(variant=IcpVariant.POINT_TO_LINE))),
        ("icp point-to-point", IcpMatcher(IcpConfig(variant=IcpVariant.POINT_TO_POINT))),
    ]
    cases = {"room": room_pairs(args.pairs)}
    urg = urg_pairs(args.pairs)
    if urg is None:
        print("urg case skipped: urg04lx/exp1.dat not found (set CML_DATA)", file=sys.stderr)
    else:
        cases["urg"] = urg
    rows = []
    with threadpool_limits(1):
        for case, pairs in cases.items():
            for name, m in matchers:
                bench(name, m, pairs[:3])  # warm-up
                row = {"case": case, **bench(name, m, pairs)}
                rows.append(row)
    print(
        f"{'case':5s} {'matcher':19s} {'pts':>4s} {'ok':>7s} {'ms':>6s} {'match':>6s} "
        f"{'p90':>6s} {'cpu':>6s} {'err mm':>7s} {'err deg':>7s}"
    )
    nan = float("nan")
    for r in rows:
        print(
            f"{r['case']:5s} {r['matcher']:19s} {r['points_median']:4d} "
            f"{r['ok']:3d}/{r['pairs']:<3d} {r['ms_median']:6.2f} {r['ms_match_median']:6.2f} "
            f"{r['ms_p90']:6.2f} {r['cpu_ms_median']:6.2f} {r.get('err_mm_median', nan):7.2f} "
            f"{r.get('err_deg_median', nan):7.3f}"
        )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
