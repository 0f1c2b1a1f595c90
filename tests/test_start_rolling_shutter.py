"""The multi-view start with a rolling-shutter camera (monoslam.filters.start_rolling_shutter).

Points in front of a camera that turns at about 1 rad/s and moves at 0.3 m/s at constant
velocity are seen through a 20 ms rolling shutter: each observation is the projection by
the camera at its own row's time (solved as a fixed point, as the renderer exposes rows).
The correction with the true poses must move them onto the global-shutter projections,
and the reconstruction from the tracks must be far closer to the truth with the
correction than without it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from monoslam.filters.camera import CameraModel
from monoslam.filters.geometry import quat_to_rotmat, rotvec_to_quat
from monoslam.filters.multiview_start import MultiViewStart, MultiViewStartConfig, reconstruct
from monoslam.filters.start_rolling_shutter import corrected_pixels, view_velocities

from tests.test_multiview_start import scene_points

ROLLING = CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5, "radtan",
                      (-0.25, 0.07, 0.001, -0.0015), rolling_shutter_readout_s=0.02)
GLOBAL = dataclasses.replace(ROLLING, rolling_shutter_readout_s=0.0)
OMEGA_C = np.array([0.3, 1.0, 0.1])  # rad/s, constant in the camera frame
# the first view's orientation: with it the world-frame rate R0 omega_c differs from the
# camera-frame one, so a velocity in the wrong frame shows
R0 = quat_to_rotmat(rotvec_to_quat(np.array([0.2, -0.3, 0.1])))
V_W = np.array([0.3, 0.05, 0.1])  # m/s
FPS = 30.0
N_VIEWS = 12


def pose_at(t_s: np.ndarray) -> np.ndarray:
    """(N, 4, 4) T_w_c of the constant-velocity path at times (N,) s."""
    t_s = np.atleast_1d(t_s)
    T = np.tile(np.eye(4), (t_s.size, 1, 1))
    T[:, :3, :3] = R0 @ quat_to_rotmat(rotvec_to_quat(OMEGA_C[None] * t_s[:, None]))
    T[:, :3, 3] = V_W[None] * t_s[:, None]
    return T


def project_at(T_w_c: np.ndarray, points_w: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of points (N, 3), each by its own camera (N, 4, 4) T_w_c."""
    p_c = np.einsum("nji,nj->ni", T_w_c[:, :3, :3], points_w - T_w_c[:, :3, 3])
    return np.asarray(GLOBAL.project(p_c)[0])


def observe() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rolling-shutter pixels (F, K, 2), global-shutter pixels (F, K, 2) and view times."""
    points = scene_points(np.random.default_rng(0), 300) @ R0.T  # in front of view 0
    times = np.arange(N_VIEWS) / FPS
    row_s = ROLLING.rolling_shutter_readout_s / ROLLING.height
    rolling = np.empty((N_VIEWS, points.shape[0], 2))
    still = np.empty_like(rolling)
    for k, t_k in enumerate(times):
        still[k] = project_at(pose_at(np.full(points.shape[0], t_k)), points)
        uv = still[k]
        for _ in range(8):  # the row's time and the row: a fixed point
            t_row = t_k + (uv[:, 1] - 0.5 * (ROLLING.height - 1)) * row_s
            uv = project_at(pose_at(t_row), points)
        rolling[k] = uv
    inside = np.all((rolling > 20) & (rolling < [620, 460]), axis=(0, 2))
    return rolling[:, inside], still[:, inside], times


def test_velocities_of_a_constant_velocity_path_are_exact() -> None:
    times = np.arange(N_VIEWS) / FPS
    v_w, omega_c = view_velocities(pose_at(times), times)
    np.testing.assert_allclose(v_w, np.broadcast_to(V_W, v_w.shape), atol=1e-12)
    np.testing.assert_allclose(omega_c, np.broadcast_to(OMEGA_C, omega_c.shape), atol=1e-9)
    assert np.linalg.norm(R0 @ OMEGA_C - OMEGA_C) > 0.1  # the frames differ
    with pytest.raises(ValueError, match="increase"):
        view_velocities(pose_at(times), np.zeros(N_VIEWS))


def test_correction_with_the_true_poses_gives_the_global_shutter_pixels() -> None:
    rolling, still, times = observe()
    shift = np.linalg.norm(rolling - still, axis=2)
    assert np.median(shift) > 2.0  # the effect is there
    err = np.linalg.norm(corrected_pixels(rolling, pose_at(times), times, ROLLING) - still,
                         axis=2)
    # first order in the readout: what is left is the row time's own error
    assert np.median(err) < 0.05 and np.percentile(err, 99) < 0.3
    # a global shutter is left alone
    np.testing.assert_array_equal(corrected_pixels(rolling, pose_at(times), times, GLOBAL),
                                  rolling)


def _errors(start: MultiViewStart, times: np.ndarray) -> tuple[float, float]:
    """Largest rotation error (deg) over the views, and the angle (deg) between the
    estimated and true direction of the last view's centre (the scale is free)."""
    truth = np.linalg.inv(pose_at(times[:1])) @ pose_at(times)  # the first view's world
    cos = (np.einsum("kij,kij->k", start.T_w_c[:, :3, :3], truth[:, :3, :3]) - 1.0) / 2.0
    rot_deg = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max())
    a, b = start.T_w_c[-1, :3, 3], truth[-1, :3, 3]
    dir_deg = float(np.degrees(np.arccos(a @ b / np.linalg.norm(a) / np.linalg.norm(b))))
    return rot_deg, dir_deg


def test_the_corrected_start_is_close_to_the_truth_and_the_uncorrected_one_is_not() -> None:
    rolling, _, times = observe()
    labels = np.arange(N_VIEWS)
    config = MultiViewStartConfig()
    corrected = reconstruct(rolling, times, labels, ROLLING, config, 1.0)
    ignored = reconstruct(rolling, times, labels, GLOBAL, config, 1.0)
    assert isinstance(corrected, MultiViewStart) and isinstance(ignored, MultiViewStart)
    rot_c, dir_c = _errors(corrected, times)
    rot_i, dir_i = _errors(ignored, times)
    assert rot_c < 0.01 and dir_c < 0.2
    assert rot_i > 10 * rot_c and dir_i > 10 * dir_c
    # the patches are cut where the features are: the tracked pixels, not the corrected
    np.testing.assert_array_equal(corrected.uv_px, rolling[-1, corrected.track_index])
