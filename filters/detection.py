"""Corner detection for new map features, only where the map has none.

Two corner responses on the structure tensor M = mean_w [Ix^2, IxIy; IxIy, Iy^2] of a
``block_px`` window (3x3 Sobel derivatives):

- ``shi_tomasi``: the smaller eigenvalue of M (Shi & Tomasi 1994; Davison 2007 sec. 3.3
  picks Shi-Tomasi salient patches), computed by ``cv2.cornerMinEigenVal``;
- ``harris_noble``: Noble's Harris variant det(M) / (trace(M) + eps), as used by
  Liu et al. 2014 (sec. 3.1), which needs no Harris ``k``.

Both are on the same scale: derivatives are those of the image divided by 255, so for an
8-bit image the response is in (grey fraction / px)^2 and one absolute ``min_response``
threshold works for both (for a corner Noble's value lies between lambda_min / 2 and
lambda_min). Flat or weakly textured regions stay below the threshold and give nothing.

Where to look: only inside candidate regions free of current features, either random boxes
(Civera et al. 2010, MATLAB ``initialize_features``; the ENSTA code's random windows far
from existing points) or the cells of a regular grid, visited in random order. The response
is computed on each region only (a region is a small fraction of the frame, and only a
few regions are visited per frame). Inside a region the corners are local maxima of the
response (non-maximum suppression over ``min_spacing_px``), at least ``min_spacing_px``
apart from each other, at least ``min_distance_px`` from every point in ``avoid_uv_px``,
and at least ``border_px`` from the image border so that the stored patches fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from .configuration import ConfigError, setting

DETECTION_METHODS = ("shi_tomasi", "harris_noble")
REGION_MODES = ("random_boxes", "grid")

# Scale of OpenCV's 3x3 Sobel derivative (1, 2, 1) x (-1, 0, 1): 8 per grey level / px
# before halving by the central difference, i.e. 4 * 2; with the 1/255 of 8-bit images this
# matches the normalisation of cv2.cornerMinEigenVal (ksize 3) so both responses agree.
_SOBEL3_SCALE = 1.0 / (4.0 * 255.0)


@dataclass(frozen=True)
class DetectionConfig:
    """Where and how new corners are detected (the ``detection:`` section).

    Response units are (grey fraction / px)^2 for 8-bit images, see the module docstring.
    """

    method: str = setting("shi_tomasi", choices=DETECTION_METHODS,
                          doc="corner response: Shi-Tomasi min eigenvalue or Harris-Noble")
    region_mode: str = setting("random_boxes", choices=REGION_MODES,
                               doc="candidate regions: random free boxes or free grid cells")
    box_size_px: int = setting(60, low=8, high=400,
                               doc="side of a random box (random_boxes), px")
    max_box_tries: int = setting(100, low=1, high=10000,
                                 doc="random boxes drawn per call at most (random_boxes)")
    grid_cols: int = setting(8, low=1, high=100, doc="grid columns (grid)")
    grid_rows: int = setting(6, low=1, high=100, doc="grid rows (grid)")
    corners_per_region: int = setting(1, low=1, high=100,
                                      doc="corners kept per box or cell at most")
    min_response: float = setting(2e-3, low=0.0, high=10.0,
                                  doc="response threshold, (grey fraction/px)^2; weaker "
                                      "corners track worse")
    min_spacing_px: float = setting(10.0, low=1.0, high=500.0,
                                    doc="NMS radius and spacing between new corners, px")
    min_distance_px: float = setting(20.0, low=0.0, high=500.0,
                                     doc="distance kept from avoid_uv_px (current features), px")
    border_px: int = setting(16, low=1, high=500,
                             doc="margin to the image border; at least half the largest "
                                 "stored patch (the warping reference patch), px")
    block_px: int = setting(3, low=3, high=15, doc="structure tensor window, px (odd)")
    noble_eps: float = setting(1e-9, low=0.0, high=1.0,
                               doc="eps of Noble's det/(trace+eps)")

    def validate(self) -> None:
        if self.block_px % 2 != 1:
            raise ConfigError(f"detection.block_px: {self.block_px} must be odd")


def corner_response(gray_region: np.ndarray, method: str, block_px: int = 3,
                    noble_eps: float = 1e-9) -> np.ndarray:
    """Corner response of every pixel of an image region.

    Args:
        gray_region: (h, w) uint8 (or float32 in grey levels 0-255) image crop.
        method: one of :data:`DETECTION_METHODS`.
        block_px: structure tensor window (odd).
        noble_eps: eps in Noble's det / (trace + eps).
    Returns:
        (h, w) float32 response in (grey fraction / px)^2. Values within
        ``block_px // 2 + 1`` of the crop edge see OpenCV's reflected border; callers pad.
    """
    img = np.asarray(gray_region)
    if img.dtype != np.uint8:
        img = img.astype(np.float32) * np.float32(1.0 / 255.0)
        scale = 1.0 / 4.0
    else:
        scale = _SOBEL3_SCALE
    if method == "shi_tomasi":
        # cornerMinEigenVal scales 8-bit input by 1/255 itself, float input is pre-scaled
        return np.asarray(cv2.cornerMinEigenVal(img, block_px, ksize=3))
    if method != "harris_noble":
        raise ValueError(f"unknown corner method {method!r}; choose one of {DETECTION_METHODS}")
    ix = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=scale)
    iy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=scale)
    win = (block_px, block_px)
    a = cv2.boxFilter(ix * ix, cv2.CV_32F, win)
    b = cv2.boxFilter(ix * iy, cv2.CV_32F, win)
    c = cv2.boxFilter(iy * iy, cv2.CV_32F, win)
    # Noble 1988 / Liu et al. 2014 eq. (1): R = det(M) / (trace(M) + eps)
    return np.asarray((a * c - b * b) / (a + c + np.float32(noble_eps)))


def _min_sq_distance(uv: np.ndarray, points: np.ndarray) -> float:
    if points.shape[0] == 0:
        return np.inf
    d = points - uv
    return float(np.min(np.einsum("ij,ij->i", d, d)))


def _near_mask(uv: np.ndarray, points: np.ndarray, radius: float) -> np.ndarray:
    """(K,) bool: which of the (K, 2) pixels ``uv`` lie within ``radius`` of any of the
    (M, 2) ``points``."""
    if points.shape[0] == 0 or uv.shape[0] == 0 or radius <= 0:
        return np.zeros(uv.shape[0], dtype=bool)
    d2 = ((uv[:, None, :] - points[None, :, :]) ** 2).sum(axis=2)
    return np.asarray(np.any(d2 < radius**2, axis=1))


def _region_corners(
    gray: np.ndarray,
    box: tuple[int, int, int, int],
    avoid_uv_px: np.ndarray,
    taken_uv_px: list[np.ndarray],
    n_max: int,
    config: DetectionConfig,
) -> list[tuple[float, np.ndarray]]:
    """Up to ``n_max`` corners (response, (2,) uv) in the pixel box [x0, x1) x [y0, y1)."""
    x0, y0, x1, y1 = box
    h_img, w_img = gray.shape
    # NMS radius; the crop is padded by it (and the tensor window) so that a maximum at the
    # box edge is compared with its true neighbours outside the box
    r = max(int(np.floor(config.min_spacing_px)), 1)
    pad = config.block_px // 2 + 2 + r
    px0, py0 = max(x0 - pad, 0), max(y0 - pad, 0)
    px1, py1 = min(x1 + pad, w_img), min(y1 + pad, h_img)
    resp_full = corner_response(gray[py0:py1, px0:px1], config.method, config.block_px,
                                config.noble_eps)
    resp = resp_full[y0 - py0:y1 - py0, x0 - px0:x1 - px0]
    # Non-maximum suppression: a corner is the maximum of its (2r+1)^2 neighbourhood
    kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    dil = cv2.dilate(resp_full, kernel)[y0 - py0:y1 - py0, x0 - px0:x1 - px0]
    taken = np.array(taken_uv_px, dtype=np.float64).reshape(-1, 2)
    radius = config.min_distance_px
    use_avoid = avoid_uv_px.shape[0] > 0 and radius > 0
    uv = np.empty((max(n_max, 0), 2))
    score = np.empty(max(n_max, 0), dtype=np.float32)
    n = _pick_corners(np.ascontiguousarray(resp, dtype=np.float32),
                      np.ascontiguousarray(dil, dtype=np.float32), x0, y0,
                      # compared in float32, as numpy compares a float32 array with a
                      # Python float
                      np.float32(config.min_response),
                      np.ascontiguousarray(avoid_uv_px, dtype=np.float64).reshape(-1, 2),
                      use_avoid, float(radius**2), taken, float(config.min_spacing_px**2),
                      uv, score)
    return [(float(score[k]), uv[k].copy()) for k in range(n)]


@njit(cache=True, nogil=True)
def _pick_corners(resp: np.ndarray, dil: np.ndarray, x0: int, y0: int,
                  min_response: np.float32, avoid: np.ndarray, use_avoid: bool,
                  radius2: float, taken: np.ndarray, spacing2: float, uv_out: np.ndarray,
                  score_out: np.ndarray) -> int:
    """The corners of one region from its response ``resp`` (h, w) and its dilation
    ``dil`` (the box's part), box corner (x0, y0) px: the local maxima above
    ``min_response`` (row-major), without those within ``radius2`` (squared) of an
    ``avoid`` (M, 2) point, strongest first (a stable sort: ties keep the row-major
    order), each kept when farther than ``spacing2`` (squared) from every ``taken``
    (T, 2) corner and every corner kept before it; at most len(uv_out) of them. Writes
    uv_out (K, 2) and score_out (K,) and returns how many. The squared distances are
    du * du + dv * dv, as the numpy forms computed them."""
    h, w = resp.shape
    n_cand = 0
    cand = np.empty((h * w, 2))
    scores = np.empty(h * w, dtype=np.float32)
    for y in range(h):
        for x in range(w):
            value = resp[y, x]
            if not (value >= dil[y, x] and value > min_response):
                continue
            u, v = float(x + x0), float(y + y0)
            near = False
            if use_avoid:
                for a in range(avoid.shape[0]):
                    du = u - avoid[a, 0]
                    dv = v - avoid[a, 1]
                    if du * du + dv * dv < radius2:
                        near = True
                        break
            if near:
                continue
            cand[n_cand, 0] = u
            cand[n_cand, 1] = v
            scores[n_cand] = value
            n_cand += 1
    if uv_out.shape[0] == 0:
        return 0
    order = np.argsort(-scores[:n_cand], kind="mergesort")
    n_out = 0
    for c in order:
        u, v = cand[c, 0], cand[c, 1]
        close = False
        for t in range(taken.shape[0]):
            du = taken[t, 0] - u
            dv = taken[t, 1] - v
            if du * du + dv * dv < spacing2:
                close = True
                break
        if not close:
            for t in range(n_out):
                du = uv_out[t, 0] - u
                dv = uv_out[t, 1] - v
                if du * du + dv * dv < spacing2:
                    close = True
                    break
        if close:
            continue
        uv_out[n_out, 0] = u
        uv_out[n_out, 1] = v
        score_out[n_out] = scores[c]
        n_out += 1
        if n_out >= uv_out.shape[0]:
            break
    return n_out


def compile_kernels() -> None:
    """Load (or compile) the detection's numba kernel now, on a tiny image (see
    ``search.compile_kernels``)."""
    rng = np.random.default_rng(0)
    gray = rng.integers(0, 256, (48, 48), dtype=np.uint8)
    _region_corners(gray, (16, 16, 32, 32), np.zeros((1, 2)), [], 1, DetectionConfig())


def _contains_any(box: tuple[int, int, int, int], points: np.ndarray) -> bool:
    if points.shape[0] == 0:
        return False
    x0, y0, x1, y1 = box
    inside = ((points[:, 0] >= x0) & (points[:, 0] < x1)
              & (points[:, 1] >= y0) & (points[:, 1] < y1))
    return bool(np.any(inside))


def _boxes_containing_any(boxes: list[tuple[int, int, int, int]],
                          points: np.ndarray) -> np.ndarray:
    """(B,) bool: :func:`_contains_any` of each box, for all boxes at once ((M, 2)
    points)."""
    if points.shape[0] == 0 or not boxes:
        return np.zeros(len(boxes), dtype=bool)
    b = np.array(boxes, dtype=np.int64).reshape(-1, 4)
    u, v = points[None, :, 0], points[None, :, 1]
    inside = ((u >= b[:, 0:1]) & (u < b[:, 2:3]) & (v >= b[:, 1:2]) & (v < b[:, 3:4]))
    return np.asarray(inside.any(axis=1))


def _random_boxes(valid: tuple[int, int, int, int], config: DetectionConfig,
                  rng: np.random.Generator) -> list[tuple[int, int, int, int]]:
    vx0, vy0, vx1, vy1 = valid
    bw = min(config.box_size_px, vx1 - vx0)
    bh = min(config.box_size_px, vy1 - vy0)
    xs = rng.integers(vx0, vx1 - bw + 1, size=config.max_box_tries)
    ys = rng.integers(vy0, vy1 - bh + 1, size=config.max_box_tries)
    return [(int(x), int(y), int(x) + bw, int(y) + bh) for x, y in zip(xs, ys)]


def _grid_cells(valid: tuple[int, int, int, int], config: DetectionConfig,
                rng: np.random.Generator) -> list[tuple[int, int, int, int]]:
    vx0, vy0, vx1, vy1 = valid
    xe = np.linspace(vx0, vx1, config.grid_cols + 1).round().astype(int)
    ye = np.linspace(vy0, vy1, config.grid_rows + 1).round().astype(int)
    cells = [
        (int(xe[i]), int(ye[j]), int(xe[i + 1]), int(ye[j + 1]))
        for j in range(config.grid_rows) for i in range(config.grid_cols)
        if xe[i + 1] > xe[i] and ye[j + 1] > ye[j]
    ]
    order = rng.permutation(len(cells))
    return [cells[k] for k in order]


def detect_corners(
    gray: np.ndarray,
    n_wanted: int,
    avoid_uv_px: np.ndarray,
    config: DetectionConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """Detect up to ``n_wanted`` new corners away from the current features.

    Candidate regions (random boxes or grid cells, see :class:`DetectionConfig`) that
    contain any point of ``avoid_uv_px`` (or a corner found in this call) are skipped, as in
    Civera et al. 2010; inside a free region the strongest local maxima above
    ``min_response`` are kept, subject to ``min_spacing_px`` between new corners,
    ``min_distance_px`` to every avoid point and ``border_px`` to the image border.

    Args:
        gray: (H, W) uint8 grey image.
        n_wanted: maximum number of corners to return.
        avoid_uv_px: (M, 2) pixels (u, v) of current features (predicted or measured);
            may be empty; NaN rows are ignored.
        config: detection settings.
        rng: random generator (region sampling order); seeded by the caller.
    Returns:
        (K, 2) float64 integer-valued pixel positions (u, v), K <= n_wanted, strongest first.
    """
    gray = np.asarray(gray)
    if gray.ndim != 2:
        raise ValueError(f"detect_corners needs a (H, W) grey image, got shape {gray.shape}")
    if n_wanted <= 0:
        return np.zeros((0, 2))
    avoid = np.asarray(avoid_uv_px, dtype=np.float64).reshape(-1, 2)
    avoid = avoid[np.all(np.isfinite(avoid), axis=1)]
    h_img, w_img = gray.shape
    b = config.border_px
    valid = (b, b, w_img - b, h_img - b)  # pixel box [x0, x1) x [y0, y1) of allowed corners
    if valid[2] <= valid[0] or valid[3] <= valid[1]:
        return np.zeros((0, 2))
    if config.region_mode == "grid":
        regions = _grid_cells(valid, config, rng)
    else:
        regions = _random_boxes(valid, config, rng)
    found: list[tuple[float, np.ndarray]] = []
    taken: list[np.ndarray] = []
    blocked = _boxes_containing_any(regions, avoid)  # by the current features, all at once
    for box, box_blocked in zip(regions, blocked.tolist(), strict=True):
        if box_blocked:
            continue
        if taken and _contains_any(box, np.array(taken)):
            continue
        n_max = min(config.corners_per_region, n_wanted - len(found))
        corners = _region_corners(gray, box, avoid, taken, n_max, config)
        found.extend(corners)
        taken.extend(uv for _, uv in corners)
        if len(found) >= n_wanted:
            break
    if not found:
        return np.zeros((0, 2))
    found.sort(key=lambda item: -item[0])
    return np.array([uv for _, uv in found], dtype=np.float64)
