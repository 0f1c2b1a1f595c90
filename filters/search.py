"""Active search: match each feature's template only inside its innovation gate.

Davison 2003/2007 sec. 3.4 and Civera et al. 2010 sec. 5: the predicted measurement h and
its innovation covariance S (2x2, pixels^2) define the gate

    (z - h)^T S^-1 (z - h) <= gate_chi2,

an ellipse (chi2 with 2 dof: 5.99 for 95 % as in Civera's code, 9.0 for Davison's
"3 sigma"; note chi2(2) 3-sigma probability 99.7 % would be 11.8). For every feature:

1. the ellipse's bounding box (half sides sqrt(gate * S_xx), sqrt(gate * S_yy),
   ``gating.gate_half_extents``); a feature whose box is larger than ``max_box_px``
   (``gating.gate_fits``) is searched in the central ``max_box_px`` square of its gate
   (``oversize: clip``, the default: the cost per feature stays bounded and a wide prior
   still yields matches; the front end first narrows wide gates with a KLT search prior,
   ``recovery``) or not at all (``oversize: skip``, Davison 2007: too uncertain to be
   worth the cost); a feature whose box has no pixel where the template fits in the image
   is not searched;
2. zero-mean NCC of the template against every position of the box (one
   cv2.matchTemplate TM_CCOEFF_NORMED on the box region), positions outside the ellipse
   masked;
3. the best peak, accepted when NCC >= ``min_ncc`` (Civera: 0.8);
4. sub-pixel refinement: a parabola through the peak and its two neighbours in x and in y,
   optionally (the default) followed by a Lucas-Kanade translation refinement;
5. optionally, rejection of an ambiguous match: another local maximum at least
   ``ambiguity_radius_px`` away scoring within ``ambiguity_margin`` of the best.

The features of a frame are searched together: their windows, the gate masks over the
concatenated NCC maps, the peaks, the parabolas and the Lucas-Kanade steps run over all of
them at once (array operations, and compiled loops for the gate masks and peaks,
``_gated_peaks``, and inside ``subpixel``). Per
feature there is one cv2.matchTemplate call on its window (the scores stay OpenCV's), and
the reject_ambiguous option's check. Each step keeps the arithmetic of the per-feature
form, so the integer peaks, scores and parabolas are bit-identical to it, and the
Lucas-Kanade refinement's sums run in another order (``subpixel``): the matches equal
the per-feature form's to rounding (``tests/test_search_vectorised.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from .configuration import setting
from .gating import gate_fits, gate_half_extents
from .subpixel import parabola_offsets, refine_translations_lk

SUBPIXEL_METHODS = ("none", "parabola", "lk")


@dataclass(frozen=True)
class SearchConfig:
    """Active-search settings (the ``search:`` section)."""

    gate_chi2: float = setting(5.991, low=0.1, high=100.0,
                               doc="chi2(2) gate on the Mahalanobis distance^2, a quantile: "
                                   "probability = 1 - exp(-gate/2) (5.991 = 95 %, 9.0 = "
                                   "Davison's 3 sigma = 98.9 %; gating.chi2_probability)")
    max_box_px: float = setting(120.0, low=3.0, high=2000.0,
                                doc="skip a feature whose gate bounding box side exceeds this, px")
    oversize: str = setting("clip", choices=("clip", "skip"),
                            doc="a gate whose box exceeds max_box_px: search the "
                                "max_box_px box centred on the prediction (clip) or not "
                                "at all (skip, Davison 2007)")
    min_ncc: float = setting(0.8, low=-1.0, high=1.0, doc="NCC acceptance threshold")
    subpixel: str = setting("lk", choices=SUBPIXEL_METHODS,
                            doc="sub-pixel refinement of the NCC peak: none, parabola in x "
                                "and y, or Lucas-Kanade translation with gain and bias")
    lk_iterations: int = setting(5, low=1, high=50, doc="Gauss-Newton steps of 'lk'")
    reject_ambiguous: bool = setting(False, doc="reject matches with a close second peak")
    ambiguity_margin: float = setting(0.05, low=0.0, high=2.0,
                                      doc="second peak within this NCC of the best is ambiguous")
    ambiguity_radius_px: float = setting(3.0, low=1.0, high=100.0,
                                         doc="second peaks nearer than this to the best are "
                                             "the same peak, px")


@dataclass(frozen=True)
class SearchResult:
    """Outcome of :func:`active_search` for N features.

    Attributes:
        found: (N,) bool, a match with NCC >= min_ncc inside the gate (and unambiguous if
            requested).
        uv_px: (N, 2) sub-pixel match (u, v); NaN where not found.
        score: (N,) best NCC inside the gate; NaN where not searched.
        searched: (N,) bool, False when the gate was too large, off the image, S was not
            positive definite or there was no template.
        ambiguous: (N,) bool, a second peak close in score was seen (only evaluated with
            ``reject_ambiguous``).
    """

    found: np.ndarray
    uv_px: np.ndarray
    score: np.ndarray
    searched: np.ndarray
    ambiguous: np.ndarray


@dataclass(frozen=True)
class _Windows:
    """The search windows of K features: the integer candidate centres ex0.. x ey0.. (the
    gate's box where the template fits, plus one centre each side where the image allows,
    for the sub-pixel neighbours), ``width`` x ``height`` of them, and where each window's
    NCC map starts in the concatenated maps. All (K,) int64."""

    rows: np.ndarray  # the features' rows in the search's input
    ex0: np.ndarray
    ey0: np.ndarray
    width: np.ndarray
    height: np.ndarray
    offset: np.ndarray

    @property
    def size(self) -> np.ndarray:
        return np.asarray(self.width * self.height)


def _search_windows(uv_pred: np.ndarray, half: np.ndarray, candidate: np.ndarray,
                    radius: np.ndarray, shape_hw: tuple[int, ...]) -> _Windows:
    """Windows of the ``candidate`` (N,) bool features: boxes of half sides ``half``
    (N, 2) px around ``uv_pred`` (N, 2) (finite), cut to the centres where a template of
    half side ``radius`` (N,) int fits in the image; a feature whose box has no such
    centre (a gate off the image) gets no window."""
    h_img, w_img = shape_hw[:2]
    idx = np.flatnonzero(candidate)
    r = radius[idx]
    # beyond +-1e9 px a box has no pixel in the image either way; the bound keeps the
    # integer conversion exact
    lo = np.clip(uv_pred[idx] - half[idx], -1e9, 1e9)
    hi = np.clip(uv_pred[idx] + half[idx], -1e9, 1e9)
    x0 = np.maximum(np.ceil(lo[:, 0]).astype(np.int64), r)
    x1 = np.minimum(np.floor(hi[:, 0]).astype(np.int64), w_img - 1 - r)
    y0 = np.maximum(np.ceil(lo[:, 1]).astype(np.int64), r)
    y1 = np.minimum(np.floor(hi[:, 1]).astype(np.int64), h_img - 1 - r)
    fits = (x1 >= x0) & (y1 >= y0)
    idx, r = idx[fits], r[fits]
    ex0 = np.maximum(x0[fits] - 1, r)
    ex1 = np.minimum(x1[fits] + 1, w_img - 1 - r)
    ey0 = np.maximum(y0[fits] - 1, r)
    ey1 = np.minimum(y1[fits] + 1, h_img - 1 - r)
    width, height = ex1 - ex0 + 1, ey1 - ey0 + 1
    offset = np.zeros(idx.size, dtype=np.int64)
    offset[1:] = np.cumsum(width * height)[:-1]
    return _Windows(idx, ex0, ey0, width, height, offset)


def _ncc_maps(gray: np.ndarray, win: _Windows, templates: Sequence[np.ndarray | None],
              radius: np.ndarray) -> np.ndarray:
    """Zero-mean NCC (cv2.matchTemplate TM_CCOEFF_NORMED) of each window's template at
    every candidate centre: the maps raveled and concatenated, float32. The search's only
    per-feature step, one OpenCV call on each window's region (its scores must stay those
    of OpenCV: a batched NCC of our own would round differently)."""
    maps = []
    for i, x0, y0, w, h in zip(win.rows.tolist(), win.ex0.tolist(), win.ey0.tolist(),
                               win.width.tolist(), win.height.tolist(), strict=True):
        r = int(radius[i])
        region = gray[y0 - r:y0 + h + r, x0 - r:x0 + w + r]
        if region.dtype != np.float32:
            region = region.astype(np.float32)
        maps.append(cv2.matchTemplate(region, np.asarray(templates[i], dtype=np.float32),
                                      cv2.TM_CCOEFF_NORMED).ravel())
    return np.concatenate(maps) if maps else np.zeros(0, dtype=np.float32)


@njit(cache=True, nogil=True)
def _gated_peaks_kernel(ncc: np.ndarray, rows: np.ndarray, ex0: np.ndarray, ey0: np.ndarray,
                        width: np.ndarray, height: np.ndarray, offset: np.ndarray,
                        uv_pred: np.ndarray, ia: np.ndarray, ib: np.ndarray, ic: np.ndarray,
                        gate_chi2: float, masked: np.ndarray, peak: np.ndarray) -> None:
    """Fills ``masked`` (E,) and ``peak`` (K,) of :func:`_gated_peaks`, one window after
    the other in row-major order (no fast-math: every product and sum is rounded as the
    numpy expression's, in the same order)."""
    neg_inf = np.float32(-np.inf)
    for k in range(rows.size):
        f = rows[k]
        w, h, start = width[k], height[k], offset[k]
        u, v = uv_pred[f, 0], uv_pred[f, 1]
        best = neg_inf
        best_at = 0
        nan_seen = False
        for i in range(h):
            dy = float(ey0[k] + i) - v
            t_y = ic[f] * dy * dy
            for j in range(w):
                dx = float(ex0[k] + j) - u
                t_x = ia[f] * dx * dx
                b_x = 2.0 * ib[f] * dx
                maha2 = t_x + b_x * dy
                maha2 = maha2 + t_y
                e = i * w + j
                value = ncc[start + e] if maha2 <= gate_chi2 else neg_inf
                masked[start + e] = value
                # np.argmax: the first maximum, or the first NaN when there is one
                if nan_seen:
                    continue
                if value != value:
                    best_at = e
                    nan_seen = True
                elif e == 0 or value > best:
                    best = value
                    best_at = e
        peak[k] = start + best_at


def _gated_peaks(ncc: np.ndarray, win: _Windows, uv_pred: np.ndarray, ia: np.ndarray,
                 ib: np.ndarray, ic: np.ndarray, gate_chi2: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The gated NCC maps and each window's peak.

    A centre d = (x - u, y - v) is inside the gate when
    ia dx^2 + 2 ib dx dy + ic dy^2 <= gate (S^-1 = [[ia, ib], [ib, ic]]), evaluated as
    ((ia dx) dx + ((2 ib) dx) dy) + (ic dy) dy, the per-feature expression's order.
    A compiled loop over the windows (:func:`_gated_peaks_kernel`): as numpy array
    operations over all centres it cost a dozen (E,) temporaries per frame.

    Args:
        ncc: (E,) float32 concatenated NCC maps of the windows (row-major each).
        win: the K windows.
        uv_pred: (N, 2) gate centres; ia, ib, ic: (N,) entries of each S^-1.
        gate_chi2: the gate.
    Returns:
        masked: (E,) float32, the NCC inside the gate and -inf outside;
        peak: (K,) index into ``masked`` of each window's first maximum in row-major
        order (np.argmax of the window's map).
    """
    masked = np.empty(ncc.size, dtype=np.float32)
    peak = np.empty(win.rows.size, dtype=np.int64)
    _gated_peaks_kernel(np.ascontiguousarray(ncc, dtype=np.float32),
                        np.ascontiguousarray(win.rows, dtype=np.int64),
                        np.ascontiguousarray(win.ex0, dtype=np.int64),
                        np.ascontiguousarray(win.ey0, dtype=np.int64),
                        np.ascontiguousarray(win.width, dtype=np.int64),
                        np.ascontiguousarray(win.height, dtype=np.int64),
                        np.ascontiguousarray(win.offset, dtype=np.int64),
                        np.ascontiguousarray(uv_pred, dtype=np.float64),
                        np.ascontiguousarray(ia, dtype=np.float64),
                        np.ascontiguousarray(ib, dtype=np.float64),
                        np.ascontiguousarray(ic, dtype=np.float64),
                        float(gate_chi2), masked, peak)
    return masked, peak


def active_search(
    gray: np.ndarray,
    uv_pred_px: np.ndarray,
    S: np.ndarray,
    templates: Sequence[np.ndarray | None],
    config: SearchConfig,
) -> SearchResult:
    """Search every feature's template inside its chi2 gate.

    Args:
        gray: (H, W) uint8 (or float32) current image.
        uv_pred_px: (N, 2) predicted pixels h.
        S: (N, 2, 2) innovation covariances, pixels^2.
        templates: N (s_i, s_i) float32 templates (odd sides, may differ), centred on the
            feature; a None entry is not searched.
        config: search settings.
    Returns:
        A :class:`SearchResult`.
    """
    gray = np.asarray(gray)
    uv_pred = np.asarray(uv_pred_px, dtype=np.float64).reshape(-1, 2)
    S = np.asarray(S, dtype=np.float64).reshape(-1, 2, 2)
    n = uv_pred.shape[0]
    if S.shape[0] != n or len(templates) != n:
        raise ValueError(f"active_search: {n} predictions, {S.shape[0]} S, "
                         f"{len(templates)} templates")
    found = np.zeros(n, dtype=bool)
    searched = np.zeros(n, dtype=bool)
    ambiguous = np.zeros(n, dtype=bool)
    uv_out = np.full((n, 2), np.nan)
    score = np.full(n, np.nan)
    if n == 0:
        return SearchResult(found, uv_out, score, searched, ambiguous)

    # Closed-form inverses of the 2x2 S, vectorised once: S^-1 = [c, -b; -b, a] / det.
    a, b, c = S[:, 0, 0], 0.5 * (S[:, 0, 1] + S[:, 1, 0]), S[:, 1, 1]
    det = a * c - b * b
    pd = (a > 0) & (det > 0) & np.isfinite(det) & np.all(np.isfinite(uv_pred), axis=1)
    safe_det = np.where(pd, det, 1.0)
    ia, ib, ic = c / safe_det, -b / safe_det, a / safe_det
    half = gate_half_extents(S, config.gate_chi2)
    if config.oversize == "clip":
        # the gate's central max_box_px square: the cost stays bounded, the search goes on
        half = np.minimum(half, 0.5 * (config.max_box_px - 1.0))
        small = pd
    else:
        small = pd & gate_fits(S, config.gate_chi2, config.max_box_px)
    has_template = np.array([t is not None for t in templates], dtype=bool)
    radius = np.array([0 if t is None else t.shape[0] // 2 for t in templates],
                      dtype=np.int64)
    win = _search_windows(uv_pred, half, small & has_template, radius, gray.shape)
    if win.rows.size == 0:
        return SearchResult(found, uv_out, score, searched, ambiguous)
    ncc = _ncc_maps(gray, win, templates, radius)
    searched[win.rows] = True
    # the gate: centres outside the ellipse (and outside the bounding box margin) masked
    masked, peak = _gated_peaks(ncc, win, uv_pred, ia, ib, ic, config.gate_chi2)
    size = win.size
    best = masked[peak].astype(np.float64)
    jy, jx = np.divmod(peak - win.offset, win.width)
    scored = np.isfinite(best)  # else no integer centre inside a sub-pixel-small ellipse
    score[win.rows[scored]] = best[scored]
    accept = scored & (best >= config.min_ncc)
    if config.reject_ambiguous:
        for j in np.flatnonzero(accept).tolist():
            gated = masked[win.offset[j]:win.offset[j] + size[j]].reshape(
                win.height[j], win.width[j])
            if _is_ambiguous(gated, int(jy[j]), int(jx[j]), float(best[j]), config):
                ambiguous[win.rows[j]] = True
                accept[j] = False
    k = np.flatnonzero(accept)
    rows, jx, jy, peak = win.rows[k], jx[k], jy[k], peak[k]
    ox = np.zeros(k.size)
    oy = np.zeros(k.size)
    if config.subpixel != "none":
        w, h = win.width[k], win.height[k]
        centre = ncc[peak].astype(np.float64)
        ox = _neighbour_parabola(ncc, peak, 1, centre, (jx > 0) & (jx < w - 1))
        oy = _neighbour_parabola(ncc, peak, w, centre, (jy > 0) & (jy < h - 1))
    uv_peak = np.stack([(win.ex0[k] + jx) + ox, (win.ey0[k] + jy) + oy], axis=1)
    if config.subpixel == "lk":
        for r in np.unique(radius[rows]).tolist():  # one batch per template size
            g = np.flatnonzero(radius[rows] == r)
            # np.array of the list: the copy np.stack makes, without its per-array steps
            tmpl = np.array([np.asarray(templates[i], dtype=np.float32)
                             for i in rows[g].tolist()], dtype=np.float32)
            refined, ok = refine_translations_lk(gray, tmpl, uv_peak[g], config.lk_iterations)
            uv_peak[g[ok]] = refined[ok]
    found[rows] = True
    uv_out[rows] = uv_peak
    return SearchResult(found, uv_out, score, searched, ambiguous)


def _is_ambiguous(masked: np.ndarray, jy: int, jx: int, best: float,
                  config: SearchConfig) -> bool:
    """A second local maximum of the gated NCC, farther than ambiguity_radius_px from the
    best peak, scoring at least best - ambiguity_margin."""
    finite = np.where(np.isfinite(masked), masked, -2.0).astype(np.float32)
    local_max = finite >= cv2.dilate(finite, np.ones((3, 3), np.uint8))
    ys, xs = np.nonzero(local_max & (finite >= best - config.ambiguity_margin))
    far = (xs - jx) ** 2 + (ys - jy) ** 2 > config.ambiguity_radius_px**2
    return bool(np.any(far))



def _neighbour_parabola(ncc: np.ndarray, peak: np.ndarray, step: np.ndarray | int,
                        centre: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """(K,) parabola offsets of the peaks at ``peak`` (K,) in the concatenated maps
    ``ncc`` through their neighbours ``step`` away (1: along u; the map width: along v);
    0 where ``inner`` (K,) bool is False (the peak is on the map's edge)."""
    before = ncc[np.where(inner, peak - step, peak)].astype(np.float64)
    after = ncc[np.where(inner, peak + step, peak)].astype(np.float64)
    return np.where(inner, parabola_offsets(before, centre, after), 0.0)


def refine_translation_lk(
    gray: np.ndarray,
    template: np.ndarray,
    uv0_px: np.ndarray,
    iterations: int = 5,
    max_shift_px: float = 1.0,
) -> np.ndarray | None:
    """Sub-pixel position of one ``template`` (s, s) near ``uv0_px`` (2,) by Lucas-Kanade
    (``subpixel.refine_translations_lk``, which the search runs for all its matches at
    once): (2,) refined (u, v), or None when it diverged, left the image or was flat."""
    uv, ok = refine_translations_lk(gray, np.asarray(template, dtype=np.float32)[None],
                                    np.asarray(uv0_px, dtype=np.float64).reshape(1, 2),
                                    iterations, max_shift_px)
    return uv[0] if ok[0] else None


def compile_kernels() -> None:
    """Load (or compile) the search's numba kernels now, on a tiny input: the first call
    of a kernel in a process costs a few hundred ms (numba's start-up and the cache
    load), which belongs to the front end's construction, not to its first frame."""
    rng = np.random.default_rng(0)
    gray = rng.integers(0, 256, (24, 24), dtype=np.uint8)
    template = gray[6:13, 6:13].astype(np.float32)
    active_search(gray, np.array([[9.0, 9.0]]), np.eye(2)[None] * 2.0, [template],
                  SearchConfig(min_ncc=-1.0))
