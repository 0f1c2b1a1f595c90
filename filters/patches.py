"""Patch descriptors of map features and their warping to the current view.

A feature's appearance is stored once, when it is initialised (Davison 2007 sec. 3.3):

- the *descriptor*: a small ``size_px`` square patch (11-15 px; default 13 as in Civera
  et al. 2010), zero-mean and unit-variance, matched by normalised cross-correlation;
- the *reference patch*: a larger raw patch (default 31 px) around the same pixel, from
  which the descriptor is re-rendered for the current viewpoint.

Warping (Davison 2007 sec. 3.6, Civera et al. 2010 sec. 5): the feature is taken to lie on
a small plane through its 3D point ``p_w`` whose normal ``n_w`` is the initialisation ray
(the reference camera's viewing direction of the feature). Between the reference camera
``ref`` and the current camera ``cur`` that plane induces the homography

    H_cur_ref = K (R_cr + t_cr n_r^T / d_r) K^-1,

with T_c_r = (R_cr, t_cr) mapping reference-camera points to the current camera, n_r the
plane normal in the reference frame and d_r = n_r^T p_r > 0 its distance from the reference
centre (for points X_r on the plane n_r^T X_r / d_r = 1, so X_c = R_cr X_r + t_cr =
(R_cr + t_cr n_r^T / d_r) X_r). Written with the plane as n^T X + d = 0 (d < 0 here) this is
the familiar K (R - t n^T / d) K^-1. Only the reference patch is warped (cv2.warpPerspective
to a ``size_px`` output), never the whole frame.

With lens distortion the homography holds between *undistorted* pixels only; for a
:class:`CameraModel` with distortion the warp composes it with the first-order (affine)
expansion of the distortion at the feature in each view, exact at the feature's pixel.

Use in the frame loop: :func:`make_appearance` when a feature is added, then once per
frame :func:`predict_templates` for all features to search (the 3x3 algebra and the
normalisation batched; per feature only OpenCV's warp of the small reference patch and
its moments); :func:`warp_patch` is the explicit single-feature form of the same warp.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numba import njit

from .camera import CameraModel
from .configuration import ConfigError, setting

_FLAT_STD = 1e-3  # grey levels: a patch with less spread is flat and gets no descriptor scale


@dataclass(frozen=True)
class PatchConfig:
    """Patch sizes and warping (the ``patches:`` section)."""

    size_px: int = setting(13, low=5, high=41, doc="descriptor side, px (odd)")
    reference_size_px: int = setting(31, low=5, high=101,
                                     doc="stored reference patch side for warping, px (odd)")
    warp: bool = setting(True, doc="warp the descriptor to the predicted viewpoint")
    max_scale_change: float = setting(3.0, low=1.0, high=20.0,
                                      doc="do not warp beyond this scale change (ratio)")

    def validate(self) -> None:
        if self.size_px % 2 != 1 or self.reference_size_px % 2 != 1:
            raise ConfigError("patches: size_px and reference_size_px must be odd")
        if self.reference_size_px < self.size_px:
            raise ConfigError("patches: reference_size_px must be >= size_px")


def patch_fits(shape_hw: tuple[int, ...], uv_px: np.ndarray, size: int) -> bool:
    """True when a ``size`` square centred on ``uv_px`` lies inside an image of
    ``shape_hw`` = (H, W) (pixel centres, so bilinear sampling needs no border)."""
    h = (size - 1) / 2.0
    u, v = float(uv_px[0]), float(uv_px[1])
    return bool(
        np.isfinite(u) and np.isfinite(v)
        and u - h >= 0.0 and v - h >= 0.0
        and u + h <= shape_hw[1] - 1 and v + h <= shape_hw[0] - 1
    )


def extract_raw_patch(gray: np.ndarray, uv_px: np.ndarray, size: int) -> np.ndarray | None:
    """Raw grey values of the ``size`` x ``size`` patch centred on ``uv_px``.

    Args:
        gray: (H, W) uint8 or float32 image.
        uv_px: (2,) centre (u, v); sub-pixel centres are sampled bilinearly.
        size: odd side length.
    Returns:
        (size, size) float32 grey levels, or None when the patch does not fit in the image.
    """
    if size % 2 != 1:
        raise ValueError(f"patch size must be odd, got {size}")
    if not patch_fits(gray.shape, uv_px, size):
        return None
    centre = (float(uv_px[0]), float(uv_px[1]))
    return np.asarray(cv2.getRectSubPix(gray, (size, size), centre, patchType=cv2.CV_32F))


def normalise_patch(patch: np.ndarray) -> np.ndarray:
    """Zero-mean, unit-variance copy of a patch (float32); a flat patch becomes zeros."""
    p = np.asarray(patch, dtype=np.float32)
    mean, std = cv2.meanStdDev(p)
    return _standardise(p[None], mean.reshape(1), std.reshape(1))[0]


def _standardise(patches: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """(K, s, s) float32 patches made zero-mean and unit-variance with their (K,) means
    and standard deviations (float64, from cv2.meanStdDev); flat patches become zeros.
    The arithmetic of one patch is float32: (p - mean) * (1 / std)."""
    flat = std < _FLAT_STD
    inv = (1.0 / np.where(flat, 1.0, std)).astype(np.float32)
    out = (patches - mean.astype(np.float32)[:, None, None]) * inv[:, None, None]
    out[flat] = 0.0
    return np.asarray(out)


def extract_patch(gray: np.ndarray, uv_px: np.ndarray, size: int) -> np.ndarray | None:
    """The normalised patch descriptor at ``uv_px``: (size, size) float32, zero mean and
    unit variance, or None when the patch does not fit in the image."""
    raw = extract_raw_patch(gray, uv_px, size)
    return None if raw is None else normalise_patch(raw)


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Zero-mean normalised cross-correlation of two equal-size patches, in [-1, 1]
    (0 when either is flat)."""
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    a = a - a.mean()
    b = b - b.mean()
    den = float(np.sqrt((a @ a) * (b @ b)))
    return 0.0 if den < 1e-12 else float(a @ b) / den


