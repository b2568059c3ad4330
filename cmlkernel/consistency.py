"""Consistency statistics: NEES, NIS, averaged NEES over Monte Carlo runs, chi-square bounds.

A consistent filter's NEES ``e^T P^-1 e`` of a ``d``-dof error is chi-square with ``d``
degrees of freedom; averaged over ``N`` runs, ``N * ANEES`` is chi-square with ``N d``
degrees of freedom, giving the two-sided bounds of Bar-Shalom et al. (2001, section 5.4).
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

from cmlkernel import geometry as geo
from cmlkernel.errors import CovarianceError
from cmlkernel.linalg import mahalanobis_squared, mahalanobis_squared_many, symmetrized

Array = NDArray[np.float64]


def mahalanobis2(error: ArrayLike, cov: ArrayLike) -> float:
    """``e^T C^-1 e`` by a Cholesky solve; raises :class:`CovarianceError` if ``C`` is not PD."""
    d2 = mahalanobis_squared(np.asarray(cov, dtype=float), np.asarray(error, dtype=float),
                             check_finite=True)
    if d2 is None:
        raise CovarianceError("covariance is not positive definite")
    return d2


def pose_nees(estimate: ArrayLike, cov: ArrayLike, truth: ArrayLike, rcond: float = 1e-9) -> float:
    """NEES of a pose estimate ``(3,)`` with covariance ``(3, 3)``; heading error wrapped.

    NaN while the covariance is (numerically) singular -- at the start of a run anchored
    with zero initial uncertainty, one unicycle step gives a rank-2 covariance -- since the
    statistic is then undefined.
    """
    C = np.asarray(cov, dtype=float)
    w = np.linalg.eigvalsh(symmetrized(C))
    if w[-1] <= 0 or w[0] <= rcond * w[-1]:
        return float("nan")
    return mahalanobis2(geo.pose_difference(estimate, truth), C)


def pose_nees_many(estimates: ArrayLike, covs: ArrayLike, truths: ArrayLike,
                   rcond: float = 1e-9) -> Array:
    """:func:`pose_nees` of ``K`` poses at once: estimates ``(K, 3)``, covariances
    ``(K, 3, 3)``, truths ``(K, 3)`` -> ``(K,)``; NaN where a covariance is (numerically)
    singular or not positive definite. One batched eigenvalue test and Cholesky
    factorization for the whole run instead of ``K`` small ones."""
    E = geo.pose_difference(np.asarray(estimates, dtype=float).reshape(-1, 3),
                            np.asarray(truths, dtype=float).reshape(-1, 3))
    C = np.asarray(covs, dtype=float).reshape(-1, 3, 3)
    out = np.full(E.shape[0], np.nan)
    if E.shape[0] == 0:
        return out
    w = np.linalg.eigvalsh(0.5 * (C + np.swapaxes(C, -1, -2)))
    ok = np.flatnonzero((w[:, -1] > 0) & (w[:, 0] > rcond * w[:, -1]))
    d2, _ = mahalanobis_squared_many(C[ok], E[ok])  # inf where not positive definite
    out[ok] = np.where(np.isfinite(d2), d2, np.nan)
    return out


def nees(error: ArrayLike, cov: ArrayLike) -> float:
    """NEES of an already-formed error vector (angles wrapped by the caller)."""
    return mahalanobis2(error, cov)


def nis(innovation: ArrayLike, S: ArrayLike) -> float:
    """Normalized innovation squared ``nu^T S^-1 nu``."""
    return mahalanobis2(innovation, S)


def chi2_bound(dof: ArrayLike, probability: float = 0.95) -> Any:
    """One-sided bound: ``P(chi2_dof <= bound) = probability``; a float for a scalar
    ``dof``, an array for an array of dofs."""
    b = chi2.ppf(probability, dof)
    return float(b) if np.ndim(b) == 0 else np.asarray(b, dtype=float)


def mean_chi2_bounds(dof: ArrayLike, count: ArrayLike, probability: float = 0.95) -> Any:
    """Two-sided ``probability`` bounds of ``X / count`` for ``X`` chi-square with ``dof``
    degrees of freedom: ``chi2.ppf((1 -+ p) / 2, dof) / count`` (Bar-Shalom et al. 2001,
    section 5.4). An ANEES of ``N`` runs of a ``d``-dof error has ``dof = N d`` and
    ``count = N``; a NIS per degree of freedom has ``count = dof``. Floats or arrays, as
    given; NaN where ``dof`` or ``count`` is not positive."""
    dof_a = np.asarray(dof, dtype=float)
    n = np.asarray(count, dtype=float)
    ok = (dof_a > 0) & (n > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        lo = np.where(ok, chi2.ppf((1 - probability) / 2, np.where(ok, dof_a, 1)) / n, np.nan)
        hi = np.where(ok, chi2.ppf((1 + probability) / 2, np.where(ok, dof_a, 1)) / n, np.nan)
    if lo.ndim == 0:
        return float(lo), float(hi)
    return lo, hi


def anees_bounds(runs: int, dof: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the NEES averaged over ``runs`` runs of a ``dof``-dof error."""
    lo, hi = mean_chi2_bounds(runs * dof, runs, probability)
    return float(lo), float(hi)


def anees(nees_values: ArrayLike, axis: int = 0) -> Array:
    """Average NEES over runs (``axis``), ignoring NaN entries (steps a run did not reach)."""
    return cast(Array, np.nanmean(np.asarray(nees_values, dtype=float), axis=axis))


def fraction_inside(values: ArrayLike, lo: float, hi: float) -> float:
    """Share of finite ``values`` inside ``[lo, hi]``."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.mean((v >= lo) & (v <= hi))) if v.size else float("nan")
