"""Feature deletion in the kernel loop (cmlkernel.deletion): features predicted in view and
not paired for N chances in a row are marginalized out."""

import numpy as np
import pytest

import features  # noqa: F401  - registers the feature types
from cmlkernel.config import from_mapping
from cmlkernel.deletion import DeletionConfig
from cmlkernel.errors import ConfigError
from cmlkernel.pipeline import Cml, FilterConfig
from cmlkernel.types import Measurement, MeasurementKind, Velocity
from sensors.sim.run import simulate
from sensors.sim.scenario import scenario_from_mapping

R = np.diag([0.05**2, np.deg2rad(1.0) ** 2])
STILL = Velocity(0.0, 0.0, 0.1, np.diag([1e-4, 1e-6]))


def _rb(x, y, label, fov=np.pi):
    """A range-bearing measurement of the point (x, y) seen from the origin."""
    return Measurement(MeasurementKind.RANGE_BEARING, [np.hypot(x, y), np.arctan2(y, x)], R,
                       label=label, attrs={"max_range": 10.0, "fov": fov})


def _cml(misses, association="known"):  # noqa: D103
    return Cml(FilterConfig(association=association, deletion=DeletionConfig(misses=misses)),
               record=False)


def test_a_feature_in_view_and_never_paired_goes_after_n_chances():
    cml = _cml(3)
    cml.step(STILL, [_rb(5.0, 1.0, 1), _rb(4.0, -2.0, 2)])  # two features
    assert len(cml.state.features()) == 2
    # landmark 2 is observed again, landmark 1 (in view) is not: chances 1, 2, 3
    for k in range(3):
        assert len(cml.state.features()) == 2, k
        cml.step(STILL, [_rb(4.0, -2.0, 2)])
    labels = [e.label for e in cml.state.features()]
    assert labels == [2]
    assert cml.deletion.deleted == 1
    P = cml.state.cov
    np.testing.assert_allclose(P, P.T)
    assert np.all(np.linalg.eigvalsh(P[3:, 3:]) > 0)


def test_a_pairing_resets_the_count_and_out_of_view_is_no_chance():
    cml = _cml(3)
    # feature 1 ahead, feature 3 behind the robot (outside a 180 deg view)
    cml.step(STILL, [_rb(5.0, 1.0, 1), _rb(-4.0, 0.5, 3, fov=2 * np.pi), _rb(4.0, -2.0, 2)])
    for _ in range(2):
        cml.step(STILL, [_rb(4.0, -2.0, 2)])
    cml.step(STILL, [_rb(5.0, 1.0, 1), _rb(4.0, -2.0, 2)])  # paired: count back to 0
    for _ in range(2):
        cml.step(STILL, [_rb(4.0, -2.0, 2)])
    assert sorted(e.label for e in cml.state.features()) == [1, 2, 3]
    cml.step(STILL, [_rb(4.0, -2.0, 2)])
    # 1 goes on its third miss in a row; 3 behind the 180 deg view never had a chance,
    # nor does anything when a step brings no measurement (the view is unknown)
    assert sorted(e.label for e in cml.state.features()) == [2, 3]
    for _ in range(5):
        cml.step(STILL, [])
    assert sorted(e.label for e in cml.state.features()) == [2, 3]


def test_a_feature_near_the_range_limit_has_no_chance():
    cml = _cml(2)
    cml.step(STILL, [_rb(9.5, 0.0, 1), _rb(3.0, 0.0, 2)])
    for _ in range(4):
        cml.step(STILL, [_rb(3.0, 0.0, 2)])
    assert sorted(e.label for e in cml.state.features()) == [1, 2]  # 9.5 > 10 - 1 m margin


def test_deletion_is_off_by_default():
    assert DeletionConfig().misses == 0
    for association in ("known", "jcbb"):
        cml = Cml(FilterConfig(association=association), record=False)
        cml.step(STILL, [_rb(5.0, 1.0, 1), _rb(4.0, -2.0, 2)])
        for _ in range(20):
            cml.step(STILL, [_rb(4.0, -2.0, 2)])
        assert len(cml.state.features()) == 2
        assert cml.deletion.deleted == 0


@pytest.mark.parametrize(("data", "key"), [({"misses": -1}, "deletion.misses"),
                                           ({"margin": -0.5}, "deletion.margin"),
                                           ({"miss": 3}, "deletion.miss")])
def test_bad_deletion_options_name_the_key(data, key):
    with pytest.raises(ConfigError) as e:
        from_mapping(FilterConfig, {"deletion": data})
    assert e.value.key == key


def test_clutter_features_are_deleted_and_landmarks_kept():
    """Immediate initialization with clutter: clutter returns become features that are
    never seen again; deletion removes them and keeps every landmark."""
    base = {
        "name": "deletion_clutter", "seed": 4,
        "world": {"landmarks": {"clusters": {"count": 12, "size": [1, 1],
                                             "offset": [2.0, 4.0]}}},
        "trajectory": {"rectangle": {"size": [20.0, 12.0]}, "speed": 1.5, "loops": 1.3,
                       "dt": 0.2},
        "robot": {"sigma_v": 0.03, "sigma_omega_deg": 1.0},
        "sensors": [{"type": "range_bearing", "max_range": 8.0, "fov_deg": 180,
                     "rate_hz": 2.5, "sigma_range": 0.05, "sigma_bearing_deg": 1.0,
                     "clutter": 1.0}],
    }
    out = {}
    for misses in (0, 4):
        sc = scenario_from_mapping({**base, "filter": {"association": "jcbb",
                                                       "deletion": {"misses": misses}}})
        res = simulate(sc, record=False, keep_cml=False)
        s = res.summary()
        spurious = sum(f.label is None for f in res.features)
        out[misses] = (s, spurious)
    (s0, sp0), (s4, sp4) = out[0], out[4]
    assert s0["features_deleted"] == 0
    assert sp0 >= 10  # clutter mapped without deletion
    # clutter created near the sides of the view leaves it before its chances are used
    assert s4["features_deleted"] >= sp0 // 2
    assert sp4 <= sp0 // 2
    assert s4["n_features_mapped_true"] == s0["n_features_mapped_true"]
    assert s4["ate_rmse_m"] < 0.5
