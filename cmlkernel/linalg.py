"""Small dense linear-algebra helpers shared by the filter, the smoother and the front ends.

* :func:`symmetrized` -- the symmetric part ``(A + A^T) / 2`` of a square matrix, the one
  way a covariance or information matrix is made exactly symmetric after a product or a
  solve has left rounding asymmetry in it.
* :func:`syrk_upper_inplace` -- ``P += alpha W W^T`` on the upper triangle of the leading
  ``n x n`` block of larger row-major storage, in place: one BLAS ``dsyrk``.
* :func:`mahalanobis_squared_many` -- the same for a stack of small covariances (one
  batched Cholesky), with their log-determinants.
* :func:`whitened` and :func:`mahalanobis_squared` -- the Cholesky factor of an innovation
  (or difference) covariance and the squared Mahalanobis distance ``nu^T S^-1 nu`` by one
  triangular solve, the one way the EKF update, association and delayed mapping compute
  a NIS.
"""

from __future__ import annotations

import ctypes
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import blas, lapack, solve_triangular

Array = NDArray[np.float64]


def symmetrized(a: Array) -> Array:
    """The symmetric part ``0.5 * (a + a.T)`` of the square matrix ``a``, as a new array.

    Rounding in ``J P J^T`` or a Cholesky solve leaves entries that differ from their
    mirror in the last bits; averaging the two makes the matrix exactly symmetric
    without moving it by more than that rounding.
    """
    return cast(Array, 0.5 * (a + a.T))


# ---- BLAS rank-k update in place on strided storage -------------------------------------
# ``scipy.linalg.blas.dsyrk`` copies any output that is not contiguous, so it cannot update
# an n x n block of larger storage in place. The same BLAS routine is reached through the
# function pointer scipy exports for Cython (``scipy.linalg.cython_blas``), which takes the
# leading dimension explicitly.
_c_int_p = ctypes.POINTER(ctypes.c_int)
_c_double_p = ctypes.POINTER(ctypes.c_double)
_c_char_p = ctypes.c_char_p


def _cython_blas(name: str, argtypes: list[Any]) -> Any:
    try:
        from scipy.linalg import cython_blas

        capsule = cython_blas.__pyx_capi__[name]
        get_name = ctypes.pythonapi.PyCapsule_GetName
        get_name.restype = ctypes.c_char_p
        get_name.argtypes = [ctypes.py_object]
        get_ptr = ctypes.pythonapi.PyCapsule_GetPointer
        get_ptr.restype = ctypes.c_void_p
        get_ptr.argtypes = [ctypes.py_object, ctypes.c_char_p]
        ptr = get_ptr(capsule, get_name(capsule))
    except (ImportError, AttributeError, KeyError, ValueError):  # pragma: no cover
        return None
    if not ptr:  # pragma: no cover
        return None
    return ctypes.CFUNCTYPE(None, *argtypes)(ptr)


_DSYRK = _cython_blas("dsyrk", [_c_char_p, _c_char_p, _c_int_p, _c_int_p, _c_double_p,
                                _c_double_p, _c_int_p, _c_double_p, _c_double_p, _c_int_p])


def syrk_upper_inplace(storage: Array, n: int, W: Array, alpha: float = -1.0) -> None:
    """``P += alpha W W^T`` on the upper triangle (``P[i, j]``, ``j >= i``) of the leading
    ``n x n`` block ``P = storage[:n, :n]`` of a C-ordered square array, in place.

    Row-major storage seen column-major is its transpose, so its upper triangle is the
    lower triangle of the column-major view with the storage width as leading dimension:
    one BLAS ``dsyrk`` (``uplo = 'L'``, ``trans = 'N'``), ``n^2 k`` flops, no temporary,
    the lower triangle of ``P`` not touched. ``W`` ``(n, k)`` is made Fortran-ordered
    (a copy only when it is not).

    Raises:
        ShapeError: ``storage`` is not a C-contiguous square float64 array of width at
            least ``n``, or ``W`` does not have ``n`` rows.
    """
    from cmlkernel.errors import ShapeError

    if (storage.ndim != 2 or storage.shape[0] != storage.shape[1] or storage.dtype != np.float64
            or not storage.flags.c_contiguous or storage.shape[0] < n):
        raise ShapeError("syrk storage must be a C-contiguous square float64 array")
    if W.ndim != 2 or W.shape[0] != n:
        raise ShapeError(f"W must have {n} rows, got {W.shape}")
    k = W.shape[1]
    if n == 0 or k == 0:
        return
    Wf = np.asfortranarray(W, dtype=np.float64)
    if _DSYRK is None:  # pragma: no cover - scipy without the Cython BLAS table
        block = storage[:n, :n]
        upper = np.triu_indices(n)
        block[upper] += alpha * (Wf @ Wf.T)[upper]
        return
    ci = ctypes.c_int
    _DSYRK(b"L", b"N", ctypes.byref(ci(n)), ctypes.byref(ci(k)),
           ctypes.byref(ctypes.c_double(alpha)), Wf.ctypes.data_as(_c_double_p),
           ctypes.byref(ci(n)), ctypes.byref(ctypes.c_double(1.0)),
           storage.ctypes.data_as(_c_double_p), ctypes.byref(ci(storage.shape[1])))
