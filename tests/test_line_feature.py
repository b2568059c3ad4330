"""The line feature: model and Jacobians (both branches), innovation, inverse model, SPMap
extent, overlap pre-gate, view test, geometry."""

from __future__ import annotations

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError
from cmlkernel.feature import feature_type_for, get_feature_type
from cmlkernel.types import Measurement, MeasurementKind
from features.line import LineExtent, LineFeature, LineFeatureConfig, extent_closed
from tests.helpers import numeric_jacobian

LINE = MeasurementKind.LINE
FT = LineFeature()


def _invert(s, m):
    init = FT.invert(s, m)
    assert init is not None
    return init


def _meas(z, endpoints=None, R=None):
    attrs = {} if endpoints is None else {"endpoints": np.asarray(endpoints, float)}
    return Measurement(LINE, np.asarray(z, float), np.eye(2) * 1e-4 if R is None else R,
                       attrs=attrs)


def test_registered():
    assert isinstance(get_feature_type("line"), LineFeature)
    assert isinstance(feature_type_for(LINE), LineFeature)
    assert LineFeature.dim == 2 and LineFeature.state_angles == (1,)


def test_model_matches_reference_formulas():
    x = np.array([4.0, 0.3])
    s = np.array([1.0, -0.5, 0.2])
    p = FT.measure(s, x, LINE)
    rho_r = 4.0 - np.cos(0.3) - (-0.5) * np.sin(0.3)
    np.testing.assert_allclose(p.z, [rho_r, 0.1])
    np.testing.assert_allclose(p.H_pose, [[-np.cos(0.3), -np.sin(0.3), 0], [0, 0, -1]])
    np.testing.assert_allclose(p.H_feature, [[1, 1.0 * np.sin(0.3) + 0.5 * np.cos(0.3)],
                                             [0, 1]])
    # the sensor beyond the line: rho_r < 0 flips, the rho row changes sign
    s2 = np.array([6.0, 0.0, 0.0])
    q = FT.measure(s2, x, LINE)
    raw = 4.0 - 6.0 * np.cos(0.3)
    assert raw < 0
    np.testing.assert_allclose(q.z, [-raw, geo.wrap_angle(0.3 + np.pi)])
    np.testing.assert_allclose(q.H_pose[0], [np.cos(0.3), np.sin(0.3), 0])
    np.testing.assert_allclose(q.H_feature[0], [-1, -(6.0 * np.sin(0.3))])


@pytest.mark.parametrize("flip", [False, True])
def test_jacobians_against_finite_differences(flip):
    rng = np.random.default_rng(1 + flip)
    checked = 0
    while checked < 20:
        x = FT.sample(rng)
        s = np.array([*rng.uniform(-6, 6, 2), rng.uniform(-np.pi, np.pi)])
        raw = x[0] - s[0] * np.cos(x[1]) - s[1] * np.sin(x[1])
        if (raw < 0) != flip or abs(raw) < 0.2:
            continue
        p = FT.measure(s, x, LINE)

        def f_s(ss, x=x):
            return FT.measure(ss, x, LINE).z

        def f_x(xx, s=s):
            return FT.measure(s, xx, LINE).z

        np.testing.assert_allclose(p.H_pose, numeric_jacobian(f_s, s, angle_out=(1,)),
                                   atol=1e-6)
        np.testing.assert_allclose(p.H_feature, numeric_jacobian(f_x, x, angle_out=(1,)),
                                   atol=1e-6)
        checked += 1


def test_innovation_across_the_flip():
    """A line through (almost) the sensor may be reported with either normal: the
    innovation is the same small difference either way."""
    x = np.array([2.0, 0.4])
    s = np.array([2.0 * np.cos(0.4) + 0.01 * np.cos(0.4), 2.0 * np.sin(0.4)
                  + 0.01 * np.sin(0.4), 0.0])  # 1 cm beyond the line
    z_hat = FT.measure(s, x, LINE).z
    z_same = z_hat + np.array([0.003, 0.002])
    z_other = np.array([-z_same[0], geo.wrap_angle(z_same[1] + np.pi)])
    np.testing.assert_allclose(FT.innovation(z_same, z_hat, LINE), [0.003, 0.002], atol=1e-12)
    np.testing.assert_allclose(FT.innovation(z_other, z_hat, LINE), [0.003, 0.002], atol=1e-12)
    # wrapping near +-pi
    a = np.array([1.0, np.pi - 0.01])
    b = np.array([1.0, -np.pi + 0.01])
    np.testing.assert_allclose(FT.innovation(a, b, LINE), [0.0, -0.02], atol=1e-12)
    # batched as the association code calls it: (m, 1, 2) against (1, f, 2)
    Z = np.stack([z_same, z_other])[:, None, :]
    Zh = np.stack([z_hat, z_hat + [0.1, 0.0], z_hat])[None]
    assert FT.innovation(Z, Zh, LINE).shape == (2, 3, 2)


