from typing import ClassVar

import numpy as np
from cmlkernel import geometry as geo
from cmlkernel import (Cml, FeatureType, FilterConfig, Initialization, Measurement,
                       Prediction, Velocity, register_feature)


@register_feature
class Beacon(FeatureType):
    name: ClassVar[str] = "beacon"
    dim: ClassVar[int] = 2
    measurement_kinds: ClassVar[frozenset] = frozenset({"offset"})

    def measure(self, sensor_pose, x, kind):          # z = R(phi)^T (p - t)
        d = np.asarray(x, float) - np.asarray(sensor_pose, float)[..., :2]
        phi = np.broadcast_to(np.asarray(sensor_pose, float)[..., 2], d.shape[:-1])
        c, s = np.cos(phi), np.sin(phi)
        z = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
        Rt = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)   # R^T
        H_pose = np.concatenate([-Rt, np.stack([z[..., 1], -z[..., 0]], -1)[..., None]], -1)
        return Prediction(z, H_pose, Rt)

    def invert(self, sensor_pose, measurement):        # p = t + R(phi) z
        c, s = np.cos(sensor_pose[2]), np.sin(sensor_pose[2])
        R = np.array([[c, -s], [s, c]])
        Rz = R @ measurement.z
        G_pose = np.array([[1.0, 0.0, -Rz[1]], [0.0, 1.0, Rz[0]]])
        return Initialization(sensor_pose[:2] + Rz, (G_pose,), (R,))


rng = np.random.default_rng(int(__import__('sys').argv[1]))
beacons = rng.uniform(-8.0, 8.0, (6, 2))
cml = Cml(FilterConfig(association="jcbb"))
truth = np.zeros(3)
Q, R = np.diag([0.01**2, 0.01**2]), 0.05**2 * np.eye(2)
for k in range(200):
    v, w, dt = 0.5, 0.1, 0.5
    truth = geo.compose(truth, geo.unicycle_increment(v, w, dt))   # the exact arc
    c, s = np.cos(truth[2]), np.sin(truth[2])
    zs = [Measurement("offset", np.array([[c, s], [-s, c]]) @ (b - truth[:2])
                      + rng.normal(0.0, 0.05, 2), R) for b in beacons]
    cml.step(Velocity(v + rng.normal(0, 0.01), w + rng.normal(0, 0.01), dt, Q), zs)
print(len(cml.map()), end=' ')
print(round(float(np.linalg.norm(cml.robot_pose()[0][:2] - truth[:2])),3))

