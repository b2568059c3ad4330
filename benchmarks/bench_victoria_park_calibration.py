"""Victoria Park car-model calibration checks from the log itself (no filter).

Two figures per candidate setting of the reader (steering zero offset, laser time offset,
laser yaw):

* scan agreement: tree detections of scans ``lag`` scans apart (at most 2 s), projected to
  the world with dead reckoning, median nearest-neighbour distance (m, pairs under 1 m);
  a wrong car model makes the same tree land in different places;
* dead reckoning against GPS: median over 120 s windows (every 60 s) of the position RMSE
  after the best rigid alignment of the window, jumping fixes (> 10 m/s) left out.

Dead reckoning integrates the held inputs with the reader's car model
(:func:`sensors.logs.victoria_park.car_rates`) exactly as the reader does (Euler step per
input), vectorized over the whole log. Figures: ``benchmarks/README.md`` (Real data).

Run: ``.venv/bin/python benchmarks/bench_victoria_park_calibration.py [--data-dir DIR]``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from cmlkernel import geometry as geo
from cmlkernel.metrics import align_rigid
from sensors.logs.common import resolve_data_dir
from sensors.logs.victoria_park import CarModel, car_rates


@dataclass(frozen=True)
class Setting:
    """One candidate: steering zero offset (rad), laser time offset (s), laser yaw (rad)."""

    steer_offset: float = 0.0
    laser_time_offset: float = 0.0
    laser_yaw: float = 0.0


def dead_reckoning(inputs: np.ndarray, s: Setting, car: CarModel) -> tuple[np.ndarray, ...]:
    """Input times ``(k,)``, poses at them ``(k, 3)`` and the held rates ``(k, 3)``."""
    t = inputs[:, 0]
    rate, _ = car_rates(inputs[:, 1], inputs[:, 2] + s.steer_offset, car)
    h = np.diff(t)
    th = np.concatenate([[0.0], np.cumsum(h * rate[:-1, 2])])
    step = np.einsum("kij,kj->ki", geo.rotation(th[:-1]), rate[:-1, :2]) * h[:, None]
    P = np.zeros((t.size, 3))
    P[1:, :2] = np.cumsum(step, axis=0)
    P[:, 2] = th
    return t, P, rate


def pose_at(t: np.ndarray, P: np.ndarray, rate: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Dead-reckoned poses ``(q, 3)`` at times ``tq`` (the held input integrated on)."""
    k = np.clip(np.searchsorted(t, tq, "right") - 1, 0, t.size - 2)
    h = (tq - t[k])[:, None]
    return geo.compose(P[k], h * rate[k])


def scan_agreement(meas: np.ndarray, dr: tuple[np.ndarray, ...], s: Setting, lag: int) -> float:
    m = meas[meas[:, 1] <= 50.0]
    pz = pose_at(*dr, m[:, 0] + s.laser_time_offset)
    b = m[:, 2] - np.pi / 2 + s.laser_yaw
    w = pz[:, :2] + m[:, 1:2] * np.stack([np.cos(pz[:, 2] + b), np.sin(pz[:, 2] + b)], -1)
    cuts = np.flatnonzero(np.diff(m[:, 0])) + 1
    groups = np.split(np.arange(len(m)), cuts)
    d = []
    for g0, g1 in zip(groups[:-lag], groups[lag:], strict=True):
        if m[g1[0], 0] - m[g0[0], 0] > 2.0:
            continue
        nn = np.linalg.norm(w[g0][:, None] - w[g1][None], axis=2).min(1)
        d.append(nn[nn < 1.0])
    return float(np.median(np.concatenate(d)))


def dr_vs_gps(gps: np.ndarray, dr: tuple[np.ndarray, ...], window: float = 120.0) -> float:
    pz = pose_at(*dr, gps[:, 0])
    errs = []
    for a in np.arange(gps[0, 0], gps[-1, 0], window / 2):
        m = (gps[:, 0] >= a) & (gps[:, 0] < a + window)
        if m.sum() < 20:
            continue
        _, al = align_rigid(pz[m, :2], gps[m, 1:])
        errs.append(np.sqrt(np.mean(np.sum((al - gps[m, 1:]) ** 2, axis=1))))
    return float(np.median(errs))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", type=Path, default=None)
    a = p.parse_args(argv)
    folder = resolve_data_dir(a.data_dir) / "victoria_park"
    inputs = np.loadtxt(folder / "inputs.dat")
    meas = np.loadtxt(folder / "measurements.dat")
    gps = np.loadtxt(folder / "gps.dat")
    speed = np.hypot(*np.diff(gps[:, 1:], axis=0).T) / np.maximum(np.diff(gps[:, 0]), 1e-9)
    gps = gps[np.r_[True, speed <= 10.0]]
    car = CarModel()
    settings = [Setting(), Setting(laser_time_offset=-0.05), Setting(steer_offset=0.0025),
                Setting(steer_offset=0.005), Setting(steer_offset=0.005, laser_time_offset=-0.05),
                Setting(laser_yaw=-0.04)]
    print("| steer offset rad | laser time offset s | laser yaw rad | agreement lag 1 / 5 m "
          "| DR vs GPS 120 s m |")
    print("|---|---|---|---|---|")
    with threadpool_limits(1):
        for s in settings:
            dr = dead_reckoning(inputs, s, car)
            a1, a5 = scan_agreement(meas, dr, s, 1), scan_agreement(meas, dr, s, 5)
            print(f"| {s.steer_offset} | {s.laser_time_offset} | {s.laser_yaw} | "
                  f"{a1:.3f} / {a5:.3f} | {dr_vs_gps(gps, dr):.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
