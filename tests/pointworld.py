"""A seeded synthetic point world for filter tests: 3D points, a camera trajectory, and
pixel measurements with perfect data association (the point index is the match).

No images: this exercises the estimator alone. Frames follow monoslam conventions:
camera z forward, x right, y down; ``q_wc`` (w, x, y, z) maps camera to world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.filters.geometry import (
    quat_conjugate,
    quat_multiply,
    quat_to_rotmat,
    quat_to_rotvec,
    rotvec_to_quat,
)
from monoslam.filters.motion import f_cv

WIDE_CAMERA = CameraModel(640, 480, 320.0, 320.0, 319.5, 239.5)


@dataclass(frozen=True)
class Trajectory:
    """Ground-truth camera states, (T, 13) rows of (r_w, q_wc, v_w, omega_c), at t = k dt."""

    x_v: np.ndarray
    dt_s: float

    def __len__(self) -> int:
        return int(self.x_v.shape[0])

    @property
    def r_w(self) -> np.ndarray:
        return self.x_v[:, 0:3]

    @property
    def q_wc(self) -> np.ndarray:
        return self.x_v[:, 3:7]


def cv_trajectory(
    rng: np.random.Generator,
    x_v0: np.ndarray,
    n_frames: int,
    dt_s: float,
    sigma_a_mps2: float,
    sigma_alpha_radps2: float,
) -> Trajectory:
    """A trajectory drawn from the constant-velocity model itself: impulses
    V ~ N(0, (sigma_a dt)^2 I), Omega ~ N(0, (sigma_alpha dt)^2 I) each step (the
    filter's process model is then exact, which the consistency test relies on)."""
    xs = np.empty((n_frames, 13))
    xs[0] = x_v0
    for k in range(1, n_frames):
        n = np.r_[rng.normal(scale=sigma_a_mps2 * dt_s, size=3),
                  rng.normal(scale=sigma_alpha_radps2 * dt_s, size=3)]
        x = f_cv(xs[k - 1], dt_s, n)
        x[3:7] /= np.linalg.norm(x[3:7])
        xs[k] = x
    return Trajectory(xs, dt_s)


def smooth_trajectory(n_frames: int, dt_s: float, amplitude_m: float = 0.5,
                      yaw_amplitude_rad: float = 0.15) -> Trajectory:
    """A hand-held-like smooth sweep: sideways sinusoid, some height and forward motion,
    yaw and pitch oscillations. Velocities from the analytic derivatives."""
    t = np.arange(n_frames) * dt_s
    w = 2 * np.pi / max(t[-1], 1e-9) if n_frames > 1 else 1.0
    r = np.stack([amplitude_m * np.sin(w * t), 0.2 * amplitude_m * np.sin(2 * w * t),
                  0.3 * amplitude_m * (1 - np.cos(w * t))], axis=1)
    v = np.stack([amplitude_m * w * np.cos(w * t),
                  0.4 * amplitude_m * w * np.cos(2 * w * t),
                  0.3 * amplitude_m * w * np.sin(w * t)], axis=1)
    rotvec = np.stack([0.3 * yaw_amplitude_rad * np.sin(2 * w * t),
                       yaw_amplitude_rad * np.sin(w * t), np.zeros_like(t)], axis=1)
    q = rotvec_to_quat(rotvec)
    xs = np.zeros((n_frames, 13))
    xs[:, 0:3], xs[:, 3:7], xs[:, 7:10] = r, q, v
    # omega_c from consecutive orientations: q_{k+1} = q_k x q(omega dt)
    for k in range(n_frames - 1):
        dq = quat_multiply(quat_conjugate(q[k]), q[k + 1])
        xs[k, 10:13] = quat_to_rotvec(dq) / dt_s
    if n_frames > 1:
        xs[-1, 10:13] = xs[-2, 10:13]
    return Trajectory(xs, dt_s)


def points_in_box(rng: np.random.Generator, n: int, low: tuple[float, float, float] = (-3, -2, 2),
                  high: tuple[float, float, float] = (3, 2, 6)) -> np.ndarray:
    """(n, 3) points uniform in a world box (in front of a camera at the origin)."""
    return rng.uniform(low, high, size=(n, 3))


def points_on_shell(rng: np.random.Generator, n: int, r_min_m: float = 2.0,
                    r_max_m: float = 6.0) -> np.ndarray:
    """(n, 3) points in a spherical shell around the origin (visible from any heading)."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * rng.uniform(r_min_m, r_max_m, size=(n, 1))


def project_points(points_w: np.ndarray, x_v: np.ndarray,
                   camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free pixels (K, 2) of all points from camera state x_v, and a (K,) mask of
    those in front of the camera and inside the image."""
    R = quat_to_rotmat(x_v[3:7])
    p_c = (points_w - x_v[0:3]) @ R
    uv, _ = camera.project(p_c)
    ok = (p_c[:, 2] > 0.1) & camera.in_image(uv, margin=1.0)
    return uv, ok


def observe(points_w: np.ndarray, x_v: np.ndarray, camera: CameraModel, sigma_px: float,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Visible point indices (M,) and their pixels (M, 2) with N(0, sigma_px^2) noise."""
    uv, ok = project_points(points_w, x_v, camera)
    idx = np.flatnonzero(ok)
    z = uv[idx] + (rng.normal(scale=sigma_px, size=(idx.size, 2)) if sigma_px > 0 else 0.0)
    return idx, z


def pose_error(x_v_est: np.ndarray, x_v_true: np.ndarray) -> np.ndarray:
    """(6,) error (delta_r_w, delta_theta_w) of an estimate, the convention of
    ``pose_covariance_w``: R_true = exp([dtheta]x) R_est."""
    dq = quat_multiply(x_v_true[3:7], quat_conjugate(x_v_est[3:7] / np.linalg.norm(x_v_est[3:7])))
    return np.r_[x_v_true[0:3] - x_v_est[0:3], quat_to_rotvec(dq)]


def points_in_view(rng: np.random.Generator, n: int, x_v: np.ndarray, camera: CameraModel,
                   depth_min_m: float, depth_max_m: float,
                   uniform_in_inverse_depth: bool = True, margin_px: float = 20.0) -> np.ndarray:
    """(n, 3) world points seen by the camera at x_v at random pixels, depths in
    [depth_min_m, depth_max_m] drawn uniform in inverse depth (the prior the default
    FeatureInitConfig assumes) or uniform in depth."""
    uv = rng.uniform([margin_px, margin_px],
                     [camera.width - 1 - margin_px, camera.height - 1 - margin_px], size=(n, 2))
    rays, _ = camera.unproject(uv)
    if uniform_in_inverse_depth:
        depth = 1.0 / rng.uniform(1.0 / depth_max_m, 1.0 / depth_min_m, size=n)
    else:
        depth = rng.uniform(depth_min_m, depth_max_m, size=n)
    p_c = rays / np.linalg.norm(rays, axis=1, keepdims=True) * depth[:, None]
    return np.asarray(p_c @ quat_to_rotmat(x_v[3:7]).T + x_v[0:3])
