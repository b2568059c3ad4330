"""Stochastic obstacle regions: one full cycle (clustering + map update) per scan.

A cluttered 16 x 16 m room (walls and a grid of boxes, table legs and chairs drawn as
segments) holds 300 obstacles; the map starts with one obstacle region per obstacle (its
outline's moments). Along a path through the room, each cycle of
:meth:`RegionMap.update` (step 1 clustering and region parameters through step 5
creation) is timed on a copy of that map, so every timed cycle starts from the same
300-region map. Two active-circle
radii: ``d_c = 6 m`` (a realistic local map) and ``d_c = 30 m`` (all 300 regions in the
local map: the worst case). Scanners: the IBEO LADAR of the paper (271 beams at 1 deg) and
an URG-04LX-like 682-beam sweep. The paper reports 200 ms per cycle on its 1999 hardware.
Wall-clock medians and p90 are reported with the thread's CPU time, which a shared,
loaded machine distorts much less.

Run: ``.venv/bin/python benchmarks/bench_regions.py``
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import numpy as np
from threadpoolctl import threadpool_limits

from features.region import principal_axes
from sensors.laser import Scan
from sensors.regionmap import RegionMap, RegionMapConfig


def _box(cx: float, cy: float, w: float, h: float) -> list:
    c = [(cx - w / 2, cy - h / 2), (cx + w / 2, cy - h / 2), (cx + w / 2, cy + h / 2),
         (cx - w / 2, cy + h / 2)]
    return [(c[i], c[(i + 1) % 4]) for i in range(4)]


def world(rng: np.random.Generator, target: int) -> list[list]:
    """The room as groups of segments, one group per obstacle region: 4 walls, then boxes,
    table legs (each leg a region) and chairs on a 1 m grid, up to ``target`` groups."""
    groups: list[list] = [[((-8, -8), (8, -8))], [((8, -8), (8, 8))], [((8, 8), (-8, 8))],
                          [((-8, 8), (-8, -8))]]
    for x in np.arange(-7.0, 7.5, 1.0):
        for y in np.arange(-7.0, 7.5, 1.0):
            if abs(y) < 0.8:  # keep a corridor for the path
                continue
            kind = rng.integers(3)
            jx, jy = rng.uniform(-0.15, 0.15, 2)
            if kind == 0:  # a box
                groups.append(_box(x + jx, y + jy, rng.uniform(0.2, 0.5), rng.uniform(0.2, 0.5)))
            elif kind == 1:  # table legs
                for dx in (-0.3, 0.3):
                    for dy in (-0.2, 0.2):
                        groups.append(_box(x + jx + dx, y + jy + dy, 0.04, 0.04))
            else:  # a chair
                groups.append(_box(x + jx, y + jy, 0.4, 0.05))
    return groups[:target]


def region_of(group: list) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Region parameters of the outline of one obstacle (dense samples, not timed)."""
    t = np.linspace(0.0, 1.0, 40)[:, None]
    pts = np.concatenate([np.asarray(p) + t * (np.asarray(q) - np.asarray(p)) for p, q in group])
    lam, theta = principal_axes(np.cov(pts.T, bias=True))
    return pts.mean(0), lam, float(theta), 20


def cast(sp: np.ndarray, segs: np.ndarray, angles: np.ndarray, max_range: float,
         rng: np.random.Generator, sigma: float = 0.01) -> np.ndarray:
    """Exact ray cast of beams ``angles`` from the world sensor pose ``sp`` (not timed)."""
    a = sp[2] + angles
    u = np.stack([np.cos(a), np.sin(a)], -1)
    p, d = segs[:, 0], segs[:, 1] - segs[:, 0]
    den = u[:, None, 0] * d[None, :, 1] - u[:, None, 1] * d[None, :, 0]
    w = p[None] - sp[:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * d[None, :, 1] - w[..., 1] * d[None, :, 0]) / den
        s = (w[..., 0] * u[:, None, 1] - w[..., 1] * u[:, None, 0]) / den
    ok = (np.abs(den) > 1e-12) & (t > 0) & (s >= 0) & (s <= 1)
    r = np.where(ok, t, np.inf).min(1) + rng.normal(0.0, sigma, a.size)
    return np.where(r < max_range, r, np.inf)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=60, help="timed cycles per setting")
    ap.add_argument("--regions", type=int, default=300)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    groups = world(rng, args.regions)
    segs = np.asarray([seg for g in groups for seg in g], dtype=float)
    scanners = {"LADAR 271 beams": np.deg2rad(np.arange(-135.0, 135.5, 1.0)),
                "URG 682 beams": np.deg2rad(-119.88 + 0.3515625 * np.arange(682))}
    with threadpool_limits(1):
        base = RegionMap()
        params = [region_of(g) for g in groups]
        base.insert([p[0] for p in params], [p[1] for p in params], [p[2] for p in params],
                    [p[3] for p in params])
        print(f"map: {len(base)} regions from {segs.shape[0]} world segments")
        print(f"{'scanner':<16} {'d_c':>5} {'local':>6} {'clusters':>8} {'median ms':>10} "
              f"{'p90 ms':>7} {'cpu median ms':>13}")
        for name, angles in scanners.items():
            for d_c in (6.0, 30.0):
                cfg = RegionMapConfig(d_c=d_c)
                times, cpu, local, clusters = [], [], [], []
                for k in range(args.scans):
                    x = -6.5 + 13.0 * k / max(args.scans - 1, 1)
                    pose = np.array([x, 0.1 * np.sin(k / 5), 0.05 * np.cos(k / 7)])
                    scan = Scan(0.2 * k, angles, cast(pose, segs, angles, 30.0, rng))
                    rm = copy.deepcopy(base)
                    rm.config = cfg
                    t0, c0 = time.perf_counter(), time.thread_time()
                    rm.update(scan, pose, step=10_000 + k)
                    cpu.append(time.thread_time() - c0)
                    times.append(time.perf_counter() - t0)
                    assert rm.last is not None
                    local.append(rm.last.local_ids.size)
                    clusters.append(len(rm.last.clusters))
                med = statistics.median(times) * 1e3
                p90 = float(np.percentile(times, 90)) * 1e3
                print(f"{name:<16} {d_c:>5.0f} {statistics.median(local):>6.0f} "
                      f"{statistics.median(clusters):>8.0f} {med:>10.2f} {p90:>7.2f} "
                      f"{statistics.median(cpu) * 1e3:>13.2f}")


if __name__ == "__main__":
    main()
