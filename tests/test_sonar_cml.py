"""Sonar CML: the line and point features as explainers of sonar returns (range model and
beam pre-gates), the scenario sensor, the Hough front end feeding delayed mapping, real
ring data, and the corridor with door mouldings mapped from sonar alone."""

from __future__ import annotations

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.feature import feature_type_for, get_feature_type
from cmlkernel.types import Measurement, MeasurementKind
from tests.helpers import numeric_jacobian

RANGE = MeasurementKind.RANGE
BEAM = np.deg2rad(30.0)


def _sonar(r, sensor=(0.0, 0.0, 0.0), beam=BEAM, margin=None):
    attrs = {"beam_width": beam, "transducer": 0, "max_range": 10.7}
    if margin is not None:
        attrs["beam_margin"] = margin
    return Measurement(RANGE, [r], [[1e-4]], sensor=np.asarray(sensor, float), attrs=attrs)


# ---- the line feature explains a return as the perpendicular distance ------------------
def test_line_range_model_is_the_perpendicular_distance_on_both_sides():
    ft = get_feature_type("line")
    x = np.array([2.0, np.pi / 2])  # the wall y = 2
    for s, expect in (([1.0, 0.5, 0.3], 1.5), ([-3.0, 3.25, -1.0], 1.25)):
        p = ft.measure(np.array(s), x, RANGE)
        assert p.z.shape == (1,) and p.z[0] == pytest.approx(expect)
        sensor = np.array(s)
        np.testing.assert_allclose(
            p.H_pose, numeric_jacobian(lambda q: ft.measure(q, x, RANGE).z, sensor), atol=1e-7)
        np.testing.assert_allclose(
            p.H_feature, numeric_jacobian(lambda q: ft.measure(sensor, q, RANGE).z, x), atol=1e-7)
    # batched over lines, broadcast against one sensor
    xs = np.array([[2.0, np.pi / 2], [3.0, 0.0], [1.0, np.pi]])
    b = ft.measure(np.array([0.5, 0.5, 0.0]), xs, RANGE)
    np.testing.assert_allclose(b.z[:, 0], [1.5, 2.5, 1.5])
    assert b.H_pose.shape == (3, 1, 3) and b.H_feature.shape == (3, 1, 2)
    assert ft.measurement_angles(RANGE) == ()


def test_new_range_features_are_points_unless_asked():
    # the line explains ranges, but range-only sensors keep making points
    assert RANGE in get_feature_type("line").measurement_kinds
    assert feature_type_for(RANGE).name == "point"
    assert feature_type_for(MeasurementKind.LINE).name == "line"


def test_line_pregate_tests_the_beam_around_the_normal():
    ft = get_feature_type("line")
    x = np.array([2.0, np.pi / 2])
    margin = np.deg2rad(5.0)
    # the normal from the sensor to the wall points along +y
    for heading, ok in ((90, True), (90 + 19, True), (90 - 19, True), (90 + 21, False),
                        (0, False), (-90, False)):
        s = np.array([0.0, 0.0, np.deg2rad(heading)])
        assert ft.pregate(x, None, _sonar(2.0, margin=margin), s) is ok, heading
    # from beyond the line the normal flips: a sensor above the wall looks down
    s = np.array([0.0, 3.0, -np.pi / 2])
    assert ft.pregate(x, None, _sonar(1.0, margin=margin), s)
    assert not ft.pregate(x, None, _sonar(1.0, margin=margin), np.array([0.0, 3.0, np.pi / 2]))
    # the default margin comes from the feature's config (5 deg)
    assert ft.pregate(x, None, _sonar(2.0), np.array([0.0, 0.0, np.deg2rad(109)]))
    assert not ft.pregate(x, None, _sonar(2.0), np.array([0.0, 0.0, np.deg2rad(111)]))
    # a range without a beam width (a plain range sensor) is not refused
    plain = Measurement(RANGE, [2.0], [[1e-4]])
    assert ft.pregate(x, None, plain, np.array([0.0, 0.0, 0.0]))


