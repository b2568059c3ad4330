"""The shared Cholesky Mahalanobis helper against an independent dense solve, and the
callers that use it (EKF update NIS, joint NIS of association, NEES) agree with it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cmlkernel.consistency import mahalanobis2
from cmlkernel.errors import CovarianceError
from cmlkernel.linalg import mahalanobis_squared, whitened


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 8), st.integers(0, 2**31 - 1))
def test_mahalanobis_matches_a_dense_solve(m, seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, m))
    S = A @ A.T + 1e-3 * np.eye(m)
    nu = rng.normal(size=m)
    want = float(nu @ np.linalg.solve(S, nu))
    got = mahalanobis_squared(S, nu)
    assert got == pytest.approx(want, rel=1e-8, abs=1e-12)
    L, v = whitened(S, nu)
    np.testing.assert_allclose(L @ L.T, S, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(L @ v, nu, rtol=1e-10, atol=1e-10)
    assert mahalanobis2(nu, S) == pytest.approx(want, rel=1e-8, abs=1e-12)


def test_not_positive_definite_or_not_finite_gives_none_and_nees_refuses():
    S = np.diag([1.0, -1e-3])
    assert mahalanobis_squared(S, np.ones(2)) is None and whitened(S, np.ones(2)) is None
    bad = np.array([[1.0, np.nan], [np.nan, 1.0]])
    assert mahalanobis_squared(bad, np.ones(2), check_finite=True) is None
    with pytest.raises(CovarianceError):
        mahalanobis2(np.ones(2), S)
    with pytest.raises(CovarianceError):
        mahalanobis2(np.ones(2), bad)


def test_the_ekf_update_nis_is_the_mahalanobis_of_its_innovation():
    from cmlkernel.ekf import Ekf
    from cmlkernel.feature import get_feature_type
    from cmlkernel.state import ROBOT_ID, EntityKind, State
    from cmlkernel.types import Measurement, MeasurementKind, Pairing

    st_ = State(np.zeros(3), np.diag([0.1, 0.2, 0.01]))
    pt = get_feature_type("point")
    R = np.diag([0.05**2, 0.01**2])
    ids = []
    for p in ([4.0, 1.0], [2.0, -3.0]):
        m = Measurement(MeasurementKind.RANGE_BEARING, [np.hypot(*p), np.arctan2(p[1], p[0])], R)
        init = pt.initialize(st_.robot, m)
        ids.append(st_.add(EntityKind.FEATURE, init.x, {ROBOT_ID: init.G_poses[0]},
                           init.noise_covariance([m]), ftype="point"))
    ms = [Measurement(MeasurementKind.RANGE_BEARING, [4.2, 0.25], R),
          Measurement(MeasurementKind.RANGE_BEARING, [3.5, -0.95], R)]
    pairings = [Pairing(m, fid) for m, fid in zip(ms, ids)]
    ekf = Ekf(st_)
    lin = ekf.linearize(pairings)
    _, S = ekf.innovation_covariance(lin)
    want = float(lin.nu @ np.linalg.solve(S, lin.nu))
    assert ekf.update(pairings).nis == pytest.approx(want, rel=1e-9)


def test_mahalanobis_squared_many_against_one_by_one_solves():
    """The batched distances and log-determinants equal dense solves item by item; an
    item that is not positive definite gives inf / nan without spoiling the others."""
    import numpy as np

    from cmlkernel.linalg import mahalanobis_squared_many

    rng = np.random.default_rng(7)
    for m in (1, 2, 3, 5):
        A = rng.normal(size=(6, m, m))
        S = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(m)
        nu = rng.normal(size=(6, m))
        S[3] = -np.eye(m)  # not positive definite
        d2, logdet = mahalanobis_squared_many(S, nu)
        for i in range(6):
            if i == 3:
                assert d2[i] == np.inf and np.isnan(logdet[i])
                continue
            assert abs(d2[i] - nu[i] @ np.linalg.solve(S[i], nu[i])) < 1e-9 * max(1.0, d2[i])
            assert abs(logdet[i] - np.linalg.slogdet(S[i])[1]) < 1e-9
        d2b, _ = mahalanobis_squared_many(S.reshape(2, 3, m, m), nu.reshape(2, 3, m))
        assert d2b.shape == (2, 3) and np.array_equal(d2b.ravel(), d2)