def whitened(S: Array, nu: Array, check_finite: bool = False) -> tuple[Array, Array] | None:
    """The lower Cholesky factor ``L`` of ``S`` ``(m, m)`` (Fortran-ordered, the layout
    BLAS triangular solves want) and the whitened vector ``v = L^-1 nu`` (``(m,)``, or
    ``(m, k)`` for several), so that ``v^T v = nu^T S^-1 nu``; None when ``S`` is not
    positive definite (or, with ``check_finite``, not finite).

    LAPACK ``dpotrf`` and BLAS ``dtrsv`` are called directly: scipy's ``cholesky`` /
    ``solve_triangular`` wrappers cost 20-30 us a call, a third of the fixed cost of an
    EKF update."""
    if check_finite and not (np.all(np.isfinite(S)) and np.all(np.isfinite(nu))):
        return None
    if S.ndim != 2 or S.shape[0] != S.shape[1]:
        return None
    L, info = lapack.dpotrf(S, lower=1, clean=1)
    if info != 0 or not np.all(np.isfinite(L)):
        return None
    if nu.ndim == 1:
        v = blas.dtrsv(L, np.asarray(nu, dtype=np.float64), lower=1)
    else:
        v = solve_triangular(L, nu, lower=True, check_finite=False)
    return cast(Array, L), cast(Array, v)


def mahalanobis_squared(S: Array, nu: Array, check_finite: bool = False) -> float | None:
    """``nu^T S^-1 nu`` by a Cholesky factor and one triangular solve (:func:`whitened`),
    or None when ``S`` is not positive definite."""
    w = whitened(S, nu, check_finite)
    return None if w is None else float(w[1] @ w[1])


def mahalanobis_squared_many(S: Array, nu: Array) -> tuple[Array, Array]:
    """``nu_i^T S_i^-1 nu_i`` and ``ln det S_i`` for a stack: ``S`` ``(..., m, m)``,
    ``nu`` ``(..., m)``, both results of the leading shape ``(...)``.

    One batched Cholesky factorization; when it fails, the factors are taken one by one
    and an ``S_i`` that is not positive definite gives ``inf`` (distance) and ``nan``
    (log-determinant)."""
    S = np.asarray(S, dtype=np.float64)
    nu = np.asarray(nu, dtype=np.float64)
    shape = S.shape[:-2]
    m = S.shape[-1]
    Sf = S.reshape(-1, m, m)
    nf = nu.reshape(-1, m)
    d2 = np.full(Sf.shape[0], np.inf)
    logdet = np.full(Sf.shape[0], np.nan)
    good: NDArray[np.intp] = np.arange(Sf.shape[0])
    try:
        L = np.linalg.cholesky(Sf)
    except np.linalg.LinAlgError:
        keep = []
        for i in range(Sf.shape[0]):
            try:
                np.linalg.cholesky(Sf[i])
            except np.linalg.LinAlgError:
                continue
            keep.append(i)
        good = np.asarray(keep, dtype=np.intp)
        L = np.linalg.cholesky(Sf[good]) if good.size else np.zeros((0, m, m))
    if good.size:
        v = np.linalg.solve(L, nf[good][..., None])[..., 0]  # L v = nu, L lower triangular
        d2[good] = np.einsum("ki,ki->k", v, v)
        logdet[good] = 2.0 * np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)), axis=1)
    return d2.reshape(shape), logdet.reshape(shape)
