"""Motion increments that depend on estimated parameters (``Odometry.extra_jacobians``):
the O(n) prediction against a dense computation, and a turn-rate bias recovered in
simulation."""

from __future__ import annotations

import numpy as np
import pytest

import features.point  # noqa: F401  (registers the point feature)
from cmlkernel import geometry as geo
from cmlkernel.ekf import Ekf, Linearization
from cmlkernel.errors import ShapeError, UnknownEntityError
from cmlkernel.state import EntityKind, State
from cmlkernel.types import Measurement, MeasurementKind, Odometry, Pairing


def _random_state(seed: int) -> tuple[np.random.Generator, State, int, int]:
    """Robot, two points, a 1-dof and a 2-dof parameter, a trajectory pose, a dense
    random positive-definite covariance."""
    rng = np.random.default_rng(seed)
    s = State(np.array([1.0, -2.0, 0.7]), np.eye(3))
    s.add(EntityKind.FEATURE, rng.normal(size=2) * 5, {}, np.eye(2), ftype="point")
    b1 = s.add(EntityKind.PARAMETER, np.array([0.01]), {}, np.eye(1) * 1e-4)
    s.add(EntityKind.FEATURE, rng.normal(size=2) * 5, {}, np.eye(2), ftype="point")
    b2 = s.add(EntityKind.PARAMETER, np.array([-0.02, 0.3]), {}, np.eye(2) * 1e-2)
    s.add_pose_copy()
    n = s.n
    A = rng.normal(size=(n, n))
    s.cov[:] = A @ A.T / n + 0.1 * np.eye(n)
    return rng, s, b1, b2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_prediction_with_extra_jacobians_equals_dense_reference(seed):
    rng, s, b1, b2 = _random_state(seed)
    delta = np.array([0.8, 0.1, 0.2])
    Qu = np.diag([0.01, 0.004, 0.002])
    G1 = rng.normal(size=(3, 1))
    G2 = rng.normal(size=(3, 2))
    x0, P0 = s.mean.copy(), s.cov.copy()
    n = s.n
    # dense reference: x_r' = x_r (+) (delta + G1 b1 + G2 b2), full Jacobian
    i1, i2 = s.entity(b1).slice, s.entity(b2).slice
    u = delta + G1 @ x0[i1] + G2 @ x0[i2]
    new, F, Ju = geo.compose(x0[:3], u, jacobians=True)
    T = np.eye(n)
    T[:3, :3] = F
    T[:3, i1] = Ju @ G1
    T[:3, i2] = Ju @ G2
    E = np.zeros((n, 3))
    E[:3] = Ju
    P_ref = T @ P0 @ T.T + E @ Qu @ E.T
    Ekf(s).predict(Odometry(delta, Qu, extra_jacobians={b1: G1, b2: G2}))
    np.testing.assert_allclose(s.robot, new, atol=1e-12)
    np.testing.assert_allclose(s.mean[3:], x0[3:], atol=0)
    np.testing.assert_allclose(s.cov, P_ref, atol=1e-12)
    np.testing.assert_array_equal(s.cov, s.cov.T)


def test_zero_jacobians_match_plain_prediction_and_fej_uses_them():
    _, s, b1, _ = _random_state(3)
    t = s.snapshot()
    delta, Qu = np.array([0.5, 0.0, 0.1]), np.eye(3) * 1e-3
    Ekf(s).predict(Odometry(delta, Qu, extra_jacobians={b1: np.zeros((3, 1))}))
    Ekf(t).predict(Odometry(delta, Qu))
    np.testing.assert_allclose(s.cov, t.cov, atol=1e-12)
    np.testing.assert_allclose(s.mean, t.mean, atol=1e-15)
    # FEJ: the bias block still enters (robot-bias cross-covariance changes)
    _, f, b1, _ = _random_state(4)
    P0 = f.cov.copy()
    G = np.array([[0.0], [0.0], [1.0]])
    Ekf(f, Linearization.FEJ).predict(Odometry(delta, Qu, extra_jacobians={b1: G}))
    i = f.entity(b1).offset
    assert not np.allclose(f.cov[:3, i], P0[:3, i])
    f.check()


def test_bad_extra_jacobians_are_refused():
    _, s, b1, _ = _random_state(5)
    with pytest.raises(ShapeError):
        Odometry(np.zeros(3), np.eye(3), extra_jacobians={b1: np.zeros((2, 1))})
    with pytest.raises(UnknownEntityError):
        Ekf(s).predict(Odometry(np.zeros(3), np.eye(3), extra_jacobians={999: np.zeros((3, 1))}))
    with pytest.raises(ShapeError):
        Ekf(s).diffuse(b1, np.eye(2))


def test_parameter_entity_is_no_feature_and_diffuse_adds_noise():
    _, s, b1, b2 = _random_state(6)
    assert all(e.kind is EntityKind.FEATURE for e in s.features())
    assert s.entity(b1) not in s.features()
    assert s.entity(b1).angle_indices == ()
    before = s.cov.copy()
    Ekf(s).diffuse(b2, np.diag([1e-3, 2e-3]))
    d = s.cov - before
    sl = s.entity(b2).slice
    np.testing.assert_allclose(d[sl, sl], np.diag([1e-3, 2e-3]))
    d[sl, sl] = 0
    assert np.all(d == 0)


def test_constant_turn_rate_bias_is_recovered():
    """A unicycle whose gyro/steering reads ``omega - beta``: with the bias as a state
    and known point landmarks, the filter finds ``beta`` within its own uncertainty."""
    rng = np.random.default_rng(11)
    beta = 0.03  # rad/s
    v, dt = 1.0, 0.1
    s = State(np.zeros(3), np.eye(3) * 1e-6)
    R = np.diag([0.05**2, np.deg2rad(1.0) ** 2])
    marks = [np.array([5.0 * np.cos(a), 5.0 * np.sin(a) + 5.0]) for a in np.linspace(0, 6, 8)]
    ids = [s.add(EntityKind.FEATURE, m, {}, np.eye(2) * 1e-8, ftype="point") for m in marks]
    b = s.add(EntityKind.PARAMETER, np.zeros(1), {}, np.eye(1) * 0.1**2)
    ekf = Ekf(s)
    truth = np.zeros(3)
    sig_w = 0.01
    for k in range(600):
        w_true = 0.2
        w_meas = w_true - beta + rng.normal() * sig_w
        truth = geo.compose(truth, geo.unicycle_increment(v, w_true, dt))
        u, J = geo.unicycle_increment(v, w_meas, dt, jacobians=True)
        Qu = J @ np.diag([1e-4, sig_w**2]) @ J.T + np.eye(3) * 1e-10
        ekf.predict(Odometry(u, Qu, extra_jacobians={b: J[:, 1:2]}))
        if k % 5 == 0:
            pairs = []
            for fid, m in zip(ids, marks):
                d = geo.inverse_transform_point(truth, m)
                z = np.array([np.hypot(*d), np.arctan2(d[1], d[0])])
                z = z + rng.multivariate_normal(np.zeros(2), R)
                pairs.append(Pairing(Measurement(MeasurementKind.RANGE_BEARING, z, R), fid))
            ekf.update(pairs)
    est = float(s.x(b)[0])
    sigma = float(np.sqrt(s.cov[s.entity(b).offset, s.entity(b).offset]))
    assert sigma < 0.01
    assert abs(est - beta) < 3 * sigma
    assert np.hypot(*(s.robot[:2] - truth[:2])) < 0.2