def plane_homography(
    K: np.ndarray,
    T_w_c_ref: np.ndarray,
    T_w_c_cur: np.ndarray,
    p_w: np.ndarray | None,
    n_w: np.ndarray,
) -> np.ndarray:
    """Homography of reference pixels to current pixels induced by a plane.

    Args:
        K: (3, 3) intrinsics (undistorted pixels).
        T_w_c_ref, T_w_c_cur: (4, 4) camera-to-world poses of the two views.
        p_w: (3,) a point of the plane (the feature), world frame; None for a point at
            infinity, which gives the infinite homography K R_cr K^-1.
        n_w: (3,) plane normal in the world frame (any length; Davison/Civera: the
            initialisation ray).
    Returns:
        (3, 3) H_cur_ref with x_cur ~ H_cur_ref x_ref (homogeneous pixels).
    Raises:
        ValueError: when the plane passes through the reference camera centre.
    """
    R_wr, t_wr = T_w_c_ref[:3, :3], T_w_c_ref[:3, 3]
    R_cw = T_w_c_cur[:3, :3].T
    R_cr = R_cw @ R_wr
    t_cr = R_cw @ (t_wr - T_w_c_cur[:3, 3])
    K = np.asarray(K, dtype=np.float64)
    if p_w is None:
        M = R_cr
    else:
        n_r = R_wr.T @ np.asarray(n_w, dtype=np.float64)
        p_r = R_wr.T @ (np.asarray(p_w, dtype=np.float64) - t_wr)
        d_r = float(n_r @ p_r)  # the normal's length cancels in n_r / d_r
        if not abs(d_r) > 1e-12 * float(np.linalg.norm(n_r)):
            raise ValueError("plane through the reference camera centre: no homography")
        # X_c = (R_cr + t_cr n_r^T / d_r) X_r for X_r on the plane (module docstring)
        M = R_cr + np.outer(t_cr, n_r / d_r)
    # K^-1 in closed form (upper triangular, no skew assumed beyond K[0, 1])
    fx, s_k, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    K_inv = np.array([[1.0 / fx, -s_k / (fx * fy), (s_k * cy - cx * fy) / (fx * fy)],
                      [0.0, 1.0 / fy, -cy / fy], [0.0, 0.0, 1.0]])
    return np.asarray(K @ M @ K_inv)


def _distortion_affine(camera: CameraModel, m: np.ndarray) -> np.ndarray:
    """(3, 3) affine map of ideal pixels to distorted pixels, the first-order expansion of
    the lens distortion around the ideal normalised point ``m`` (2,)."""
    md, dmd_dm = camera.distort(m[None, :])
    F = np.diag([camera.fx, camera.fy])
    J = F @ dmd_dm[0] @ np.linalg.inv(F)  # d uv_distorted / d uv_ideal
    uv_ideal = F @ m + (camera.cx, camera.cy)
    uv_dist = F @ md[0] + (camera.cx, camera.cy)
    A = np.eye(3)
    A[:2, :2] = J
    A[:2, 2] = uv_dist - J @ uv_ideal
    return A


