"""The covariance downdate P <- P - B B^T in place, exactly symmetric.

The EKF update's P - W S W^T = P - B B^T (``update``) costs one rank-2M product, the
largest arithmetic of a frame. numpy forms B B^T with BLAS syrk in a buffer (one
triangle, mirrored) and then subtracts it, three passes over n x n doubles. Here BLAS
dsyrk (scipy's ``cython_blas``, through its function pointer) accumulates
-B B^T straight into one triangle of P, with beta = 1, and a compiled loop mirrors that
triangle onto the other: two passes, no buffer. Each entry is P_ij - sum_k B_ik B_jk as
in numpy's form, and the mirror makes P exactly symmetric as before. The two agree to
rounding, and bit for bit where BLAS sums an entry in one block of k (k = 2M up to a few
hundred; ``tests/test_covariance_downdate.py`` compares it with ``P - B @ B.T``). Without
scipy the numpy form runs (``FilterState.apply_update``).

dsyrk is Fortran: the C-ordered (n, n) block of P inside its (capacity, capacity)
storage is, column-major with leading dimension ``capacity``, P^T = P, and its lower
triangle is the C upper one; the C-ordered B (n, k) is, column-major, B^T (k, n), so
trans = 'T' gives B B^T.
"""

from __future__ import annotations

import ctypes

import numpy as np
from numba import njit

_c_double_p = ctypes.POINTER(ctypes.c_double)
_c_int_p = ctypes.POINTER(ctypes.c_int)
_c_char_p = ctypes.POINTER(ctypes.c_char)
# dsyrk(uplo, trans, n, k, alpha, a, lda, beta, c, ldc), every argument by reference
_DSYRK_TYPE = ctypes.CFUNCTYPE(None, _c_char_p, _c_char_p, _c_int_p, _c_int_p, _c_double_p,
                               _c_double_p, _c_int_p, _c_double_p, _c_double_p, _c_int_p)


def _load_dsyrk() -> ctypes._CFuncPtr | None:  # type: ignore[name-defined]
    """scipy's BLAS dsyrk, or None without scipy. Loaded at import, before any
    ``threadpool_limits`` context is entered, so that the limits cover its library."""
    try:
        from numba.extending import get_cython_function_address

        return _DSYRK_TYPE(get_cython_function_address("scipy.linalg.cython_blas", "dsyrk"))
    except (ImportError, ValueError):
        return None


_DSYRK = _load_dsyrk()


@njit(cache=True, nogil=True)
def _mirror_upper(P: np.ndarray, n: int) -> None:
    """P[i, j] = P[j, i] for j < i < n (the upper triangle onto the lower), in 64 x 64
    tiles so that the transposed reads stay in cache."""
    tile = 64
    for ib in range(0, n, tile):
        for jb in range(0, ib + 1, tile):
            for i in range(ib, min(ib + tile, n)):
                for j in range(jb, min(jb + tile, i)):
                    P[i, j] = P[j, i]


def downdate_in_place(storage: np.ndarray, n: int, B: np.ndarray) -> bool:
    """storage[:n, :n] -= B B^T through BLAS dsyrk and the mirror, exactly symmetric
    when it was. Returns False, with storage untouched, when scipy's BLAS is not there
    or ``storage`` is not C-contiguous float64 (the caller then runs the numpy form).

    Args:
        storage: (capacity, capacity), P in its top-left (n, n).
        n: the state dimension.
        B: (n, k) the downdate factor.
    """
    if _DSYRK is None or not (storage.flags.c_contiguous and storage.dtype == np.float64):
        return False
    B = np.ascontiguousarray(B, dtype=np.float64)
    if B.ndim != 2 or B.shape[0] != n or n > storage.shape[0]:
        raise ValueError(f"B has shape {B.shape}, P is {n} x {n}")
    k = B.shape[1]
    if k == 0 or n == 0:
        return True
    uplo, trans = ctypes.c_char(b"L"), ctypes.c_char(b"T")
    n_c, k_c = ctypes.c_int(n), ctypes.c_int(k)
    alpha, beta = ctypes.c_double(-1.0), ctypes.c_double(1.0)
    lda, ldc = ctypes.c_int(k), ctypes.c_int(storage.shape[1])
    _DSYRK(ctypes.byref(uplo), ctypes.byref(trans), ctypes.byref(n_c), ctypes.byref(k_c),
           ctypes.byref(alpha), B.ctypes.data_as(_c_double_p), ctypes.byref(lda),
           ctypes.byref(beta), storage.ctypes.data_as(_c_double_p), ctypes.byref(ldc))
    _mirror_upper(storage, n)
    return True


def compile_kernels() -> None:
    """Load (or compile) the mirror's numba kernel now."""
    downdate_in_place(np.eye(3), 2, np.ones((2, 1)))
