"""The compiled measurement model against the array form it replaces.

``measurement.project_features`` (the chain to the camera frame, its Jacobians and the
chain rule through the projection) and ``measurement.innovation_covariances`` run as
numba loops per feature. The references below are the numpy array form they replaced,
kept here as written; on random seeded states with XYZ and inverse-depth features, points
near infinity (rho -> 0), unnormalised quaternions, per-feature pixel noise and cameras
with and without distortion, both must give the same pixels, visibility, Jacobians and
S to rounding (the order of the sums differs), and the same RANSAC outcome.
"""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.camera import CameraModel
from monoslam.filters.geometry import quat_to_rotmat
from monoslam.filters.measurement import (
    _visible,
    direction_from_angles,
    drotate_dq,
    feature_columns,
    innovation_covariances,
    predict_measurements,
    project_features,
    project_hypotheses,
)
from monoslam.filters.state import CAMERA_DIM
from threadpoolctl import threadpool_limits

from tests.test_ransac import CAMERA, SIGMA_PX
from tests.test_ransac_vectorised import _mixed_scene

CAMERAS = {
    "pinhole": CAMERA,
    "radtan": CameraModel(640, 480, 500.0, 505.0, 320.0, 240.0, "radtan",
                          (-0.28, 0.07, 1e-3, -5e-4, 0.01)),
    "civera": CameraModel(640, 480, 525.06, 524.25, 308.65, 236.54, "civera",
                          (-7.613e-3, 9.388e-4, 0.0070216, 0.0070272)),
}


@pytest.fixture(autouse=True)
def _one_blas_thread():
    with threadpool_limits(1):
        yield


def _ref_project_features(x_v, Y, is_id, camera, margin_px=0.0):
    """The array form: uv, visible, p_c, dh_dxv, dh_dy."""
    q = x_v[3:7]
    N = Y.shape[0]
    R = quat_to_rotmat(q)
    rho = np.where(is_id, Y[:, 5], 1.0)
    d = Y[:, :3] - x_v[0:3]
    m = np.where(is_id[:, None], direction_from_angles(Y[:, 3], Y[:, 4]), 0.0)
    v_w = rho[:, None] * d + m
    p_c = v_w @ R
    uv, duv_dpc = camera.project(p_c)
    visible = _visible(p_c, uv, camera, margin_px)
    theta, phi = Y[:, 3], Y[:, 4]
    ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    dm_dth = np.stack([cp * ct, np.zeros_like(ct), -cp * st], axis=-1)
    dm_dph = np.stack([-sp * st, -cp, -sp * ct], axis=-1)
    dpc_dy = np.zeros((N, 3, 6))
    dpc_dy[:, :, 0:3] = rho[:, None, None] * R.T
    dpc_dy[:, :, 3] = np.where(is_id[:, None], dm_dth @ R, 0.0)
    dpc_dy[:, :, 4] = np.where(is_id[:, None], dm_dph @ R, 0.0)
    dpc_dy[:, :, 5] = np.where(is_id[:, None], d @ R, 0.0)
    dpc_dxv = np.zeros((N, 3, 7))
    dpc_dxv[:, :, 0:3] = -dpc_dy[:, :, 0:3]
    dpc_dxv[:, :, 3:7] = drotate_dq(q, v_w, transpose=True)
    dh_dxv = np.zeros((N, 2, CAMERA_DIM))
    dh_dxv[:, :, 0:7] = duv_dpc @ dpc_dxv
    dh_dy = duv_dpc @ dpc_dy
    return uv, visible, p_c, dh_dxv, dh_dy


def _ref_innovation_covariances(state, pred, sigma_px):
    P = state.P
    Hv, Hy = pred.dh_dxv, pred.dh_dy
    cols = feature_columns(pred.starts, state.n)
    P_vy = P[:CAMERA_DIM][:, cols].transpose(1, 0, 2)
    P_yy = P[cols[:, :, None], cols[:, None, :]]
    cross = Hv @ P_vy @ Hy.transpose(0, 2, 1)
    S = ((Hv @ P[:CAMERA_DIM, :CAMERA_DIM]) @ Hv.transpose(0, 2, 1)
         + cross + cross.transpose(0, 2, 1) + Hy @ P_yy @ Hy.transpose(0, 2, 1))
    S = 0.5 * (S + S.transpose(0, 2, 1))
    r2 = pred.pixel_variances(sigma_px)
    S[:, 0, 0] += r2
    S[:, 1, 1] += r2
    return S


def _close(a, b, rel=1e-12):
    scale = max(float(np.abs(b).max()), 1e-300) if b.size else 1.0
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= rel * scale))