def local_plane_homography(
    camera: CameraModel,
    uv_ref_px: np.ndarray,
    T_w_c_ref: np.ndarray,
    T_w_c_cur: np.ndarray,
    p_w: np.ndarray | None,
    n_w: np.ndarray,
) -> np.ndarray | None:
    """The plane homography around one feature for a camera with lens distortion.

    H = A_cur K (R_cr + t_cr n_r^T / d_r) K^-1 A_ref^-1, where A_ref, A_cur are the
    first-order (affine) expansions of the distortion at the feature's pixel in each view:
    exact at the feature itself, first order in the distortion across the small patch.

    Args:
        camera: the camera (any distortion model).
        uv_ref_px: (2,) the feature's distorted pixel in the reference view.
        T_w_c_ref, T_w_c_cur, p_w, n_w: as :func:`plane_homography`.
    Returns:
        (3, 3) H_cur_ref in distorted pixels, or None when the point is behind the current
        camera or the plane passes through the reference centre.
    """
    uv_ref = np.asarray(uv_ref_px, dtype=np.float64).reshape(1, 2)
    md_ref = (uv_ref - (camera.cx, camera.cy)) / (camera.fx, camera.fy)
    m_ref, _ = camera.undistort_normalised(md_ref)
    if p_w is not None:
        p_c = T_w_c_cur[:3, :3].T @ (np.asarray(p_w, dtype=np.float64) - T_w_c_cur[:3, 3])
        if p_c[2] <= 1e-9:
            return None
    try:
        H_ideal = plane_homography(camera.K, T_w_c_ref, T_w_c_cur, p_w, n_w)
    except ValueError:
        return None
    # the ideal point where H sends the feature (exactly the projection when p_w is on
    # the plane through itself, which it is by construction)
    x = H_ideal @ np.array([*(camera.K[:2, :2] @ m_ref[0] + camera.K[:2, 2]), 1.0])
    m_cur = (x[:2] / x[2] - (camera.cx, camera.cy)) / (camera.fx, camera.fy)
    A_ref = _distortion_affine(camera, m_ref[0])
    A_cur = _distortion_affine(camera, m_cur)
    return np.asarray(A_cur @ H_ideal @ np.linalg.inv(A_ref))


