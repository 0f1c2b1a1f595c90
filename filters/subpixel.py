"""Sub-pixel refinement of NCC peaks, batched over the features of a frame.

Two refinements of an integer NCC peak (``search``):

- :func:`parabola_offsets`: the vertex of the parabola through the peak and its two
  neighbours, in x and in y separately;
- :func:`refine_translations_lk`: Lucas-Kanade (1981) translation with an affine brightness
  change, in the inverse-compositional form (Baker & Matthews 2004), Gauss-Newton steps
  per feature until it converged, diverged or left the image.

The bilinear windows are those of ``cv2.getRectSubPix`` (:func:`bilinear_windows`) and
the 4x4 normal matrices are inverted by the Cholesky recurrence of ``cv2.invert(...,
DECOMP_CHOLESKY)`` (:func:`cholesky_inverses`), bit for bit; the Lucas-Kanade steps of
all features run in one numba loop (compiled without fast-math, so each product and sum
is rounded as written), whose products M^T M, (M^T M)^-1 M^T and pinv w sum in another
order than the per-feature form's BLAS calls: the refined pixels equal those of a
per-feature loop over OpenCV calls to rounding (``tests/test_search_vectorised.py``
keeps that loop as the reference).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numba import njit

_F32_ONE = np.float32(1.0)


def parabola_offsets(left: np.ndarray, centre: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(K,) vertices of the parabolas through (-1, left), (0, centre), (1, right), clipped
    to [-0.5, 0.5]; 0 where the three points are not a maximum (or NaN). All (K,) float64.
    """
    den = left - 2.0 * centre + right
    peak = den < 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        off = 0.5 * (left - right) / np.where(peak, den, -1.0)
    return np.where(peak, np.minimum(np.maximum(off, -0.5), 0.5), 0.0)


def bilinear_windows(gray: np.ndarray, centres_uv: np.ndarray, side: int) -> np.ndarray:
    """(K, side, side) float32 windows of ``gray`` centred on ``centres_uv`` (K, 2) px,
    sampled bilinearly as ``cv2.getRectSubPix(gray, (side, side), centre, patchType=CV_32F)``.

    For a uint8 image this is that function's arithmetic in float32, batched: the centre
    rounded to float32, the weights ((1 - a)(1 - b), a (1 - b), (1 - a) b, a b) of the
    fractional offsets (a, b) and the sum (w00 p00 + w01 p01) + (w10 p10 + w11 p11) (the
    IPP kernel of the opencv-python builds; equal to it bit for bit). Other dtypes call
    cv2.getRectSubPix per window. Every window must lie inside the image with one pixel
    to spare (the LK bound guarantees it).
    """
    c = np.asarray(centres_uv, dtype=np.float64).reshape(-1, 2)
    if gray.dtype != np.uint8:
        return np.stack([cv2.getRectSubPix(gray, (side, side), (float(u), float(v)),
                                           patchType=cv2.CV_32F) for u, v in c.tolist()]
                        ).reshape(-1, side, side)
    corner = c.astype(np.float32) - np.float32((side - 1) * 0.5)  # (K, 2) float32
    base = np.floor(corner)
    frac = corner - base  # float32, as the C float arithmetic
    a, b = frac[:, 0], frac[:, 1]
    w00 = (_F32_ONE - a) * (_F32_ONE - b)
    w01 = a * (_F32_ONE - b)
    w10 = (_F32_ONE - a) * b
    w11 = a * b
    ix = base[:, 0].astype(np.int64)
    iy = base[:, 1].astype(np.int64)
    h_img, w_img = gray.shape[:2]
    if c.shape[0] and (ix.min() < 0 or iy.min() < 0 or ix.max() + side >= w_img
                       or iy.max() + side >= h_img):
        raise ValueError("bilinear_windows: a window reaches outside the image")
    out = np.empty((c.shape[0], side, side), dtype=np.float32)
    _bilinear_kernel(np.ascontiguousarray(gray), ix, iy, w00, w01, w10, w11, out)
    return out


