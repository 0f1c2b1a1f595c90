"""The EKF core on a synthetic point world with perfect data association.

(a) noise-free measurements, map at truth: the estimate follows the true trajectory;
(b) noisy pixels and a trajectory drawn from the motion model: camera NEES is consistent;
(c) inverse-depth initialisation from single pixels: map and trajectory converge (scale
    fixed by a few known features, as from Davison's known target).
"""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.camera import CameraModel
from monoslam.filters.inverse_depth import (
    FeatureInitConfig,
    init_inverse_depth,
    inverse_depth_to_xyz,
    linearity_index,
)
from monoslam.filters.measurement import predict_measurements
from monoslam.filters.motion import MotionConfig, predict
from monoslam.filters.particles import DepthParticles
from monoslam.filters.state import FeatureKind, FilterState
from monoslam.filters.update import ekf_update, pose_covariance_w
from threadpoolctl import threadpool_limits

from tests.pointworld import (
    WIDE_CAMERA,
    Trajectory,
    cv_trajectory,
    observe,
    points_in_box,
    points_in_view,
    points_on_shell,
    pose_error,
    smooth_trajectory,
)


@pytest.fixture(autouse=True)
def _one_blas_thread():
    """OpenBLAS threads made a dense 613x613 EKF update 20 ms instead of 5.4 ms
    single-threaded on a 2-core machine: one BLAS thread."""
    with threadpool_limits(1):
        yield


def chi2_quantile(p: float, dof: int) -> float:
    """Wilson-Hilferty approximation of the chi2 quantile (good to <1% for dof > 30)."""
    # inverse normal by bisection on erf, to keep the tests free of scipy
    from math import erf, sqrt

    lo, hi = -10.0, 10.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if 0.5 * (1 + erf(mid / sqrt(2))) < p:
            lo = mid
        else:
            hi = mid
    z = 0.5 * (lo + hi)
    k = float(dof)
    return k * (1 - 2 / (9 * k) + z * sqrt(2 / (9 * k))) ** 3


class PointWorldFilter:
    """A minimal front end over the EKF core: point index = data association."""

    def __init__(self, x_v0: np.ndarray, P_vv0: np.ndarray, camera: CameraModel,
                 motion: MotionConfig, sigma_px: float) -> None:
        self.state = FilterState(x_v0, P_vv0, capacity=64)
        self.camera = camera
        self.motion = motion
        self.sigma_px = sigma_px
        self.feature_of_point: dict[int, int] = {}

    def add_xyz(self, point: int, p_w: np.ndarray, P_pp: np.ndarray) -> None:
        self.feature_of_point[point] = self.state.add_feature_with_covariance(
            FeatureKind.XYZ, p_w, P_pp)

    def add_inverse_depth(self, point: int, uv_px: np.ndarray, rho0: float,
                          sigma_rho: float) -> None:
        y, J_v, J_m, R_m = init_inverse_depth(self.state.x_v, uv_px, self.camera, rho0,
                                              sigma_rho, self.sigma_px)
        self.feature_of_point[point] = self.state.add_feature(
            FeatureKind.INVERSE_DEPTH, y, J_v, J_m, R_m)

    def step(self, dt_s: float, points: np.ndarray, z_px: np.ndarray) -> int:
        """Predict, then update with the measured points that are in the map and predicted
        in view. Returns the number of measurements used."""
        predict(self.state, dt_s, self.motion)
        known = np.array([p in self.feature_of_point for p in points], dtype=bool)
        if not known.any():
            return 0
        ids = [self.feature_of_point[int(p)] for p in points[known]]
        pred = predict_measurements(self.state, self.camera, ids)
        use = np.flatnonzero(pred.visible)
        ekf_update(self.state, pred, use, z_px[known][use], self.sigma_px)
        return int(use.size)

    def convert_linear_features(self, threshold: float) -> int:
        """Inverse depth -> XYZ where the linearity index is below ``threshold``."""
        converted = 0
        r_w = self.state.x_v[0:3]
        for fid in self.state.feature_ids():
            slot = self.state.slot(fid)  # fresh: a conversion shifts the later slots
            if slot.kind is not FeatureKind.INVERSE_DEPTH:
                continue
            y = self.state.x[slot.sl]
            if y[5] <= 0:
                continue
            P_yy = self.state.P[slot.sl, slot.sl]
            if linearity_index(y, P_yy, r_w) < threshold:
                p_w, J = inverse_depth_to_xyz(y)
                self.state.reparametrise(slot.feature_id, FeatureKind.XYZ, p_w, J)
                converted += 1
        return converted

    def point_estimate(self, point: int) -> np.ndarray:
        slot = self.state.slot(self.feature_of_point[point])
        y = self.state.x[slot.sl]
        if slot.kind is FeatureKind.XYZ:
            return y.copy()
        return inverse_depth_to_xyz(y)[0]


