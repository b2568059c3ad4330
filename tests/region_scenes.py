"""Hand-built laser scenes for the obstacle-region tests: a small exact ray caster against
line segments (independent of the simulator package)."""

from __future__ import annotations

import numpy as np

from cmlkernel import geometry as geo
from sensors.laser import Scan

LADAR_ANGLES = np.deg2rad(np.arange(-135.0, 135.5, 1.0))  # 271 beams, paper 000 section 2.1


def box(cx: float, cy: float, w: float, h: float) -> list:
    """The four sides of an axis-aligned ``w x h`` box centred at ``(cx, cy)``."""
    c = [(cx - w / 2, cy - h / 2), (cx + w / 2, cy - h / 2), (cx + w / 2, cy + h / 2),
         (cx - w / 2, cy + h / 2)]
    return [(c[i], c[(i + 1) % 4]) for i in range(4)]


def cast(sensor_pose, segments, angles=LADAR_ANGLES, max_range=8.0, sigma=0.0, rng=None):
    """Ranges ``(B,)`` of beams at ``angles`` (sensor frame) from the world ``sensor_pose``
    against ``segments`` ``[((x1, y1), (x2, y2)), ...]``; ``inf`` beyond ``max_range``."""
    sp = np.asarray(sensor_pose, dtype=float)
    segs = np.asarray(segments, dtype=float).reshape(-1, 2, 2)
    a = sp[2] + np.asarray(angles, dtype=float)
    u = np.stack([np.cos(a), np.sin(a)], -1)
    p, d = segs[:, 0], segs[:, 1] - segs[:, 0]
    den = u[:, None, 0] * d[None, :, 1] - u[:, None, 1] * d[None, :, 0]
    w = p[None] - sp[:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * d[None, :, 1] - w[..., 1] * d[None, :, 0]) / den
        s = (w[..., 0] * u[:, None, 1] - w[..., 1] * u[:, None, 0]) / den
    ok = (np.abs(den) > 1e-12) & (t > 0) & (s >= 0) & (s <= 1)
    r = np.where(ok, t, np.inf).min(1) if segs.size else np.full(a.size, np.inf)
    if sigma > 0:
        r = r + (rng or np.random.default_rng()).normal(0.0, sigma, r.shape)
    return np.where(r < max_range, r, np.inf)


def scan_of(pose, segments, angles=LADAR_ANGLES, max_range=8.0, sigma=0.0, rng=None,
            sensor=(0.0, 0.0, 0.0), time=0.0) -> Scan:
    """A :class:`Scan` from the robot at world ``pose`` with the sensor mounted at
    ``sensor``."""
    sp = geo.compose(np.asarray(pose, dtype=float), np.asarray(sensor, dtype=float))
    r = cast(sp, segments, angles, max_range, sigma, rng)
    return Scan(time, angles, r, sensor=np.asarray(sensor, dtype=float))


def segment_region(p, q, n=200):
    """``(mean, lam, theta)`` of points spread uniformly on the segment ``p``-``q``."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    pts = np.asarray(p, float) + t * (np.asarray(q, float) - np.asarray(p, float))
    mean = pts.mean(0)
    w, v = np.linalg.eigh(np.cov(pts.T, bias=True))
    lam = np.sqrt(np.maximum(w[::-1], 0))
    theta = float(np.arctan2(v[1, 1], v[0, 1]))
    theta = (theta + np.pi / 2) % np.pi - np.pi / 2
    return mean, lam, theta
