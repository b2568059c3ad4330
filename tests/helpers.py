"""Test utilities: finite-difference Jacobians."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cmlkernel.geometry import wrap_angle


def numeric_jacobian(
    f: Callable[[np.ndarray], np.ndarray], x: np.ndarray, eps: float = 1e-6,
    angle_out: tuple[int, ...] = (),
) -> np.ndarray:
    """Central-difference Jacobian of ``f`` at ``x``; output components in ``angle_out``
    are differenced with wrapping."""
    x = np.asarray(x, dtype=float)
    f0 = np.asarray(f(x), dtype=float)
    J = np.zeros((f0.size, x.size))
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        diff = np.asarray(f(x + d), dtype=float) - np.asarray(f(x - d), dtype=float)
        diff = diff.reshape(-1)
        if angle_out:
            diff[list(angle_out)] = wrap_angle(diff[list(angle_out)])
        J[:, i] = diff / (2 * eps)
    return J