def test_noise_free_measurements_track_the_true_trajectory() -> None:
    rng = np.random.default_rng(1)
    truth = smooth_trajectory(120, 1 / 30)
    points = points_in_box(rng, 60)
    P_vv0 = np.diag([1e-8] * 7 + [1e-4] * 6)
    ekf = PointWorldFilter(truth.x_v[0], P_vv0, WIDE_CAMERA, MotionConfig(2.0, 2.0), 0.5)
    for i, p in enumerate(points):
        ekf.add_xyz(i, p, 1e-6 * np.eye(3))
    errors = []
    for k in range(1, len(truth)):
        idx, z = observe(points, truth.x_v[k], WIDE_CAMERA, 0.0, rng)
        assert ekf.step(truth.dt_s, idx, z) >= 20
        errors.append(pose_error(ekf.state.x_v, truth.x_v[k]))
    e = np.array(errors)
    # the motion model's error is corrected every frame: sub-millimetre, ~0.1 mrad
    assert np.abs(e[10:, :3]).max() < 1e-3
    assert np.abs(e[10:, 3:]).max() < 3e-4
    assert np.abs(e[-1, :3]).max() < 3e-4


def _nees_run(seed: int, n_frames: int, motion: MotionConfig) -> np.ndarray:
    """Per-frame camera-pose NEES (6 dof) of one run with consistent noise everywhere."""
    rng = np.random.default_rng(seed)
    x_v0 = np.r_[np.zeros(3), 1.0, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.1, 0.0]
    truth = cv_trajectory(rng, x_v0, n_frames, 1 / 30, motion.sigma_a_mps2,
                          motion.sigma_alpha_radps2)
    points = points_on_shell(rng, 150)
    sigma_map_m, sigma_px = 0.02, 1.0
    # filter starts at the true camera state; tiny pose/velocity covariance (known start)
    P_vv0 = np.diag([1e-10] * 7 + [1e-10] * 6)
    ekf = PointWorldFilter(x_v0, P_vv0, WIDE_CAMERA, motion, sigma_px)
    for i, p in enumerate(points):
        # map estimates drawn from their stated covariance (a consistent prior)
        ekf.add_xyz(i, p + rng.normal(scale=sigma_map_m, size=3), sigma_map_m**2 * np.eye(3))
    nees = np.empty(n_frames - 1)
    for k in range(1, n_frames):
        idx, z = observe(points, truth.x_v[k], WIDE_CAMERA, sigma_px, rng)
        assert ekf.step(truth.dt_s, idx, z) >= 10
        e = pose_error(ekf.state.x_v, truth.x_v[k])
        C = pose_covariance_w(ekf.state.x_v, ekf.state.P_vv)
        nees[k - 1] = e @ np.linalg.solve(C, e)
    return nees


def test_camera_nees_is_consistent_with_noisy_pixels() -> None:
    """Bar-Shalom's test: over N Monte Carlo runs the run-averaged NEES at each frame is
    chi2(6N)/N; its mean over frames must lie in the two-sided 95% interval. (The time
    average has a smaller spread than one frame's, so this interval is conservative.)"""
    motion = MotionConfig(sigma_a_mps2=0.5, sigma_alpha_radps2=0.5)
    runs = 8
    nees = np.array([_nees_run(100 + s, 80, motion) for s in range(runs)])
    mean_nees = float(nees.mean())
    lo = chi2_quantile(0.025, 6 * runs) / runs
    hi = chi2_quantile(0.975, 6 * runs) / runs
    assert lo < mean_nees < hi, (lo, mean_nees, hi)


