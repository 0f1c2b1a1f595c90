"""A change of world frame applied to the whole EKF (filters/change_of_frame.py): the
Jacobian against central differences, S then S^-1 gives the original state, and the
predicted pixels and innovation covariances do not change (projection is invariant when
the camera and the features move together)."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.change_of_frame import (
    change_state_frame,
    state_change,
    transform_appearance,
    transform_camera,
    transform_inverse_depth,
    transform_pose,
)
from monoslam.filters.geometry import pose_matrix, quat_to_rotmat, rotvec_to_quat
from monoslam.filters.measurement import innovation_covariances, predict_measurements
from monoslam.filters.patches import warp_patch
from monoslam.filters.sim3 import Sim3
from monoslam.filters.state import CAMERA_DIM, FilterState

from tests.numdiff import central_jacobian
from tests.test_measurement import CAMERAS, build_state


def _change(seed: int, scale: float) -> Sim3:
    rng = np.random.default_rng(seed)
    R = quat_to_rotmat(rotvec_to_quat(rng.normal(size=3)))
    return Sim3(scale, R, rng.normal(size=3))


def _with_mean(state: FilterState, x: np.ndarray) -> FilterState:
    other = state.copy()
    other.apply_change_of_coordinates(x, np.eye(state.n))
    return other


@pytest.mark.parametrize("scale", [0.6, 1.0, 1.7])
def test_state_jacobian_matches_central_differences(scale: float, rng) -> None:
    state, _ = build_state(CAMERAS["pinhole"], rng)
    change = _change(1, scale)
    x0, J = state_change(change, state)
    J_num = central_jacobian(lambda x: state_change(change, _with_mean(state, x))[0],
                             np.array(state.x), eps=1e-6)
    np.testing.assert_allclose(J, J_num, atol=1e-6)
    assert x0.shape == (state.n,) and J.shape == (state.n, state.n)


def test_inverse_depth_jacobian_near_the_poles() -> None:
    """Steep rays (phi near +-90 degrees, where the angles are singular) and rho near 0."""
    change = _change(4, 1.3)
    for theta, phi, rho in [(0.3, 1.45, 1e-4), (-2.9, -1.4, 0.5), (3.1, 0.0, 2.0)]:
        y = np.array([0.2, -0.1, 0.4, theta, phi, rho])
        _, J = transform_inverse_depth(change, y)
        J_num = central_jacobian(lambda v: transform_inverse_depth(change, v)[0], y, 1e-7)
        np.testing.assert_allclose(J, J_num, atol=2e-5)


def test_camera_moves_like_a_pose() -> None:
    change = _change(2, 2.0)
    q = rotvec_to_quat(np.array([0.3, -0.2, 0.5]))
    x_v = np.r_[0.1, 0.2, 0.3, q, 0.5, -0.1, 0.2, 0.01, 0.02, -0.03]
    out, _ = transform_camera(change, x_v)
    T = transform_pose(change, pose_matrix(x_v[0:3], x_v[3:7]))
    np.testing.assert_allclose(pose_matrix(out[0:3], out[3:7]), T, atol=1e-12)
    np.testing.assert_allclose(out[7:10], 2.0 * change.R @ x_v[7:10], atol=1e-12)
    np.testing.assert_array_equal(out[10:13], x_v[10:13])  # camera-frame angular velocity


def test_a_change_and_its_inverse_give_the_original_state(rng) -> None:
    state, _ = build_state(CAMERAS["radtan"], rng)
    moved = state.copy()
    change = _change(3, 1.4)
    change_state_frame(change, moved)
    assert not np.allclose(moved.x, state.x)
    change_state_frame(change.inverse(), moved)
    np.testing.assert_allclose(moved.x, state.x, atol=1e-12)
    np.testing.assert_allclose(moved.P, state.P, atol=1e-12)


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_predictions_do_not_change(name: str, rng) -> None:
    cam = CAMERAS[name]
    state, _ = build_state(cam, rng)
    moved = state.copy()
    change_state_frame(_change(5, 0.7), moved)
    before = predict_measurements(state, cam)
    after = predict_measurements(moved, cam)
    np.testing.assert_allclose(after.uv_px, before.uv_px, atol=1e-9)
    np.testing.assert_array_equal(after.visible, before.visible)
    # S = H P H^T + R is invariant too (H' J = H for h(g(x)) = h(x))
    np.testing.assert_allclose(innovation_covariances(moved, after, 1.0),
                               innovation_covariances(state, before, 1.0), rtol=1e-7,
                               atol=1e-9)
    # the camera block is moved, not reset: its covariance is J_v P_vv J_v^T
    _, J_v = transform_camera(_change(5, 0.7), state.x_v)
    np.testing.assert_allclose(moved.P_vv, J_v @ state.P_vv @ J_v.T, atol=1e-12)
    assert moved.n == state.n and moved.feature_ids() == state.feature_ids()
    assert moved.P.shape == (state.n, state.n) and state.n > CAMERA_DIM


def test_a_warped_patch_does_not_change() -> None:
    """The patch plane's normal and reference pose move with the frame: the template
    rendered for the current view is the same."""
    from monoslam.filters.patches import FeatureAppearance

    cam = CAMERAS["pinhole"]
    rng = np.random.default_rng(0)
    reference = rng.uniform(0, 255, size=(31, 31)).astype(np.float32)
    T_ref = pose_matrix(np.zeros(3), rotvec_to_quat(np.array([0.0, 0.1, 0.0])))
    T_cur = pose_matrix(np.array([0.1, 0.02, 0.05]), rotvec_to_quat(np.array([0.05, 0.2, 0.0])))
    ray = np.array([0.05, -0.03, 1.0])
    n_w = T_ref[:3, :3] @ (ray / np.linalg.norm(ray))
    p_w = T_ref[:3, :3] @ (2.0 * ray) + T_ref[:3, 3]
    app = FeatureAppearance(np.zeros((13, 13), np.float32), reference, np.array([340.0, 230.0]),
                            T_ref, n_w, ray / np.linalg.norm(ray), np.eye(3))
    change = _change(6, 1.9)
    moved = transform_appearance(change, app)
    a = warp_patch(reference, app.uv_ref_px, cam, app.T_w_c_ref, T_cur, p_w, app.n_w, 13)
    b = warp_patch(reference, moved.uv_ref_px, cam, moved.T_w_c_ref,
                   transform_pose(change, T_cur), change.apply(p_w), moved.n_w, 13)
    assert a is not None and b is not None
    np.testing.assert_allclose(b[0], a[0], atol=1e-4)
    np.testing.assert_allclose(b[1], a[1], atol=1e-9)


def test_a_bad_frame_change_is_refused() -> None:
    with pytest.raises(ValueError, match="scale"):
        Sim3(0.0, np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="rotation"):
        Sim3(1.0, 2.0 * np.eye(3), np.zeros(3))


class OffersOnce:
    """A map that holds nothing to relocalise against and asks for one change of frame
    after ``at_frame`` processed frames (the relocalisation contract's
    ``take_frame_change``, which the front end calls after every frame; ``observe`` is
    not called while a multi-view start is pending)."""

    def __init__(self, change: Sim3, at_frame: int) -> None:
        self.change: Sim3 | None = change
        self.at_frame = at_frame
        self.processed = 0

    def observe(self, gray: np.ndarray, estimate: object) -> None:
        pass

    def can_relocalise(self) -> bool:
        return False

    def relocalise(self, gray: np.ndarray, timestamp_s: float) -> None:
        return None

    def take_frame_change(self) -> Sim3 | None:
        self.processed += 1
        if self.processed < self.at_frame:
            return None
        change, self.change = self.change, None
        return change


@pytest.fixture(scope="module")
def short_smooth() -> list[tuple[float, np.ndarray]]:
    from monoslam.tools.io.synth import SynthOptions, generate

    seq = generate(SynthOptions(width=320, height=240, frames=70, motion="smooth", seed=3))
    return [(float(t), g) for t, g in seq.frames()], seq.camera


@pytest.mark.parametrize("scale", [1.0, 1.5])
def test_the_front_end_goes_on_in_the_new_frame(short_smooth, scale: float) -> None:
    """A rigid change mid-run: the rest of the run is the original run moved by it (to
    rounding: the filter is equivariant under rotations and translations). With a scale
    the motion and depth priors are not scaled, so the runs differ a little; tracking goes
    on without a re-initialisation."""
    from monoslam.filters.config import FrontendConfig
    from monoslam.filters.estimate import TrackingState
    from monoslam.filters.frontend import Frontend

    frames, camera = short_smooth
    change = Sim3(scale, quat_to_rotmat(rotvec_to_quat(np.array([0.4, -1.0, 0.3]))),
                         np.array([1.0, -2.0, 0.5]))
    plain = Frontend(camera, FrontendConfig())
    ref = [plain.process(g, t, i).T_w_c for i, (t, g) in enumerate(frames)]
    fe = Frontend(camera, FrontendConfig(), relocaliser=OffersOnce(change, 30))
    out = [fe.process(g, t, i) for i, (t, g) in enumerate(frames)]
    assert fe.n_frame_changes == 1 and fe.n_reinitialisations == 0
    assert all(e.state == TrackingState.TRACKING for e in out[30:])
    for i in range(30):
        np.testing.assert_array_equal(out[i].T_w_c, ref[i])
    err = [np.linalg.norm(out[i].T_w_c[:3, 3] - transform_pose(change, ref[i])[:3, 3])
           for i in range(30, len(frames))]
    rot = [np.linalg.norm(out[i].T_w_c[:3, :3] - transform_pose(change, ref[i])[:3, :3])
           for i in range(30, len(frames))]
    if scale == 1.0:
        # measured: 0.6 um after 40 frames (rounding grows through the updates)
        assert max(err) < 1e-5 and max(rot) < 1e-5, (max(err), max(rot))
    else:
        path = sum(np.linalg.norm(ref[i + 1][:3, 3] - ref[i][:3, 3]) for i in range(69))
        # measured: 0.36 mm over a 16 cm path
        assert max(err) < 0.01 * scale * path and max(rot) < 0.01, (max(err), path)
