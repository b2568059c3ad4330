"""A user-defined 3-dof feature type (a corner: a point with an orientation, measured by
range, bearing and relative orientation), defined here through the public feature
contract and ``register_feature`` only, mapped with JCBB under every linearization.

A corner world: 24 corners along a 40 x 20 m rectangular loop, two laps, range 10 m,
180 deg. With first-estimate Jacobians the map must hold exactly the 24 corners, as
with the standard linearization.
"""

from __future__ import annotations

from collections.abc import Hashable
from typing import ClassVar

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.feature import (
    FeatureType,
    Initialization,
    Prediction,
    get_feature_type,
    register_feature,
)
from cmlkernel.pipeline import Cml, FilterConfig
from cmlkernel.types import Measurement, Velocity

CORNER = "corner_rbo"


@register_feature
class Corner(FeatureType):
    """State ``(x, y, phi)`` (m, m, rad, world frame); measurement ``(range, bearing,
    phi - sensor heading)`` (m, rad, rad), both angles wrapped."""

    name: ClassVar[str] = "test_corner"
    dim: ClassVar[int] = 3
    measurement_kinds: ClassVar[frozenset[Hashable]] = frozenset({CORNER})
    state_angles: ClassVar[tuple[int, ...]] = (2,)

    def measurement_angles(self, kind):
        return (1, 2)

    def measure(self, sensor_pose, x, kind):
        s = np.asarray(sensor_pose, float)
        x = np.asarray(x, float)
        d = x[..., :2] - s[..., :2]
        heading = np.broadcast_to(s[..., 2], d.shape[:-1])
        q = d[..., 0] ** 2 + d[..., 1] ** 2
        r = np.sqrt(q)
        b = geo.wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - heading)
        o = geo.wrap_angle(np.broadcast_to(x[..., 2], r.shape) - heading)
        z = np.stack([r, b, o], axis=-1)
        shape = r.shape
        Hs = np.zeros(shape + (3, 3))
        Hf = np.zeros(shape + (3, 3))
        Hs[..., 0, 0] = -d[..., 0] / r
        Hs[..., 0, 1] = -d[..., 1] / r
        Hs[..., 1, 0] = d[..., 1] / q
        Hs[..., 1, 1] = -d[..., 0] / q
        Hs[..., 1, 2] = -1.0
        Hs[..., 2, 2] = -1.0
        Hf[..., 0, 0] = d[..., 0] / r
        Hf[..., 0, 1] = d[..., 1] / r
        Hf[..., 1, 0] = -d[..., 1] / q
        Hf[..., 1, 1] = d[..., 0] / q
        Hf[..., 2, 2] = 1.0
        return Prediction(z, Hs, Hf)

    def invert(self, sensor_pose, measurement):
        s = np.asarray(sensor_pose, float)
        r, b, o = measurement.z
        a = s[2] + b
        x = np.array([s[0] + r * np.cos(a), s[1] + r * np.sin(a), geo.wrap_angle(s[2] + o)])
        Gs = np.array([[1.0, 0.0, -r * np.sin(a)], [0.0, 1.0, r * np.cos(a)], [0.0, 0.0, 1.0]])
        Gz = np.array([[np.cos(a), -r * np.sin(a), 0.0], [np.sin(a), r * np.cos(a), 0.0],
                       [0.0, 0.0, 1.0]])
        return Initialization(x, (Gs,), (Gz,))

    def in_view(self, sensor_pose, x, max_range, fov, margin=0.0):
        x = np.asarray(x, float).reshape(-1, 3)
        d = x[:, :2] - sensor_pose[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        b = geo.wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - sensor_pose[2])
        return (r <= max_range + margin) & (np.abs(b) <= fov / 2 + np.arctan2(margin, r))


