"""Camera models: round trips, analytic Jacobians against central differences, and the
OpenCV models against OpenCV itself (``cv2.projectPoints``, ``cv2.fisheye``)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from monoslam.filters.camera import CameraModel
from monoslam.filters.configuration import ConfigError

from tests.numdiff import central_jacobian

CAMERAS = {
    "none": CameraModel(640, 480, 500.0, 505.0, 320.0, 240.0),
    "radtan": CameraModel(640, 480, 500.0, 505.0, 320.0, 240.0, "radtan",
                          (-0.28, 0.07, 1e-3, -5e-4, 0.01)),
    "equidistant": CameraModel(640, 480, 300.0, 300.0, 320.0, 240.0, "equidistant",
                               (0.1, -0.02, 0.003, -0.001)),
    "davison": CameraModel(320, 240, 195.0, 195.0, 162.0, 125.0, "davison", (9e-7,)),
    "civera": CameraModel(640, 480, 525.06, 524.25, 308.65, 236.54, "civera",
                          (-7.613e-3, 9.388e-4, 0.0070216, 0.0070272)),
}


def _points(rng: np.random.Generator, cam: CameraModel, n: int = 20) -> np.ndarray:
    """Camera-frame points spread over the image, including its border and centre."""
    uv = np.column_stack([rng.uniform(0, cam.width - 1, n), rng.uniform(0, cam.height - 1, n)])
    uv[0] = [cam.cx, cam.cy]
    uv[1] = [0.0, 0.0]
    uv[2] = [cam.width - 1, cam.height - 1]
    rays, _ = cam.unproject(uv)
    return rays * rng.uniform(0.5, 8.0, (n, 1))


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_project_unproject_round_trip(name: str, rng: np.random.Generator) -> None:
    cam = CAMERAS[name]
    p_c = _points(rng, cam)
    uv, _ = cam.project(p_c)
    rays, _ = cam.unproject(uv)
    np.testing.assert_allclose(rays[:, :2], p_c[:, :2] / p_c[:, 2:], atol=1e-9)


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_project_jacobian_matches_central_differences(name: str, rng) -> None:
    cam = CAMERAS[name]
    for p in _points(rng, cam, 8):
        _, J = cam.project(p[None])
        num = central_jacobian(lambda x: cam.project(x[None])[0][0], p, eps=1e-7)
        np.testing.assert_allclose(J[0], num, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_unproject_jacobian_matches_central_differences(name: str, rng) -> None:
    cam = CAMERAS[name]
    uv = np.array([[cam.cx, cam.cy], [1.0, 2.0], [cam.width - 2.0, cam.height - 3.0],
                   [cam.cx + 0.001, cam.cy]])
    for px in uv:
        _, J = cam.unproject(px[None])
        num = central_jacobian(lambda x: cam.unproject(x[None])[0][0], px, eps=1e-4)
        np.testing.assert_allclose(J[0], num, rtol=1e-5, atol=1e-9)


def test_from_mapping_shared_formats() -> None:
    tum = CameraModel.from_mapping({"width": 640, "height": 480, "fx": 535.4, "fy": 539.2,
                                    "cx": 320.1, "cy": 247.6, "distortion": [0, 0, 0, 0, 0],
                                    "depth_scale": 5000.0})
    assert tum.distortion_model == "none"
    civ = CameraModel.from_mapping({"width": 640, "height": 480, "fx": 525.0, "fy": 524.0,
                                    "cx": 308.0, "cy": 236.0, "K1": -7.6e-3, "K2": 9.4e-4,
                                    "dx_mm": 0.007, "dy_mm": 0.007})
    assert civ.distortion_model == "civera"
    ocv = CameraModel.from_mapping({
        "image_width": 752, "image_height": 480,
        "camera_matrix": {"rows": 3, "cols": 3, "data": [458.6, 0, 367.2, 0, 457.3, 248.4,
                                                         0, 0, 1]},
        "distortion_coefficients": {"rows": 1, "cols": 4,
                                    "data": [-0.28, 0.07, 1.9e-4, 1.8e-5]},
    })
    assert ocv.distortion_model == "radtan" and ocv.fx == pytest.approx(458.6)


@pytest.mark.parametrize("bad", [
    {"width": 640, "height": 480, "fx": -1, "fy": 1, "cx": 1, "cy": 1},
    {"width": 640, "height": 480, "fx": 1, "fy": 1, "cx": 1},
    {"width": 640, "height": 480, "fx": 1, "fy": 1, "cx": 1, "cy": 1, "focal": 3},
    {"width": 640, "height": 480, "fx": 1, "fy": 1, "cx": 1, "cy": 1,
     "distortion_model": "equidistant", "distortion": [0.1]},
])
def test_bad_camera_is_a_clear_error(bad: dict) -> None:
    with pytest.raises(ConfigError, match="camera"):
        CameraModel.from_mapping(bad)


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_to_mapping_round_trip(name: str) -> None:
    cam = CAMERAS[name]
    assert CameraModel.from_mapping(cam.to_mapping()) == cam


# ------------------------------------------------------------------ against OpenCV
RADTAN_CAMERAS = [
    CAMERAS["radtan"],
    CameraModel(752, 480, 458.65, 457.3, 367.2, 248.4, "radtan",
                (-0.2834, 0.0739, 1.94e-4, 1.76e-5)),  # EuRoC cam0, 4 coefficients
    CameraModel(320, 240, 260.0, 255.0, 161.3, 118.9, "radtan", (0.12, -0.3, -2e-3, 1e-3, 0.2)),
]
FISHEYE_CAMERAS = [
    CAMERAS["equidistant"],
    CameraModel(848, 800, 286.2, 286.4, 416.7, 403.3, "equidistant",
                (-0.0113, 0.0495, -0.0471, 0.0089)),  # a T265-like wide fisheye
]


FISHEYE_MAX_THETA_D = 1.3  # rad: the wide fisheye's corners lie beyond 90 deg incidence


def _grid_with_border(cam: CameraModel, rng: np.random.Generator, n: int = 2000) -> np.ndarray:
    """(n + border, 2) pixels: uniform over the image and every pixel of a ring within
    1.5 px of the border, corners included. For a fisheye, only those within
    FISHEYE_MAX_THETA_D (75 degrees) of the axis: the corners of a wide fisheye's image
    look further than 90 degrees off axis, where no ray (x, y, 1) in front exists."""
    w, h = cam.width - 1.0, cam.height - 1.0
    inner = np.column_stack([rng.uniform(0, w, n), rng.uniform(0, h, n)])
    u, v = np.arange(0.0, w + 1), np.arange(0.0, h + 1)
    ring = np.concatenate([
        np.column_stack([u, np.zeros_like(u)]), np.column_stack([u, np.full_like(u, h)]),
        np.column_stack([np.zeros_like(v), v]), np.column_stack([np.full_like(v, w), v]),
        np.column_stack([u, np.full_like(u, 1.5)]), np.column_stack([np.full_like(v, w - 1.5), v]),
        [[-0.5, -0.5], [w + 0.5, -0.5], [w + 0.5, h + 0.5], [-0.5, h + 0.5]],
    ])
    uv = np.concatenate([inner, ring])
    if cam.distortion_model == "equidistant":
        theta_d = np.hypot((uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy)
        uv = uv[theta_d < FISHEYE_MAX_THETA_D]
    return uv


def _opencv_rays(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """(N, 3) rays (x, y, 1) of pixels by OpenCV's own iterative undistortion."""
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    pts = uv.reshape(-1, 1, 2).astype(np.float64)
    D = np.array(cam.distortion, dtype=np.float64)
    if cam.distortion_model == "equidistant":
        m = cv2.fisheye.undistortPoints(pts, cam.K, D, criteria=criteria)
    else:
        m = cv2.undistortPoints(pts, cam.K, D, None, None, None, criteria)
    m = m.reshape(-1, 2)
    return np.concatenate([m, np.ones((len(m), 1))], axis=1)


