"""Individual compatibility, the view pre-filter, known / NN / SCNN association, the
factory and configuration, and bad input."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

import features  # noqa: F401  (registers the point feature)
from cmlkernel.association import (
    AssociationConfig,
    AssociationMethod,
    Associator,
    Hypothesis,
    Jcbb,
    KnownAssociation,
    NearestNeighbour,
    SequentialCompatibilityNN,
    candidate_features,
    individual_compatibility,
    joint_nis,
    make_associator,
)
from cmlkernel.association.base import ChiSquareTable
from cmlkernel.ekf import Ekf, Linearization
from cmlkernel.errors import AssociationError, ConfigError
from cmlkernel.feature import get_feature_type
from cmlkernel.state import EntityKind, State
from cmlkernel.types import Measurement, MeasurementKind, Pairing

RB = MeasurementKind.RANGE_BEARING
RANGE = MeasurementKind.RANGE
BEARING = MeasurementKind.BEARING
POINT = get_feature_type("point")
METHODS = [m.value for m in AssociationMethod]


def mapped_state(rng, n, robot=(1.0, -0.5, 0.4), spread=6.0):
    """A state whose point features were initialized from measurements of an uncertain
    robot (full cross-covariances), after which the robot moved a little."""
    st = State(np.asarray(robot, float), np.diag([0.04, 0.03, 0.004]))
    R = np.diag([0.05**2, np.radians(1.0) ** 2])
    pts = rng.uniform(-spread, spread, (n, 2)) + st.robot[:2]
    for k, p in enumerate(pts):
        z = POINT.measure(st.robot.copy(), p, RB).z + rng.normal(0, [0.05, 0.017])
        meas = Measurement(RB, z, R)
        init = POINT.initialize(st.robot, meas)
        st.add(EntityKind.FEATURE, init.x, {0: init.G_poses[0]}, init.noise_covariance([meas]),
               ftype="point", label=k)
    st.robot[:] += [0.3, 0.1, 0.05]
    st.cov[:3, :3] += np.diag([0.01, 0.01, 0.001])
    return st, pts


def measure(pose, point, kind, R, sensor=None, label=None, attrs=None):
    sensor = np.zeros(3) if sensor is None else sensor
    pred = POINT.predict(np.asarray(pose, float), np.asarray(point, float), kind, sensor)
    return Measurement(kind, pred.z, R, sensor=sensor, label=label, attrs=attrs or {})


# ---------------------------------------------------------------------------------------
# individual compatibility
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("linearization", [Linearization.STANDARD, Linearization.FEJ])
def test_vectorized_distances_equal_per_pair_ekf_computation(linearization):
    rng = np.random.default_rng(1)
    st, pts = mapped_state(rng, 7)
    ekf = Ekf(st, linearization=linearization)
    if linearization is Linearization.FEJ:
        ekf.mark_prior()
        st.robot[:] += [0.05, -0.04, 0.02]
        for e in st.features():
            st.x(e.id)[:] += rng.normal(0, 0.1, 2)
    true_pose = st.robot + np.array([0.1, -0.05, 0.03])
    mount = np.array([0.3, 0.1, 0.2])
    ms = [
        measure(true_pose, pts[0], RB, np.diag([0.01, 3e-4])),
        measure(true_pose, pts[1], RB, np.array([[0.02, 0.001], [0.001, 5e-4]]), sensor=mount),
        measure(true_pose, pts[2], RANGE, np.array([[0.03]])),
        measure(true_pose, pts[3], BEARING, np.array([[4e-4]]), sensor=mount),
        measure(true_pose, pts[4], RB, np.diag([0.01, 3e-4])),
    ]
    feats = st.features()
    compat = individual_compatibility(ekf, ms, feats, ChiSquareTable(0.99))
    assert compat.d2.shape == (5, 7)
    for i, m in enumerate(ms):
        for j, e in enumerate(feats):
            d2, dof = joint_nis(ekf, [Pairing(m, e.id)])
            assert dof == m.dim
            assert compat.d2[i, j] == pytest.approx(d2, rel=1e-9, abs=1e-12)
            assert compat.gate[i, j] == (d2 <= compat.threshold[i])
    from scipy.stats import chi2

    np.testing.assert_allclose(compat.threshold, [chi2.ppf(0.99, m.dim) for m in ms], rtol=1e-12)


def test_bearing_innovation_is_wrapped():
    # a landmark straight behind the robot: predicted bearing near +pi, measured near -pi
    st = State(np.zeros(3), np.eye(3) * 1e-4)
    st.add(EntityKind.FEATURE, np.array([-5.0, 1e-3]), {}, np.eye(2) * 1e-4, ftype="point")
    ekf = Ekf(st)
    m = Measurement(RB, [5.0, -math.pi + 1e-3], np.diag([0.01, 1e-4]))
    compat = individual_compatibility(ekf, [m], st.features(), ChiSquareTable(0.99))
    nu = compat.pair(0, 0)[0]
    assert abs(nu[1]) < 1e-2
    assert compat.gate[0, 0]


def test_view_prefilter_uses_measurement_attrs_then_config():
    st = State(np.zeros(3), np.eye(3) * 1e-4)
    ids = [st.add(EntityKind.FEATURE, np.array(p, float), {}, np.eye(2) * 1e-3, ftype="point")
           for p in [(3.0, 0.0), (12.0, 0.0), (0.0, 4.0), (-4.0, 0.0)]]
    ekf = Ekf(st)
    R = np.diag([0.01, 1e-4])
    front = Measurement(RB, [3.0, 0.0], R, attrs={"max_range": 8.0, "fov": math.pi})
    cfg = AssociationConfig(view_margin=0.5)
    kept = [e.id for e in candidate_features(ekf, [front], None, cfg)]
    assert kept == [ids[0], ids[2]]  # 12 m is out of range, (-4, 0) is behind
    plain = Measurement(RB, [3.0, 0.0], R)
    assert len(candidate_features(ekf, [plain], None, cfg)) == 4
    cfg_range = AssociationConfig(max_range=5.0, view_margin=0.0)
    assert [e.id for e in candidate_features(ekf, [plain], None, cfg_range)] == [
        ids[0], ids[2], ids[3]]
    # explicit candidates restrict the search; the associator never pairs outside them
    h = Jcbb(cfg).associate(ekf, [front], candidates=[ids[1], ids[2]])
    assert h.pairings == () and h.unpaired == (0,)
    with pytest.raises(AssociationError, match="not a feature"):
        candidate_features(ekf, [front], [0], cfg)


def test_view_prefilter_widens_the_field_of_view_by_the_heading_uncertainty():
    # a landmark 8 m away at 96 deg of bearing, outside a 180 deg view by more than the
    # 0.5 m margin (3.6 deg at 8 m): kept once the heading sigma makes a 6 deg rotation of
    # the view plausible (3.7 deg sigma), not with 0.1 or 0.5 deg
    b = math.radians(96.0)
    cfg = AssociationConfig(gate_probability=0.999, view_margin=0.5)
    m = Measurement(RB, [8.0, math.radians(88.0)], np.diag([0.03**2, 1e-5]),
                    attrs={"max_range": 10.0, "fov": math.pi})
    kept = []
    for sigma_deg in (0.1, 0.5, 3.7):
        st = State(np.zeros(3), np.diag([1e-4, 1e-4, math.radians(sigma_deg) ** 2]))
        st.add(EntityKind.FEATURE, 8.0 * np.array([math.cos(b), math.sin(b)]), {},
               np.eye(2) * 1e-4, ftype="point")
        kept.append(len(candidate_features(Ekf(st), [m], None, cfg)))
    # n = 3.29: each edge moves out by 0.33, 1.6 and 12.2 deg, to 93.9, 95.2 and 105.8 deg
    # with the margin
    assert kept == [0, 0, 1]


def test_view_prefilter_keeps_cost_independent_of_map_size():
    # a large map around a robot whose sensor sees 5 m: only the nearby features are
    # candidates, so the compatibility matrix does not grow with the map
    rng = np.random.default_rng(3)
    st = State(np.zeros(3), np.eye(3) * 1e-3)
    for p in rng.uniform(-100, 100, (2000, 2)):
        st.add(EntityKind.FEATURE, p, {}, np.eye(2) * 1e-3, ftype="point")
    ekf = Ekf(st)
    m = Measurement(RB, [2.0, 0.1], np.diag([0.01, 1e-4]), attrs={"max_range": 5.0})
    cand = candidate_features(ekf, [m], None, AssociationConfig(view_margin=1.0))
    xs = np.array([st.x(e.id) for e in cand])
    assert 0 < len(cand) < 40
    assert np.all(np.hypot(xs[:, 0], xs[:, 1]) <= 6.0)


# ---------------------------------------------------------------------------------------
# associators
# ---------------------------------------------------------------------------------------
def scan(rng, st, pts, true_pose, which, clutter=0):
    R = np.diag([0.05**2, np.radians(1.0) ** 2])
    ms = []
    for k in which:
        z = POINT.measure(true_pose, pts[k], RB).z + rng.normal(0, [0.05, 0.017])
        ms.append(Measurement(RB, z, R, label=int(k)))
    for _ in range(clutter):
        ms.append(Measurement(RB, [rng.uniform(1, 5), rng.uniform(-3, 3)], R))
    return ms


@pytest.mark.parametrize("method", ["nn", "scnn", "jcbb"])
def test_well_separated_landmarks_are_paired_correctly(method):
    rng = np.random.default_rng(5)
    st, pts = mapped_state(rng, 10, spread=10.0)
    ekf = Ekf(st)
    true_pose = st.robot + np.array([0.05, -0.05, 0.01])
    ms = scan(rng, st, pts, true_pose, range(0, 10, 2))
    h = make_associator(method).associate(ekf, ms)
    assert [(p.measurement.label, st.entity(p.feature_id).label) for p in h.pairings] == [
        (k, k) for k in range(0, 10, 2)
    ]
    assert h.joint_nis == pytest.approx(joint_nis(ekf, h.pairings)[0], rel=1e-9)
    assert h.dof == 10 and h.unpaired == ()


def test_known_association_pairs_by_label():
    rng = np.random.default_rng(6)
    st, pts = mapped_state(rng, 4)
    ekf = Ekf(st)
    R = np.diag([0.01, 1e-4])
    ms = [Measurement(RB, [3.0, 0.1], R, label=2),
          Measurement(RB, [3.0, 0.1], R, label=None),  # clutter
          Measurement(RB, [4.0, 0.2], R, label=9),  # a landmark not yet mapped
          Measurement(RB, [2.0, -0.1], R, label=0)]
    h = KnownAssociation().associate(ekf, ms)
    assert [(p.measurement.label, st.entity(p.feature_id).label) for p in h.pairings] == [
        (2, 2), (0, 0)]
    assert h.unpaired == (1, 2)
    assert h.gated == frozenset({1})
    assert (h.joint_nis, h.dof) == pytest.approx(joint_nis(ekf, h.pairings))


def test_nearest_neighbour_takes_each_feature_once():
    st = State(np.zeros(3), np.eye(3) * 1e-4)
    fid = st.add(EntityKind.FEATURE, np.array([4.0, 0.0]), {}, np.eye(2) * 1e-3, ftype="point")
    ekf = Ekf(st)
    R = np.diag([0.01, 1e-4])
    ms = [Measurement(RB, [4.05, 0.0], R), Measurement(RB, [4.0, 0.001], R)]
    h = NearestNeighbour().associate(ekf, ms)
    assert [(p.measurement, p.feature_id) for p in h.pairings] == [(ms[1], fid)]
    assert h.unpaired == (0,) and h.gated == frozenset({0})
    shared = NearestNeighbour(AssociationConfig(unique_features=False)).associate(ekf, ms)
    assert len(shared.pairings) == 2


def test_scnn_commits_to_its_first_choice():
    # SCNN keeps its first (nearest) pairing even when that blocks a better set
    R = np.diag([0.02**2, np.radians(0.5) ** 2])
    pts = [(5.0, 0.0), (5.0, 0.3)]
    st = State(np.zeros(3), np.diag([1e-4, 0.25**2, 1e-5]))
    f0, f1 = (st.add(EntityKind.FEATURE, np.array(p), {}, np.eye(2) * 1e-4, ftype="point")
              for p in pts)
    ekf = Ekf(st)
    true_pose = np.array([0.0, -0.3, 0.0])
    ms = [measure(true_pose, p, RB, R, label=k) for k, p in enumerate(pts)]
    h = SequentialCompatibilityNN().associate(ekf, ms)
    assert [(p.measurement.label, p.feature_id) for p in h.pairings] == [(0, f1)]
    # given that (wrong) pairing the robot is where it thinks, so the second return is far
    # from both landmarks: it is not held back from becoming a feature
    assert h.unpaired == (1,) and h.gated == frozenset()


# ---------------------------------------------------------------------------------------
# factory, configuration, bad input
# ---------------------------------------------------------------------------------------
def test_factory_builds_every_method():
    types = {"known": KnownAssociation, "nn": NearestNeighbour,
             "scnn": SequentialCompatibilityNN, "jcbb": Jcbb}
    cfg = AssociationConfig(gate_probability=0.9)
    for name in METHODS:
        a = make_associator(name, cfg)
        assert type(a) is types[name]
        assert isinstance(a, Associator)
        assert a.config is cfg
    with pytest.raises(ConfigError, match="unknown association 'greedy'") as err:
        make_associator("greedy")
    assert err.value.key == "association"


@pytest.mark.parametrize("p", [0.0, 1.0, -0.1, 1.5, "high", True, float("nan")])
def test_gate_probability_outside_unit_interval_is_refused(p):
    with pytest.raises(ConfigError) as err:
        AssociationConfig(gate_probability=p)
    assert err.value.key == "gate_probability"
    with pytest.raises(ConfigError) as err:
        AssociationConfig.from_mapping({"gate_probability": p}, prefix="filter.association",
                                       source="run.yaml")
    assert err.value.key == "filter.association.gate_probability"
    assert "run.yaml" in str(err.value)


@pytest.mark.parametrize("key, value", [("node_budget", 0), ("node_budget", 2.5),
                                        ("time_budget", 0.0), ("fallback", "random"),
                                        ("view_margin", -1.0), ("max_range", 0.0),
                                        ("fov", -1.0), ("ambiguity_odds", 0.5),
                                        ("ambiguity_odds", -1.0),
                                        ("ambiguity_odds", float("inf"))])
def test_bad_config_values_name_their_key(key, value):
    with pytest.raises(ConfigError) as err:
        AssociationConfig(**{key: value})
    assert err.value.key == key


@pytest.mark.parametrize("p", [0.0, 1.0, 1.5])
def test_scenario_with_bad_gate_probability_is_refused_at_load(tmp_path, p):
    from sensors.sim.scenario import load_scenario

    path = tmp_path / "bad.yaml"
    path.write_text(
        "trajectory: {circle: {radius: 3.0}}\n"
        "sensors: [{type: range_bearing}]\n"
        f"filter: {{association: jcbb, association_options: {{gate_probability: {p}}}}}\n")
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert err.value.key == "filter.association_options.gate_probability"
    assert str(path) in str(err.value) and "(0, 1)" in str(err.value)


def test_unknown_config_key_is_refused():
    with pytest.raises(ConfigError, match="unknown key") as err:
        AssociationConfig.from_mapping({"gate": 0.9}, prefix="filter.association")
    assert err.value.key == "filter.association.gate"
    cfg = AssociationConfig.from_mapping({"gate_probability": 0.9, "fallback": "scnn"})
    assert cfg.gate_probability == 0.9 and cfg.fallback.value == "scnn"


@pytest.mark.parametrize("method", METHODS)
def test_empty_inputs_give_empty_hypotheses(method):
    a = make_associator(method)
    st = State(np.zeros(3), np.eye(3) * 1e-3)
    ekf = Ekf(st)
    R = np.diag([0.01, 1e-4])
    assert a.associate(ekf, []) == Hypothesis()
    ms = [Measurement(RB, [3.0, 0.1], R, label=1), Measurement(RB, [2.0, 0.4], R, label=2)]
    h = a.associate(ekf, ms)  # empty map
    assert h.pairings == () and h.unpaired == (0, 1) and h.gated == frozenset()
    assert h.joint_nis == 0.0 and h.dof == 0 and not h.budget_hit
    st.add(EntityKind.FEATURE, np.array([3.0, 0.3]), {}, np.eye(2) * 1e-3, ftype="point",
           label=1)
    assert a.associate(ekf, []).pairings == ()


@pytest.mark.parametrize("method", METHODS)
def test_nan_measurement_raises_naming_it(method):
    st = State(np.zeros(3), np.eye(3) * 1e-3)
    st.add(EntityKind.FEATURE, np.array([3.0, 0.3]), {}, np.eye(2) * 1e-3, ftype="point")
    ekf = Ekf(st)
    R = np.diag([0.01, 1e-4])
    good = Measurement(RB, [3.0, 0.1], R, time=2.5)
    bad = Measurement(RB, [3.0, 0.1], R, time=2.5)
    object.__setattr__(bad, "z", np.array([np.nan, 0.1]))  # bypasses construction checks
    with pytest.raises(AssociationError, match=r"measurement 1 \(.*t=2.5\).*NaN"):
        make_associator(method).associate(ekf, [good, bad])
    duck = SimpleNamespace(kind=RB, z=np.array([3.0, 0.1]), R=np.array([[np.inf, 0], [0, 1.0]]),
                           sensor=np.zeros(3), time=7.0, attrs={}, label=None, dim=2)
    with pytest.raises(AssociationError, match=r"measurement 0 .*t=7.0"):
        make_associator(method).associate(ekf, [duck])


# ---------------------------------------------------------------------------------------
# pipeline integration
# ---------------------------------------------------------------------------------------
def test_simulation_records_each_pairing_and_whether_it_was_true(tmp_path):
    from cmlkernel.record import RunRecord
    from sensors.sim.run import simulate
    from sensors.sim.scenario import scenario_from_mapping

    ang = np.linspace(0, 2 * np.pi, 10, endpoint=False)
    pts = np.column_stack([6 * np.cos(ang), 6 * np.sin(ang)])
    pts = np.vstack([pts, pts[:3] + [0.4, 0.0]]).round(2).tolist()  # three close pairs
    sc = scenario_from_mapping({
        "seed": 3,
        "world": {"landmarks": pts},
        "trajectory": {"circle": {"radius": 3.0}, "speed": 1.0, "loops": 1.0, "dt": 0.2},
        "robot": {"sigma_v": 0.1, "sigma_omega_deg": 8.0},
        "sensors": [{"type": "range_bearing", "max_range": 8.0, "fov_deg": 180, "rate_hz": 2.5,
                     "sigma_range": 0.05, "sigma_bearing_deg": 1.0, "clutter": 1.0}],
        "filter": {"association": "nn"},
    })
    res = simulate(sc)
    record = res.cml.record
    outcomes = [p.true for s in record.steps for p in s.pairings]
    counts = res.association
    assert len(outcomes) == counts.true_pairings + counts.false_pairings > 50
    # the record marks each pairing against the label its feature was created with
    assert outcomes.count(True) == counts.label_true_pairings
    assert outcomes.count(False) + outcomes.count(None) == counts.label_false_pairings
    assert counts.false_pairings > 0  # nearest neighbour with clutter and close pairs
    state = res.cml.state
    for s in record.steps:
        for p in s.pairings:
            if p.feature_id in state:
                assert p.feature_label == state.entity(p.feature_id).label
    record.save(tmp_path / "record.jsonl")
    again = RunRecord.load(tmp_path / "record.jsonl")
    assert [p.true for s in again.steps for p in s.pairings] == outcomes
