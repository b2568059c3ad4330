"""Small dense linear-algebra helpers shared by the filter, the smoother and the front ends.

* :func:`symmetrized` -- the symmetric part ``(A + A^T) / 2`` of a square matrix, the one
  way a covariance or information matrix is made exactly symmetric after a product or a
  solve has left rounding asymmetry in it.
"""

from __future__ import annotations

from typing import cast

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def symmetrized(a: Array) -> Array:
    """The symmetric part ``0.5 * (a + a.T)`` of the square matrix ``a``, as a new array.

    Rounding in ``J P J^T`` or a Cholesky solve leaves entries that differ from their
    mirror in the last bits; averaging the two makes the matrix exactly symmetric
    without moving it by more than that rounding.
    """
    return cast(Array, 0.5 * (a + a.T))