@njit(cache=True, nogil=True)
def _bilinear_kernel(gray: np.ndarray, ix: np.ndarray, iy: np.ndarray, w00: np.ndarray,
                     w01: np.ndarray, w10: np.ndarray, w11: np.ndarray,
                     out: np.ndarray) -> None:
    """out[k, y, x] = (w00 p00 + w01 p01) + (w10 p10 + w11 p11) in float32 (the pixels
    of ``gray`` (H, W) uint8 at (iy + y, ix + x) and its right, lower and lower-right
    neighbours), for the (K,) corners and weights of :func:`bilinear_windows`."""
    side = out.shape[1]
    for k in range(out.shape[0]):
        a00, a01, a10, a11 = w00[k], w01[k], w10[k], w11[k]
        for y in range(side):
            r0 = iy[k] + y
            for x in range(side):
                c0 = ix[k] + x
                top = a00 * np.float32(gray[r0, c0]) + a01 * np.float32(gray[r0, c0 + 1])
                bottom = (a10 * np.float32(gray[r0 + 1, c0])
                          + a11 * np.float32(gray[r0 + 1, c0 + 1]))
                out[k, y, x] = top + bottom


def cholesky_inverses(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverses of (K, m, m) symmetric positive definite matrices by the Cholesky
    recurrence of OpenCV's ``invert(..., DECOMP_CHOLESKY)`` for small matrices (L with
    reciprocal diagonal, then the forward and back substitutions against I, each sum
    accumulated in the same order), one compiled loop over K (:func:`_cholesky_kernel`).

    Returns:
        ok: (K,) bool, False where a pivot fell below float64 epsilon (OpenCV returns 0);
        inverses: (K, m, m), undefined where not ok.
    """
    L = np.array(A, dtype=np.float64)
    K, m, _ = L.shape
    ok = np.ones(K, dtype=bool)
    X = np.empty((K, m, m))
    _cholesky_kernel(L, ok, X)
    return ok, X


@njit(cache=True, nogil=True)
def _cholesky_kernel(L: np.ndarray, ok: np.ndarray, X: np.ndarray) -> None:
    """Factorise each L[k] in place (lower triangle, reciprocal diagonal), set ok[k] and
    X[k] = L[k]^-T L[k]^-1 (every sum in OpenCV's order; no fast-math)."""
    eps = np.finfo(np.float64).eps
    K, m = L.shape[0], L.shape[1]
    for q in range(K):
        good = True
        for i in range(m):
            for j in range(i):
                s = L[q, i, j]
                for k in range(j):
                    s -= L[q, i, k] * L[q, j, k]
                L[q, i, j] = s * L[q, j, j]
            s = L[q, i, i]
            for k in range(i):
                t = L[q, i, k]
                s -= t * t
            if s < eps:
                good = False
            if not good:  # as np.where(ok, s, 1.0) once a pivot failed
                s = 1.0
            L[q, i, i] = 1.0 / np.sqrt(s)
        ok[q] = good
        for i in range(m):  # L y = I
            for j in range(m):
                s = 1.0 if i == j else 0.0
                for k in range(i):
                    s -= L[q, i, k] * X[q, k, j]
                X[q, i, j] = s * L[q, i, i]
        for i in range(m - 1, -1, -1):  # L^T x = y
            for j in range(m):
                s = X[q, i, j]
                for k in range(m - 1, i, -1):
                    s -= L[q, k, i] * X[q, k, j]
                X[q, i, j] = s * L[q, i, i]


def refine_translations_lk(
    gray: np.ndarray,
    templates: np.ndarray,
    uv0_px: np.ndarray,
    iterations: int = 5,
    max_shift_px: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel positions of K templates near their NCC peaks by Lucas-Kanade.

    The image window W(x) = I(uv + x) is modelled as a T(x + delta) + b, linearised as
    a T + (a delta_x) T_x + (a delta_y) T_y + b: linear in (a, a delta, b) with a design
    matrix M = [T, T_x, T_y, 1] over the inner (s-2)^2 pixels built from the template
    alone, so its pseudo-inverse (M^T M)^-1 M^T is computed once (the 4x4 inverse by
    OpenCV's Cholesky recurrence, :func:`cholesky_inverses`) and each step costs one
    bilinear window sample (:func:`bilinear_windows`' arithmetic); the template's centre
    then sits at uv - delta. Brightness gain and bias give the invariance of the zero-mean
    NCC that found the integer peak. The NCC surface of a small patch is not a paraboloid
    (the 3-point parabola vertex is off by 0.1-0.2 px rms on textured patches); this
    refinement is within a few hundredths of a pixel.

    One compiled loop over the features (:func:`_lk_kernel`), each run to its own end (a
    feature's steps never depended on the others'). For a uint8 image the windows, the
    inverse and every decision are those of the per-feature OpenCV form; the products
    M^T M, (M^T M)^-1 M^T and pinv w are sums in another order than numpy's BLAS calls
    (equal to rounding; ``tests/test_search_vectorised.py`` keeps the OpenCV loop as the
    reference). Other image dtypes take the array form, window by window through
    ``cv2.getRectSubPix`` (:func:`_refine_translations_lk_arrays`).

    Args:
        gray: (H, W) image.
        templates: (K, s, s) float32 templates centred on their features (s >= 5, one
            size); the gradients use central differences, so the fit runs over the inner
            (s-2, s-2) pixels.
        uv0_px: (K, 2) starts (the NCC peaks).
        iterations: Gauss-Newton steps at most.
        max_shift_px: a feature whose estimate moves farther from its start fails.
    Returns:
        uv_px: (K, 2) refined (u, v) (the last estimate where not ok); ok: (K,) bool, False
        where the refinement diverged, left the image or the template was flat.
    """
    uv0 = np.asarray(uv0_px, dtype=np.float64).reshape(-1, 2)
    K = uv0.shape[0]
    if K == 0:
        return uv0.copy(), np.zeros(0, dtype=bool)
    if gray.dtype != np.uint8:
        return _refine_translations_lk_arrays(gray, templates, uv0, iterations, max_shift_px)
    t = np.ascontiguousarray(templates, dtype=np.float64)
    uv = uv0.copy()
    ok = np.empty(K, dtype=np.bool_)
    _lk_kernel(np.ascontiguousarray(gray), t, uv0, int(iterations), float(max_shift_px),
               uv, ok)
    return uv, ok


@njit(cache=True, nogil=True)
def _lk_kernel(gray: np.ndarray, t: np.ndarray, uv0: np.ndarray, iterations: int,
               max_shift_px: float, uv: np.ndarray, ok: np.ndarray) -> None:
    """:func:`refine_translations_lk` for a uint8 ``gray``: templates ``t`` (K, s, s)
    float64, starts ``uv0`` (K, 2); fills ``uv`` (K, 2) (holding the starts on entry)
    and ``ok`` (K,)."""
    K, s = t.shape[0], t.shape[1]
    s_in = s - 2
    n_px = s_in * s_in
    half = s_in // 2 + 1
    h_img, w_img = gray.shape[0], gray.shape[1]
    M = np.empty((n_px, 4))
    MtM = np.empty((1, 4, 4))
    good = np.empty(1, dtype=np.bool_)
    inv = np.empty((1, 4, 4))
    pinv = np.empty((4, n_px))
    win = np.empty(n_px)
    c = np.empty(3)
    offset = np.float32((s_in - 1) * 0.5)
    one = np.float32(1.0)
    for q in range(K):
        for y in range(s_in):
            for x in range(s_in):
                e = y * s_in + x
                M[e, 0] = t[q, y + 1, x + 1]
                M[e, 1] = 0.5 * (t[q, y + 1, x + 2] - t[q, y + 1, x])
                M[e, 2] = 0.5 * (t[q, y + 2, x + 1] - t[q, y, x + 1])
                M[e, 3] = 1.0
        for i in range(4):
            for j in range(4):
                acc = 0.0
                for e in range(n_px):
                    acc += M[e, i] * M[e, j]
                MtM[0, i, j] = acc
        _cholesky_kernel(MtM, good, inv)
        ok[q] = good[0]
        if not good[0]:
            continue
        for i in range(4):
            for e in range(n_px):
                pinv[i, e] = (inv[0, i, 0] * M[e, 0] + inv[0, i, 1] * M[e, 1]
                              + inv[0, i, 2] * M[e, 2] + inv[0, i, 3] * M[e, 3])
        u, v = uv0[q, 0], uv0[q, 1]
        for _ in range(iterations):
            if not (half <= u and u <= w_img - 1 - half and half <= v
                    and v <= h_img - 1 - half):
                ok[q] = False
                break
            # bilinear_windows: the corner and its fractions in float32
            cu = np.float32(u) - offset
            cv = np.float32(v) - offset
            bu, bv = np.floor(cu), np.floor(cv)
            a_, b_ = cu - bu, cv - bv
            w00 = (one - a_) * (one - b_)
            w01 = a_ * (one - b_)
            w10 = (one - a_) * b_
            w11 = a_ * b_
            ix, iy = int(bu), int(bv)
            for y in range(s_in):
                r0 = iy + y
                for x in range(s_in):
                    c0 = ix + x
                    top = w00 * np.float32(gray[r0, c0]) + w01 * np.float32(gray[r0, c0 + 1])
                    bottom = (w10 * np.float32(gray[r0 + 1, c0])
                              + w11 * np.float32(gray[r0 + 1, c0 + 1]))
                    win[y * s_in + x] = np.float64(top + bottom)
            for i in range(3):
                acc = 0.0
                for e in range(n_px):
                    acc += pinv[i, e] * win[e]
                c[i] = acc
            gain = c[0]
            if not gain > 1e-6:  # the window does not look like the template
                ok[q] = False
                break
            du, dv = c[1] / gain, c[2] / gain
            u, v = u - du, v - dv
            uv[q, 0], uv[q, 1] = u, v
            if math.hypot(u - uv0[q, 0], v - uv0[q, 1]) > max_shift_px:
                ok[q] = False
                break
            if abs(du) + abs(dv) < 5e-3:
                break


def _lk_pseudo_inverses(templates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The design matrices M = [T, T_x, T_y, 1] over the inner (s-2)^2 pixels of (K, s, s)
    templates and their pseudo-inverses (M^T M)^-1 M^T, (K, 4, (s-2)^2); ok (K,) False
    for a flat template (singular normal matrix)."""
    t = np.asarray(templates, dtype=np.float64)
    K, s = t.shape[0], t.shape[1]
    s_in = s - 2
    M = np.empty((K, s_in, s_in, 4))
    M[..., 0] = t[:, 1:-1, 1:-1]
    M[..., 1] = 0.5 * (t[:, 1:-1, 2:] - t[:, 1:-1, :-2])
    M[..., 2] = 0.5 * (t[:, 2:, 1:-1] - t[:, :-2, 1:-1])
    M[..., 3] = 1.0
    M = M.reshape(K, s_in * s_in, 4)
    Mt = M.transpose(0, 2, 1)
    ok, MtM_inv = cholesky_inverses(Mt @ M)
    return ok, MtM_inv @ Mt


def _refine_translations_lk_arrays(gray: np.ndarray, templates: np.ndarray, uv0: np.ndarray,
                                   iterations: int, max_shift_px: float
                                   ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`refine_translations_lk` as array operations over the features in lock step
    (a feature that converged, diverged or left the image drops out), for images other
    than uint8 (windows by ``cv2.getRectSubPix``)."""
    uv = uv0.copy()
    ok, pinv = _lk_pseudo_inverses(templates)
    s_in = np.shape(templates)[1] - 2
    half = s_in // 2 + 1
    h_img, w_img = gray.shape[:2]
    active = ok.copy()
    for _ in range(iterations):
        u, v = uv[:, 0], uv[:, 1]
        inside = (half <= u) & (u <= w_img - 1 - half) & (half <= v) & (v <= h_img - 1 - half)
        ok &= inside | ~active
        active &= inside
        rows = np.flatnonzero(active)
        if rows.size == 0:
            break
        win = bilinear_windows(gray, uv[rows], s_in).reshape(rows.size, -1)
        coef = np.matmul(pinv[rows], win[:, :, None])[:, :, 0]  # (a, a dx, a dy, b)
        a = coef[:, 0]
        gain_ok = a > 1e-6  # the window does not look like the template (gain <= 0)
        ok[rows[~gain_ok]] = False
        rows, coef, a = rows[gain_ok], coef[gain_ok], a[gain_ok]
        du, dv = coef[:, 1] / a, coef[:, 2] / a
        uv[rows, 0] -= du
        uv[rows, 1] -= dv
        far = _beyond(uv[rows] - uv0[rows], max_shift_px)
        ok[rows[far]] = False
        done = np.abs(du) + np.abs(dv) < 5e-3
        active[:] = False
        active[rows[~far & ~done]] = True
    return uv, ok


def _beyond(d: np.ndarray, radius: float) -> np.ndarray:
    """(K,) bool: |d| > radius for (K, 2) offsets, with |d| as ``math.hypot`` computes it
    (np.hypot may round differently; the few values within rounding of the radius are
    recomputed with math.hypot, so the decision is that of the single-feature form)."""
    r = np.hypot(d[:, 0], d[:, 1])
    out = r > radius
    close = np.flatnonzero(np.abs(r - radius) <= 1e-12 * max(radius, 1.0))
    for k in close.tolist():
        out[k] = math.hypot(float(d[k, 0]), float(d[k, 1])) > radius
    return out
