"""Patch descriptors and plane-induced warping (monoslam.filters.patches)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from monoslam.filters.camera import CameraModel
from monoslam.filters.configuration import ConfigError, section_from_mapping
from monoslam.filters.detection import DetectionConfig, detect_corners
from monoslam.filters.geometry import pose_matrix, rotvec_to_quat
from monoslam.filters.patches import (
    PatchConfig,
    extract_patch,
    extract_raw_patch,
    local_plane_homography,
    make_appearance,
    ncc,
    plane_homography,
    predict_template,
    predict_templates,
    warp_patch,
)
from monoslam.filters.search import SearchConfig, active_search
from skimage import data

CAMERA = CameraModel(width=640, height=480, fx=420.0, fy=420.0, cx=319.5, cy=239.5)
PLANE_Z_M = 2.0


def pose(rotvec: tuple[float, float, float], r_w: tuple[float, float, float]) -> np.ndarray:
    return pose_matrix(np.array(r_w, dtype=float), rotvec_to_quat(np.array(rotvec, float)))


def wall_image() -> np.ndarray:
    """The reference view: a photograph (scikit-image's brick wall is too regular; the
    'coffee' picture has varied texture) on the fronto-parallel plane z = PLANE_Z_M."""
    img = cv2.cvtColor(data.coffee(), cv2.COLOR_RGB2GRAY)
    return np.asarray(cv2.resize(img, (640, 480), interpolation=cv2.INTER_AREA))


def test_extract_patch_is_normalised_and_none_near_the_border() -> None:
    img = wall_image()
    p = extract_patch(img, np.array([100.0, 80.0]), 13)
    assert p is not None and p.shape == (13, 13) and p.dtype == np.float32
    assert abs(float(p.mean())) < 1e-5 and abs(float(p.std()) - 1.0) < 1e-4
    raw = extract_raw_patch(img, np.array([100.0, 80.0]), 13)
    assert raw is not None
    assert np.array_equal(raw, img[74:87, 94:107].astype(np.float32))
    assert extract_patch(img, np.array([5.0, 80.0]), 13) is None
    assert extract_patch(img, np.array([6.0, 6.0]), 13) is not None
    assert extract_patch(img, np.array([633.0, 473.0]), 13) is not None
    assert extract_patch(img, np.array([633.5, 100.0]), 13) is None
    assert extract_patch(img, np.array([np.nan, 100.0]), 13) is None
    flat = extract_patch(np.full((50, 50), 7, np.uint8), np.array([25.0, 25.0]), 11)
    assert flat is not None and not flat.any()
    with pytest.raises(ValueError, match="odd"):
        extract_patch(img, np.array([100.0, 80.0]), 12)


def test_subpixel_extraction_matches_a_shifted_image() -> None:
    img = wall_image().astype(np.float32)
    M = np.float32([[1, 0, 0.25], [0, 1, -0.5]])  # content moved by (+0.25, -0.5)
    moved = cv2.warpAffine(img, M, (640, 480), flags=cv2.INTER_LINEAR)
    a = extract_raw_patch(img, np.array([200.0, 150.0]), 11)
    b = extract_raw_patch(moved, np.array([200.25, 149.5]), 11)
    assert a is not None and b is not None
    # both are bilinear resamplings of the same content: equal up to interpolation smoothing
    assert ncc(a, b) > 0.98


def test_plane_homography_maps_plane_points_between_views(rng) -> None:
    K = CAMERA.K
    for _ in range(20):
        T_ref = pose(tuple(rng.normal(0, 0.3, 3)), tuple(rng.normal(0, 0.5, 3)))
        T_cur = pose(tuple(rng.normal(0, 0.3, 3)), tuple(rng.normal(0, 0.5, 3)))
        n_w = rng.normal(0, 1, 3)
        # a plane point in front of the reference camera
        p_w = T_ref[:3, :3] @ np.array([0.1, -0.2, 3.0]) + T_ref[:3, 3]
        H = plane_homography(K, T_ref, T_cur, p_w, n_w)
        # more points on the plane: p_w + a e1 + b e2
        e1 = np.cross(n_w, [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n_w / np.linalg.norm(n_w), e1)
        X_w = p_w + rng.uniform(-0.3, 0.3, (10, 1)) * e1 + rng.uniform(-0.3, 0.3, (10, 1)) * e2

        def project(T_w_c: np.ndarray, X: np.ndarray) -> np.ndarray:
            T_c_w = np.linalg.inv(T_w_c)
            Xc = X @ T_c_w[:3, :3].T + T_c_w[:3, 3]
            x = Xc @ K.T
            return np.asarray(x[:, :2] / x[:, 2:])

        uv_ref, uv_cur = project(T_ref, X_w), project(T_cur, X_w)
        mapped = np.c_[uv_ref, np.ones(10)] @ H.T
        assert np.allclose(mapped[:, :2] / mapped[:, 2:], uv_cur, atol=1e-6)


def test_infinite_homography_for_points_at_infinity() -> None:
    T_ref = pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    T_cur = pose((0.05, -0.1, 0.2), (0.3, 0.0, 0.0))
    H = plane_homography(CAMERA.K, T_ref, T_cur, None, np.array([0.0, 0.0, 1.0]))
    R_cr = (np.linalg.inv(T_cur) @ T_ref)[:3, :3]
    assert np.allclose(H, CAMERA.K @ R_cr @ np.linalg.inv(CAMERA.K))
    far = plane_homography(CAMERA.K, T_ref, T_cur, np.array([0.0, 0.0, 1e9]),
                           np.array([0.0, 0.0, 1.0]))
    assert np.allclose(far, H, atol=1e-6)


def test_local_homography_equals_the_analytic_one_without_distortion() -> None:
    T_ref = pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    T_cur = pose((0.1, -0.2, 0.3), (0.2, 0.1, 0.4))
    p_w = np.array([0.3, 0.1, 2.0])
    n_w = p_w / np.linalg.norm(p_w)
    uv_ref = CAMERA.project(p_w[None])[0][0]
    H = plane_homography(CAMERA.K, T_ref, T_cur, p_w, n_w)
    H_loc = local_plane_homography(CAMERA, uv_ref, T_ref, T_cur, p_w, n_w)
    assert H_loc is not None
    assert np.allclose(H_loc / H_loc[2, 2], H / H[2, 2], atol=1e-6)


def test_local_homography_follows_the_lens_distortion() -> None:
    cam = CameraModel(width=640, height=480, fx=420.0, fy=420.0, cx=319.5, cy=239.5,
                      distortion_model="radtan", distortion=(-0.28, 0.09, 0.0, 0.0))
    T_ref = pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    T_cur = pose((0.05, 0.2, 0.1), (0.3, -0.1, 0.2))
    p_w = np.array([0.8, 0.5, 2.0])  # far from the centre: strong distortion
    n_w = p_w / np.linalg.norm(p_w)
    uv_ref = cam.project(p_w[None])[0][0]
    H = local_plane_homography(cam, uv_ref, T_ref, T_cur, p_w, n_w)
    assert H is not None

    def through_plane(uv: np.ndarray) -> np.ndarray:
        """Truth: back-project in the reference view, hit the plane, project in cur."""
        ray = cam.unproject(uv[None])[0][0]
        X = ray * (n_w @ p_w) / (n_w @ ray)
        T_c_w = np.linalg.inv(T_cur)
        return np.asarray(cam.project((T_c_w[:3, :3] @ X + T_c_w[:3, 3])[None])[0][0])

    def apply(M: np.ndarray, uv: np.ndarray) -> np.ndarray:
        x = M @ np.r_[uv, 1.0]
        return np.asarray(x[:2] / x[2])

    assert np.linalg.norm(apply(H, uv_ref) - through_plane(uv_ref)) < 1e-6
    # across a 13 px patch the first-order distortion model is off by second-order terms
    # only (measured 0.06 px at the patch corners here, k1 = -0.28 near the image edge)
    for d in ([6.0, 6.0], [-6.0, 6.0], [6.0, -6.0], [-6.0, -6.0]):
        q = uv_ref + np.array(d)
        assert np.linalg.norm(apply(H, q) - through_plane(q)) < 0.1
    # ignoring the distortion would put the feature visibly elsewhere
    H_pin = plane_homography(cam.K, T_ref, T_cur, p_w, n_w)
    assert np.linalg.norm(apply(H_pin, uv_ref) - through_plane(uv_ref)) > 1.0


def test_same_view_warp_reproduces_the_descriptor() -> None:
    img = wall_image()
    T = pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    uv = np.array([300.0, 200.0])
    app = make_appearance(img, uv, CAMERA, T, PatchConfig())
    assert app is not None
    ray = CAMERA.unproject(uv[None])[0][0]
    assert np.allclose(app.n_w, ray / np.linalg.norm(ray))
    p_w = ray * PLANE_Z_M
    out = warp_patch(app.reference, app.uv_ref_px, CAMERA, T, T, p_w, app.n_w, 13)
    assert out is not None
    tmpl, uv_cur = out
    assert np.allclose(uv_cur, uv)
    assert ncc(tmpl, app.descriptor) > 0.9999
    assert make_appearance(img, np.array([10.0, 200.0]), CAMERA, T, PatchConfig()) is None


@pytest.fixture(scope="module")
def two_views():
    """The wall seen from the reference camera and from a camera rotated 35 deg about its
    optical axis, tilted, and 0.6 m closer (scale ~1.4); the current image is rendered
    with the true plane homography."""
    img = wall_image()
    T_ref = pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    T_cur = pose((0.0, 0.15, np.deg2rad(35.0)), (0.1, -0.05, 0.6))
    n_true = np.array([0.0, 0.0, 1.0])
    p_plane = np.array([0.0, 0.0, PLANE_Z_M])
    H_true = plane_homography(CAMERA.K, T_ref, T_cur, p_plane, n_true)
    cur = cv2.warpPerspective(img, H_true, (640, 480), flags=cv2.INTER_LINEAR)
    cfg = DetectionConfig(region_mode="grid", border_px=40, min_distance_px=0.0)
    uv_ref = detect_corners(img, 60, np.zeros((0, 2)), cfg, np.random.default_rng(4))
    mapped = np.c_[uv_ref, np.ones(len(uv_ref))] @ H_true.T
    uv_cur = mapped[:, :2] / mapped[:, 2:]
    keep = CAMERA.in_image(uv_cur, margin=30)
    assert keep.sum() >= 20
    return img, cur, T_ref, T_cur, uv_ref[keep], uv_cur[keep]


def test_warped_patch_matches_much_better_than_the_unwarped_one(two_views) -> None:
    img, cur, T_ref, T_cur, uv_ref, uv_cur = two_views
    cfg = PatchConfig()
    scores_warp, scores_plain = [], []
    for a, b in zip(uv_ref, uv_cur):
        app = make_appearance(img, a, CAMERA, T_ref, cfg)
        assert app is not None
        ray = CAMERA.unproject(a[None])[0][0]
        p_w = ray * (PLANE_Z_M / ray[2])  # the feature's 3D point (its depth known here)
        tmpl = predict_template(app, CAMERA, T_cur, p_w, cfg)
        truth = extract_patch(cur, b, cfg.size_px)
        assert truth is not None
        scores_warp.append(ncc(tmpl, truth))
        scores_plain.append(ncc(app.descriptor, truth))
    w, p = np.array(scores_warp), np.array(scores_plain)
    # the normal is the initialisation ray, not the wall's true normal: still close
    assert np.median(w) > 0.9
    assert np.median(p) < 0.6
    assert np.mean(w > p) > 0.95


def test_warped_templates_are_found_by_active_search(two_views) -> None:
    img, cur, T_ref, T_cur, uv_ref, uv_cur = two_views
    cfg = PatchConfig()
    warped, plain = [], []
    for a in uv_ref:
        app = make_appearance(img, a, CAMERA, T_ref, cfg)
        assert app is not None
        ray = CAMERA.unproject(a[None])[0][0]
        warped.append(predict_template(app, CAMERA, T_cur, ray * (PLANE_Z_M / ray[2]), cfg))
        plain.append(app.descriptor)
    S = np.tile(np.eye(2) * 9.0, (len(uv_cur), 1, 1))
    pred = uv_cur + 1.5
    r_w = active_search(cur, pred, S, warped, SearchConfig())
    r_p = active_search(cur, pred, S, plain, SearchConfig())
    good_w = r_w.found & (np.linalg.norm(r_w.uv_px - uv_cur, axis=1) < 0.5)
    assert good_w.mean() > 0.8
    # unwarped, only a few rotation-tolerant blobs pass the 0.8 threshold
    assert r_p.found.mean() < 0.35
    assert good_w.mean() - r_p.found.mean() > 0.5


def test_warp_refuses_degenerate_geometry() -> None:
    img = wall_image()
    T_ref = pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    uv = np.array([320.0, 240.0])
    app = make_appearance(img, uv, CAMERA, T_ref, PatchConfig())
    assert app is not None
    p_w = np.array([0.0, 0.0, PLANE_Z_M])
    # 4x closer: the scale change exceeds max_scale_change and the footprint the patch
    T_close = pose((0.0, 0.0, 0.0), (0.0, 0.0, 1.5))
    assert warp_patch(app.reference, uv, CAMERA, T_ref, T_close, p_w, app.n_w, 13) is None
    # the descriptor is then used unwarped
    tmpl = predict_template(app, CAMERA, T_close, p_w, PatchConfig())
    assert tmpl is app.descriptor
    # the plane through the reference centre has no homography
    assert warp_patch(app.reference, uv, CAMERA.K, T_ref, T_close,
                      np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), 13) is None
    # warping switched off
    off = predict_template(app, CAMERA, pose((0, 0, 0.3), (0, 0, 0)), p_w,
                           PatchConfig(warp=False))
    assert off is app.descriptor


@pytest.mark.parametrize("distortion", [(), (-0.28, 0.09, 0.001, -0.002)])
def test_batched_templates_equal_the_single_feature_warp(distortion) -> None:
    cam = CameraModel(width=640, height=480, fx=420.0, fy=420.0, cx=319.5, cy=239.5,
                      distortion_model="radtan" if distortion else "none",
                      distortion=distortion)
    img = wall_image()
    T_ref = pose((0.02, -0.03, 0.01), (0.1, 0.0, -0.1))
    T_cur = pose((0.05, 0.12, 0.3), (0.2, -0.05, 0.3))
    cfg = PatchConfig()
    uv = np.array([[100.0, 90.0], [320.0, 240.0], [520.0, 400.0], [200.0, 380.0],
                   [450.0, 120.0]])
    apps = [make_appearance(img, p, cam, T_ref, cfg) for p in uv]
    assert all(a is not None for a in apps)
    apps_ok = [a for a in apps if a is not None]
    p_w = []
    for a in apps_ok:
        ray = cam.unproject(a.uv_ref_px[None])[0][0]
        p_w.append(T_ref[:3, :3] @ (ray * 2.5) + T_ref[:3, 3])
    p_arr = np.array(p_w)
    p_arr[3] = np.nan  # a point at infinity
    p_arr[4] = T_cur[:3, 3] - 1.0 * T_cur[:3, 2]  # behind the current camera
    templates, warped = predict_templates(apps_ok, cam, T_cur, p_arr, cfg)
    assert warped.tolist() == [True, True, True, True, False]
    for i, a in enumerate(apps_ok):
        single = warp_patch(a.reference, a.uv_ref_px, cam, a.T_w_c_ref, T_cur,
                            None if i == 3 else p_arr[i], a.n_w, 13)
        assert (single is not None) == warped[i]
        if single is not None:
            assert np.allclose(templates[i], single[0], atol=1e-4)
        else:
            assert templates[i] is a.descriptor
    off, none_warped = predict_templates(apps_ok, cam, T_cur, p_arr, PatchConfig(warp=False))
    assert not none_warped.any() and all(t is a.descriptor for t, a in zip(off, apps_ok))


def test_patch_config_validation() -> None:
    with pytest.raises(ConfigError):
        section_from_mapping(PatchConfig, {"size_px": 12}, prefix="patches")
    with pytest.raises(ConfigError):
        section_from_mapping(PatchConfig, {"size_px": 15, "reference_size_px": 11})
    assert section_from_mapping(PatchConfig, {"size_px": 11}).size_px == 11
