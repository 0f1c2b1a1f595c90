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
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .configuration import setting
from .gating import gate_fits, gate_half_extents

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


def _parabola_offset(left: float, centre: float, right: float) -> float:
    """Vertex of the parabola through (-1, left), (0, centre), (1, right), in [-0.5, 0.5]."""
    den = left - 2.0 * centre + right
    if not den < 0.0:  # not a maximum (or NaN)
        return 0.0
    off = 0.5 * (left - right) / den
    return float(min(max(off, -0.5), 0.5))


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
    h_img, w_img = gray.shape[:2]
    gate = config.gate_chi2

    for i in np.flatnonzero(small).tolist():
        tmpl = templates[i]
        if tmpl is None:
            continue
        s = tmpl.shape[0]
        r = s // 2
        u, v = uv_pred[i]
        hx, hy = half[i]
        # integer centres inside the bounding box and where the template fits
        x0 = max(int(np.ceil(u - hx)), r)
        x1 = min(int(np.floor(u + hx)), w_img - 1 - r)
        y0 = max(int(np.ceil(v - hy)), r)
        y1 = min(int(np.floor(v + hy)), h_img - 1 - r)
        if x1 < x0 or y1 < y0:
            continue  # the gate has no pixel where the template fits: off the image
        # one extra centre each side (if the image allows) for the sub-pixel neighbours
        ex0, ex1 = max(x0 - 1, r), min(x1 + 1, w_img - 1 - r)
        ey0, ey1 = max(y0 - 1, r), min(y1 + 1, h_img - 1 - r)
        region = gray[ey0 - r:ey1 + r + 1, ex0 - r:ex1 + r + 1]
        if region.dtype != np.float32:
            region = region.astype(np.float32)
        ncc = cv2.matchTemplate(region, np.asarray(tmpl, dtype=np.float32),
                                cv2.TM_CCOEFF_NORMED)
        # mask the centres outside the ellipse (and outside the bounding box margin)
        dx = (np.arange(ex0, ex1 + 1) - u)[None, :]
        dy = (np.arange(ey0, ey1 + 1) - v)[:, None]
        maha2 = ia[i] * dx * dx + 2.0 * ib[i] * dx * dy + ic[i] * dy * dy
        masked = np.where(maha2 <= gate, ncc, -np.inf)
        k = int(np.argmax(masked))
        jy, jx = divmod(k, masked.shape[1])
        best = float(masked[jy, jx])
        searched[i] = True
        if not np.isfinite(best):
            continue  # no integer centre inside a sub-pixel-small ellipse
        score[i] = best
        if best < config.min_ncc:
            continue
        if config.reject_ambiguous and _is_ambiguous(masked, jy, jx, best, config):
            ambiguous[i] = True
            continue
        ox = oy = 0.0
        if config.subpixel != "none":
            if 0 < jx < ncc.shape[1] - 1:
                ox = _parabola_offset(float(ncc[jy, jx - 1]), best, float(ncc[jy, jx + 1]))
            if 0 < jy < ncc.shape[0] - 1:
                oy = _parabola_offset(float(ncc[jy - 1, jx]), best, float(ncc[jy + 1, jx]))
        uv_peak = np.array([ex0 + jx + ox, ey0 + jy + oy])
        if config.subpixel == "lk":
            refined = refine_translation_lk(gray, tmpl, uv_peak, config.lk_iterations)
            if refined is not None:
                uv_peak = refined
        found[i] = True
        uv_out[i] = uv_peak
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



def refine_translation_lk(
    gray: np.ndarray,
    template: np.ndarray,
    uv0_px: np.ndarray,
    iterations: int = 5,
    max_shift_px: float = 1.0,
) -> np.ndarray | None:
    """Sub-pixel position of ``template`` near ``uv0_px`` by Lucas-Kanade (1981), in the
    inverse-compositional form (Baker & Matthews 2004) with an affine brightness change.

    The image window W(x) = I(uv + x) is modelled as a T(x + delta) + b, linearised as
    a T + (a delta_x) T_x + (a delta_y) T_y + b: linear in (a, a delta, b) with a design
    matrix [T, T_x, T_y, 1] built from the template alone, so its pseudo-inverse is
    computed once and each step costs one bilinear window sample; the template's centre
    then sits at uv - delta. Brightness gain and bias give the invariance of the zero-mean
    NCC that found the integer peak. The NCC surface of a small patch is not a paraboloid
    (the 3-point parabola vertex is off by 0.1-0.2 px rms on textured patches); this
    refinement is within a few hundredths of a pixel.

    Args:
        gray: (H, W) image.
        template: (s, s) float32 template centred on the feature (s >= 5); the gradients
            use central differences, so the fit runs over its inner (s-2, s-2) pixels.
        uv0_px: (2,) start (the NCC peak).
        iterations: Gauss-Newton steps at most.
        max_shift_px: give up (None) when the estimate moves farther from ``uv0_px``.
    Returns:
        (2,) refined (u, v), or None when it diverged, left the image or was degenerate.
    """
    t = np.asarray(template, dtype=np.float64)
    s_in = t.shape[0] - 2
    M = np.empty((s_in, s_in, 4))
    M[:, :, 0] = t[1:-1, 1:-1]
    M[:, :, 1] = 0.5 * (t[1:-1, 2:] - t[1:-1, :-2])
    M[:, :, 2] = 0.5 * (t[2:, 1:-1] - t[:-2, 1:-1])
    M[:, :, 3] = 1.0
    M = M.reshape(-1, 4)
    # cv2.invert on the 4x4 normal matrix: ~1 us, where a LAPACK call costs ~20 us
    ok, MtM_inv = cv2.invert(M.T @ M, flags=cv2.DECOMP_CHOLESKY)
    if not ok:
        return None  # flat template
    pinv = MtM_inv @ M.T  # (4, s_in^2)
    half = s_in // 2 + 1
    h_img, w_img = gray.shape[:2]
    u0, v0 = float(uv0_px[0]), float(uv0_px[1])
    u, v = u0, v0
    for _ in range(iterations):
        if not (half <= u <= w_img - 1 - half and half <= v <= h_img - 1 - half):
            return None
        win = cv2.getRectSubPix(gray, (s_in, s_in), (u, v), patchType=cv2.CV_32F)
        a, c_x, c_y, _b = (pinv @ win.reshape(-1)).tolist()
        if not a > 1e-6:  # the window does not look like the template (gain <= 0)
            return None
        du, dv = c_x / a, c_y / a
        u, v = u - du, v - dv
        if math.hypot(u - u0, v - v0) > max_shift_px:
            return None
        if abs(du) + abs(dv) < 5e-3:
            break
    return np.array([u, v])
