"""EKF against the closed-form linear Kalman filter, and its numerical safeguards."""

from __future__ import annotations

from collections.abc import Hashable
from typing import ClassVar

import numpy as np
import pytest

from cmlkernel.ekf import Ekf, Linearization
from cmlkernel.errors import CmlError
from cmlkernel.feature import FeatureType, Prediction, get_feature_type, register_feature
from cmlkernel.state import ROBOT_ID, EntityKind, State
from cmlkernel.types import Measurement, MeasurementKind, Odometry, Pairing


@register_feature
class OffsetFeature(FeatureType):
    """A user plug-in with a linear model: the feature minus the sensor position, in the world
    axes (a linear problem while the heading is exactly known)."""

    name: ClassVar[str] = "test_offset"
    dim: ClassVar[int] = 2
    measurement_kinds: ClassVar[frozenset[Hashable]] = frozenset({"offset"})

    def measure(self, sensor_pose, x, kind):
        s = np.asarray(sensor_pose, float)
        x = np.asarray(x, float)
        z = x - s[..., :2]
        shape = z.shape[:-1]
        Hs = np.zeros(shape + (2, 3))
        Hs[..., 0, 0] = Hs[..., 1, 1] = -1.0
        Hf = np.broadcast_to(np.eye(2), shape + (2, 2)).copy()
        return Prediction(z, Hs, Hf)


def _linear_problem(seed):
    rng = np.random.default_rng(seed)
    P0 = np.diag([0.2, 0.3, 0.0])
    s = State(np.array([0.5, -0.2, 0.0]), P0)
    ft = get_feature_type("test_offset")
    for _ in range(4):
        x = rng.normal(size=2) * 3
        s.add(EntityKind.FEATURE, x, {ROBOT_ID: rng.normal(size=(2, 3)) * [1, 1, 0]},
              np.diag(rng.uniform(0.1, 1, 2)), ftype=ft.name)
    return rng, s


@pytest.mark.parametrize("joseph", [False, True])
def test_update_equals_closed_form_kalman(joseph):
    rng, s = _linear_problem(0)
    ekf = Ekf(s, joseph=joseph)
    feats = [e.id for e in s.features()]
    # an odometry step with no heading change keeps the problem linear
    odo = Odometry(np.array([1.0, 0.5, 0.0]), np.diag([0.01, 0.02, 0.0]))
    x = s.mean.copy()
    P = s.cov.copy()
    F = np.eye(x.size)
    x[:2] += odo.delta[:2]
    Q = np.zeros_like(P)
    Q[:3, :3] = odo.cov
    P = F @ P @ F.T + Q
    ekf.predict(odo)
    np.testing.assert_allclose(s.mean, x, atol=1e-12)
    np.testing.assert_allclose(s.cov, P, atol=1e-12)

    pairs, zs, Hs, Rs = [], [], [], []
    for fid in feats[:3]:
        R = np.diag(rng.uniform(0.01, 0.1, 2))
        z = s.x(fid) - s.robot[:2] + rng.normal(size=2) * 0.1
        pairs.append(Pairing(Measurement("offset", z, R), fid))
        H = np.zeros((2, x.size))
        H[:, :2] = -np.eye(2)
        H[:, s.slice(fid)] = np.eye(2)
        zs.append(z), Hs.append(H), Rs.append(R)
    H = np.vstack(Hs)
    R = np.zeros((6, 6))
    for i, Ri in enumerate(Rs):
        R[2 * i:2 * i + 2, 2 * i:2 * i + 2] = Ri
    nu = np.concatenate(zs) - H @ x
    S = H @ P @ H.T + R
    K = np.linalg.solve(S, H @ P).T
    x_kf = x + K @ nu
    P_kf = (np.eye(x.size) - K @ H) @ P
    res = ekf.update(pairs)
    np.testing.assert_allclose(s.mean, x_kf, atol=1e-10)
    np.testing.assert_allclose(s.cov, P_kf, atol=1e-10)
    np.testing.assert_allclose(res.S, S, atol=1e-12)
    assert res.nis == pytest.approx(nu @ np.linalg.solve(S, nu), rel=1e-10)
    assert res.dof == 6
    np.testing.assert_array_equal(s.cov, s.cov.T)


def test_prediction_touches_only_robot_rows():
    rng = np.random.default_rng(1)
    s = State(np.zeros(3), np.diag([0.1, 0.1, 0.05]))
    for _ in range(3):
        s.add(EntityKind.FEATURE, rng.normal(size=2), {ROBOT_ID: rng.normal(size=(2, 3))},
              np.eye(2), ftype="point")
    ekf = Ekf(s)
    before = s.cov.copy()
    ekf.predict(Odometry(np.array([0.3, 0.1, 0.2]), np.eye(3) * 1e-3))
    np.testing.assert_array_equal(s.cov[3:, 3:], before[3:, 3:])
    assert not np.allclose(s.cov[:3, 3:], before[:3, 3:])
    np.testing.assert_array_equal(s.cov, s.cov.T)


def test_point_feature_update_reduces_uncertainty_and_stays_pd():
    s = State(np.zeros(3), np.diag([0.1, 0.1, 0.01]))
    pt = get_feature_type("point")
    m = Measurement(MeasurementKind.RANGE_BEARING, [5.0, 0.3], np.diag([0.01, 1e-4]))
    init = pt.initialize(s.robot, m)
    fid = s.add(EntityKind.FEATURE, init.x, {ROBOT_ID: init.G_poses[0]},
                init.noise_covariance([m]), ftype="point")
    ekf = Ekf(s)
    ekf.predict(Odometry(np.array([1.0, 0.0, 0.05]), np.diag([0.01, 0.01, 0.001])))
    tr = np.trace(s.cov)
    ekf.update([Pairing(m, fid)])
    assert np.trace(s.cov) < tr
    s.check()


def test_fej_uses_first_estimate_and_ideal_needs_truth():
    s = State(np.zeros(3), np.diag([0.1, 0.1, 0.01]))
    pt = get_feature_type("point")
    m = Measurement(MeasurementKind.RANGE_BEARING, [5.0, 0.3], np.diag([0.01, 1e-4]))
    init = pt.initialize(s.robot, m)
    fid = s.add(EntityKind.FEATURE, init.x, {ROBOT_ID: init.G_poses[0]},
                init.noise_covariance([m]), ftype="point")
    s.x(fid)[:] += [0.5, -0.5]  # the estimate has moved since the first estimate
    ekf = Ekf(s, Linearization.FEJ)
    lin = ekf.linearize([Pairing(m, fid)])
    expect = pt.predict(ekf.robot_prior, s.entity(fid).first_estimate, m.kind)
    np.testing.assert_allclose(lin.H[:, 3:5], expect.H_feature)
    ideal = Ekf(s, Linearization.IDEAL)
    with pytest.raises(CmlError, match="true"):
        ideal.linearize([Pairing(m, fid)])