def test_broadcasting():
    rng = np.random.default_rng(4)
    X = FT.sample(rng, 5)
    S = np.column_stack([rng.uniform(-2, 2, (5, 2)), rng.uniform(-3, 3, 5)])
    batch = FT.measure(S, X, LINE)
    assert batch.z.shape == (5, 2) and batch.H_pose.shape == (5, 2, 3)
    for i in range(5):
        one = FT.measure(S[i], X[i], LINE)
        np.testing.assert_allclose(batch.z[i], one.z)
        np.testing.assert_allclose(batch.H_pose[i], one.H_pose)
        np.testing.assert_allclose(batch.H_feature[i], one.H_feature)
    grid = FT.measure(S[:2, None, :], X[None, :, :], LINE)
    assert grid.z.shape == (2, 5, 2) and grid.H_feature.shape == (2, 5, 2, 2)
    np.testing.assert_allclose(grid.z[1, 3], FT.measure(S[1], X[3], LINE).z)


@pytest.mark.parametrize("sensor", [(0.5, -1.0, 0.7), (9.0, 9.0, -2.0)])
def test_invert_round_trip_and_jacobians(sensor):
    s = np.array(sensor)
    z = np.array([1.5, -2.5])
    init = _invert(s, _meas(z))
    assert init.x[0] >= 0
    np.testing.assert_allclose(FT.innovation(FT.measure(s, init.x, LINE).z, z, LINE),
                               np.zeros(2), atol=1e-12)

    def g_s(ss):
        return _invert(ss, _meas(z)).x

    def g_z(zz):
        return _invert(s, _meas(zz)).x

    np.testing.assert_allclose(init.G_poses[0], numeric_jacobian(g_s, s, angle_out=(1,)),
                               atol=1e-6)
    np.testing.assert_allclose(init.G_measurements[0],
                               numeric_jacobian(g_z, z, angle_out=(1,)), atol=1e-6)


def test_world_line_covariance_is_honest():
    """Lines inverted from noisy measurements scatter as G_z R G_z^T says."""
    rng = np.random.default_rng(7)
    x_true = np.array([3.0, 2.0])
    s = np.array([1.0, 0.5, 0.3])
    z0 = FT.measure(s, x_true, LINE).z
    R = np.array([[4e-4, -1e-4], [-1e-4, 2.5e-4]])
    L = np.linalg.cholesky(R)
    nees = []
    for _ in range(2000):
        m = _meas(z0 + L @ rng.standard_normal(2), R=R)
        init = _invert(s, m)
        P = init.noise_covariance([m])
        e = np.array([init.x[0] - x_true[0], geo.wrap_angle(init.x[1] - x_true[1])])
        nees.append(e @ np.linalg.solve(P, e))
    assert 1.85 < np.mean(nees) < 2.15  # 2 dof; the std of the mean is 0.045


def _segment_measurement(sensor_pose, a, b):
    """The LINE measurement of the world segment a-b seen from ``sensor_pose``."""
    ea = geo.inverse_transform_point(sensor_pose, np.asarray(a, float))
    eb = geo.inverse_transform_point(sensor_pose, np.asarray(b, float))
    d = eb - ea
    n = np.array([-d[1], d[0]]) / np.hypot(*d)
    rho = n @ ea
    if rho < 0:
        n, rho = -n, -rho
    return _meas([rho, np.arctan2(n[1], n[0])], np.stack([ea, eb]))