def test_corner_jacobians_match_finite_differences():
    ft = get_feature_type("test_corner")
    rng = np.random.default_rng(0)
    for _ in range(10):
        s = rng.uniform(-3, 3, 3)
        x = np.concatenate([s[:2] + rng.uniform(2, 5, 2), rng.uniform(-3, 3, 1)])
        p = ft.measure(s, x, CORNER)
        eps = 1e-6
        for k in range(3):
            e = np.zeros(3)
            e[k] = eps
            num_s = ft.innovation(ft.measure(s + e, x, CORNER).z, ft.measure(s - e, x, CORNER).z,
                                  CORNER) / (2 * eps)
            num_f = ft.innovation(ft.measure(s, x + e, CORNER).z, ft.measure(s, x - e, CORNER).z,
                                  CORNER) / (2 * eps)
            np.testing.assert_allclose(p.H_pose[:, k], num_s, atol=1e-6)
            np.testing.assert_allclose(p.H_feature[:, k], num_f, atol=1e-6)


WAYPOINTS = np.array([[0.0, 0.0], [40.0, 0.0], [40.0, 20.0], [0.0, 20.0]])


def corner_world(rng):
    """24 corners, 3 on each side of the rectangle on both sides of the path, 2-4 m off,
    with random orientations (some near +-pi, where an unwrapped difference jumps)."""
    pts = []
    for k in range(4):
        a, b = WAYPOINTS[k], WAYPOINTS[(k + 1) % 4]
        t = (b - a) / np.hypot(*(b - a))
        n = np.array([-t[1], t[0]])
        for f in np.linspace(0.15, 0.85, 6):
            side = 1 if len(pts) % 2 == 0 else -1
            p = a + f * (b - a) + side * n * rng.uniform(2.0, 4.0)
            pts.append([p[0], p[1], rng.uniform(-np.pi, np.pi)])
    return np.array(pts)


def run_corner_world(seed, linearization, laps=2):
    """Run the loop; returns (features mapped, false pairings, true pairings)."""
    rng = np.random.default_rng(seed)
    corners = corner_world(rng)
    ft = get_feature_type("test_corner")
    R = np.diag([0.05**2, np.radians(1.0) ** 2, np.radians(2.0) ** 2])
    dt, speed = 0.2, 1.0
    sig_v, sig_w = 0.05, np.radians(2.0)
    pose = np.array([0.0, 0.0, 0.0])
    cfg = FilterConfig(linearization=linearization, association="jcbb",
                       new_features={CORNER: "test_corner"})
    cml = Cml(cfg, pose.copy(), record=False)
    target, legs, k = 1, 0, 0
    false = true = 0
    while legs < 4 * laps:
        d = WAYPOINTS[target] - pose[:2]
        if np.hypot(*d) < 1.0:
            target = (target + 1) % 4
            legs += 1
            continue
        w = float(np.clip(2.0 * geo.wrap_angle(np.arctan2(d[1], d[0]) - pose[2]),
                          -np.radians(60), np.radians(60)))
        pose = geo.compose(pose, geo.unicycle_increment(speed, w, dt))
        k += 1
        motion = Velocity(speed + rng.normal(0, sig_v), w + rng.normal(0, sig_w), dt,
                          np.diag([sig_v**2, sig_w**2]), time=k * dt)
        meas = []
        if k % 2 == 0:
            seen = ft.in_view(pose, corners, 10.0, np.pi)
            for lab in np.flatnonzero(seen):
                z = ft.measure(pose, corners[lab], CORNER).z + rng.multivariate_normal(
                    np.zeros(3), R)
                z[1:] = geo.wrap_angle(z[1:])
                meas.append(Measurement(CORNER, z, R, time=k * dt, label=int(lab),
                                        attrs={"max_range": 10.0, "fov": np.pi}))
        labels = {e.id: e.label for e in cml.state.features()}
        rep = cml.step(motion, meas, time_s=k * dt)
        for p in rep.pairings:
            ok = labels.get(p.feature_id) == p.measurement.label
            true += ok
            false += not ok
    return len(cml.state.features()), false, true


@pytest.mark.parametrize("linearization", ["standard", "fej"])
@pytest.mark.parametrize("seed", [0, 2])  # seeds that mapped 26 before the fixes
def test_corner_world_maps_exactly_the_true_count(linearization, seed):
    n, false, true = run_corner_world(seed, linearization)
    assert true > 1000
    assert false == 0
    assert n == 24
