"""The covariance kept as its upper triangle: the in-place rank-k update against dense
products, the accessors against the mirrored matrix, growth in place against a state that
never grows, and the EKF update against an independent dense computation."""

from __future__ import annotations

import numpy as np
import pytest

import features  # noqa: F401  (registers the point feature)
from cmlkernel.ekf import Ekf
from cmlkernel.feature import get_feature_type
from cmlkernel.linalg import syrk_upper_inplace
from cmlkernel.state import ROBOT_ID, EntityKind, State
from cmlkernel.types import Measurement, MeasurementKind, Odometry, Pairing

RB = MeasurementKind.RANGE_BEARING
POINT = get_feature_type("point")
R = np.diag([0.05**2, np.radians(1.0) ** 2])


@pytest.mark.parametrize("n, cap, k", [(1, 1, 1), (7, 10, 3), (64, 64, 20), (130, 171, 2)])
def test_syrk_updates_only_the_upper_triangle_of_the_leading_block(n, cap, k):
    rng = np.random.default_rng(n)
    storage = rng.normal(size=(cap, cap))
    before = storage.copy()
    W = rng.normal(size=(n, k))
    syrk_upper_inplace(storage, n, W)
    iu = np.triu_indices(n)
    expect = before[:n, :n] - W @ W.T
    np.testing.assert_allclose(storage[:n, :n][iu], expect[iu], rtol=1e-12, atol=1e-12)
    il = np.tril_indices(n, -1)
    assert np.array_equal(storage[:n, :n][il], before[:n, :n][il])
    assert np.array_equal(storage[n:], before[n:])
    assert np.array_equal(storage[:, n:], before[:, n:])


def grown_state(rng, n_features, capacity=4):
    s = State(rng.normal(size=3), np.diag([0.04, 0.03, 0.004]), capacity=capacity)
    for _ in range(n_features):
        z = np.array([rng.uniform(1, 20), rng.uniform(-np.pi, np.pi)])
        m = Measurement(RB, z, R)
        init = POINT.initialize(s.robot, m)
        s.add(EntityKind.FEATURE, init.x, {ROBOT_ID: init.G_poses[0]},
              init.noise_covariance([m]), ftype="point")
    return s


def pairings_for(rng, s, count):
    out = []
    for fid in rng.choice([e.id for e in s.features()], size=count, replace=False):
        z = POINT.predict(s.robot, s.x(int(fid)), RB).z + rng.normal(0, [0.05, 0.017])
        out.append(Pairing(Measurement(RB, z, R), int(fid)))
    return out


def dense_update(x, P, s, pairings):
    """The textbook EKF update with a dense m x n Jacobian and an explicit gain."""
    lin = Ekf(s).linearize(pairings)
    H = np.zeros((lin.nu.size, x.size))
    H[:, lin.cols] = lin.H
    S = H @ P @ H.T + lin.R
    K = np.linalg.solve(S, H @ P).T
    return x + K @ lin.nu, P - K @ S @ K.T


