"""State bookkeeping against a naive dense reference implementation."""

from __future__ import annotations

import numpy as np
import pytest

from cmlkernel.errors import CovarianceError, NonFiniteError, ShapeError, UnknownEntityError
from cmlkernel.state import ROBOT_ID, EntityKind, State


class NaiveState:
    """Dense reference: full augmentation Jacobian, deletion by index."""

    def __init__(self, pose, cov):
        self.x = np.array(pose, float)
        self.P = np.array(cov, float)
        self.blocks = [(ROBOT_ID, 3)]

    def idx(self, eid):
        o = 0
        for i, d in self.blocks:
            if i == eid:
                return np.arange(o, o + d)
            o += d
        raise KeyError(eid)

    def add(self, eid, mean, jac, noise):
        n, d = self.x.size, mean.size
        G = np.zeros((d, n))
        for i, Gi in jac.items():
            G[:, self.idx(i)] += Gi
        A = np.vstack([np.eye(n), G])
        P = A @ self.P @ A.T
        P[n:, n:] += noise
        self.P = P
        self.x = np.concatenate([self.x, mean])
        self.blocks.append((eid, d))

    def remove(self, eid):
        keep = np.setdiff1d(np.arange(self.x.size), self.idx(eid))
        self.x = self.x[keep]
        self.P = self.P[np.ix_(keep, keep)]
        self.blocks = [b for b in self.blocks if b[0] != eid]


def _spd(rng, d):
    A = rng.normal(size=(d, d))
    return A @ A.T + d * np.eye(d)


@pytest.mark.parametrize("seed", range(5))
def test_random_add_remove_matches_reference(seed):
    rng = np.random.default_rng(seed)
    pose = rng.normal(size=3)
    cov = _spd(rng, 3) * 0.01
    s = State(pose, cov, capacity=4)
    ref = NaiveState(s.mean.copy(), cov)
    for _ in range(60):
        ids = [e.id for e in s]
        if rng.random() < 0.65 or len(ids) < 3:
            d = int(rng.integers(1, 4))
            src = rng.choice(ids, size=min(len(ids), int(rng.integers(1, 3))), replace=False)
            jac = {int(i): rng.normal(size=(d, s.entity(int(i)).dim)) for i in src}
            noise = _spd(rng, d) * 0.1
            mean = rng.normal(size=d)
            kind = EntityKind.FEATURE if rng.random() < 0.7 else EntityKind.POSE
            if kind is EntityKind.POSE:
                d = 3
                jac = {ROBOT_ID: np.eye(3)}
                noise = np.zeros((3, 3))
                mean = s.robot.copy()
            eid = s.add(kind, mean, jac, noise)
            ref.add(eid, mean, jac, noise)
        else:
            victim = int(rng.choice(ids[1:]))
            s.remove(victim)
            ref.remove(victim)
        order = [e.id for e in s]
        assert order == [b[0] for b in ref.blocks]
        np.testing.assert_allclose(s.mean, ref.x, atol=1e-10)
        np.testing.assert_allclose(s.cov, ref.P, atol=1e-8)
    # storage grows geometrically (by a quarter, at least 16), not per entity
    assert s.reallocations <= int(np.ceil(np.log(s.capacity / 16) / np.log(1.25))) + 2


def test_marginal_and_multi_remove():
    rng = np.random.default_rng(1)
    s = State(np.zeros(3), np.eye(3) * 0.1)
    a = s.add(EntityKind.FEATURE, np.ones(2), {ROBOT_ID: rng.normal(size=(2, 3))}, np.eye(2))
    b = s.add(EntityKind.FEATURE, np.ones(2) * 2, {a: np.eye(2)}, np.eye(2))
    c = s.add(EntityKind.FEATURE, np.ones(2) * 3, {ROBOT_ID: rng.normal(size=(2, 3))}, np.eye(2))
    m, P = s.marginal([c, a])
    full = s.cov.copy()
    idx = s.indices([c, a])
    np.testing.assert_allclose(P, full[np.ix_(idx, idx)])
    np.testing.assert_allclose(m, [3, 3, 1, 1])
    s.remove(a, b)
    assert [e.id for e in s] == [ROBOT_ID, c]
    np.testing.assert_allclose(s.cov, full[np.ix_(np.r_[0:3, 7:9], np.r_[0:3, 7:9])])


def test_trajectory_state_copies_robot_rows():
    rng = np.random.default_rng(2)
    s = State(rng.normal(size=3), _spd(rng, 3) * 0.01)
    f = s.add(EntityKind.FEATURE, np.ones(2), {ROBOT_ID: rng.normal(size=(2, 3))}, np.eye(2))
    before = s.cov.copy()
    t = s.add_pose_copy(step=4)
    P = s.cov
    st = s.slice(t)
    np.testing.assert_allclose(s.x(t), s.robot)
    np.testing.assert_allclose(P[st, st], P[0:3, 0:3])
    np.testing.assert_allclose(P[st, s.slice(f)], P[0:3, s.slice(f)])
    np.testing.assert_allclose(P[st, 0:3], P[0:3, 0:3])
    s.remove(t)
    np.testing.assert_allclose(s.cov, before)


def test_bad_input_errors():
    with pytest.raises(ShapeError):
        State(np.zeros(2), np.eye(3))
    with pytest.raises(NonFiniteError):
        State(np.array([0, np.nan, 0]), np.eye(3))
    with pytest.raises(CovarianceError):
        State(np.zeros(3), -np.eye(3))
    s = State(np.zeros(3), np.eye(3))
    with pytest.raises(UnknownEntityError, match="unknown entity id 42"):
        s.remove(42)
    with pytest.raises(ShapeError):
        s.add(EntityKind.FEATURE, np.ones(2), {ROBOT_ID: np.ones((3, 3))})
    with pytest.raises(ShapeError):
        s.remove(ROBOT_ID)


def test_snapshot_is_independent():
    s = State(np.zeros(3), np.eye(3))
    f = s.add(EntityKind.FEATURE, np.ones(2), {ROBOT_ID: np.ones((2, 3))}, np.eye(2))
    snap = s.snapshot()
    s.mean[:] += 1
    s.remove(f)
    assert snap.n == 5 and np.allclose(snap.mean, [0, 0, 0, 1, 1])


@pytest.mark.parametrize("n_features,capacity", [(40, 100), (150, 400), (150, 303)])
def test_subtract_outer_equals_the_dense_update(n_features, capacity):
    """``P -= W W^T`` through the storage rows (above 192 states: whole padded rows) equals
    the dense product, leaves the padding alone and keeps P symmetric."""
    rng = np.random.default_rng(n_features)
    s = State(np.zeros(3), np.eye(3) * 0.1, capacity=capacity)
    for _ in range(n_features):
        s.add(EntityKind.FEATURE, rng.normal(size=2), {ROBOT_ID: rng.normal(size=(2, 3))},
              np.eye(2))
    n = s.n
    s._P[:n, n:] = 7.0  # padding: must stay as it is
    W = rng.normal(size=(n, 5)) * 0.01
    ref = s.cov - W @ W.T
    s.subtract_outer(W)
    np.testing.assert_allclose(s.cov, ref, rtol=0, atol=1e-12)
    assert np.all(s._P[:n, n:] == 7.0)
    if n <= 192:
        np.testing.assert_array_equal(s.cov, s.cov.T)
    else:
        np.testing.assert_allclose(s.cov, s.cov.T, rtol=0, atol=1e-13)
    with pytest.raises(ShapeError):
        s.subtract_outer(W[:-1])
