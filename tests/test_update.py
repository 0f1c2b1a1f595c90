"""Sparse EKF update against the dense textbook update; pose covariance convention."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.geometry import (
    quat_conjugate,
    quat_multiply,
    quat_to_rotmat,
    quat_to_rotvec,
    rotvec_to_quat,
)
from monoslam.filters.measurement import innovation_covariances, predict_measurements
from monoslam.filters.update import (
    ekf_update,
    joint_innovation_covariance,
    kalman_correction,
    normalised_innovation_squared,
    pose_covariance_w,
    pose_error_jacobian,
)

from tests.numdiff import central_jacobian
from tests.test_measurement import CAMERAS, build_state


def _dense_H(pred, n: int) -> np.ndarray:
    H = np.zeros((2 * len(pred), n))
    for i in range(len(pred)):
        H[2 * i : 2 * i + 2, :13] = pred.dh_dxv[i]
        k = int(pred.sizes[i])
        H[2 * i : 2 * i + 2, pred.starts[i] : pred.starts[i] + k] = pred.dh_dy[i][:, :k]
    return H


@pytest.mark.parametrize("per_feature_noise", [False, True])
def test_sparse_update_equals_dense_textbook_update(rng, per_feature_noise: bool) -> None:
    """Also with one noise ratio per feature (noise_adaptation): R = diag((sigma *
    ratio_i)^2) then, in the update, its gain and S."""
    cam = CAMERAS["radtan"]
    state, _ = build_state(cam, rng)
    idx = np.array([0, 2, 3, 5])
    ratios = np.ones(state.n_features)
    if per_feature_noise:
        ratios = rng.uniform(0.2, 3.0, size=state.n_features)
        state.set_pixel_noise_ratios(np.array(state.feature_ids()), ratios)
    pred = predict_measurements(state, cam)
    np.testing.assert_array_equal(pred.noise_ratio, ratios)
    z = pred.uv_px[idx] + rng.normal(scale=2.0, size=(4, 2))
    sigma = 1.3
    x0, P0 = state.x.copy(), state.P.copy()
    H = _dense_H(pred.subset(idx), state.n)
    R = np.diag(np.repeat((sigma * ratios[idx]) ** 2, 2))
    S = H @ P0 @ H.T + R
    np.testing.assert_allclose(joint_innovation_covariance(state, pred, idx, sigma), S,
                               rtol=1e-10, atol=1e-12)
    S_i = innovation_covariances(state, pred, sigma)[idx]
    for j in range(4):
        np.testing.assert_allclose(S_i[j], S[2 * j:2 * j + 2, 2 * j:2 * j + 2], rtol=1e-10,
                                   atol=1e-12)
    K = P0 @ H.T @ np.linalg.inv(S)
    nu = (z - pred.uv_px[idx]).ravel()
    x_ref = x0 + K @ nu
    P_ref = (np.eye(state.n) - K @ H) @ P0
    P_ref = 0.5 * (P_ref + P_ref.T)

    dx = kalman_correction(state, pred, idx, z, sigma)
    np.testing.assert_allclose(dx, K @ nu, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(state.P, P0)  # mean-only: P untouched
    nis = normalised_innovation_squared(state, pred, idx, z, sigma)
    np.testing.assert_allclose(nis, nu @ np.linalg.solve(S, nu), rtol=1e-9)

    ekf_update(state, pred, idx, z, sigma)
    np.testing.assert_allclose(state.x, x_ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(state.P, P_ref, rtol=1e-8, atol=1e-12)
    np.testing.assert_array_equal(state.P, state.P.T)
    assert np.linalg.eigvalsh(state.P).min() > -1e-12


def test_update_reduces_uncertainty_of_observed_directions(rng) -> None:
    cam = CAMERAS["pinhole"]
    state, _ = build_state(cam, rng)
    pred = predict_measurements(state, cam)
    idx = np.arange(len(pred))
    P0 = state.P.copy()
    ekf_update(state, pred, idx, pred.uv_px, 1.0)
    D = P0 - state.P
    assert np.linalg.eigvalsh(D).min() > -1e-12  # P shrinks in the Loewner order
    np.testing.assert_allclose(state.x[:13], build_state(cam, np.random.default_rng(12345))[0]
                               .x[:13], atol=1e-12)  # zero innovation: no correction


def test_pose_error_jacobian_matches_rotation_vector_of_world_perturbation(rng) -> None:
    q_hat = rng.normal(size=4)
    q_hat *= 0.98 / np.linalg.norm(q_hat)

    def dtheta_w(q: np.ndarray) -> np.ndarray:
        # R = exp([dtheta]x) R_hat  ->  dtheta = log(R R_hat^T)
        return quat_to_rotvec(quat_multiply(q / np.linalg.norm(q),
                                            quat_conjugate(q_hat / np.linalg.norm(q_hat))))

    np.testing.assert_allclose(pose_error_jacobian(q_hat), central_jacobian(dtheta_w, q_hat),
                               atol=1e-8)


def test_pose_covariance_w_of_a_sampled_world_rotation(rng) -> None:
    """Sample small world-frame rotations with known covariance, push them into q, fit P_vv
    from the samples and recover the covariance through pose_covariance_w."""
    q_hat = rotvec_to_quat(np.array([0.3, -1.0, 0.4]))
    C_theta = np.diag([1e-4, 4e-4, 9e-4])
    thetas = rng.multivariate_normal(np.zeros(3), C_theta, size=20000)
    qs = quat_multiply(rotvec_to_quat(thetas), q_hat)
    P_vv = np.eye(13) * 1e-2
    P_vv[3:7, 3:7] = np.cov((qs - q_hat).T)
    P_vv[3:7, :3] = P_vv[:3, 3:7] = 0.0
    x_v = np.r_[np.zeros(3), q_hat, np.zeros(6)]
    C = pose_covariance_w(x_v, P_vv)
    np.testing.assert_allclose(C[:3, :3], 1e-2 * np.eye(3))
    np.testing.assert_allclose(C[3:, 3:], np.cov(thetas.T), rtol=1e-3, atol=1e-7)
    # sanity: the world frame, not the camera frame (R_hat mixes the axes)
    R_hat = quat_to_rotmat(q_hat)
    assert not np.allclose(C[3:, 3:], R_hat.T @ C_theta @ R_hat, rtol=0.05)


def test_a_stale_prediction_is_refused(rng) -> None:
    cam = CAMERAS["pinhole"]
    state, ids = build_state(cam, rng)
    pred = predict_measurements(state, cam)
    state.remove_feature(ids[0])
    with pytest.raises(ValueError, match="stale"):
        ekf_update(state, pred, np.array([1, 2]), pred.uv_px[1:3], 1.0)