@pytest.mark.parametrize("seed", range(6))
def test_update_on_the_triangle_matches_the_dense_update(seed):
    rng = np.random.default_rng(seed)
    s = grown_state(rng, 20 + 30 * seed)
    ekf = Ekf(s)
    for _ in range(4):
        x0, P0 = s.mean.copy(), s.cov.copy()
        pairs = pairings_for(rng, s, int(rng.integers(1, 8)))
        x1, P1 = dense_update(x0, P0, s, pairs)
        ekf.update(pairs)
        mirrors = s.mirrors
        # accessors read the triangle: no mirror, same values as the dense result
        idx = rng.choice(s.n, size=9, replace=False)
        np.testing.assert_allclose(s.cov_rows(idx), P1[idx], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(s.cov_block(idx), P1[np.ix_(idx, idx)], rtol=1e-9,
                                   atol=1e-12)
        a, b = rng.integers(0, s.n, size=(2, 5, 3))
        np.testing.assert_allclose(s.cov_at(a, b), P1[a, b], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(s.robot_cov, P1[:3, :3], rtol=1e-9, atol=1e-14)
        assert s.mirrors == mirrors
        P = s.cov  # the whole matrix: mirrored once, exactly symmetric
        assert s.mirrors == mirrors + 1
        assert np.array_equal(P, P.T)
        np.testing.assert_allclose(P, P1, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(s.mean, x1, rtol=1e-9, atol=1e-12)
        assert np.min(np.linalg.eigvalsh(P)) > 0
        # a prediction after the update writes the robot rows of the triangle
        ekf.predict(Odometry(np.array([0.3, 0.0, 0.02]), np.eye(3) * 1e-4))
        s.check()


def test_growth_in_place_gives_the_state_that_never_grew():
    rng = np.random.default_rng(7)
    a = State(np.zeros(3), np.diag([0.04, 0.03, 0.004]), capacity=4)
    b = State(np.zeros(3), np.diag([0.04, 0.03, 0.004]), capacity=2000)
    for step in range(400):
        z = np.array([rng.uniform(1, 20), rng.uniform(-np.pi, np.pi)])
        m = Measurement(RB, z, R)
        for s in (a, b):
            init = POINT.initialize(s.robot, m)
            s.add(EntityKind.FEATURE, init.x, {ROBOT_ID: init.G_poses[0]},
                  init.noise_covariance([m]), ftype="point")
        if step % 7 == 3:  # updates between growths: the triangle alone is current
            pairs = pairings_for(rng, a, 2)
            Ekf(a).update(pairs)
            Ekf(b).update(pairs)
    assert a.reallocations > 20 and b.reallocations == 0
    assert a.capacity < 1.2 * a.n
    np.testing.assert_allclose(a.cov, b.cov, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(a.mean, b.mean, rtol=1e-12, atol=1e-15)


def test_growth_with_a_view_held_elsewhere_copies_and_leaves_the_view_valid():
    rng = np.random.default_rng(3)
    s = grown_state(rng, 10, capacity=23)
    view = s.cov
    before = view.copy()
    grown_state_rows = s.n
    for _ in range(20):  # past the capacity: must not free the memory the view reads
        s.add(EntityKind.FEATURE, rng.normal(size=2), {ROBOT_ID: rng.normal(size=(2, 3))},
              np.eye(2) * 0.1, ftype="point")
    assert s.capacity > 23
    assert np.array_equal(view, before)
    np.testing.assert_array_equal(s.cov[:grown_state_rows, :grown_state_rows], before)


def test_remove_after_an_update_keeps_the_marginal():
    rng = np.random.default_rng(11)
    s = grown_state(rng, 40)
    Ekf(s).update(pairings_for(rng, s, 5))
    ids = [e.id for e in s.features()]
    gone = [ids[3], ids[17], ids[30]]
    keep = [i for i in [ROBOT_ID, *ids] if i not in gone]
    x_ref, P_ref = s.marginal(keep)
    s.remove(*gone)
    np.testing.assert_allclose(s.cov, P_ref, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(s.mean, x_ref, rtol=1e-13, atol=1e-15)
    s.remove(ids[5])
    Ekf(s).update(pairings_for(rng, s, 3))
    s.check()


def test_a_state_pickles_and_copies_with_its_covariance():
    import copy
    import pickle

    rng = np.random.default_rng(2)
    s = grown_state(rng, 30)
    Ekf(s).update(pairings_for(rng, s, 3))  # only the upper triangle current
    for t in (pickle.loads(pickle.dumps(s)), copy.deepcopy(s)):
        assert np.array_equal(t.cov, s.cov) and np.array_equal(t.mean, s.mean)
        assert [e.id for e in t] == [e.id for e in s]
        t.add(EntityKind.FEATURE, np.zeros(2), {ROBOT_ID: np.ones((2, 3))}, np.eye(2),
              ftype="point")  # grows from its compact storage
        Ekf(t).update(pairings_for(rng, t, 2))
        t.check()


def test_innovation_cov_alone_equals_the_one_beside_the_gain():
    rng = np.random.default_rng(4)
    s = grown_state(rng, 60)
    ekf = Ekf(s)
    ekf.update(pairings_for(rng, s, 4))  # only the triangle current
    lin = ekf.linearize(pairings_for(rng, s, 6))
    _, S = ekf.innovation_covariance(lin)
    H = np.zeros((lin.nu.size, s.n))
    H[:, lin.cols] = lin.H
    np.testing.assert_allclose(ekf.innovation_cov(lin), S, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(S, H @ s.cov @ H.T + lin.R, rtol=1e-12, atol=1e-15)