def _opencv_project(cam: CameraModel, p_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and d uv / d tvec (N, 2, 3) of camera-frame points by OpenCV; with a
    zero rotation and translation d uv / d tvec is d uv / d p_c."""
    zero = np.zeros(3)
    D = np.array(cam.distortion, dtype=np.float64)
    if cam.distortion_model == "equidistant":
        uv, jac = cv2.fisheye.projectPoints(p_c.reshape(-1, 1, 3), zero, zero, cam.K, D)
        # columns: f (2), c (2), k (4), rvec (3), tvec (3), alpha (1)
        d_tvec = jac[:, 11:14]
    else:
        uv, jac = cv2.projectPoints(p_c.reshape(-1, 1, 3), zero, zero, cam.K, D)
        d_tvec = jac[:, 3:6]  # columns: rvec (3), tvec (3), f (2), c (2), distortion
    return uv.reshape(-1, 2), d_tvec.reshape(-1, 2, 3)


@pytest.mark.parametrize("cam", RADTAN_CAMERAS + FISHEYE_CAMERAS,
                         ids=lambda c: f"{c.distortion_model}-{c.width}")
def test_projection_matches_opencv_over_the_image_and_its_border(cam: CameraModel,
                                                                 rng) -> None:
    uv_px = _grid_with_border(cam, rng)
    # points on OpenCV's own rays (so they cover exactly the image, border included), at
    # random depths
    p_c = _opencv_rays(cam, uv_px) * rng.uniform(0.3, 20.0, (len(uv_px), 1))
    ours, J = cam.project(p_c)
    theirs, J_cv = _opencv_project(cam, p_c)
    np.testing.assert_allclose(ours, theirs, atol=1e-6, rtol=0)
    np.testing.assert_allclose(ours, uv_px, atol=1e-6, rtol=0)  # OpenCV's inverse closes
    np.testing.assert_allclose(J, J_cv, rtol=1e-6, atol=1e-6 * np.abs(J_cv).max())


@pytest.mark.parametrize("cam", RADTAN_CAMERAS + FISHEYE_CAMERAS,
                         ids=lambda c: f"{c.distortion_model}-{c.width}")
def test_unprojection_matches_opencv_undistortion(cam: CameraModel, rng) -> None:
    uv_px = _grid_with_border(cam, rng, 500)
    ours, _ = cam.unproject(uv_px)
    theirs = _opencv_rays(cam, uv_px)
    np.testing.assert_allclose(ours, theirs, atol=1e-9, rtol=0)


def test_pinhole_matches_opencv_for_random_points_in_front(rng) -> None:
    cam = CAMERAS["none"]
    p_c = np.column_stack([rng.uniform(-3, 3, 3000), rng.uniform(-3, 3, 3000),
                           rng.uniform(0.05, 10, 3000)])
    ours, J = cam.project(p_c)
    theirs, J_cv = _opencv_project(cam, p_c)
    np.testing.assert_allclose(ours, theirs, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(J, J_cv, rtol=1e-8, atol=1e-8)