def test_line_extent_grows_with_the_feet_of_sonar_returns():
    ft = get_feature_type("line")
    x = np.array([2.0, np.pi / 2])
    e = ft.new_extent(x, _sonar(2.0), np.array([1.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(e, [[1.0, 2.0], [1.0, 2.0]])
    e = ft.update_extent(e, x, _sonar(2.0), np.array([-0.5, 0.0, np.pi / 2]))
    e = ft.update_extent(e, x, _sonar(2.0), np.array([3.0, 0.1, np.pi / 2]))
    assert sorted(e[:, 0].tolist()) == pytest.approx([-0.5, 3.0])
    np.testing.assert_allclose(e[:, 1], 2.0)


def test_point_pregate_keys_on_the_beam_width():
    ft = get_feature_type("point")
    p = np.array([2.0, 1.0])  # bearing 26.6 deg from the origin
    assert not ft.pregate(p, None, _sonar(2.2), np.array([0.0, 0.0, 0.0]))
    assert ft.pregate(p, None, _sonar(2.2, margin=np.deg2rad(12)), np.array([0.0, 0.0, 0.0]))
    assert ft.pregate(p, None, _sonar(2.2), np.array([0.0, 0.0, np.deg2rad(20)]))
    assert ft.pregates(_sonar(2.2))
    # plain range-only and range-bearing measurements are never pre-gated
    plain = Measurement(RANGE, [2.2], [[1e-4]], attrs={"max_range": 5.0})
    assert ft.pregate(p, None, plain, np.array([0.0, 0.0, np.pi]))
    assert not ft.pregates(plain)
    rb = Measurement(MeasurementKind.RANGE_BEARING, [2.2, 3.0], np.eye(2) * 1e-3)
    assert not ft.pregates(rb)


# ---- association of a ring's returns: one group batched over the transducer poses --------
def _ring_state():
    from cmlkernel.ekf import Ekf
    from cmlkernel.state import EntityKind, State

    rng = np.random.default_rng(4)
    st = State(np.array([1.0, 0.2, 0.3]), np.diag([0.02, 0.03, 0.01]) ** 2)
    lines = [np.array([1.2, np.pi / 2]), np.array([1.3, -np.pi / 2]), np.array([6.0, 0.05])]
    for x in lines:
        st.add(EntityKind.FEATURE, x, {0: rng.normal(0, 0.3, (2, 3))}, np.diag([1e-4, 1e-4]),
               ftype="line")
    for p in ([2.0, 1.2], [3.5, -1.3], [0.2, 1.25]):
        st.add(EntityKind.FEATURE, np.array(p, float), {0: rng.normal(0, 0.3, (2, 3))},
               np.eye(2) * 4e-4, ftype="point")
    return Ekf(st), rng


def test_ring_compatibility_matches_pairwise_linearization():
    """The returns of a ring (24 mountings) form one batched group; every finite distance
    equals the one computed pair by pair through the EKF's linearization, and the
    beam pre-gates remove the pairs outside the beams."""
    from cmlkernel.association.base import ChiSquareTable
    from cmlkernel.association.compatibility import individual_compatibility
    from cmlkernel.types import Pairing
    from sensors.sonar import SonarRingModel

    ekf, rng = _ring_state()
    model = SonarRingModel()
    ring = model.reading(0.0, rng.uniform(0.4, 4.0, 24))
    ms = ring.measurements(model, beam_margin=np.deg2rad(5))
    feats = ekf.state.features()
    comp = individual_compatibility(ekf, ms, feats, ChiSquareTable(0.99))
    assert len(comp._blocks) == 2  # one group per feature type, not one per transducer
    robot = ekf.state.robot
    checked = refused = 0
    for i, m in enumerate(ms):
        sp = geo.compose(robot, m.sensor)
        for j, e in enumerate(comp.features):
            ft = get_feature_type(e.ftype)
            if not ft.pregate(ekf.state.x(e.id), e.extent, m, sp):
                assert np.isinf(comp.d2[i, j])
                refused += 1
                continue
            lin = ekf.linearize([Pairing(m, e.id)])
            _, S = ekf.innovation_covariance(lin)
            d2 = float(lin.nu @ np.linalg.solve(S, lin.nu))
            assert comp.d2[i, j] == pytest.approx(d2, rel=1e-9)
            nu, Hr, Hf, Sij = comp.pair(i, j)
            np.testing.assert_allclose(Sij, S, rtol=1e-9)
            checked += 1
    assert checked > 10 and refused > 10


# ---- real rings: the UCI 24-transducer ring and CARMEN SONAR lines ------------------------
FIX = __import__("pathlib").Path(__file__).parent / "fixtures" / "logs"


def test_readers_produce_sonar_rings_and_measurements():
    from sensors.logs.carmen import CarmenReader
    from sensors.logs.sonar_uci import UciSonarConfig, UciSonarReader
    from sensors.sonar import SonarRing, SonarRingModel

    cfg = UciSonarConfig(n_sensors=4, rate=2.0)
    ring = next(UciSonarReader(FIX / "sonar" / "ring4.csv", config=cfg).events())
    assert isinstance(ring, SonarRing)
    ms = ring.measurements(cfg.model())
    # the 5.000 m reading is the no-echo maximum: three returns, on transducers 0, 1, 3
    assert [m.attrs["transducer"] for m in ms] == [0, 1, 3]
    np.testing.assert_allclose([m.z[0] for m in ms], [0.5, 0.6, 0.7])
    np.testing.assert_allclose(ms[1].sensor, cfg.sensor_poses()[1])
    assert all(m.attrs["beam_width"] == pytest.approx(np.deg2rad(30)) for m in ms)
    # CARMEN: the SONAR line (cone 0.5 rad, offsets given; 11 m is beyond the maximum)
    son = [e for e in CarmenReader(FIX / "carmen" / "small.log").events()
           if isinstance(e, SonarRing)]
    assert len(son) == 1 and son[0].beam_width == 0.5
    model = SonarRingModel(count=2, beam_width_deg=10.0)
    ms = son[0].measurements(model)
    assert len(ms) == 1 and ms[0].z[0] == 1.5 and ms[0].attrs["beam_width"] == 0.5
    np.testing.assert_allclose(ms[0].sensor, [0.1, 0.0, 0.0])
    # a ring without transducer poses takes the model's layout and beam
    bare = SonarRing(0.0, np.array([1.0, 2.0]), np.array([True, True]))
    ms = bare.measurements(model)
    np.testing.assert_allclose(ms[1].sensor, model.poses()[1])
    assert ms[0].attrs["beam_width"] == pytest.approx(np.deg2rad(10.0))
    with pytest.raises(__import__("cmlkernel").errors.ShapeError, match="3 readings"):
        SonarRing(0.0, np.ones(3), np.ones(3, bool)).measurements(model)


def test_readings_out_of_range_are_no_returns():
    from sensors.sonar import SonarRing, SonarRingModel

    model = SonarRingModel(count=6)
    r = np.array([0.10, 0.15, 3.0, 10.7, 12.0, np.nan])
    ring = model.reading(0.0, r)
    ms = ring.measurements(model)
    assert [m.attrs["transducer"] for m in ms] == [1, 2]
    # a ring whose own validity is looser is still held to the model's limits
    loose = SonarRing(0.0, r, np.isfinite(r))
    assert [m.attrs["transducer"] for m in loose.measurements(model)] == [1, 2]
    with pytest.raises(__import__("cmlkernel").errors.ShapeError, match="5 readings for 6"):
        model.reading(0.0, r[:5])


def test_uci_ring_geometry_and_ranges_on_real_returns(real_data):
    """The SCITOS G5 ring followed a wall clockwise around a room (the wall on its left):
    with the reader's clockwise layout the short returns of straight driving come from
    the left-looking transducers, and the returns of the transducers facing that wall
    agree with one straight wall at the ring's geometry. Readings at the 5 m maximum and
    beyond are no returns; every measurement lies within the ring's range limits."""
    from sensors.logs.sonar_uci import UciSonarReader

    p = real_data / "sonar_ring_uci" / "sensor_readings_24.csv"
    if not p.exists():
        pytest.skip(f"UCI sonar data not found at {p}")
    reader = UciSonarReader(p)
    model = reader.config.model()
    rows = list(reader.rows())
    assert len(rows) == 5456
    R = np.stack([ring.ranges for ring, _ in rows])
    V = np.stack([ring.valid for ring, _ in rows])
    # max-range readings (5.000 and the few beyond) are no returns, nothing else is lost
    np.testing.assert_array_equal(V, R < 5.0)
    assert 0.10 < 1.0 - V.mean() < 0.2
    n_meas = sum(len(ring.measurements(model)) for ring, _ in rows[:500])
    assert n_meas == int(V[:500].sum())
    r_valid = R[V]
    assert r_valid.min() >= model.min_range and r_valid.max() < model.max_range
    # heading of each transducer in the robot frame (anticlockwise): left is +90 deg
    head = np.rad2deg(model.poses()[:, 2])
    fwd = np.array([lab == "Move-Forward" for _, lab in rows])
    med = np.array([np.median(R[fwd & V[:, i], i]) for i in range(24)])
    left = np.abs(head - 90) <= 30
    right = np.abs(head + 90) <= 30
    assert med[left].max() < 0.5 * med[right].min()
    assert abs(head[np.argmin(med)] - 90) <= 30
    # the three transducers whose beams hold the wall's normal (75, 90, 105 deg) see one
    # straight wall: perpendicular distances from their ring positions agree
    i75, i90, i105 = (int(np.argmin(np.abs(head - a))) for a in (75, 90, 105))
    ok = fwd & V[:, i75] & V[:, i90] & V[:, i105]
    P = model.poses()
    d = R[ok][:, [i75, i90, i105]] + P[[i75, i90, i105], 1]  # wall distance from the centre
    spread = d.max(axis=1) - d.min(axis=1)
    assert np.median(spread) < 0.1 * np.median(d)


# ---- the simulator fires the whole ring at once ----------------------------------------
def test_ring_echoes_match_one_transducer_at_a_time():
    from sensors.sim.geometry_world import GeometryWorld
    from sensors.sim.sonar import SonarSimulator
    from sensors.sonar import SonarRingModel

    walls = [[[0, 1.2], [4, 1.2]], [[4, 1.2], [4, 1.5]], [[4, 1.5], [5, 1.5]],
             [[5, 1.5], [5, 1.2]], [[5, 1.2], [9, 1.2]], [[0, -1.2], [9, -1.2]],
             [[9, -1.2], [9, 1.2]]]
    world = GeometryWorld.from_mapping(walls=walls, pillars=[[6.0, -0.6, 0.2]])
    sim = SonarSimulator(SonarRingModel())
    rng = np.random.default_rng(3)
    answered = 0
    for _ in range(40):
        pose = np.array([rng.uniform(0.5, 8.5), rng.uniform(-0.8, 0.8), rng.uniform(-np.pi, np.pi)])
        S = geo.compose(pose, sim.model.poses())
        r, lab = sim.echoes(world, S)
        for i, s in enumerate(S):
            r1, lab1 = sim.echo(world, s)
            assert lab[i] == lab1
            assert (np.isinf(r1) and np.isinf(r[i])) or r[i] == pytest.approx(r1, abs=1e-9)
            answered += np.isfinite(r1)
    assert answered > 300


# ---- sonar CML in a corridor with door mouldings -----------------------------------------
SCENARIO = __import__("pathlib").Path(__file__).resolve().parents[1] / "benchmarks" / "scenarios"


def _short_corridor(seed: int) -> dict:
    """The shipped sonar corridor (same ring, front end and filter) shortened to 12 m,
    with two door recesses and a pilaster in each wall, driven twice back and forth."""
    from cmlkernel.config import read_mapping
    from sensors.sim.corridor import CorridorConfig, corridor_walls

    data = read_mapping(SCENARIO / "sonar_corridor.yaml")
    cfg = CorridorConfig(length=12.0, doors_north=(3.0, 8.0), doors_south=(5.5, 9.5),
                         pilasters_north=(6.0,), pilasters_south=(2.5,))
    data["world"] = {"walls": corridor_walls(cfg)}
    data["trajectory"]["waypoints"] = [[1.5, 0.3], [10.5, 0.3], [10.5, -0.3], [1.5, -0.3]]
    data["seed"] = seed
    data["name"] = f"sonar_corridor_12m_seed{seed}"
    return data


def _check_walls(summary: dict) -> None:
    walls = [w for w in summary["walls"] if w["seen"]]
    # the two side walls, the two lines of door recesses and the two end walls
    assert len(walls) == 6
    for w in walls:
        assert w["mapped"], w
        assert w["angle_error_deg"] < 2.0 and w["offset_error_m"] < 0.05, w


def test_sonar_corridor_maps_every_wall_with_consistent_robot_nees():
    """Five seeds: every wall mapped from sonar alone (angle error < 2 deg, offset error
    < 5 cm), corners mapped as points, and the robot NEES inside the 95 % chi-square
    bound (3 dof) on at least 80 % of the steps of the five runs together."""
    from cmlkernel.consistency import chi2_bound
    from sensors.sim.run import simulate
    from sensors.sim.scenario import scenario_from_mapping
    from sensors.sim.sonar_sensor import sonar_map_summary

    nees = []
    for seed in range(1, 6):
        res = simulate(scenario_from_mapping(_short_corridor(seed)), record=False)
        s = sonar_map_summary(res)
        _check_walls(s)
        assert s["n_corners_mapped"] >= 0.5 * s["n_corners_seen"]
        assert s["n_point_features"] <= 1.5 * s["n_corners_seen"]
        assert s["n_line_features_unmatched"] <= 4  # lines no wall explains (corner echoes)
        nees.append(res.robot_nees[1:])
    n = np.concatenate(nees)
    n = n[np.isfinite(n)]
    assert n.size > 3000
    assert np.mean(n <= chi2_bound(3, 0.95)) >= 0.8


@pytest.mark.slow
def test_shipped_30m_sonar_corridor_over_five_seeds():
    """The shipped scenario itself (30 m, eight door recesses, four pilasters, two passes
    back and forth, 2120 steps), five seeds: sonar alone maps every wall within 2 deg and
    5 cm, and the robot NEES is inside the 95 % bound on >= 80 % of the steps."""
    from cmlkernel.config import read_mapping
    from cmlkernel.consistency import chi2_bound
    from sensors.sim.run import simulate
    from sensors.sim.scenario import scenario_from_mapping
    from sensors.sim.sonar_sensor import sonar_map_summary

    nees = []
    for seed in range(1, 6):
        data = read_mapping(SCENARIO / "sonar_corridor.yaml")
        data["seed"] = seed
        res = simulate(scenario_from_mapping(data), record=False)
        s = sonar_map_summary(res)
        _check_walls(s)
        assert s["n_point_features"] <= 1.5 * s["n_corners_seen"]
        n = res.robot_nees[1:]
        nees.append(n[np.isfinite(n)])
        assert nees[-1].size > 2000
    n = np.concatenate(nees)
    assert np.mean(n <= chi2_bound(3, 0.95)) >= 0.8


def test_sonar_corridor_needs_delayed_initialization():
    from cmlkernel.errors import ConfigError
    from sensors.sim.run import simulate
    from sensors.sim.scenario import scenario_from_mapping

    data = _short_corridor(1)
    data["filter"] = {"association": "jcbb"}
    with pytest.raises(ConfigError, match="initialization: delayed"):
        simulate(scenario_from_mapping(data), max_steps=3)


# ---- the conditioning rule judges a line at its views, not at the map origin ------------
def test_line_conditioning_does_not_depend_on_the_map_origin():
    from cmlkernel.multiview import conditioning, least_squares_initialization

    ft = get_feature_type("line")
    noise = np.random.default_rng(2).normal(0, 0.01, 8)
    kappas = {}
    for shift in (0.0, 20.0):
        x_true = np.array([1.2, np.pi / 2])  # the wall y = 1.2, seen from y = 0.3
        poses = np.column_stack([shift + np.linspace(0.0, 1.0, 8), np.full(8, 0.3),
                                 np.zeros(8)])
        ms = []
        for p, e in zip(poses, noise):
            r = ft.measure(p, x_true, RANGE).z[0] + e
            ms.append(Measurement(RANGE, [r], [[1e-4]]))
        init = least_squares_initialization(ft, poses, ms, x_true + [0.02, 0.01])
        assert len(init) == 1
        frame = ft.conditioning_frame(init[0].x, poses[:, :2])
        kappas[shift] = (conditioning(init[0], ms), conditioning(init[0], ms, frame))
    # in (rho, theta) the same views 20 m further look 20x worse conditioned ...
    assert kappas[20.0][0] > 10 * kappas[0.0][0]
    # ... at the views they are the same, and well conditioned
    assert kappas[20.0][1] == pytest.approx(kappas[0.0][1], rel=1e-6)
    assert kappas[0.0][1] < 6.0
    assert get_feature_type("point").conditioning_frame(np.zeros(2), np.zeros((3, 2))) is None


# ---- free space and first echo --------------------------------------------------------------
def test_free_space_removes_what_the_robot_drives_through():
    from cmlkernel.delayed import DelayedConfig, DelayedInitializer
    from cmlkernel.pipeline import Cml, FilterConfig
    from cmlkernel.state import EntityKind
    from cmlkernel.types import Odometry
    from sensors.extract.sonar_frontend import SonarFrontEnd
    from sensors.sonar import SonarRingModel

    fe = SonarFrontEnd(SonarRingModel())
    cml = Cml(FilterConfig(association="jcbb", initialization="delayed",
                           delayed=DelayedConfig(grouping="external")), np.zeros(3),
              np.eye(3) * 1e-4, front_ends=[fe])
    assert isinstance(cml.initializer, DelayedInitializer)
    assert cml.initializer.candidate_sources == (fe.candidates,)
    assert cml.front_ends == (fe,)
    st = cml.state
    J = {0: np.hstack([np.eye(2), np.zeros((2, 1))])}
    across = st.add(EntityKind.FEATURE, np.array([1.0, 0.0]), J, np.eye(2) * 1e-4,
                    ftype="line", extent=np.array([[1.0, -0.5], [1.0, 0.5]]))
    wall = st.add(EntityKind.FEATURE, np.array([1.2, np.pi / 2]), J, np.eye(2) * 1e-4,
                  ftype="line", extent=np.array([[-1.0, 1.2], [3.0, 1.2]]))
    on_path = st.add(EntityKind.FEATURE, np.array([1.5, 0.1]), J, np.eye(2) * 1e-4,
                     ftype="point")
    corner = st.add(EntityKind.FEATURE, np.array([1.5, 1.2]), J, np.eye(2) * 1e-4,
                    ftype="point")
    assert fe.removals(cml.view()) is None  # first call: where the robot is
    cml.ekf.predict(Odometry([2.0, 0.0, 0.0], np.eye(3) * 1e-6))
    removal = fe.removals(cml.view())
    assert removal is not None and sorted(removal.ids) == sorted([across, on_path])
    assert len(st.features()) == 4  # the front end decides; the pipeline removes
    cml.apply_decision(removal)
    assert {e.id for e in st.features()} == {wall, corner}
    assert fe.stats.pruned == {"line": 1, "point": 1}


def test_first_echo_refuses_a_point_hidden_by_a_nearer_one():
    from cmlkernel.association.base import Hypothesis
    from cmlkernel.ekf import Ekf
    from cmlkernel.state import EntityKind, State
    from cmlkernel.types import Pairing
    from sensors.extract.sonar_frontend import FirstEchoAssociator

    st = State(np.zeros(3), np.eye(3) * 1e-4)
    J = {0: np.hstack([np.eye(2), np.zeros((2, 1))])}
    near = st.add(EntityKind.FEATURE, np.array([2.0, 0.1]), J, np.eye(2) * 1e-4, ftype="point")
    far = st.add(EntityKind.FEATURE, np.array([2.5, 0.0]), J, np.eye(2) * 1e-4, ftype="point")
    aside = st.add(EntityKind.FEATURE, np.array([0.0, 3.0]), J, np.eye(2) * 1e-4, ftype="point")
    ms = [_sonar(2.5), _sonar(2.0), _sonar(3.0, sensor=(0, 0, np.pi / 2))]

    class Fixed:
        config = None

        def associate(self, ekf, measurements, candidates=None):
            return Hypothesis((Pairing(measurements[0], far), Pairing(measurements[1], near),
                               Pairing(measurements[2], aside)), (), frozenset(), 1.0, 3)

    hyp = FirstEchoAssociator(Fixed()).associate(Ekf(st), ms)
    # the far point cannot have answered: the near one in the same beam would have
    assert [p.feature_id for p in hyp.pairings] == [near, aside]
    assert hyp.unpaired == (0,) and hyp.dof == 2