def _inverse_depth_run(seed: int, n_anchors: int, n_frames: int = 240):
    """Targetless-style run: every point enters the map as an inverse-depth feature from
    one noisy pixel with the default prior (rho0 = 1, sigma_rho = 0.5 per m); ``n_anchors``
    points are instead known (a target) and fix the scale. The scene has depths
    0.5-5 m drawn uniform in inverse depth, the range that prior describes.
    Returns the filter, the true points, the truth and the per-frame pose errors."""
    rng = np.random.default_rng(seed)
    cfg = FeatureInitConfig()
    truth = smooth_trajectory(n_frames, 1 / 30, amplitude_m=0.5, yaw_amplitude_rad=0.1)
    points = points_in_view(rng, 80, truth.x_v[0], WIDE_CAMERA, 0.5, 5.0)
    sigma_px = 1.0
    x_v0 = truth.x_v[0].copy()
    x_v0[7:13] = 0.0  # velocity unknown at start: 0 +- 0.5 m/s, 0.5 rad/s
    P_vv0 = np.diag([1e-10] * 7 + [0.5**2] * 6)
    ekf = PointWorldFilter(x_v0, P_vv0, WIDE_CAMERA, MotionConfig(2.0, 2.0), sigma_px)
    idx0, _ = observe(points, truth.x_v[0], WIDE_CAMERA, sigma_px, rng)
    for i in idx0[:n_anchors]:
        ekf.add_xyz(int(i), points[i], 1e-6 * np.eye(3))
    n_converted = 0
    errors = []
    for k in range(n_frames):
        idx, z = observe(points, truth.x_v[k], WIDE_CAMERA, sigma_px, rng)
        if k > 0:
            ekf.step(truth.dt_s, idx, z)
            errors.append(pose_error(ekf.state.x_v, truth.x_v[k]))
        for i, uv in zip(idx, z):
            if int(i) not in ekf.feature_of_point:
                ekf.add_inverse_depth(int(i), uv, cfg.rho0_inv_m, cfg.sigma_rho_inv_m)
        n_converted += ekf.convert_linear_features(cfg.linearity_threshold)
    return ekf, points, truth, np.array(errors), n_converted


def test_inverse_depth_initialisation_converges_with_known_scale() -> None:
    ekf, points, truth, e, n_converted = _inverse_depth_run(seed=7, n_anchors=4)
    last = e[-60:]
    assert np.sqrt((last[:, :3] ** 2).sum(axis=1).mean()) < 0.01  # m, path length ~4 m
    assert np.abs(last[:, 3:]).max() < 0.01  # rad
    est = np.array([ekf.point_estimate(i) for i in ekf.feature_of_point])
    true = points[list(ekf.feature_of_point)]
    depth = np.linalg.norm(true - truth.r_w[-1], axis=1)
    rel = np.linalg.norm(est - true, axis=1) / depth
    assert np.median(rel) < 0.01 and np.percentile(rel, 90) < 0.03
    # metric scale from the target: least-squares scale of the map about the first camera
    a, b = est - truth.r_w[0], true - truth.r_w[0]
    assert abs(float((a * b).sum() / (b * b).sum()) - 1.0) < 0.01
    # the linearity index turned most of the map into XYZ points (Civera 2008)
    assert n_converted > 0.5 * (len(ekf.feature_of_point) - 4)
    # 240 predictions, updates, additions and conversions later P is still exactly
    # symmetric and positive semi-definite to rounding
    P = ekf.state.P
    assert np.array_equal(P, P.T)
    eig = np.linalg.eigvalsh(P)
    assert eig.min() > -1e-12 * eig.max()


def test_inverse_depth_without_a_target_converges_up_to_scale() -> None:
    """No known feature: the scale comes from the depth prior and the motion model, so the
    map and the trajectory are compared after fitting one scale about the first camera."""
    ekf, points, truth, _, _ = _inverse_depth_run(seed=8, n_anchors=0, n_frames=180)
    ids = list(ekf.feature_of_point)
    est = np.array([ekf.point_estimate(i) for i in ids]) - truth.r_w[0]
    true = points[ids] - truth.r_w[0]
    s = float((est * true).sum() / (true * true).sum())
    assert 0.3 < s < 3.0  # the prior fixes the scale only roughly
    rel = np.linalg.norm(est / s - true, axis=1) / np.linalg.norm(true, axis=1)
    assert np.median(rel) < 0.02
    cam = (ekf.state.x_v[0:3] - truth.r_w[0]) / s
    assert np.linalg.norm(cam - (truth.r_w[-1] - truth.r_w[0])) < 0.02


