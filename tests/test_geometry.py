"""SE(2) geometry: analytic Jacobians against finite differences, group laws as properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cmlkernel import geometry as geo
from cmlkernel.errors import ShapeError
from tests.helpers import numeric_jacobian

coord = st.floats(-50, 50, allow_nan=False)
angle = st.floats(-np.pi, np.pi, allow_nan=False, exclude_max=True)
poses = st.tuples(coord, coord, angle).map(np.array)
points = st.tuples(coord, coord).map(np.array)


def close_pose(a, b, tol=1e-9):
    d = geo.pose_difference(a, b)
    return np.all(np.abs(d) < tol * (1 + np.abs(a).max()))


@given(poses, poses, poses)
def test_compose_is_associative(a, b, c):
    assert close_pose(geo.compose(geo.compose(a, b), c), geo.compose(a, geo.compose(b, c)))


@given(poses)
def test_inverse_gives_identity(a):
    assert close_pose(geo.compose(a, geo.inverse(a)), np.zeros(3))
    assert close_pose(geo.compose(geo.inverse(a), a), np.zeros(3))


@given(poses, poses)
def test_relative_undoes_compose(a, b):
    assert close_pose(geo.relative(a, geo.compose(a, b)), b)
    assert close_pose(geo.compose(a, geo.relative(a, b)), b)


@given(poses, points)
def test_point_transform_round_trip(a, p):
    q = geo.transform_point(a, p)
    np.testing.assert_allclose(geo.inverse_transform_point(a, q), p, atol=1e-9)


@given(st.floats(-1e3, 1e3, allow_nan=False))
def test_wrap_angle_range(x):
    w = geo.wrap_angle(x)
    assert -np.pi <= w < np.pi
    assert np.isclose(np.cos(w), np.cos(x), atol=1e-6) and np.isclose(
        np.sin(w), np.sin(x), atol=1e-6
    )


@settings(max_examples=50)
@given(poses, poses)
def test_compose_jacobians(a, b):
    _, ja, jb = geo.compose(a, b, jacobians=True)
    np.testing.assert_allclose(
        ja, numeric_jacobian(lambda x: geo.compose(x, b), a, angle_out=(2,)), atol=1e-5
    )
    np.testing.assert_allclose(
        jb, numeric_jacobian(lambda x: geo.compose(a, x), b, angle_out=(2,)), atol=1e-5
    )


@settings(max_examples=50)
@given(poses)
def test_inverse_jacobian(a):
    _, j = geo.inverse(a, jacobians=True)
    np.testing.assert_allclose(j, numeric_jacobian(geo.inverse, a, angle_out=(2,)), atol=1e-5)


@settings(max_examples=50)
@given(poses, poses)
def test_relative_jacobians(a, b):
    _, ja, jb = geo.relative(a, b, jacobians=True)
    np.testing.assert_allclose(
        ja, numeric_jacobian(lambda x: geo.relative(x, b), a, angle_out=(2,)), atol=1e-5
    )
    np.testing.assert_allclose(
        jb, numeric_jacobian(lambda x: geo.relative(a, x), b, angle_out=(2,)), atol=1e-5
    )


@settings(max_examples=50)
@given(poses, points)
def test_point_transform_jacobians(a, p):
    _, jpose, jp = geo.transform_point(a, p, jacobians=True)
    np.testing.assert_allclose(
        jpose, numeric_jacobian(lambda x: geo.transform_point(x, p), a), atol=1e-5
    )
    np.testing.assert_allclose(
        jp, numeric_jacobian(lambda x: geo.transform_point(a, x), p), atol=1e-5
    )
    _, jpose, jp = geo.inverse_transform_point(a, p, jacobians=True)
    np.testing.assert_allclose(
        jpose, numeric_jacobian(lambda x: geo.inverse_transform_point(x, p), a), atol=1e-5
    )
    np.testing.assert_allclose(
        jp, numeric_jacobian(lambda x: geo.inverse_transform_point(a, x), p), atol=1e-5
    )


@pytest.mark.parametrize("omega", [0.0, 1e-7, 1e-3, 0.5, -2.0])
def test_unicycle_increment_jacobian_and_arc(omega):
    v, dt = 1.3, 0.7
    u, J = geo.unicycle_increment(v, omega, dt, jacobians=True)
    num = numeric_jacobian(lambda q: geo.unicycle_increment(q[0], q[1], dt), np.array([v, omega]))
    np.testing.assert_allclose(J, num, atol=1e-6)
    # integrating the arc in many small steps gives the same increment
    pose = np.zeros(3)
    for _ in range(2000):
        pose = geo.compose(pose, geo.unicycle_increment(v, omega, dt / 2000))
    np.testing.assert_allclose(u, pose, atol=1e-6)


def test_batched_compose_matches_loop():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 3))
    b = rng.normal(size=(5, 3))
    out, ja, jb = geo.compose(a, b, jacobians=True)
    for i in range(5):
        o, ja_i, jb_i = geo.compose(a[i], b[i], jacobians=True)
        np.testing.assert_allclose(out[i], o)
        np.testing.assert_allclose(ja[i], ja_i)
        np.testing.assert_allclose(jb[i], jb_i)


def test_bad_shape_is_refused():
    with pytest.raises(ShapeError, match="pose of shape"):
        geo.compose(np.zeros(2), np.zeros(3))
