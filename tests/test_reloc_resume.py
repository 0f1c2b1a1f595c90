"""A filter kept through a dark gap resumed at a relocalised pose (``resume_at_pose``):
the camera lands on the relocalised pose with the inflated PnP covariance, the features
keep their means, and the features' own measurements then correct the relocalised pose's
error in the filter's frame."""

from __future__ import annotations

import dataclasses

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.filters.geometry import quat_to_rotmat, rotmat_to_quat, rotvec_to_quat
from monoslam.filters.measurement import predict_measurements
from monoslam.filters.relocalisation import (
    Relocalisation,
    RelocalisationConfig,
    can_resume,
    resume_at_pose,
)
from monoslam.filters.state import CAMERA_DIM, FeatureKind, FilterState
from monoslam.filters.update import ekf_update, pose_covariance_w

CAMERA = CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0)


def _pose(rotvec: np.ndarray, r_w: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_to_rotmat(rotvec_to_quat(np.asarray(rotvec, dtype=np.float64)))
    T[:3, 3] = r_w
    return T


def _kept_filter(rng: np.random.Generator, T_before: np.ndarray, points_w: np.ndarray
                 ) -> FilterState:
    """A filter whose camera was at ``T_before`` when the lights went out, with XYZ
    features at the true (N, 3) points, correlated with the camera (as features created
    from it are), and its velocity from before the gap."""
    x_v = np.r_[T_before[:3, 3], rotmat_to_quat(T_before[:3, :3]), 0.2, 0.0, 0.1,
                0.0, 0.3, 0.0]
    A = rng.normal(size=(CAMERA_DIM, CAMERA_DIM))
    state = FilterState(x_v, 1e-6 * (A @ A.T) + 1e-6 * np.eye(CAMERA_DIM), capacity=200)
    J_v = np.zeros((3, CAMERA_DIM))
    J_v[:, 0:3] = np.eye(3)  # a feature moves with the camera that made it
    for p_w in points_w:
        state.add_feature(FeatureKind.XYZ, p_w, J_v, np.eye(3), (2e-3) ** 2 * np.eye(3))
    return state


def _scene(rng: np.random.Generator, T_w_c: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) points 1.5-3 m in front of ``T_w_c`` over the whole image."""
    uv = np.column_stack([rng.uniform(40, 600, n), rng.uniform(40, 440, n)])
    rays, _ = CAMERA.unproject(uv)
    depth = rng.uniform(1.5, 3.0, n)
    p_c = rays / np.linalg.norm(rays, axis=1, keepdims=True) * depth[:, None]
    return np.asarray(p_c @ T_w_c[:3, :3].T + T_w_c[:3, 3])


def _relocalisation(T_w_c: np.ndarray, sigma_m: float, sigma_rad: float) -> Relocalisation:
    return Relocalisation(T_w_c=T_w_c, pose_sigma_m=sigma_m, pose_sigma_rad=sigma_rad,
                          seeds=(), keyframe_id=0, n_inliers=100)


def test_resume_puts_the_camera_at_the_relocalised_pose(rng: np.random.Generator) -> None:
    T_before = _pose(np.array([0.0, 0.1, 0.0]), np.zeros(3))
    T_now = _pose(np.array([0.05, 0.3, -0.02]), np.array([0.3, -0.05, 0.1]))
    points = _scene(rng, T_now, 30)
    state = _kept_filter(rng, T_before, points)
    y_before = state.x[CAMERA_DIM:].copy()
    config = RelocalisationConfig()
    sigma_m, sigma_rad = 0.004, 0.003
    resume_at_pose(state, _relocalisation(T_now, sigma_m, sigma_rad), config, 0.025, 0.025)

    np.testing.assert_allclose(state.x_v[0:3], T_now[:3, 3], atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(state.x_v[3:7]), T_now[:3, :3], atol=1e-12)
    np.testing.assert_array_equal(state.x_v[7:13], np.zeros(6))  # rest prior after the gap
    np.testing.assert_array_equal(state.x[CAMERA_DIM:], y_before)  # the map is static
    P = state.P
    np.testing.assert_array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > -1e-12
    # the pose's covariance is about the inflated measurement's (the widened prior is
    # 100 times wider: within 1 %)
    C = pose_covariance_w(state.x_v, state.P_vv)
    k = config.resume_sigma_factor
    np.testing.assert_allclose(np.sqrt(np.diag(C)[:3]), k * sigma_m, rtol=1e-2)
    np.testing.assert_allclose(np.sqrt(np.diag(C)[3:]), k * sigma_rad, rtol=1e-2)


def test_the_features_correct_the_relocalised_pose(rng: np.random.Generator) -> None:
    """A relocalised pose 3 cm and 0.8 degrees off (a PnP in a partial view): two frames
    of the features' exact measurements bring the camera within a few millimetres."""
    T_before = _pose(np.array([0.0, 0.0, 0.0]), np.zeros(3))
    T_true = _pose(np.array([0.02, 0.25, 0.0]), np.array([0.25, 0.0, 0.05]))
    points = _scene(rng, T_true, 40)
    state = _kept_filter(rng, T_before, points)
    T_found = T_true @ _pose(np.radians([0.0, 0.8, 0.0]), np.array([-0.03, 0.0, 0.0]))
    error_before = np.linalg.norm(T_found[:3, 3] - T_true[:3, 3])
    resume_at_pose(state, _relocalisation(T_found, 0.006, 0.003), RelocalisationConfig(),
                   0.025, 0.025)
    x_true = state.x.copy()
    x_true[0:3] = T_true[:3, 3]
    x_true[3:7] = rotmat_to_quat(T_true[:3, :3])
    z = predict_measurements(state, CAMERA, x=x_true, with_jacobians=False).uv_px
    z = z + rng.normal(scale=0.3, size=z.shape)
    for _ in range(2):
        pred = predict_measurements(state, CAMERA)
        ekf_update(state, pred, np.arange(len(points)), z, 0.5)
    error_after = np.linalg.norm(state.x_v[0:3] - T_true[:3, 3])
    assert error_after < 0.15 * error_before
    R_err = quat_to_rotmat(state.x_v[3:7]) @ T_true[:3, :3].T
    assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.15


def test_only_a_tight_fit_in_view_of_the_features_resumes(rng: np.random.Generator) -> None:
    config = RelocalisationConfig()
    T = _pose(np.zeros(3), np.zeros(3))
    state = _kept_filter(rng, T, _scene(rng, T, 30))
    tight = dataclasses.replace(_relocalisation(T, 0.01, 0.01), fit_rms_px=0.9)
    assert can_resume(tight, state, CAMERA, config)
    loose = dataclasses.replace(tight, fit_rms_px=config.resume_max_rms_px + 0.5)
    assert not can_resume(loose, state, CAMERA, config)
    assert not can_resume(_relocalisation(T, 0.01, 0.01), state, CAMERA, config)  # no RMS
    # kidnapped: the same fit, the camera turned round, none of the features in view
    away = dataclasses.replace(tight, T_w_c=_pose(np.array([0.0, np.pi, 0.0]), np.zeros(3)))
    assert not can_resume(away, state, CAMERA, config)
