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
