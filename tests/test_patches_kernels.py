"""The compiled template warps against the array form they replace.

``patches.template_warps`` (the plane homography, the first-order distortion, the map A
of reference-patch pixels to template pixels and the checks on it) runs as numba loops
per feature. The reference below is the numpy array form it replaced, kept as written;
on random seeded features (points at infinity, behind the camera, planes nearly through
the reference centre, strong scale changes), with and without distortion, both must
accept the same warps with the same A to rounding, and ``predict_templates`` must give
the templates that warp gives.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from monoslam.filters.camera import CameraModel
from monoslam.filters.geometry import pose_matrix, rotvec_to_quat
from monoslam.filters.patches import (
    PatchConfig,
    distorted_homographies,
    make_appearance,
    normalise_patch,
    predict_templates,
    template_warps,
)

CAMERAS = {
    "pinhole": CameraModel(640, 480, 420.0, 425.0, 319.5, 239.5),
    "radtan": CameraModel(640, 480, 420.0, 420.0, 319.5, 239.5, "radtan",
                          (-0.28, 0.09, 0.001, -0.002)),
}


def _ref_template_warps(appearances, camera, T_w_c_cur, p_w, max_scale_change):
    """The array form of the warps: (A (N, 3, 3), ok (N,))."""
    n = len(appearances)
    p_w = np.asarray(p_w, dtype=np.float64).reshape(n, 3)
    geometry = np.stack([a.warp_geometry for a in appearances])

    def part(a, b, *shape):
        return np.ascontiguousarray(geometry[:, a:b]).reshape(n, *shape)

    R_wr, t_wr, n_r = part(0, 9, 3, 3), part(9, 12, 3), part(12, 15, 3)
    uv_ref, G_ref = part(15, 17, 2), part(17, 26, 3, 3)
    R_cw = T_w_c_cur[:3, :3].T
    R_cr = np.einsum("ij,njk->nik", R_cw, R_wr)
    t_cr = (t_wr - T_w_c_cur[:3, 3]) @ R_cw.T
    finite = np.all(np.isfinite(p_w), axis=1)
    p_r = np.einsum("nji,nj->ni", R_wr, np.where(finite[:, None], p_w, 0.0) - t_wr)
    d_r = np.einsum("ni,ni->n", n_r, p_r)
    plane = finite & (np.abs(d_r) > 1e-12)
    ok = plane | ~finite
    z_cur = (np.where(finite[:, None], p_w, 0.0) - T_w_c_cur[:3, 3]) @ R_cw[2]
    ok &= ~finite | (z_cur > 1e-9)
    inv_d = np.where(plane, 1.0 / np.where(plane, d_r, 1.0), 0.0)
    M = R_cr + t_cr[:, :, None] * (n_r * inv_d[:, None])[:, None, :]
    K = camera.K
    H = K @ M @ np.linalg.inv(K)
    if camera.has_distortion:  # the lens step is shared; the kernels replace the rest
        H = distorted_homographies(camera, H, G_ref, uv_ref, ok)
    x = np.einsum("nij,nj->ni", H, np.c_[uv_ref, np.ones(n)])
    ok &= np.abs(x[:, 2]) > 1e-12
    uv_cur = x[:, :2] / np.where(ok, x[:, 2], 1.0)[:, None]
    S_ref = np.array([a.reference.shape[0] for a in appearances], dtype=np.float64)
    s_cur = np.array([a.descriptor.shape[0] for a in appearances], dtype=np.float64)
    c_ref, c_cur = (S_ref - 1) / 2.0, (s_cur - 1) / 2.0
    T_ref = np.tile(np.eye(3), (n, 1, 1))
    T_ref[:, :2, 2] = uv_ref - c_ref[:, None]
    T_cur = np.tile(np.eye(3), (n, 1, 1))
    T_cur[:, :2, 2] = c_cur[:, None] - uv_cur
    A = T_cur @ H @ T_ref
    det = np.linalg.det(A)
    ok &= np.isfinite(det) & (np.abs(det) > 1e-12)
    A_inv = np.linalg.inv(np.where(ok[:, None, None], A, np.eye(3)))
    e = s_cur - 1.0
    zeros, ones = np.zeros(n), np.ones(n)
    corners = np.stack([np.stack([zeros, e, e, zeros], axis=1),
                        np.stack([zeros, zeros, e, e], axis=1),
                        np.stack([ones, ones, ones, ones], axis=1)], axis=1)
    back = A_inv @ corners
    w_ok = np.all(back[:, 2] > 1e-12, axis=1)
    ok &= w_ok
    bxy = back[:, :2] / np.where(w_ok[:, None], back[:, 2], 1.0)[:, None, :]
    ok &= (bxy.min(axis=(1, 2)) >= 0.0) & (bxy.max(axis=(1, 2)) <= S_ref - 1)
    xc = np.einsum("nij,nj->ni", A_inv, np.stack([c_cur, c_cur, ones], axis=1))
    w = np.where(np.abs(xc[:, 2]) > 1e-12, xc[:, 2], 1.0)
    D = (A_inv[:, :2, :2] * w[:, None, None]
         - xc[:, :2, None] * A_inv[:, 2, None, :2]) / (w**2)[:, None, None]
    scale = np.sqrt(np.abs(D[:, 0, 0] * D[:, 1, 1] - D[:, 0, 1] * D[:, 1, 0]))
    ok &= (scale >= 1.0 / max_scale_change) & (scale <= max_scale_change)
    return A, ok


def _scene(seed: int, camera: CameraModel):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (480, 640)).astype(np.uint8), (0, 0), 1.5)
    T_ref = pose_matrix(rng.normal(0.0, 0.05, 3), rotvec_to_quat(rng.normal(0.0, 0.1, 3)))
    T_cur = pose_matrix(T_ref[:3, 3] + rng.normal(0.0, 0.3, 3),
                        rotvec_to_quat(rng.normal(0.0, 0.3, 3)))
    uv = np.c_[rng.uniform(20, 620, 80), rng.uniform(20, 460, 80)]
    apps = [make_appearance(img, p, camera, T_ref, PatchConfig()) for p in uv]
    apps_ok = [a for a in apps if a is not None]
    rays = camera.unproject(np.stack([a.uv_ref_px for a in apps_ok]))[0]
    depth = rng.choice([rng.uniform(0.3, 6.0), 0.05, 1e-13], len(apps_ok), p=[0.8, 0.1, 0.1])
    p_w = (rays * depth[:, None]) @ T_ref[:3, :3].T + T_ref[:3, 3]
    p_w[::9] = np.nan  # at infinity
    p_w[4::11] = T_cur[:3, 3] - T_cur[:3, 2]  # behind the current camera
    return img, apps_ok, T_cur, p_w


@pytest.mark.parametrize("name", sorted(CAMERAS))
@pytest.mark.parametrize("seed", range(5))
def test_template_warps_equal_the_array_form(name: str, seed: int) -> None:
    camera = CAMERAS[name]
    _, apps, T_cur, p_w = _scene(seed, camera)
    for max_scale in (3.0, 1.2):
        A, ok = template_warps(apps, camera, T_cur, p_w, max_scale)
        A_ref, ok_ref = _ref_template_warps(apps, camera, T_cur, p_w, max_scale)
        assert np.array_equal(ok, ok_ref)
        assert 0 < ok.sum() < len(apps)  # both outcomes are exercised
        scale = np.abs(A_ref[ok]).max()
        assert np.all(np.abs(A[ok] - A_ref[ok]) <= 1e-12 * scale)


@pytest.mark.parametrize("seed", range(3))
def test_templates_are_the_warps_of_template_warps(seed: int) -> None:
    camera = CAMERAS["pinhole"]
    _, apps, T_cur, p_w = _scene(seed, camera)
    templates, warped = predict_templates(apps, camera, T_cur, p_w, PatchConfig())
    A, ok = template_warps(apps, camera, T_cur, p_w, PatchConfig().max_scale_change)
    assert np.array_equal(warped, ok)
    for i, a in enumerate(apps):
        if not ok[i]:
            assert templates[i] is a.descriptor
            continue
        out = cv2.warpPerspective(a.reference, A[i], (13, 13), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REPLICATE)
        assert np.array_equal(templates[i], normalise_patch(out))
