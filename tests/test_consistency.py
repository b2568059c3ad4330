"""Consistency statistics and the ideal EKF's NEES on a simulated loop."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from cmlkernel.consistency import anees_bounds, chi2_bound, fraction_inside, nees, pose_nees
from cmlkernel.errors import CovarianceError
from sensors.sim.run import simulate
from sensors.sim.scenario import scenario_from_mapping


@pytest.mark.parametrize("runs,dof", [(50, 3), (50, 2), (100, 3), (20, 3), (1, 2)])
def test_anees_bounds_are_chi_square_quantiles(runs, dof):
    lo, hi = anees_bounds(runs, dof)
    assert chi2.cdf(lo * runs, runs * dof) == pytest.approx(0.025)
    assert chi2.cdf(hi * runs, runs * dof) == pytest.approx(0.975)


def test_literature_bounds():
    # the bounds quoted for N = 50 and 100 runs (Bar-Shalom et al. 2001, section 5.4)
    assert anees_bounds(50, 3) == pytest.approx((2.36, 3.72), abs=0.01)
    assert anees_bounds(50, 2) == pytest.approx((1.48, 2.59), abs=0.01)
    assert anees_bounds(100, 3) == pytest.approx((2.54, 3.50), abs=0.01)
    assert chi2_bound(3) == pytest.approx(7.8147, abs=1e-3)


def test_nees_of_gaussian_samples_has_chi_square_mean():
    rng = np.random.default_rng(0)
    C = np.array([[2.0, 0.3, 0.1], [0.3, 1.0, 0.05], [0.1, 0.05, 0.2]])
    L = np.linalg.cholesky(C)
    vals = [pose_nees(L @ rng.standard_normal(3) * [1, 1, 1], C, np.zeros(3)) for _ in range(4000)]
    assert np.mean(vals) == pytest.approx(3.0, rel=0.05)
    assert fraction_inside(vals, 0, chi2_bound(3)) == pytest.approx(0.95, abs=0.015)
    with pytest.raises(CovarianceError):
        nees(np.ones(2), -np.eye(2))


def _loop(seed, lin):
    return scenario_from_mapping({
        "seed": seed,
        "world": {"landmarks": {"random": {"count": 25, "region": [-12, -12, 32, 22]}}},
        "trajectory": {"waypoints": [[0, 0], [20, 0], [20, 10], [0, 10]], "speed": 2.0,
                       "loops": 1, "dt": 0.1, "switch_distance": 1.5},
        "robot": {"sigma_v": 0.1, "sigma_omega_deg": 3.0},
        "sensors": [{"type": "range_bearing", "max_range": 15, "fov_deg": 180, "rate_hz": 5,
                     "sigma_range": 0.1, "sigma_bearing_deg": 1.0}],
        "filter": {"linearization": lin, "association": "known"},
    })


def test_ideal_ekf_robot_nees_is_consistent():
    """Ideal linearization, known association, 20 seeded runs of a short loop: the robot
    NEES is under the 95% chi-square bound on at least 90% of steps, and the ANEES over
    the runs is inside its two-sided 95% bounds on at least 90% of steps."""
    runs = [simulate(_loop(seed, "ideal"), record=False, keep_cml=False) for seed in range(20)]
    K = min(r.robot_nees.size for r in runs)
    N = np.array([r.robot_nees[1:K] for r in runs])
    per_step = N[np.isfinite(N)]
    assert np.mean(per_step <= chi2_bound(3)) >= 0.90
    # NEES is undefined while the covariance is singular (the first unicycle step of an
    # anchored start): those steps are left out, and must be few
    defined = np.isfinite(N).any(axis=0)
    assert defined.sum() > 0.9 * defined.size
    anees = np.nanmean(N[:, defined], axis=0)
    lo, hi = anees_bounds(len(runs), 3)
    assert np.mean((anees >= lo) & (anees <= hi)) >= 0.90
    assert max(r.summary()["ate_rmse_m"] for r in runs) < 1.0


def test_understated_noise_is_detected_as_inconsistent():
    """The same loop with the filter told 3x smaller odometry noise is optimistic."""
    sc = _loop(3, "ideal")
    sc.robot.filter_noise_scale = 1 / 3
    res = simulate(sc, record=False, keep_cml=False)
    assert res.summary()["robot_nees_mean"] > 3 * 3.0


def test_mean_chi2_bounds_agree_with_anees_bounds_and_the_quantiles() -> None:
    from scipy.stats import chi2

    from cmlkernel.consistency import anees_bounds, chi2_bound, mean_chi2_bounds

    assert anees_bounds(50, 3) == pytest.approx((2.36, 3.72), abs=0.01)  # Bar-Shalom's table
    assert anees_bounds(50, 2) == pytest.approx((1.48, 2.59), abs=0.01)
    lo, hi = mean_chi2_bounds(np.array([0.0, 6.0, 150.0]), np.array([0.0, 2.0, 50.0]))
    assert np.isnan(lo[0]) and np.isnan(hi[0])
    assert lo[2] == pytest.approx(anees_bounds(50, 3)[0])
    assert hi[1] == pytest.approx(chi2.ppf(0.975, 6) / 2)
    np.testing.assert_allclose(chi2_bound(np.array([2, 3])), chi2.ppf(0.95, [2, 3]))
    assert isinstance(chi2_bound(3), float)