def warp_reference_patch(
    reference_patch: np.ndarray,
    uv_ref_px: np.ndarray,
    H_cur_ref: np.ndarray,
    size: int,
    max_scale_change: float = 3.0,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Render the ``size`` square descriptor seen in the current view from the reference
    patch, by the homography H_cur_ref (reference pixels -> current pixels).

    Args:
        reference_patch: (S, S) raw grey reference patch centred on ``uv_ref_px``.
        uv_ref_px: (2,) the feature's pixel in the reference image.
        H_cur_ref: (3, 3) homography of full-image pixels.
        size: odd output side.
        max_scale_change: refuse (None) when the local scale of H changes by more.
    Returns:
        (template (size, size) float32 normalised, uv_cur_px (2,) the feature's predicted
        pixel = H uv_ref, which is the template centre), or None when the warped footprint
        leaves the reference patch, the scale change is too large, or H is degenerate.
    """
    S = reference_patch.shape[0]
    uv_ref = np.asarray(uv_ref_px, dtype=np.float64)
    x = H_cur_ref @ np.array([uv_ref[0], uv_ref[1], 1.0])
    if not np.isfinite(x).all() or abs(x[2]) < 1e-12:
        return None
    uv_cur = x[:2] / x[2]
    c_ref, c_cur = (S - 1) / 2.0, (size - 1) / 2.0
    # patch coordinates: p_patch = p_img - (uv - c)
    T_ref = np.array([[1.0, 0.0, uv_ref[0] - c_ref], [0.0, 1.0, uv_ref[1] - c_ref],
                      [0.0, 0.0, 1.0]])
    T_cur = np.array([[1.0, 0.0, c_cur - uv_cur[0]], [0.0, 1.0, c_cur - uv_cur[1]],
                      [0.0, 0.0, 1.0]])
    A = T_cur @ H_cur_ref @ T_ref  # reference-patch pixels -> current-template pixels
    A_inv = _inverse_3x3(A)
    if A_inv is None:
        return None
    # footprint of the template's corners in the reference patch
    e = size - 1.0
    back = A_inv @ np.array([[0.0, e, e, 0.0], [0.0, 0.0, e, e], [1.0, 1.0, 1.0, 1.0]])
    if not np.all(back[2] > 1e-12):
        return None
    back = back[:2] / back[2]
    if back.min() < 0.0 or back.max() > S - 1:
        return None
    # local scale at the centre: sqrt |det| of the derivative of A^-1 at the centre
    J = _homography_jacobian(A_inv, np.array([c_cur, c_cur]))
    scale = np.sqrt(abs(J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0]))
    if not (1.0 / max_scale_change <= scale <= max_scale_change):
        return None
    warped = cv2.warpPerspective(
        np.asarray(reference_patch, dtype=np.float32), A, (size, size),
        flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE,
    )
    return normalise_patch(warped), uv_cur


def _inverse_3x3(A: np.ndarray) -> np.ndarray | None:
    """Inverse of a 3x3 matrix by its adjugate (much cheaper than a LAPACK call for one
    small matrix); None when singular."""
    (a, b, c), (d, e, f), (g, h, i) = A.tolist()
    c00, c01, c02 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * c00 + b * c01 + c * c02
    if not abs(det) > 1e-12:
        return None
    return np.array([[c00, c * h - b * i, b * f - c * e],
                     [c01, a * i - c * g, c * d - a * f],
                     [c02, b * g - a * h, a * e - b * d]]) / det


def _homography_jacobian(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(2, 2) derivative of the map x -> H x (dehomogenised) at ``xy``."""
    x = H @ np.array([xy[0], xy[1], 1.0])
    w = x[2]
    return np.asarray((H[:2, :2] * w - np.outer(x[:2], H[2, :2])) / w**2)


@dataclass(frozen=True)
class FeatureAppearance:
    """What a feature looked like when it was initialised.

    Attributes:
        descriptor: (s, s) float32 normalised patch (the unwarped template).
        reference: (S, S) float32 raw grey reference patch for warping.
        uv_ref_px: (2,) pixel of the feature in the reference image (distorted, as seen).
        T_w_c_ref: (4, 4) camera-to-world pose of the reference view (the estimate then).
        n_w: (3,) unit plane normal in the world frame, along the initialisation ray
            (from the reference camera towards the feature).
        n_r: (3,) the same normal in the reference camera frame.
        ideal_from_distorted_ref: (3, 3) affine map of distorted to ideal (undistorted)
            pixels around ``uv_ref_px`` (first-order; identity without distortion).
    """

    descriptor: np.ndarray
    reference: np.ndarray
    uv_ref_px: np.ndarray
    T_w_c_ref: np.ndarray
    n_w: np.ndarray
    n_r: np.ndarray
    ideal_from_distorted_ref: np.ndarray
    # what predict_templates stacks, packed once: R_wr (9), t_wr (3), n_r (3), uv_ref (2),
    # ideal_from_distorted_ref (9)
    warp_geometry: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        T = np.asarray(self.T_w_c_ref, dtype=np.float64)
        packed = np.concatenate([T[:3, :3].ravel(), T[:3, 3], np.ravel(self.n_r),
                                 np.ravel(self.uv_ref_px),
                                 np.ravel(self.ideal_from_distorted_ref)]).astype(np.float64)
        object.__setattr__(self, "warp_geometry", packed)


def make_appearance(
    gray: np.ndarray,
    uv_px: np.ndarray,
    camera: CameraModel,
    T_w_c: np.ndarray,
    config: PatchConfig,
) -> FeatureAppearance | None:
    """Store a new feature's descriptor and reference patch, with what its warps need
    later (None if either patch does not fit in the image).

    Args:
        gray: (H, W) image of the reference view.
        uv_px: (2,) the feature's pixel.
        camera: the camera of the image.
        T_w_c: (4, 4) camera-to-world pose estimate of this view.
        config: patch sizes.
    """
    uv = np.asarray(uv_px, dtype=np.float64).reshape(2)
    desc = extract_patch(gray, uv, config.size_px)
    ref = extract_raw_patch(gray, uv, config.reference_size_px)
    if desc is None or ref is None:
        return None
    T = np.array(T_w_c, dtype=np.float64)
    ray_c, _ = camera.unproject(uv[None, :])
    n_r = ray_c[0] / np.linalg.norm(ray_c[0])
    if camera.has_distortion:
        A_ref = _distortion_affine(camera, ray_c[0, :2])
        ideal_from_distorted = _inverse_3x3(A_ref)
        if ideal_from_distorted is None:
            return None
    else:
        ideal_from_distorted = np.eye(3)
    return FeatureAppearance(
        descriptor=desc, reference=ref, uv_ref_px=uv.copy(), T_w_c_ref=T,
        n_w=T[:3, :3] @ n_r, n_r=n_r, ideal_from_distorted_ref=ideal_from_distorted,
    )


def warp_patch(
    reference_patch: np.ndarray,
    uv_ref_px: np.ndarray,
    camera: CameraModel | np.ndarray,
    T_w_c_ref: np.ndarray,
    T_w_c_cur: np.ndarray,
    p_w: np.ndarray | None,
    n_w: np.ndarray,
    size: int,
    max_scale_change: float = 3.0,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Predict a feature's appearance in the current view (Davison 2007 sec. 3.6).

    The explicit single-feature form; :func:`predict_templates` does the same for all the
    features of a frame at once (faster).

    Args:
        reference_patch: (S, S) raw reference patch centred on ``uv_ref_px``.
        uv_ref_px: (2,) the feature's pixel in the reference view.
        camera: a :class:`CameraModel` (distortion by its first-order expansion at the
            feature, see the module docstring) or a (3, 3) K of an undistorted camera.
        T_w_c_ref, T_w_c_cur: (4, 4) camera-to-world poses of the reference and current view.
        p_w: (3,) current estimate of the feature's point, world frame; None for a point at
            infinity (inverse depth rho <= 0: the rotation-only homography).
        n_w: (3,) plane normal (the initialisation ray), world frame.
        size: odd side of the template to render.
        max_scale_change: refuse to warp beyond this scale ratio.
    Returns:
        (template (size, size) float32 normalised, uv_cur_px (2,) where H puts the feature),
        or None when no sensible warp exists (then match the unwarped descriptor or skip).
    """
    if p_w is not None:
        z_cur = T_w_c_cur[:3, 2] @ (np.asarray(p_w, dtype=np.float64) - T_w_c_cur[:3, 3])
        if not z_cur > 1e-9:
            return None  # behind the current camera
    H: np.ndarray | None
    if isinstance(camera, CameraModel) and camera.has_distortion:
        H = local_plane_homography(camera, uv_ref_px, T_w_c_ref, T_w_c_cur, p_w, n_w)
    else:
        K = camera.K if isinstance(camera, CameraModel) else np.asarray(camera)
        try:
            H = plane_homography(K, T_w_c_ref, T_w_c_cur, p_w, n_w)
        except ValueError:
            H = None
    if H is None:
        return None
    return warp_reference_patch(reference_patch, uv_ref_px, H, size, max_scale_change)


def predict_templates(
    appearances: Sequence[FeatureAppearance],
    camera: CameraModel,
    T_w_c_cur: np.ndarray,
    p_w: np.ndarray,
    config: PatchConfig,
) -> tuple[list[np.ndarray], np.ndarray]:
    """The templates to search for in this frame, all features at once.

    The same warp as :func:`warp_patch` (plane through p_w with normal n_w, distortion to
    first order at the feature), with the 3x3 algebra compiled over the features
    (:func:`template_warps`) so that only OpenCV's warp of each small reference patch (and
    its moments) runs per feature in Python.

    Args:
        appearances: N stored appearances (from :func:`make_appearance` with this camera).
        camera: the camera.
        T_w_c_cur: (4, 4) camera-to-world pose of the current view (the prediction).
        p_w: (N, 3) current point estimates, world frame; a non-finite row means a point at
            infinity (inverse depth rho <= 0: rotation-only homography).
        config: ``warp`` off returns the stored descriptors.
    Returns:
        templates: N float32 normalised (s, s) templates (the warped descriptor, or the
        stored one where no sensible warp exists); warped: (N,) bool, which were warped.
    """
    n = len(appearances)
    warped = np.zeros(n, dtype=bool)
    templates = [a.descriptor for a in appearances]
    if n == 0 or not config.warp:
        return templates, warped
    A, ok = template_warps(appearances, camera, T_w_c_cur, p_w, config.max_scale_change)
    rows = np.flatnonzero(ok)
    if rows.size == 0:
        return templates, warped
    # the per-feature step: OpenCV's warp of each small reference patch and the moments
    # of the result (cv2's own sums: normalise_patch's); the normalisation is batched
    out, mean, std = [], np.empty(rows.size), np.empty(rows.size)
    sides = np.empty(rows.size, dtype=np.int64)
    for k, i in enumerate(rows.tolist()):
        size = sides[k] = appearances[i].descriptor.shape[0]
        out.append(cv2.warpPerspective(appearances[i].reference, A[i], (size, size),
                                       flags=cv2.INTER_LINEAR,
                                       borderMode=cv2.BORDER_REPLICATE))
        m, sd = cv2.meanStdDev(out[-1])
        mean[k], std[k] = m[0, 0], sd[0, 0]
    for side in np.unique(sides).tolist():  # one batch per template size
        g = np.flatnonzero(sides == side)
        # np.array of the list: the copy np.stack makes, without its per-array steps
        batch = _standardise(np.array([out[k] for k in g.tolist()]), mean[g], std[g])
        for k, t in zip(g.tolist(), batch, strict=True):
            templates[rows[k]] = t
    warped[rows] = True
    return templates, warped


def template_warps(
    appearances: Sequence[FeatureAppearance],
    camera: CameraModel,
    T_w_c_cur: np.ndarray,
    p_w: np.ndarray,
    max_scale_change: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The warps of :func:`predict_templates`: (N, 3, 3) maps A of reference-patch pixels
    to template pixels, and (N,) bool where a sensible warp exists (a plane through p_w
    with normal n_w not through the reference centre, the point in front of the current
    camera, the template's footprint inside the reference patch, the local scale change
    within ``max_scale_change``; A is undefined elsewhere). ``p_w`` (N, 3), a non-finite
    row a point at infinity.

    The 3x3 algebra per feature is two compiled loops (:func:`_plane_homographies_kernel`,
    :func:`_template_warps_kernel`); the first-order distortion at the feature in the
    current view sits between them for a camera with distortion. The products sum in
    another order than the array form's (equal to rounding;
    ``tests/test_patches_kernels.py`` keeps it as the reference)."""
    n = len(appearances)
    p_w = np.ascontiguousarray(p_w, dtype=np.float64).reshape(n, 3)
    geometry = np.array([a.warp_geometry for a in appearances], dtype=np.float64)  # (N, 26)
    T = np.asarray(T_w_c_cur, dtype=np.float64)
    K = np.ascontiguousarray(camera.K, dtype=np.float64)
    H = np.empty((n, 3, 3))
    ok = np.empty(n, dtype=np.bool_)
    _plane_homographies_kernel(geometry, p_w, np.ascontiguousarray(T[:3, :3].T),
                               np.ascontiguousarray(T[:3, 3]), K,
                               np.ascontiguousarray(np.linalg.inv(K)), H, ok)
    uv_ref = np.ascontiguousarray(geometry[:, 15:17])
    if camera.has_distortion:
        G_ref = np.ascontiguousarray(geometry[:, 17:26]).reshape(n, 3, 3)
        H = np.ascontiguousarray(distorted_homographies(camera, H, G_ref, uv_ref, ok))
    S_ref = np.array([a.reference.shape[0] for a in appearances], dtype=np.float64)
    s_cur = np.array([a.descriptor.shape[0] for a in appearances], dtype=np.float64)
    A = np.empty((n, 3, 3))
    _template_warps_kernel(H, uv_ref, S_ref, s_cur, float(max_scale_change), ok, A)
    return A, ok


def distorted_homographies(camera: CameraModel, H: np.ndarray, G_ref: np.ndarray,
                           uv_ref: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """The ideal-image homographies (N, 3, 3) ``H`` composed with the lenses (the batched
    :func:`_distortion_affine`, in the float order of the array path): ``G_ref``
    (N, 3, 3) takes the reference patch to the ideal image, and the distortion is
    linearised where the ideal homography sends each feature's reference pixel
    ``uv_ref`` (N, 2) (the affine map of the distortion there). Clears ``ok`` (N,) where
    that pixel goes to infinity. Returns (N, 3, 3)."""
    n = H.shape[0]
    K = camera.K
    x_ideal = np.einsum("nij,nj->ni", H @ G_ref, np.c_[uv_ref, np.ones(n)])
    z_ok = np.abs(x_ideal[:, 2]) > 1e-12
    ok &= z_ok
    uv_ideal = x_ideal[:, :2] / np.where(z_ok, x_ideal[:, 2], 1.0)[:, None]
    m_cur = (uv_ideal - K[:2, 2]) / np.array([camera.fx, camera.fy])
    md, dmd_dm = camera.distort(m_cur)
    F = np.diag([camera.fx, camera.fy])
    J = F @ dmd_dm @ np.linalg.inv(F)
    A_cur = np.tile(np.eye(3), (n, 1, 1))
    A_cur[:, :2, :2] = J
    A_cur[:, :2, 2] = md * (camera.fx, camera.fy) + K[:2, 2] - np.einsum(
        "nij,nj->ni", J, uv_ideal)
    return A_cur @ H @ G_ref


@njit(cache=True, nogil=True)
def _plane_homographies_kernel(geometry: np.ndarray, p_w: np.ndarray, R_cw: np.ndarray,
                               t_w_cur: np.ndarray, K: np.ndarray, K_inv: np.ndarray,
                               H: np.ndarray, ok: np.ndarray) -> None:
    """Per feature (``geometry`` rows as ``FeatureAppearance.warp_geometry``): the ideal
    plane homography H = K (R_cr + t_cr n_r^T / d_r) K^-1 (R_cr alone for a point at
    infinity, a non-finite ``p_w`` row) and ok: the plane misses the reference centre
    (|d_r| > 1e-12) and the point is in front of the current camera (z > 1e-9)."""
    M = np.empty((3, 3))
    KM = np.empty((3, 3))
    t_cr = np.empty(3)
    for q in range(geometry.shape[0]):
        g = geometry[q]
        finite = np.isfinite(p_w[q, 0]) and np.isfinite(p_w[q, 1]) and np.isfinite(p_w[q, 2])
        for i in range(3):
            # R_cr = R_cw R_wr, t_cr = R_cw (t_wr - t_cur); R_wr row-major in g[0:9]
            for j in range(3):
                M[i, j] = R_cw[i, 0] * g[j] + R_cw[i, 1] * g[3 + j] + R_cw[i, 2] * g[6 + j]
            t_cr[i] = (R_cw[i, 0] * (g[9] - t_w_cur[0]) + R_cw[i, 1] * (g[10] - t_w_cur[1])
                       + R_cw[i, 2] * (g[11] - t_w_cur[2]))
        good = True
        if finite:
            d0, d1, d2 = p_w[q, 0] - g[9], p_w[q, 1] - g[10], p_w[q, 2] - g[11]
            d_r = 0.0
            for i in range(3):  # n_r . (R_wr^T (p - t_wr))
                d_r += g[12 + i] * (g[i] * d0 + g[3 + i] * d1 + g[6 + i] * d2)
            z_cur = ((p_w[q, 0] - t_w_cur[0]) * R_cw[2, 0] + (p_w[q, 1] - t_w_cur[1]) * R_cw[2, 1]
                     + (p_w[q, 2] - t_w_cur[2]) * R_cw[2, 2])
            good = abs(d_r) > 1e-12 and z_cur > 1e-9
            if abs(d_r) > 1e-12:
                inv_d = 1.0 / d_r
                for i in range(3):
                    for j in range(3):
                        M[i, j] += t_cr[i] * (g[12 + j] * inv_d)
        ok[q] = good
        for i in range(3):
            for j in range(3):
                KM[i, j] = K[i, 0] * M[0, j] + K[i, 1] * M[1, j] + K[i, 2] * M[2, j]
        for i in range(3):
            for j in range(3):
                H[q, i, j] = (KM[i, 0] * K_inv[0, j] + KM[i, 1] * K_inv[1, j]
                              + KM[i, 2] * K_inv[2, j])


@njit(cache=True, nogil=True)
def _template_warps_kernel(H: np.ndarray, uv_ref: np.ndarray, S_ref: np.ndarray,
                           s_cur: np.ndarray, max_scale: float, ok: np.ndarray,
                           A: np.ndarray) -> None:
    """From each homography H (N, 3, 3) of image pixels: A = T_cur H T_ref (reference-patch
    pixels of side S_ref to template pixels of side s_cur, the template centred where H
    puts uv_ref), and ``ok`` (in and out) cleared where H sends the feature to infinity,
    A is singular, a template corner maps outside the reference patch or behind it, or
    the local scale sqrt |det d(A^-1)| at the template centre leaves
    [1 / max_scale, max_scale]."""
    TH = np.empty((3, 3))
    Ai = np.empty((3, 3))
    for q in range(H.shape[0]):
        u, v = uv_ref[q, 0], uv_ref[q, 1]
        x0 = H[q, 0, 0] * u + H[q, 0, 1] * v + H[q, 0, 2]
        x1 = H[q, 1, 0] * u + H[q, 1, 1] * v + H[q, 1, 2]
        x2 = H[q, 2, 0] * u + H[q, 2, 1] * v + H[q, 2, 2]
        if not abs(x2) > 1e-12:
            ok[q] = False
            x2 = 1.0
        uc, vc = x0 / x2, x1 / x2
        c_ref, c_cur = (S_ref[q] - 1.0) / 2.0, (s_cur[q] - 1.0) / 2.0
        # T_cur = [[1, 0, c_cur - uc], [0, 1, c_cur - vc], [0, 0, 1]],
        # T_ref = [[1, 0, u - c_ref], [0, 1, v - c_ref], [0, 0, 1]]
        tx, ty = c_cur - uc, c_cur - vc
        for j in range(3):
            TH[0, j] = H[q, 0, j] + tx * H[q, 2, j]
            TH[1, j] = H[q, 1, j] + ty * H[q, 2, j]
            TH[2, j] = H[q, 2, j]
        rx, ry = u - c_ref, v - c_ref
        for i in range(3):
            A[q, i, 0] = TH[i, 0]
            A[q, i, 1] = TH[i, 1]
            A[q, i, 2] = TH[i, 0] * rx + TH[i, 1] * ry + TH[i, 2]
        a, b, c = A[q, 0, 0], A[q, 0, 1], A[q, 0, 2]
        d, e, f = A[q, 1, 0], A[q, 1, 1], A[q, 1, 2]
        g, h, k = A[q, 2, 0], A[q, 2, 1], A[q, 2, 2]
        c00, c01, c02 = e * k - f * h, f * g - d * k, d * h - e * g
        det = a * c00 + b * c01 + c * c02
        if not (np.isfinite(det) and abs(det) > 1e-12):
            ok[q] = False
            continue
        Ai[0, 0], Ai[0, 1], Ai[0, 2] = c00 / det, (c * h - b * k) / det, (b * f - c * e) / det
        Ai[1, 0], Ai[1, 1], Ai[1, 2] = c01 / det, (a * k - c * g) / det, (c * d - a * f) / det
        Ai[2, 0], Ai[2, 1], Ai[2, 2] = c02 / det, (b * g - a * h) / det, (a * e - b * d) / det
        # the footprint of the template's corners in the reference patch
        last = s_cur[q] - 1.0
        for corner in range(4):
            cx = last if corner == 1 or corner == 2 else 0.0
            cy = last if corner >= 2 else 0.0
            bw = Ai[2, 0] * cx + Ai[2, 1] * cy + Ai[2, 2]
            if not bw > 1e-12:
                ok[q] = False
                break
            bx = (Ai[0, 0] * cx + Ai[0, 1] * cy + Ai[0, 2]) / bw
            by = (Ai[1, 0] * cx + Ai[1, 1] * cy + Ai[1, 2]) / bw
            if bx < 0.0 or by < 0.0 or bx > S_ref[q] - 1.0 or by > S_ref[q] - 1.0:
                ok[q] = False
                break
        if not ok[q]:
            continue
        # local scale: sqrt |det| of the derivative of A^-1 at the template centre
        xc0 = Ai[0, 0] * c_cur + Ai[0, 1] * c_cur + Ai[0, 2]
        xc1 = Ai[1, 0] * c_cur + Ai[1, 1] * c_cur + Ai[1, 2]
        w = Ai[2, 0] * c_cur + Ai[2, 1] * c_cur + Ai[2, 2]
        if not abs(w) > 1e-12:
            w = 1.0
        w2 = w * w
        D00 = (Ai[0, 0] * w - xc0 * Ai[2, 0]) / w2
        D01 = (Ai[0, 1] * w - xc0 * Ai[2, 1]) / w2
        D10 = (Ai[1, 0] * w - xc1 * Ai[2, 0]) / w2
        D11 = (Ai[1, 1] * w - xc1 * Ai[2, 1]) / w2
        scale = np.sqrt(abs(D00 * D11 - D01 * D10))
        ok[q] = ok[q] and 1.0 / max_scale <= scale <= max_scale


def predict_template(
    appearance: FeatureAppearance,
    camera: CameraModel,
    T_w_c_cur: np.ndarray,
    p_w: np.ndarray | None,
    config: PatchConfig,
) -> np.ndarray:
    """The template of one feature for this frame (see :func:`predict_templates`);
    ``p_w`` None for a point at infinity. (s, s) float32."""
    p = np.full((1, 3), np.nan) if p_w is None else np.asarray(p_w, float).reshape(1, 3)
    templates, _ = predict_templates([appearance], camera, T_w_c_cur, p, config)
    return templates[0]


def compile_kernels() -> None:
    """Load (or compile) the template warps' numba kernels now, on a tiny input (the first
    call in a process costs numba's start-up and the cache load)."""
    geometry = np.zeros((1, 26))
    geometry[0, [0, 4, 8]] = 1.0  # R_wr = I
    geometry[0, 14] = 1.0  # n_r = z
    geometry[0, 15:17] = 15.0
    H, ok, A = np.empty((1, 3, 3)), np.empty(1, dtype=np.bool_), np.empty((1, 3, 3))
    _plane_homographies_kernel(geometry, np.array([[0.0, 0.0, 2.0]]), np.eye(3), np.zeros(3),
                               np.eye(3), np.eye(3), H, ok)
    _template_warps_kernel(H, np.ascontiguousarray(geometry[:, 15:17]), np.array([31.0]),
                           np.array([13.0]), 3.0, ok, A)
