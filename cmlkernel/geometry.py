"""Pure SE(2) geometry on arrays: compounding, inversion, relative poses, point transforms.

A pose is ``(x, y, theta)`` in metres and radians; angles are wrapped to ``[-pi, pi)``.
Every function accepts leading batch axes (``(..., 3)`` poses, ``(..., 2)`` points) and,
when asked with ``jacobians=True``, also returns the analytic Jacobians with shapes
``(..., 3, 3)`` / ``(..., 2, 3)`` / ``(..., 2, 2)``. The notation follows Smith, Self and
Cheeseman: ``a (+) b`` is compounding, ``(-) a`` inversion (paper 001, section 4).

Nothing else in the package re-derives these formulas.
"""

from __future__ import annotations

from typing import Literal, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

TWO_PI = 2.0 * np.pi


def wrap_angle(angle: ArrayLike) -> Array:
    """Wrap angles (radians, any shape) to ``[-pi, pi)``."""
    a = np.asarray(angle, dtype=float)
    return (a + np.pi) % TWO_PI - np.pi


def rotation(theta: ArrayLike) -> Array:
    """Rotation matrices ``(..., 2, 2)`` for angles ``(...)``."""
    t = np.asarray(theta, dtype=float)
    c, s = np.cos(t), np.sin(t)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _as_pose(p: ArrayLike, name: str) -> Array:
    a = np.asarray(p, dtype=float)
    if a.shape[-1:] != (3,):
        from cmlkernel.errors import ShapeError

        raise ShapeError(f"{name}: expected a pose of shape (..., 3), got {a.shape}")
    return a


def _as_point(p: ArrayLike, name: str) -> Array:
    a = np.asarray(p, dtype=float)
    if a.shape[-1:] != (2,):
        from cmlkernel.errors import ShapeError

        raise ShapeError(f"{name}: expected a point of shape (..., 2), got {a.shape}")
    return a


@overload
def compose(a: ArrayLike, b: ArrayLike, jacobians: Literal[False] = ...) -> Array: ...
@overload
def compose(
    a: ArrayLike, b: ArrayLike, jacobians: Literal[True]
) -> tuple[Array, Array, Array]: ...
def compose(
    a: ArrayLike, b: ArrayLike, jacobians: bool = False
) -> Array | tuple[Array, Array, Array]:
    """Compound ``a (+) b``: pose ``b`` given in frame ``a``, expressed in ``a``'s parent.

    Returns the pose ``(..., 3)``, and with ``jacobians`` also ``J_a = d/da`` and
    ``J_b = d/db``, each ``(..., 3, 3)``.
    """
    a = _as_pose(a, "a")
    b = _as_pose(b, "b")
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    bx, by = b[..., 0], b[..., 1]
    x = a[..., 0] + c * bx - s * by
    y = a[..., 1] + s * bx + c * by
    out = np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], -1)
    if not jacobians:
        return out
    shape = np.broadcast_shapes(a.shape, b.shape)[:-1]
    ja = np.zeros(shape + (3, 3))
    ja[..., 0, 0] = 1.0
    ja[..., 1, 1] = 1.0
    ja[..., 2, 2] = 1.0
    ja[..., 0, 2] = -s * bx - c * by
    ja[..., 1, 2] = c * bx - s * by
    jb = np.zeros(shape + (3, 3))
    jb[..., :2, :2] = rotation(a[..., 2])
    jb[..., 2, 2] = 1.0
    return out, ja, jb


@overload
def inverse(a: ArrayLike, jacobians: Literal[False] = ...) -> Array: ...
@overload
def inverse(a: ArrayLike, jacobians: Literal[True]) -> tuple[Array, Array]: ...
def inverse(a: ArrayLike, jacobians: bool = False) -> Array | tuple[Array, Array]:
    """Invert ``(-) a``; with ``jacobians`` also ``d/da`` ``(..., 3, 3)``."""
    a = _as_pose(a, "a")
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x, y = a[..., 0], a[..., 1]
    xi = -c * x - s * y
    yi = s * x - c * y
    out = np.stack([xi, yi, wrap_angle(-a[..., 2])], -1)
    if not jacobians:
        return out
    j = np.zeros(a.shape[:-1] + (3, 3))
    j[..., 0, 0] = -c
    j[..., 0, 1] = -s
    j[..., 0, 2] = yi
    j[..., 1, 0] = s
    j[..., 1, 1] = -c
    j[..., 1, 2] = -xi
    j[..., 2, 2] = -1.0
    return out, j


@overload
def relative(a: ArrayLike, b: ArrayLike, jacobians: Literal[False] = ...) -> Array: ...
@overload
def relative(
    a: ArrayLike, b: ArrayLike, jacobians: Literal[True]
) -> tuple[Array, Array, Array]: ...
def relative(
    a: ArrayLike, b: ArrayLike, jacobians: bool = False
) -> Array | tuple[Array, Array, Array]:
    """Relative pose ``x_ab = (-) a (+) b``: ``b`` seen from frame ``a``.

    With ``jacobians`` also ``d/da`` and ``d/db``, each ``(..., 3, 3)``.
    """
    a = _as_pose(a, "a")
    b = _as_pose(b, "b")
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx = b[..., 0] - a[..., 0]
    dy = b[..., 1] - a[..., 1]
    x = c * dx + s * dy
    y = -s * dx + c * dy
    out = np.stack([x, y, wrap_angle(b[..., 2] - a[..., 2])], -1)
    if not jacobians:
        return out
    shape = np.broadcast_shapes(a.shape, b.shape)[:-1]
    ja = np.zeros(shape + (3, 3))
    ja[..., 0, 0] = -c
    ja[..., 0, 1] = -s
    ja[..., 0, 2] = y
    ja[..., 1, 0] = s
    ja[..., 1, 1] = -c
    ja[..., 1, 2] = -x
    ja[..., 2, 2] = -1.0
    jb = np.zeros(shape + (3, 3))
    jb[..., 0, 0] = c
    jb[..., 0, 1] = s
    jb[..., 1, 0] = -s
    jb[..., 1, 1] = c
    jb[..., 2, 2] = 1.0
    return out, ja, jb


