"""The spatial index of the view pre-filter against brute force: the grid's disc queries
against distances to every point, and the indexed candidates against the view test run on
every feature of the map, on generated maps that grow, move, shrink and restart."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import chdtri

import features  # noqa: F401  (registers the feature types)
from cmlkernel.association import AssociationConfig, KnownAssociation, candidate_features
from cmlkernel.association.compatibility import VIEW_MARGIN_STEP
from cmlkernel.association.nn import label_index
from cmlkernel.association.spatial import GridIndex, positioned, view_index
from cmlkernel.ekf import Ekf
from cmlkernel.feature import get_feature_type
from cmlkernel.geometry import compose
from cmlkernel.state import ROBOT_ID, EntityKind, State
from cmlkernel.types import Measurement, MeasurementKind, Odometry, Pairing

RB = MeasurementKind.RANGE_BEARING
POINT = get_feature_type("point")
R = np.diag([0.05**2, np.radians(1.0) ** 2])


@pytest.mark.parametrize("seed", range(10))
def test_grid_disc_queries_hold_every_point_inside(seed):
    rng = np.random.default_rng(seed)
    cell = rng.uniform(0.5, 8.0)
    grid = GridIndex(cell)
    pos = {}
    for key in range(400):
        pos[key] = rng.uniform(-60, 60, 2)
        grid.insert(key, pos[key])
    for _ in range(30):
        # moves of every size (most under the slack, some across many cells), removals
        for key in rng.choice(list(pos), size=60, replace=False):
            pos[int(key)] = pos[int(key)] + rng.normal(0, rng.choice([0.05, 0.5, 5.0]), 2)
        for key in rng.choice(list(pos), size=5, replace=False):
            grid.remove(int(key))
            del pos[int(key)]
        for key in range(max(pos) + 1, max(pos) + 6):
            pos[key] = rng.uniform(-60, 60, 2)
            grid.insert(key, pos[key])
        keys = grid.slots()
        grid.refresh(np.array([pos[k] for k in keys]))
        c, r = rng.uniform(-70, 70, 2), rng.uniform(0.1, 30.0)
        inside = {k for k, p in pos.items() if np.hypot(*(p - c)) <= r}
        got = grid.query_disc(c, r)
        assert inside <= set(got)
        assert len(got) == len(set(got))
        assert set(got) <= set(pos)
    assert len(grid) == len(pos)


def test_only_position_types_are_indexed():
    assert positioned("point")
    assert not positioned("line")  # (rho, theta): no position to bin


def uncertain_map(rng, n, side=80.0):
    """Point features of a wide map: most from range-bearing measurements of an uncertain
    robot (cross-covariances), some with metres of uncertainty."""
    s = State(np.array([side / 2, side / 2, 0.0]), np.diag([0.04, 0.04, 0.003]))
    for _ in range(n):
        add_feature(rng, s, side)
    return s


def add_feature(rng, s, side):
    if rng.random() < 0.1:
        s.add(EntityKind.FEATURE, rng.uniform(0, side, 2), {},
              np.eye(2) * rng.uniform(0.5, 9.0), ftype="point", label=s.next_id)
        return
    p = rng.uniform(0, side, 2)
    d = p - s.robot[:2]
    z = np.array([np.hypot(*d), math.atan2(d[1], d[0]) - s.robot[2]])
    m = Measurement(RB, z, R)
    init = POINT.initialize(s.robot, m)
    s.add(EntityKind.FEATURE, init.x, {ROBOT_ID: init.G_poses[0]},
          init.noise_covariance([m]), ftype="point", label=s.next_id)


def sensor_batch(rng):
    out = []
    for _ in range(int(rng.integers(1, 3))):
        sensor = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3),
                           rng.uniform(-np.pi, np.pi)])
        attrs = {"max_range": float(rng.uniform(4.0, 25.0)),
                 "fov": float(rng.choice([math.pi / 2, math.pi, 2 * math.pi]))}
        for _ in range(3):
            out.append(Measurement(RB, [rng.uniform(1, 10), rng.uniform(-1, 1)], R,
                                   sensor=sensor, attrs=attrs))
    return out


def brute(ekf, meas, cfg):
    """The view test feature by feature: each feature's own range extension (n sigma of
    its position relative to the robot, rounded up to 5 cm), the view widened by the
    heading uncertainty, ``in_view`` called once per feature and sensor."""
    s = ekf.state
    # entries read through State.cov_block: a whole-matrix read would make the index
    # rebuild, and the incremental upkeep is what is under test
    n1 = math.sqrt(float(chdtri(1, 1.0 - cfg.gate_probability)))
    n2 = math.sqrt(float(chdtri(2, 1.0 - cfg.gate_probability)))
    widen = 2.0 * n1 * math.sqrt(s.cov_block([2])[0, 0])
    views = {(m.sensor.tobytes(), m.attrs["max_range"], m.attrs["fov"]): m for m in meas}
    out = []
    for e in s.features():
        o = e.offset
        B = s.cov_block([o, o + 1, 0, 1])
        C = B[:2, :2] + B[2:, 2:] - B[:2, 2:] - B[2:, :2]
        extra = n2 * math.sqrt(max(np.linalg.eigvalsh(C)[-1], 0.0))
        extra = math.ceil(extra / VIEW_MARGIN_STEP) * VIEW_MARGIN_STEP
        for m in views.values():
            sp = compose(s.robot, m.sensor)
            fov = min(m.attrs["fov"] + widen, 2 * math.pi)
            if POINT.in_view(sp, s.x(e.id), m.attrs["max_range"] + extra, fov,
                             cfg.view_margin)[0]:
                out.append(e.id)
                break
    return out


@pytest.mark.parametrize("seed", range(8))
def test_indexed_candidates_equal_the_view_test_on_every_feature(seed):
    rng = np.random.default_rng(100 + seed)
    s = uncertain_map(rng, 200)
    ekf = Ekf(s)
    cfg = AssociationConfig(view_margin=float(rng.uniform(0.0, 1.0)),
                            gate_probability=float(rng.choice([0.95, 0.999])))
    seen = 0
    index = None
    for step in range(30):
        ekf.predict(Odometry(np.array([rng.uniform(0, 3), 0.0, rng.normal(0, 0.2)]),
                             np.diag([0.01, 0.01, 0.002])))
        meas = sensor_batch(rng)
        got = [e.id for e in candidate_features(ekf, meas, None, cfg)]
        assert got == brute(ekf, meas, cfg)
        seen += len(got)
        index = index or view_index(s, 1.0)
        feats = [e.id for e in s.features()]
        event = step % 5
        if event == 0:  # an update: every feature moves a little, covariances shrink
            pairs = []
            for fid in rng.choice(feats, size=4, replace=False):
                z = POINT.predict(s.robot, s.x(int(fid)), RB).z + rng.normal(0, [0.3, 0.05])
                pairs.append(Pairing(Measurement(RB, z, R), int(fid)))
            ekf.update(pairs)
        elif event == 1:  # features moved far (a loop closure) through the mean
            sel = rng.choice(feats, size=30, replace=False)
            for fid in sel:
                s.x(int(fid))[:] += rng.normal(0, 4.0, 2)
        elif event == 2:  # deletions
            s.remove(*(int(f) for f in rng.choice(feats, size=6, replace=False)))
        elif event == 3:  # new features
            for _ in range(8):
                add_feature(rng, s, 80.0)
        elif step == 24:  # a new local map
            s.restart(s.robot.copy(), np.diag([1e-4, 1e-4, 1e-5]))
            for _ in range(100):
                add_feature(rng, s, 80.0)
    assert seen > 0
    # kept in step incrementally: rebuilt only after the removals and the restart
    assert index is not None and index.rebuilds <= 8 and index.rebinned > 0


def test_index_follows_only_the_features_in_view():
    # a 2000-feature map: a query re-bins nothing when nothing moved, and returns the
    # features near the sensor, not the map
    rng = np.random.default_rng(5)
    s = State(np.array([100.0, 100.0, 0.0]), np.eye(3) * 1e-4)
    for p in rng.uniform(0, 200, (2000, 2)):
        s.add(EntityKind.FEATURE, p, {}, np.eye(2) * 1e-3, ftype="point")
    ekf = Ekf(s)
    m = Measurement(RB, [2.0, 0.1], R, attrs={"max_range": 10.0, "fov": math.pi})
    cfg = AssociationConfig(view_margin=0.5)
    candidate_features(ekf, [m], None, cfg)
    idx = view_index(s, 5.0)
    before = idx.rebinned, idx.rebuilds
    got = candidate_features(ekf, [m], None, cfg)
    assert (idx.rebinned, idx.rebuilds) == before
    assert got and [e.id for e in got] == brute(ekf, [m], cfg)
    near = idx.candidates(s, [s.robot[:2]], 10.5, 0.01, 3.0)
    assert 0 < len(near) < 200  # the disc holds about 0.4 % of the map


@pytest.mark.parametrize("seed", range(4))
def test_label_index_equals_the_labels_of_the_map(seed):
    rng = np.random.default_rng(seed)
    s = uncertain_map(rng, 60)
    for step in range(30):
        feats = [e.id for e in s.features()]
        if step % 3 == 0:
            s.remove(*(int(f) for f in rng.choice(feats, size=3, replace=False)))
        else:
            for _ in range(4):
                add_feature(rng, s, 80.0)
            # a label held twice: the later feature takes it, as in storage order
            s.add(EntityKind.FEATURE, np.zeros(2), {}, np.eye(2), ftype="point",
                  label=s.entity(feats[0]).label)
        expect = {e.label: e.id for e in s.features() if e.label is not None}
        assert label_index(s) == expect
    m = Measurement(RB, [1.0, 0.0], R, label=s.features()[-1].label)
    h = KnownAssociation().associate(Ekf(s), [m])
    assert [p.feature_id for p in h.pairings] == [s.features()[-1].id]
