"""The run-level consistency figure of a Monte Carlo sweep (``<q>_run_mean`` and its
standard error): right where the per-step shares inside the bounds are all or nothing."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from cmlkernel.montecarlo import variant_statistics


def _runs(nees: np.ndarray) -> list[dict[str, np.ndarray]]:
    return [{"robot_nees": n, "nis": np.zeros((0, 3))} for n in nees]


def test_persistent_errors_of_a_consistent_filter():
    """Each run's error is drawn once and kept (the NEES of one run is constant over its
    steps, chi-square 3 across runs): the grand mean is 3 within two standard errors, while
    the share of steps inside the 20-run bounds is 0 or 1."""
    rng = np.random.default_rng(7)
    K = 300
    shares, z = [], []
    for _ in range(40):
        per_run = chi2.rvs(3, size=20, random_state=rng)
        nees = np.repeat(per_run[:, None], K + 1, axis=1)
        nees[:, 0] = np.nan
        m = variant_statistics(_runs(nees))["summary"]
        assert abs(m["robot_run_mean"] - np.mean(per_run)) < 1e-12
        assert abs(m["robot_run_mean_se"] - np.std(per_run, ddof=1) / np.sqrt(20)) < 1e-12
        shares.append(m["robot_inside"])
        z.append((m["robot_run_mean"] - 3.0) / m["robot_run_mean_se"])
    assert set(shares) <= {0.0, 1.0} and 0.0 in shares  # all or nothing
    assert np.mean(np.abs(z) < 2.5) >= 0.9


def test_an_optimistic_filter_is_flagged_by_the_run_mean():
    rng = np.random.default_rng(8)
    nees = 1.5 * chi2.rvs(3, size=(200, 50), random_state=rng)
    m = variant_statistics(_runs(nees))["summary"]
    assert (m["robot_run_mean"] - 3.0) / m["robot_run_mean_se"] > 5


def test_runs_with_no_finite_value_are_left_out():
    nees = np.full((3, 5), np.nan)
    nees[0, 1:] = [2.0, 4.0, 3.0, 3.0]
    nees[1, 2:] = 6.0
    m = variant_statistics(_runs(nees))["summary"]
    assert abs(m["robot_run_mean"] - 4.5) < 1e-12  # (3 + 6) / 2; the third run has no value
    assert abs(m["robot_run_mean_se"] - np.std([3.0, 6.0], ddof=1) / np.sqrt(2)) < 1e-12