def test_extent_grows_spmap_style():
    # the wall y = 2 (rho = 2, theta = pi/2), seen in two overlapping parts
    x = np.array([2.0, np.pi / 2])
    s1 = np.array([0.0, 0.0, 0.3])
    s2 = np.array([3.0, -1.0, 1.2])
    m1 = _segment_measurement(s1, (-1.0, 2.0), (2.0, 2.0))
    ext = FT.new_extent(x, m1, s1)
    np.testing.assert_allclose(np.sort(ext[:, 0]), [-1.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(ext[:, 1], 2.0)
    m2 = _segment_measurement(s2, (1.5, 2.0), (4.0, 2.0))
    ext = FT.update_extent(ext, x, m2, s2)
    np.testing.assert_allclose(np.sort(ext[:, 0]), [-1.0, 4.0], atol=1e-9)
    # endpoints are re-projected on the current line estimate
    x_new = np.array([2.1, np.pi / 2 + 0.01])
    ext2 = FT.update_extent(ext, x_new, m2, s2)
    n = np.array([np.cos(x_new[1]), np.sin(x_new[1])])
    np.testing.assert_allclose(ext2 @ n, x_new[0], atol=1e-12)
    # ordered along the line's direction (-sin, cos)
    d = np.array([-np.sin(x_new[1]), np.cos(x_new[1])])
    assert ext2[0] @ d < ext2[1] @ d
    assert FT.new_extent(x, _meas([2.0, 0.0]), s1) is None


def test_extent_grows_only_with_paired_support():
    """A segment paired across an unseen gap (its facing end open) updates the line but
    does not stretch the extent over the gap; a segment adjoining it (within the overlap
    tolerance) extends it, and later pieces that close the gap step by step extend it up
    to the far one."""
    ft = LineFeature(LineFeatureConfig(overlap_tolerance=0.5))
    x = np.array([2.0, np.pi / 2])
    s = np.array([0.0, 0.0, 0.0])
    ext = ft.new_extent(x, _seg_with_ends(s, (0.0, 2.0), (3.0, 2.0), (True, True)), s)
    far = _seg_with_ends(s, (20.0, 2.0), (24.0, 2.0), (True, True))
    assert ft.pregate(x, ext, far, s)  # the gap was not seen: the pairing is allowed
    kept = ft.update_extent(ext, x, far, s)
    np.testing.assert_allclose(np.sort(np.asarray(kept)[:, 0]), [0.0, 3.0], atol=1e-9)
    near = _seg_with_ends(s, (3.4, 2.0), (6.0, 2.0), (True, True))
    grown = ft.update_extent(kept, x, near, s)
    np.testing.assert_allclose(np.sort(np.asarray(grown)[:, 0]), [0.0, 6.0], atol=1e-9)
    for lo in range(6, 20, 2):  # the wall in between, seen piece by piece
        grown = ft.update_extent(grown, x, _seg_with_ends(s, (lo + 0.3, 2.0),
                                                          (lo + 2.0, 2.0), (True, True)), s)
    grown = ft.update_extent(grown, x, far, s)
    np.testing.assert_allclose(np.sort(np.asarray(grown)[:, 0]), [0.0, 24.0], atol=1e-9)


def test_pregate_requires_overlap():
    ft = LineFeature(LineFeatureConfig(overlap_tolerance=0.5))
    x = np.array([2.0, np.pi / 2])
    extent = np.array([[3.0, 2.0], [-1.0, 2.0]])
    s = np.array([0.0, 0.0, 0.0])
    assert ft.pregate(x, extent, _segment_measurement(s, (2.5, 2.0), (5.0, 2.0)), s)
    assert ft.pregate(x, extent, _segment_measurement(s, (3.4, 2.0), (5.0, 2.0)), s)
    assert not ft.pregate(x, extent, _segment_measurement(s, (3.6, 2.0), (5.0, 2.0)), s)
    assert not ft.pregate(x, extent, _segment_measurement(s, (-4.0, 2.0), (-1.8, 2.0)), s)
    assert ft.pregate(x, None, _segment_measurement(s, (-4.0, 2.0), (-1.8, 2.0)), s)
    assert ft.pregate(x, extent, _meas([2.0, np.pi / 2]), s)


def _seg_with_ends(sensor_pose, a, b, open_ends):
    m = _segment_measurement(sensor_pose, a, b)
    m.attrs["open_ends"] = open_ends
    return m


def test_extent_remembers_where_the_surface_ended():
    # the wall y = 2 (rho = 2, theta = pi/2); along its direction (-1, 0) the extent runs
    # from large x to small x
    x = np.array([2.0, np.pi / 2])
    s = np.array([0.0, 0.0, 0.0])
    ft = LineFeature(LineFeatureConfig(overlap_tolerance=0.5))
    # seen from x = 0 to 3: the end at x = 3 closed (the beam past it went farther)
    ext = ft.new_extent(x, _seg_with_ends(s, (0.0, 2.0), (3.0, 2.0), (True, False)), s)
    assert isinstance(ext, LineExtent)
    np.testing.assert_allclose(np.asarray(ext), [[3.0, 2.0], [0.0, 2.0]], atol=1e-12)
    assert ext.closed == (True, False)  # first endpoint (x = 3) along the line is closed
    # seen again a little further out with that end open: stays closed
    ext2 = ft.update_extent(ext, x, _seg_with_ends(s, (3.1, 2.0), (1.0, 2.0), (True, True)), s)
    np.testing.assert_allclose(np.asarray(ext2)[0], [3.1, 2.0], atol=1e-12)
    assert ext2.closed == (True, False)
    # extended well past it (1 m): the wall went on after all, the end opens
    ext3 = ft.update_extent(ext2, x, _seg_with_ends(s, (4.1, 2.0), (2.0, 2.0), (True, True)), s)
    assert ext3.closed == (False, False)
    # the far end closes when seen ending; an unflagged measurement leaves flags alone
    ext4 = ft.update_extent(ext3, x, _seg_with_ends(s, (-1.0, 2.0), (1.0, 2.0), (True, False)), s)
    assert ext4.closed == (False, False)  # x = -1 is its (open) first endpoint
    ext5 = ft.update_extent(ext4, x, _seg_with_ends(s, (-1.2, 2.0), (1.0, 2.0), (False, True)), s)
    assert ext5.closed == (False, True)
    assert ft.update_extent(ext5, x, _meas([2.0, np.pi / 2]), s).closed == (False, True)
    # a plain array reads as open ends
    assert extent_closed(np.asarray(ext5)) == (False, False)


def test_pregate_does_not_extend_a_surface_past_a_closed_end():
    ft = LineFeature(LineFeatureConfig(overlap_tolerance=0.5))
    x = np.array([2.0, np.pi / 2])
    s = np.array([0.0, 0.0, 0.0])
    # mapped between x = -1 and 3; a segment beyond x = 3, 1.5 m apart, whose end facing
    # the extent is open
    far = _seg_with_ends(s, (4.5, 2.0), (8.0, 2.0), (True, True))
    both_open = LineExtent([[3.0, 2.0], [-1.0, 2.0]], (False, False))
    assert ft.pregate(x, both_open, far, s)
    # the mapped surface was seen ending at x = 3: a pilaster face, a wall before a
    # recess; what lies beyond is another surface
    assert not ft.pregate(x, LineExtent([[3.0, 2.0], [-1.0, 2.0]], (True, False)), far, s)
    # closed at the other end only: still allowed on this side ...
    other = LineExtent([[3.0, 2.0], [-1.0, 2.0]], (False, True))
    assert ft.pregate(x, other, far, s)
    # ... not on that one
    assert not ft.pregate(x, other, _seg_with_ends(s, (-6.0, 2.0), (-2.5, 2.0),
                                                   (True, True)), s)
    # overlapping segments pass whatever the flags; the order of the stored endpoints
    # does not matter (the line's direction may have turned since)
    assert ft.pregate(x, LineExtent([[3.0, 2.0], [-1.0, 2.0]], (True, True)),
                      _seg_with_ends(s, (2.5, 2.0), (5.0, 2.0), (True, True)), s)
    flipped = LineExtent([[-1.0, 2.0], [3.0, 2.0]], (False, True))  # x = 3 closed
    assert not ft.pregate(x, flipped, far, s)


def test_a_surface_is_paired_only_from_its_front():
    """The wall y = 2 mapped from below is not paired with a segment of the same line seen
    from above (the back of the wall, or a wall across the robot), whatever the robot's
    position estimate; a segment through the sensor (rho within noise) passes."""
    x = np.array([2.0, np.pi / 2])
    below = np.array([0.5, 0.0, 0.4])
    above = np.array([1.0, 4.0, -1.3])
    ext = FT.new_extent(x, _segment_measurement(below, (3.0, 2.0), (-1.0, 2.0)), below)
    # the front faces -y (towards the sensor that mapped it)
    assert np.isclose(np.cos(ext.facing + np.pi / 2), 1.0)
    again = _segment_measurement(np.array([-0.5, -1.0, 2.0]), (2.0, 2.0), (0.0, 2.0))
    assert FT.pregate(x, ext, again, np.array([-0.5, -1.0, 2.0]))
    back = _segment_measurement(above, (2.0, 2.0), (0.0, 2.0))
    assert not FT.pregate(x, ext, back, above)
    # the side is kept as the extent grows, and by a pickled copy
    grown = FT.update_extent(ext, x, again, np.array([-0.5, -1.0, 2.0]))
    assert grown.facing == ext.facing and not FT.pregate(x, grown, back, above)
    import pickle
    assert pickle.loads(pickle.dumps(grown)).facing == ext.facing
    # without the rule, or without a known side (a plain array), the overlap decides
    assert LineFeature(LineFeatureConfig(one_sided=False)).pregate(x, ext, back, above)
    assert FT.pregate(x, np.asarray(ext), back, above)
    # a segment whose rho is within 3 stds of zero reports either normal
    on = np.array([1.0, 2.004, 0.0])
    near = _segment_measurement(on, (2.0, 2.0), (0.0, 2.0))
    near = Measurement(LINE, near.z, np.diag([0.002**2, 1e-4]), attrs=near.attrs)
    assert FT.pregate(x, ext, near, on)
    with pytest.raises(ConfigError):
        LineFeatureConfig(side_sigmas=-1.0)


def test_only_well_determined_segments_start_lines():
    """A short face seen from afar (direction std 0.04 rad, offset std 5 mm at its
    centroid) does not start a line; a long wall does; both would update one."""
    s = np.zeros(3)

    def cov(sd_rho_c, sd_theta, t):
        # rho and theta of a line whose centroid is at along-line coordinate t
        J = np.array([[1.0, t], [0.0, 1.0]])
        return J @ np.diag([sd_rho_c**2, sd_theta**2]) @ J.T

    face = Measurement(LINE, np.array([4.5, 0.0]), cov(0.005, 0.04, -1.8),
                       attrs={"max_range": 8.0})
    wall = Measurement(LINE, np.array([1.5, np.pi / 2]), cov(0.002, 0.001, 3.0),
                       attrs={"max_range": 8.0})
    ft = LineFeature()
    assert not ft.can_start_line(face) and ft.invert(s, face) is None
    assert ft.can_start_line(wall) and ft.invert(s, wall) is not None
    # the bend at 8 m, 8 * 0.04^2 / 2 = 6.4 mm, is above 0.3 x the 5 mm offset std; seen
    # with a 1 m scanner and a finer direction, the face passes
    near = Measurement(LINE, np.array([0.5, 0.0]), cov(0.005, 0.01, -0.2),
                       attrs={"max_range": 1.0})
    assert ft.can_start_line(near)
    assert LineFeature(LineFeatureConfig(init_max_curvature=np.inf)).can_start_line(face)
    with pytest.raises(ConfigError):
        LineFeatureConfig(init_max_curvature=0.0)


def test_in_view():
    X = np.array([
        [3.0, 0.0],  # x = 3, ahead
        [3.0, np.pi],  # x = -3, behind
        [9.0, 0.0],  # beyond range
        [2.0, np.pi / 2],  # y = 2, to the left
    ])
    s = np.array([0.0, 0.0, 0.0])
    np.testing.assert_array_equal(FT.in_view(s, X, 5.0, np.pi / 2), [True, False, False, True])
    # within 5 m the line y = 2 is seen between bearings 0.41 and pi - 0.41 rad
    np.testing.assert_array_equal(FT.in_view(s, X, 5.0, 0.8), [True, False, False, False])
    np.testing.assert_array_equal(FT.in_view(s, X, 5.0, 0.84), [True, False, False, True])
    np.testing.assert_array_equal(FT.in_view(s, X, 2.1, 0.2), [False, False, False, False])
    np.testing.assert_array_equal(FT.in_view(s, X, 5.0, 2 * np.pi), [True, True, False, True])
    # robust to the sensor pose: turned around, the wall behind is ahead
    np.testing.assert_array_equal(FT.in_view(np.array([0, 0, np.pi]), X, 5.0, np.pi / 2),
                                  [False, True, False, True])


def test_geometry_and_position():
    x = np.array([2.0, np.pi / 2])
    g = FT.geometry(x, np.array([[1.0, 2.0], [-1.0, 2.0]]))
    assert g.geom_type == "LineString" and g.length == pytest.approx(2.0)
    np.testing.assert_allclose(FT.position(x, np.array([[1.0, 2.0], [-1.0, 2.0]])), [0, 2])
    free = FT.geometry(x)
    assert free.length == pytest.approx(10.0)
    np.testing.assert_allclose(FT.position(x), [0.0, 2.0], atol=1e-12)