def _random_features(rng, n):
    """(n, 6) features around a camera at the origin looking along +z: inverse depth
    (some with rho near 0 or negative) and XYZ rows; and their is_id flags."""
    is_id = rng.random(n) < 0.6
    Y = np.zeros((n, 6))
    Y[:, :3] = rng.normal(0.0, 0.3, (n, 3)) + [0.0, 0.0, 3.0]
    Y[is_id, :3] = rng.normal(0.0, 0.2, (int(is_id.sum()), 3))
    Y[:, 3] = rng.uniform(-0.6, 0.6, n)
    Y[:, 4] = rng.uniform(-0.4, 0.4, n)
    Y[:, 5] = rng.choice([rng.uniform(0.05, 2.0), 1e-9, -0.01], n, p=[0.8, 0.1, 0.1])
    Y[~is_id, 3:] = 0.0
    return Y, is_id


@pytest.mark.parametrize("name", sorted(CAMERAS))
@pytest.mark.parametrize("seed", range(4))
def test_projection_and_jacobians_equal_the_array_form(name: str, seed: int) -> None:
    camera = CAMERAS[name]
    rng = np.random.default_rng(seed)
    Y, is_id = _random_features(rng, 40 + 10 * seed)
    x_v = np.zeros(CAMERA_DIM)
    x_v[0:3] = rng.normal(0.0, 0.1, 3)
    q = np.array([1.0, 0.0, 0.0, 0.0]) + rng.normal(0.0, 0.1, 4)
    x_v[3:7] = q * rng.uniform(0.8, 1.2)  # not unit: the normalisation Jacobian matters
    x_v[7:] = rng.normal(0.0, 0.5, 6)
    got = project_features(x_v, Y, is_id, camera, True, 2.0)
    ref = _ref_project_features(x_v, Y, is_id, camera, 2.0)
    for a, b, what in zip(got, ref, ("uv", "visible", "p_c", "dh_dxv", "dh_dy"), strict=True):
        if what == "visible":
            assert np.array_equal(a, b)
        else:
            assert _close(a, b), what
    uv, visible, p_c, dxv, dy = project_features(x_v, Y, is_id, camera, False, 2.0)
    assert np.array_equal(uv, got[0]) and np.array_equal(p_c, got[2])
    assert np.array_equal(visible, got[1]) and dxv.size == 0 and dy.size == 0


@pytest.mark.parametrize("seed", range(6))
def test_innovation_covariances_equal_the_array_form(seed: int) -> None:
    scene, _ = _mixed_scene(seed, 0.2)
    state = scene.state
    pred = predict_measurements(state, CAMERA)
    S = innovation_covariances(state, pred, SIGMA_PX)
    ref = _ref_innovation_covariances(state, pred, SIGMA_PX)
    assert _close(S, ref)
    assert np.array_equal(S, S.transpose(0, 2, 1))
    # against the dense H P H^T of one feature, too
    i = len(pred) // 2
    H = np.zeros((2, state.n))
    H[:, :CAMERA_DIM] = pred.dh_dxv[i]
    H[:, pred.starts[i]:pred.starts[i] + pred.sizes[i]] = pred.dh_dy[i][:, :pred.sizes[i]]
    dense = H @ state.P @ H.T + np.eye(2) * pred.pixel_variances(SIGMA_PX)[i]
    assert _close(S[i], 0.5 * (dense + dense.T), 1e-10)


@pytest.mark.parametrize("seed", range(3))
def test_hypotheses_are_projected_as_each_state_alone(seed: int) -> None:
    """project_hypotheses (1-point RANSAC's support) against project_features of each
    hypothesis' camera on its own, and against the array form."""
    camera = CAMERAS["radtan"]
    rng = np.random.default_rng(seed)
    Y0, is_id = _random_features(rng, 30)
    H = 7
    x_v = np.zeros((H, CAMERA_DIM))
    x_v[:, 0:3] = rng.normal(0.0, 0.1, (H, 3))
    x_v[:, 3:7] = np.array([1.0, 0.0, 0.0, 0.0]) + rng.normal(0.0, 0.1, (H, 4))
    Y = Y0[None] + rng.normal(0.0, 1e-3, (H, 30, 6))
    uv, visible = project_hypotheses(x_v, Y, is_id, camera, 1.0)
    for h in range(H):
        got = project_features(x_v[h], Y[h], is_id, camera, False, 1.0)
        ref = _ref_project_features(x_v[h], Y[h], is_id, camera, 1.0)
        assert _close(uv[h], got[0]) and _close(uv[h], ref[0])
        assert np.array_equal(visible[h], got[1]) and np.array_equal(visible[h], ref[1])
