"""Measurement model of XYZ and inverse-depth points: Jacobians against central
differences (incl. rho near 0, image borders, lens distortion) and S against a dense H."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.camera import CameraModel
from monoslam.filters.geometry import quat_to_rotmat, rotvec_to_quat
from monoslam.filters.inverse_depth import angles_from_direction
from monoslam.filters.measurement import (
    drotate_dq,
    innovation_covariances,
    predict_measurements,
)
from monoslam.filters.state import FeatureKind, FilterState

from tests.numdiff import central_jacobian

CAMERAS = {
    "pinhole": CameraModel(640, 480, 500.0, 505.0, 320.0, 240.0),
    "radtan": CameraModel(640, 480, 500.0, 505.0, 320.0, 240.0, "radtan",
                          (-0.28, 0.07, 1e-3, -5e-4, 0.01)),
}


def build_state(cam: CameraModel, rng: np.random.Generator) -> tuple[FilterState, list[int]]:
    """A camera and features at known pixels: XYZ and inverse depth, centre and borders,
    one inverse-depth point at rho = 1e-4 (10 km)."""
    q = rotvec_to_quat(np.array([0.2, -0.4, 0.1]))
    q *= 1.02  # a slightly unnormalised quaternion, as after an update
    r = np.array([0.3, -0.2, 0.5])
    x_v = np.r_[r, q, 0.1, 0.0, 0.0, 0.0, 0.1, 0.0]
    A = rng.normal(size=(13, 13))
    state = FilterState(x_v, 1e-3 * (A @ A.T) + 1e-4 * np.eye(13), capacity=20)
    R = quat_to_rotmat(q)
    pixels = [(cam.cx, cam.cy), (2.0, 3.0), (cam.width - 3.0, cam.height - 2.0),
              (100.0, 400.0), (500.0, 60.0), (cam.width - 2.0, 5.0)]
    depths = [2.0, 1.5, 4.0, 0.8, 3.0, 1e4]
    rays, _ = cam.unproject(np.array(pixels))
    ids = []
    for k, (ray, depth) in enumerate(zip(rays, depths)):
        p_w = R @ (ray * depth / np.linalg.norm(ray)) + r
        J_v = 1e-2 * rng.normal(size=(6, 13))
        if k % 2 == 0 and depth < 100:
            ids.append(state.add_feature(FeatureKind.XYZ, p_w, J_v[:3], np.eye(3),
                                         1e-3 * np.eye(3)))
        else:
            p0 = r + np.array([-0.2, 0.05, -0.1])
            d = p_w - p0
            theta, phi = angles_from_direction(d[None])
            y = np.r_[p0, theta[0], phi[0], 1.0 / np.linalg.norm(d)]
            ids.append(state.add_feature(FeatureKind.INVERSE_DEPTH, y, J_v, np.eye(6),
                                         np.diag([1e-4] * 5 + [1e-2])))
    return state, ids


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_predicted_pixels_are_where_the_points_were_placed(name: str, rng) -> None:
    cam = CAMERAS[name]
    state, _ = build_state(cam, rng)
    pred = predict_measurements(state, cam)
    expected = [(cam.cx, cam.cy), (2.0, 3.0), (cam.width - 3.0, cam.height - 2.0),
                (100.0, 400.0), (500.0, 60.0)]
    np.testing.assert_allclose(pred.uv_px[:5], expected, atol=1e-7)
    # the 10 km point is seen from a camera 0.2 m from its anchor: same pixel to 0.05 px
    np.testing.assert_allclose(pred.uv_px[5], (cam.width - 2.0, 5.0), atol=0.05)
    assert pred.visible.all()
    assert list(pred.sizes) == [3, 6, 3, 6, 3, 6]


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_measurement_jacobians_match_central_differences(name: str, rng) -> None:
    cam = CAMERAS[name]
    state, _ = build_state(cam, rng)
    pred = predict_measurements(state, cam)
    x0 = state.x.copy()

    def h(x: np.ndarray) -> np.ndarray:
        return predict_measurements(state, cam, x=x, with_jacobians=False).uv_px.ravel()

    num = central_jacobian(h, x0, eps=1e-7)
    for i in range(len(pred)):
        rows = slice(2 * i, 2 * i + 2)
        sl = slice(int(pred.starts[i]), int(pred.starts[i] + pred.sizes[i]))
        k = int(pred.sizes[i])
        scale = max(1.0, np.abs(num[rows]).max())
        np.testing.assert_allclose(pred.dh_dxv[i], num[rows, :13], atol=2e-6 * scale)
        np.testing.assert_allclose(pred.dh_dy[i][:, :k], num[rows, sl], atol=2e-6 * scale)
        assert np.all(pred.dh_dy[i][:, k:] == 0.0)
        # nothing else in the state moves the prediction of feature i
        others = np.ones(state.n, bool)
        others[:13] = False
        others[sl] = False
        assert np.abs(num[rows][:, others]).max() < 1e-6


def test_rotation_jacobians(rng) -> None:
    q = rng.normal(size=4)
    v = rng.normal(size=(5, 3))
    for transpose in (False, True):
        J = drotate_dq(q, v, transpose)
        for i in range(5):
            def f(p: np.ndarray, i: int = i, t: bool = transpose) -> np.ndarray:
                R = quat_to_rotmat(p)
                return (R.T if t else R) @ v[i]
            np.testing.assert_allclose(J[i], central_jacobian(f, q), atol=1e-8)


def test_visibility_mask(rng) -> None:
    cam = CAMERAS["pinhole"]
    state = FilterState(np.r_[np.zeros(3), 1.0, 0, 0, 0, np.zeros(6)], np.eye(13))
    cov = 1e-2 * np.eye(3)
    a = state.add_feature_with_covariance(FeatureKind.XYZ, np.array([0.0, 0.0, 2.0]), cov)
    b = state.add_feature_with_covariance(FeatureKind.XYZ, np.array([0.0, 0.0, -2.0]), cov)
    c = state.add_feature_with_covariance(FeatureKind.XYZ, np.array([5.0, 0.0, 1.0]), cov)
    d = state.add_feature_with_covariance(FeatureKind.XYZ, np.array([0.6, 0.0, 1.0]), cov)
    pred = predict_measurements(state, cam, [a, b, c, d], margin_px=10.0)
    assert list(pred.visible) == [True, False, False, True]
    pred = predict_measurements(state, cam, [d], margin_px=25.0)  # u = 620 > 639 - 25
    assert not pred.visible[0]


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_innovation_covariances_equal_dense_HPHt(name: str, rng) -> None:
    cam = CAMERAS[name]
    state, _ = build_state(cam, rng)
    pred = predict_measurements(state, cam)
    S = innovation_covariances(state, pred, sigma_px=1.5)
    for i in range(len(pred)):
        H = np.zeros((2, state.n))
        H[:, :13] = pred.dh_dxv[i]
        k = int(pred.sizes[i])
        H[:, pred.starts[i]:pred.starts[i] + k] = pred.dh_dy[i][:, :k]
        dense = H @ state.P @ H.T + 1.5**2 * np.eye(2)
        np.testing.assert_allclose(S[i], dense, rtol=1e-10, atol=1e-10)