@overload
def transform_point(pose: ArrayLike, p: ArrayLike, jacobians: Literal[False] = ...) -> Array: ...
@overload
def transform_point(
    pose: ArrayLike, p: ArrayLike, jacobians: Literal[True]
) -> tuple[Array, Array, Array]: ...
def transform_point(
    pose: ArrayLike, p: ArrayLike, jacobians: bool = False
) -> Array | tuple[Array, Array, Array]:
    """Map a point ``p`` given in frame ``pose`` to the parent frame: ``pose (+) p``.

    With ``jacobians`` also ``d/dpose (..., 2, 3)`` and ``d/dp (..., 2, 2)``.
    """
    pose = _as_pose(pose, "pose")
    p = _as_point(p, "p")
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    px, py = p[..., 0], p[..., 1]
    out = np.stack([pose[..., 0] + c * px - s * py, pose[..., 1] + s * px + c * py], -1)
    if not jacobians:
        return out
    shape = np.broadcast_shapes(pose.shape[:-1], p.shape[:-1])
    jpose = np.zeros(shape + (2, 3))
    jpose[..., 0, 0] = 1.0
    jpose[..., 1, 1] = 1.0
    jpose[..., 0, 2] = -s * px - c * py
    jpose[..., 1, 2] = c * px - s * py
    jp = np.broadcast_to(rotation(pose[..., 2]), shape + (2, 2)).copy()
    return out, jpose, jp


@overload
def inverse_transform_point(
    pose: ArrayLike, p: ArrayLike, jacobians: Literal[False] = ...
) -> Array: ...
@overload
def inverse_transform_point(
    pose: ArrayLike, p: ArrayLike, jacobians: Literal[True]
) -> tuple[Array, Array, Array]: ...
def inverse_transform_point(
    pose: ArrayLike, p: ArrayLike, jacobians: bool = False
) -> Array | tuple[Array, Array, Array]:
    """Express a parent-frame point ``p`` in frame ``pose``: ``(-) pose (+) p``.

    With ``jacobians`` also ``d/dpose (..., 2, 3)`` and ``d/dp (..., 2, 2)``.
    """
    pose = _as_pose(pose, "pose")
    p = _as_point(p, "p")
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    dx = p[..., 0] - pose[..., 0]
    dy = p[..., 1] - pose[..., 1]
    lx = c * dx + s * dy
    ly = -s * dx + c * dy
    out = np.stack([lx, ly], -1)
    if not jacobians:
        return out
    shape = np.broadcast_shapes(pose.shape[:-1], p.shape[:-1])
    jpose = np.zeros(shape + (2, 3))
    jpose[..., 0, 0] = -c
    jpose[..., 0, 1] = -s
    jpose[..., 0, 2] = ly
    jpose[..., 1, 0] = s
    jpose[..., 1, 1] = -c
    jpose[..., 1, 2] = -lx
    jp = np.zeros(shape + (2, 2))
    jp[..., 0, 0] = c
    jp[..., 0, 1] = s
    jp[..., 1, 0] = -s
    jp[..., 1, 1] = c
    return out, jpose, jp


def pose_difference(a: ArrayLike, b: ArrayLike) -> Array:
    """Error ``a - b`` of two poses with the heading difference wrapped (``(..., 3)``)."""
    a = _as_pose(a, "a")
    b = _as_pose(b, "b")
    d = a - b
    d[..., 2] = wrap_angle(d[..., 2])
    return d


def unicycle_increment(
    v: ArrayLike, omega: ArrayLike, dt: ArrayLike, jacobians: bool = False
) -> Array | tuple[Array, Array]:
    """Pose increment (robot frame) of an exact constant ``(v, omega)`` arc over ``dt``.

    ``v`` in m/s, ``omega`` in rad/s, ``dt`` in s. Returns ``(..., 3)`` and, with
    ``jacobians``, ``d/d(v, omega)`` of shape ``(..., 3, 2)``. Small turn rates use the
    series expansion, so the result is smooth through ``omega = 0``.
    """
    v = np.asarray(v, dtype=float)
    w = np.asarray(omega, dtype=float)
    dt = np.asarray(dt, dtype=float)
    th = w * dt
    small = np.abs(th) < 1e-4
    ths = np.where(small, 1.0, th)
    # f = sin(th)/th, g = (1 - cos th)/th, with series near 0
    f = np.where(small, 1 - th**2 / 6 + th**4 / 120, np.sin(ths) / ths)
    g = np.where(small, th / 2 - th**3 / 24, (1 - np.cos(ths)) / ths)
    out = np.stack(np.broadcast_arrays(v * dt * f, v * dt * g, th), -1)
    if not jacobians:
        return out
    df = np.where(small, -th / 3 + th**3 / 30, (np.cos(ths) * ths - np.sin(ths)) / ths**2)
    dg = np.where(small, 0.5 - th**2 / 8, (np.sin(ths) * ths - (1 - np.cos(ths))) / ths**2)
    shape = out.shape[:-1]
    j = np.zeros(shape + (3, 2))
    j[..., 0, 0] = dt * f
    j[..., 1, 0] = dt * g
    j[..., 0, 1] = v * dt * df * dt
    j[..., 1, 1] = v * dt * dg * dt
    j[..., 2, 1] = dt
    return out, j