def test_delayed_initialisation_by_depth_particles_builds_the_map() -> None:
    """Davison's delayed initialisation in the loop: new points wait as depth particles
    (not in the state) until their depth spread is small, then enter as XYZ features; a
    known target (four features) carries the camera meanwhile."""
    rng = np.random.default_rng(11)
    cfg = FeatureInitConfig(method="particles", particles_converged_std_ratio=0.1)
    truth = smooth_trajectory(150, 1 / 30, amplitude_m=0.5, yaw_amplitude_rad=0.1)
    points = points_in_view(rng, 40, truth.x_v[0], WIDE_CAMERA, 0.5, 5.0)
    sigma_px = 1.0
    x_v0 = truth.x_v[0].copy()
    x_v0[7:13] = 0.0
    P_vv0 = np.diag([1e-10] * 7 + [0.5**2] * 6)
    ekf = PointWorldFilter(x_v0, P_vv0, WIDE_CAMERA, MotionConfig(2.0, 2.0), sigma_px)
    idx0, _ = observe(points, truth.x_v[0], WIDE_CAMERA, sigma_px, rng)
    for i in idx0[:4]:
        ekf.add_xyz(int(i), points[i], 1e-6 * np.eye(3))
    partial: dict[int, DepthParticles] = {}
    dropped: set[int] = set()
    for k in range(len(truth)):
        idx, z = observe(points, truth.x_v[k], WIDE_CAMERA, sigma_px, rng)
        if k > 0:
            ekf.step(truth.dt_s, idx, z)
        state = ekf.state
        seen = dict(zip(idx.tolist(), z))
        for i, parts in list(partial.items()):
            parts.update(state.x_v, state.P_vv, WIDE_CAMERA, seen.get(i), sigma_px)
            if parts.converged and i in seen:
                ekf.feature_of_point[i] = state.add_feature(
                    FeatureKind.XYZ, *parts.to_xyz_feature(state.x_v, seen[i], WIDE_CAMERA,
                                                           sigma_px))
                del partial[i]
            elif parts.expired:
                dropped.add(i)
                del partial[i]
        for i, uv in seen.items():
            if i not in ekf.feature_of_point and i not in partial and i not in dropped:
                partial[i] = DepthParticles(state.x_v, state.P_vv, uv, WIDE_CAMERA, cfg, rng,
                                            sigma_px)
    promoted = [i for i in ekf.feature_of_point if i not in idx0[:4]]
    assert len(promoted) >= 0.8 * (len(points) - 4), (len(promoted), len(dropped))
    est = np.array([ekf.point_estimate(i) for i in promoted])
    rel = np.linalg.norm(est - points[promoted], axis=1) / np.linalg.norm(
        points[promoted] - truth.r_w[-1], axis=1)
    # seeds 11-15 measured: median 0.10-0.15 %, p90 <= 0.32 %, camera <= 2 mm, 2.5 mrad
    assert np.median(rel) < 0.005 and np.percentile(rel, 90) < 0.01
    e = pose_error(ekf.state.x_v, truth.x_v[-1])
    assert np.linalg.norm(e[:3]) < 0.005 and np.linalg.norm(e[3:]) < 0.005


def test_trajectory_helpers_are_consistent() -> None:
    traj: Trajectory = smooth_trajectory(30, 0.1)
    # omega_c integrates the orientations: one CV step from frame k lands on frame k+1
    from monoslam.filters.geometry import quat_multiply, rotvec_to_quat

    for k in range(29):
        q_next = quat_multiply(traj.q_wc[k], rotvec_to_quat(traj.x_v[k, 10:13] * 0.1))
        np.testing.assert_allclose(pose_error(np.r_[traj.r_w[k + 1], q_next, np.zeros(6)],
                                              traj.x_v[k + 1])[3:], 0, atol=1e-12)
