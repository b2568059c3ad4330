"""Small dense linear-algebra helpers shared by the filter, the smoother and the front ends.

* :func:`symmetrized` -- the symmetric part ``(A + A^T) / 2`` of a square matrix, the one
  way a covariance or information matrix is made exactly symmetric after a product or a
  solve has left rounding asymmetry in it.
* :func:`whitened` and :func:`mahalanobis_squared` -- the Cholesky factor of an innovation
  (or difference) covariance and the squared Mahalanobis distance ``nu^T S^-1 nu`` by one
  triangular solve, the one way the EKF update, association and delayed mapping compute
  a NIS.
"""

from __future__ import annotations

from typing import cast

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import LinAlgError, cholesky, solve_triangular

Array = NDArray[np.float64]


def symmetrized(a: Array) -> Array:
    """The symmetric part ``0.5 * (a + a.T)`` of the square matrix ``a``, as a new array.

    Rounding in ``J P J^T`` or a Cholesky solve leaves entries that differ from their
    mirror in the last bits; averaging the two makes the matrix exactly symmetric
    without moving it by more than that rounding.
    """
    return cast(Array, 0.5 * (a + a.T))


def whitened(S: Array, nu: Array, check_finite: bool = False) -> tuple[Array, Array] | None:
    """The lower Cholesky factor ``L`` of ``S`` ``(m, m)`` and the whitened vector
    ``v = L^-1 nu`` (``(m,)``, or ``(m, k)`` for several), so that ``v^T v = nu^T S^-1 nu``;
    None when ``S`` is not positive definite (or, with ``check_finite``, not finite)."""
    try:
        L = cholesky(S, lower=True, check_finite=check_finite)
    except (LinAlgError, ValueError):
        return None
    return cast(Array, L), cast(Array, solve_triangular(L, nu, lower=True,
                                                        check_finite=check_finite))


def mahalanobis_squared(S: Array, nu: Array, check_finite: bool = False) -> float | None:
    """``nu^T S^-1 nu`` by a Cholesky factor and one triangular solve (:func:`whitened`),
    or None when ``S`` is not positive definite."""
    w = whitened(S, nu, check_finite)
    return None if w is None else float(w[1] @ w[1])
