"""Camera models: round trips and analytic Jacobians against central differences."""

from __future__ import annotations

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
