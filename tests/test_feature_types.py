"""Every registered feature type: analytic Jacobians against finite differences, inverse
models consistent with the measurement models. New types join automatically."""

from __future__ import annotations

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.errors import UnknownFeatureTypeError
from cmlkernel.feature import FeatureType, feature_types, get_feature_type
from cmlkernel.types import Measurement
from tests.helpers import numeric_jacobian

CASES = [(name, kind) for name, cls in sorted(feature_types().items())
         for kind in sorted(cls.measurement_kinds, key=str)]


def _sample(ft, rng):
    """A sensor pose and a feature comfortably in front of it."""
    for _ in range(100):
        sensor = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-np.pi, np.pi)])
        x = ft.sample(rng)
        z = ft.measure(sensor, x, next(iter(ft.measurement_kinds))).z
        if np.all(np.isfinite(z)) and np.linalg.norm(ft.position(x) - sensor[:2]) > 0.5:
            return sensor, x
    raise AssertionError("could not sample a feature")


@pytest.mark.parametrize("name,kind", CASES)
def test_measurement_jacobians(name, kind):
    ft = get_feature_type(name)
    rng = np.random.default_rng(11)
    for _ in range(10):
        sensor, x = _sample(ft, rng)
        pred = ft.measure(sensor, x, kind)
        ang = ft.measurement_angles(kind)

        def h_s(s):
            return ft.innovation(ft.measure(s, x, kind).z, pred.z, kind)

        def h_x(xx):
            return ft.innovation(ft.measure(sensor, xx, kind).z, pred.z, kind)

        np.testing.assert_allclose(pred.H_pose, numeric_jacobian(h_s, sensor, angle_out=ang),
                                   atol=1e-5, rtol=1e-5)
        np.testing.assert_allclose(pred.H_feature, numeric_jacobian(h_x, x, angle_out=ang),
                                   atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name,kind", CASES)
def test_robot_frame_prediction_chains_the_mounting(name, kind):
    ft = get_feature_type(name)
    rng = np.random.default_rng(5)
    sensor_world, x = _sample(ft, rng)
    mount = np.array([0.3, -0.1, 0.2])
    robot = geo.compose(sensor_world, geo.inverse(mount))
    pred = ft.predict(robot, x, kind, mount)
    np.testing.assert_allclose(pred.z, ft.measure(sensor_world, x, kind).z, atol=1e-9)

    def h(r):
        return ft.innovation(ft.predict(r, x, kind, mount).z, pred.z, kind)

    np.testing.assert_allclose(pred.H_pose, numeric_jacobian(h, robot), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name,kind", CASES)
def test_batched_measure_matches_single(name, kind):
    ft = get_feature_type(name)
    rng = np.random.default_rng(3)
    sensor, _ = _sample(ft, rng)
    xs = np.stack([_sample(ft, rng)[1] for _ in range(4)])
    batch = ft.measure(sensor, xs, kind)
    for i in range(4):
        one = ft.measure(sensor, xs[i], kind)
        np.testing.assert_allclose(batch.z[i], one.z, atol=1e-12)
        np.testing.assert_allclose(batch.H_pose[i], one.H_pose, atol=1e-12)
        np.testing.assert_allclose(batch.H_feature[i], one.H_feature, atol=1e-12)


@pytest.mark.parametrize("name,kind", CASES)
def test_inverse_model(name, kind):
    """Where one measurement determines a feature, inverting a prediction gives the feature
    back, and the inverse model's Jacobians match finite differences."""
    ft = get_feature_type(name)
    rng = np.random.default_rng(8)
    sensor, x = _sample(ft, rng)
    z = ft.measure(sensor, x, kind).z
    m = Measurement(kind, z, np.eye(z.size) * 1e-4)
    init = ft.invert(sensor, m)
    if init is None:
        pytest.skip(f"{name} cannot be initialized from one {kind} measurement")
    z2 = ft.measure(sensor, init.x, kind).z
    np.testing.assert_allclose(ft.innovation(z2, z, kind), 0, atol=1e-8)

    def g_s(s):
        return ft.invert(s, m).x

    def g_z(zz):
        return ft.invert(sensor, Measurement(kind, zz, m.R)).x

    np.testing.assert_allclose(init.G_poses[0], numeric_jacobian(g_s, sensor,
                                                                 angle_out=ft.state_angles),
                               atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(init.G_measurements[0], numeric_jacobian(g_z, z,
                                                                        angle_out=ft.state_angles),
                               atol=1e-5, rtol=1e-5)


def test_unknown_type_is_refused():
    with pytest.raises(UnknownFeatureTypeError, match="no_such_type"):
        get_feature_type("no_such_type")


def test_default_type_for_a_kind_is_declared_not_registration_ordered() -> None:
    """Two types for one user kind, neither declaring it: the choice is refused and named,
    whatever the order they were registered in; a declared default wins."""
    from cmlkernel.errors import UnknownFeatureTypeError
    from cmlkernel.feature import _REGISTRY, feature_type_for, register_feature

    def make(name: str, declare: bool) -> type[FeatureType]:
        attrs: dict[str, object] = {
            "name": name, "dim": 2, "measurement_kinds": frozenset({"twice_kind"}),
            "measure": lambda self, sp, x, kind: None}
        if declare:
            attrs["new_feature_kinds"] = frozenset({"twice_kind"})
        return register_feature(type(name, (FeatureType,), attrs))

    try:
        make("twice_a", False)
        assert feature_type_for("twice_kind").name == "twice_a"
        make("twice_b", False)
        with pytest.raises(UnknownFeatureTypeError, match="twice_a, twice_b"):
            feature_type_for("twice_kind")
        make("twice_c", True)
        assert feature_type_for("twice_kind").name == "twice_c"
    finally:
        for n in ("twice_a", "twice_b", "twice_c"):
            _REGISTRY.pop(n, None)
