"""``ideal`` linearization of a delayed range-only initialization: the initialization
Jacobians are those of the true poses, on the branch (of the two circle intersections)
that the estimate took."""

from __future__ import annotations

import numpy as np
import pytest

import features  # noqa: F401  - registers the point feature
from cmlkernel.delayed import DelayedConfig, multi_view_solutions
from cmlkernel.ekf import Linearization
from cmlkernel.feature import get_feature_type
from cmlkernel.pipeline import Cml, FilterConfig, InitializationMode, StepTruth
from cmlkernel.state import EntityKind
from cmlkernel.types import Measurement, MeasurementKind

SIG_R = 0.05


def _range(xy: np.ndarray, p: np.ndarray) -> Measurement:
    return Measurement(MeasurementKind.RANGE, [float(np.hypot(*(p - xy)))], [[SIG_R**2]],
                       sensor=np.zeros(3), label=3)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_ideal_initialization_jacobians_are_at_the_true_poses_on_the_estimates_branch(side):
    cfg = FilterConfig(linearization=Linearization.IDEAL, association="known",
                       initialization=InitializationMode.DELAYED, delayed=DelayedConfig())
    cml = Cml(cfg, record=False)
    ft = get_feature_type("point")
    landmark = np.array([2.0, 3.0 * side])
    true_poses = np.array([[0.0, 0.0, 0.1], [2.5, 0.4, 0.3]])
    # the estimated trajectory states are off the truth by a few decimetres
    est_poses = true_poses + np.array([[0.3, -0.2, 0.05], [-0.25, 0.35, -0.04]])
    pids = []
    for est, tru in zip(est_poses, true_poses, strict=True):
        cml.state.robot[:] = est
        pid = cml.state.add_pose_copy(step=len(pids), time=0.0)
        cml.state.entity(pid).info["truth"] = tru.copy()
        pids.append(pid)
    ms = [_range(tru[:2], landmark) for tru in true_poses]
    cml._truth = StepTruth(true_poses[-1], true_poses[-1], lambda e: None)  # as in a step
    sols_est = multi_view_solutions(ft, est_poses, ms)
    assert len(sols_est) == 2  # the two circle intersections
    chosen = min(sols_est, key=lambda s: np.hypot(*(s.x - landmark)))  # the right branch
    out = cml._ideal_initialization(ft, chosen, ms, pids)
    sols_true = multi_view_solutions(ft, true_poses, ms)
    want = min(sols_true, key=lambda s: np.hypot(*(s.x - chosen.x)))
    assert np.allclose(want.x, landmark, atol=1e-9)  # noise-free ranges: the truth
    np.testing.assert_array_equal(out.x, chosen.x)  # the mean stays the estimate's
    for got, exp, at_est in zip(out.G_poses, want.G_poses, chosen.G_poses, strict=True):
        np.testing.assert_allclose(got, exp, rtol=1e-12, atol=1e-12)
        assert not np.allclose(got, at_est, atol=1e-3)  # not the estimate's Jacobians
    np.testing.assert_allclose(out.G_measurements, want.G_measurements, rtol=1e-12,
                               atol=1e-12)
    # the feature added with it gets the cross-covariance of those Jacobians
    fid = cml.add_feature(ft, chosen, ms, pids)
    s = cml.state
    P_ft = s.cov[s.slice(fid), s.slice(pids[0])]
    expected = sum(G @ s.cov[s.slice(p), s.slice(pids[0])]
                   for G, p in zip(want.G_poses, pids, strict=True))
    np.testing.assert_allclose(P_ft, expected, rtol=1e-9, atol=1e-12)
    assert s.entity(fid).kind is EntityKind.FEATURE
