"""The rolling-shutter measurement model (filters/rolling_shutter.py) against its
definition: the row times of the renderer, the motion model's own step, the pixel of a
point seen by a camera moving during the readout (analytic and rendered), the Jacobians
against central differences, a new feature's round trip, and a global shutter that runs
none of it."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
from monoslam.filters import rolling_shutter
from monoslam.filters.camera import CameraModel
from monoslam.filters.geometry import (
    quat_multiply,
    quat_to_rotmat,
    rotmat_to_quat,
    rotvec_to_quat,
)
from monoslam.filters.inverse_depth import angles_from_direction, init_inverse_depth
from monoslam.filters.measurement import project_features, project_hypotheses
from monoslam.filters.motion import df_dxv, f_cv
from monoslam.tools.io.synth import ROOM, SyntheticSequence, SynthOptions
from monoslam.tools.io.synth_motion import look_at_rotation
from monoslam.tools.io.synth_scene import FacePatch, build_scene
from monoslam.tools.io.synth_sensor import SensorOptions, row_time_offsets_s

from tests.numdiff import central_jacobian

READOUT_S = 0.02
GLOBAL = CameraModel(640, 480, 500.0, 505.0, 319.5, 239.5, "radtan",
                     (-0.27, 0.07, 2e-4, -3e-5))
ROLLING = dataclasses.replace(GLOBAL, rolling_shutter_readout_s=READOUT_S)


def moving_camera() -> np.ndarray:
    """x_v (13,) of a fast hand-held camera: 1.5 m/s, 3.5 rad/s (fast_rotation's peaks),
    a slightly unnormalised quaternion as after an update."""
    q = rotvec_to_quat(np.array([0.2, -0.4, 0.1])) * 1.01
    return np.r_[0.3, -0.2, 0.5, q, 1.0, -0.5, 1.0, 0.8, 3.3, -1.0]


def points_in_view(x_v: np.ndarray, pixels: np.ndarray, depths: np.ndarray) -> np.ndarray:
    """(N, 3) world points at ``depths`` along the (global-shutter) rays of ``pixels``."""
    rays, _ = GLOBAL.unproject(pixels)
    p_c = rays / rays[:, 2:3] * depths[:, None]
    return np.asarray(p_c @ quat_to_rotmat(x_v[3:7]).T + x_v[0:3])


def features(x_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Y (N, 6), is_inverse_depth (N,): XYZ and inverse-depth points all over the image,
    top and bottom rows included."""
    pixels = np.array([[320.0, 240.0], [40.0, 30.0], [600.0, 450.0], [100.0, 420.0],
                       [520.0, 60.0], [330.0, 15.0]])
    depths = np.array([2.0, 1.5, 3.0, 0.9, 4.0, 2.5])
    p_w = points_in_view(x_v, pixels, depths)
    Y = np.zeros((6, 6))
    Y[:3, 0:3] = p_w[:3]
    anchor = x_v[0:3] + np.array([-0.2, 0.05, -0.1])
    d = p_w[3:] - anchor
    theta, phi = angles_from_direction(d)
    Y[3:, 0:3] = anchor
    Y[3:, 3], Y[3:, 4], Y[3:, 5] = theta, phi, 1.0 / np.linalg.norm(d, axis=1)
    return Y, np.array([False, False, False, True, True, True])


def pose_after(x_v: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """(7,) motion.f_cv's pose after t_s[0] s."""
    return f_cv(x_v, float(t_s[0]))[0:7]


def pixel_of(x_v: np.ndarray, inverse_depth: bool, y: np.ndarray) -> np.ndarray:
    """(1, 2) compensated pixel of feature y (6,)."""
    return project_features(x_v, y[None], np.array([inverse_depth]), ROLLING, False)[0]


def new_feature_at(x_v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """(6,) the inverse-depth feature of pixel m (2,) seen from x_v."""
    return init_inverse_depth(x_v, m, ROLLING, 0.5, 0.5)[0]


# ------------------------------------------------------------------ the convention
def test_row_times_are_the_renderers() -> None:
    """Row v is exposed (v - (H - 1) / 2) T / H after the frame's timestamp, the
    renderer's row times (tools/io/synth_sensor.py step 2): the centre line at the
    timestamp, where the ground truth is."""
    rows = np.arange(ROLLING.height, dtype=np.float64)
    np.testing.assert_allclose(rolling_shutter.row_times_s(rows, ROLLING),
                               row_time_offsets_s(ROLLING.height, READOUT_S), atol=1e-15)
    assert rolling_shutter.row_times_s(np.array([239.5]), ROLLING)[0] == 0.0
    # beyond the image its nearest row's time; behind the camera (not finite) 0
    edge = 0.5 * (ROLLING.height - 1) * READOUT_S / ROLLING.height
    np.testing.assert_allclose(
        rolling_shutter.row_times_s(np.array([-50.0, 900.0, np.nan]), ROLLING),
        [-edge, edge, 0.0])


def test_extrapolation_is_the_motion_models_step() -> None:
    """The camera at t is motion.f_cv over t without impulse (forwards and backwards, at
    rest and at speed), with its Jacobian's pose rows, and d/dt by central differences."""
    rng = np.random.default_rng(3)
    x_v = np.stack([moving_camera(), moving_camera() * np.r_[np.ones(10), 1e-7, 0, 0]])
    x_v = np.concatenate([x_v, x_v + rng.normal(0, 0.3, x_v.shape)])
    t = np.array([0.009, -0.004, -0.0091, 0.3])
    r_w, q, dpose_dxv, dpose_dt = rolling_shutter.extrapolate_cameras(x_v, t, True)
    for i in range(len(t)):
        ref = f_cv(x_v[i], float(t[i]))
        np.testing.assert_allclose(r_w[i], ref[0:3], atol=1e-15)
        np.testing.assert_allclose(q[i], ref[3:7], atol=1e-15)
        np.testing.assert_allclose(dpose_dxv[i], df_dxv(x_v[i], float(t[i]))[0:7], atol=1e-14)
        num = central_jacobian(functools.partial(pose_after, x_v[i]), t[i:i + 1])
        np.testing.assert_allclose(dpose_dt[i], num[:, 0], atol=1e-8)


# ------------------------------------------------------------------ the definition
def true_pixel(pose_at: object, p_w: np.ndarray, camera: CameraModel,
               readout_s: float) -> np.ndarray:
    """The pixel where a rolling-shutter camera sees ``p_w`` (3,), by the renderer's
    definition: each row r is exposed by the camera at its time t_r
    (``row_time_offsets_s``); the point is in the row r where its projection from the
    camera at t_r falls on r (found among all rows, then between the two rows that
    bracket it, by linear interpolation of the projection's offset from the row)."""
    rows = np.arange(camera.height, dtype=np.float64)
    t_rows = row_time_offsets_s(camera.height, readout_s)
    R, r = pose_at(t_rows)  # type: ignore[operator]
    p_c = np.einsum("nji,nj->ni", R, p_w[None] - r)
    uv, _ = camera.project(p_c)
    offset = uv[:, 1] - rows
    k = int(np.flatnonzero(np.diff(np.sign(offset)) != 0)[0])
    w = offset[k] / (offset[k] - offset[k + 1])
    return np.asarray((1.0 - w) * uv[k] + w * uv[k + 1])


def accelerating_camera(x_v: np.ndarray, accel: np.ndarray, alpha: np.ndarray) -> object:
    """pose_at(t) -> (R (N, 3, 3), r (N, 3)) of a camera with the state's pose and
    velocities at t = 0 and constant accelerations: r + v t + a t^2 / 2,
    q x q(omega t + alpha t^2 / 2)."""
    def pose_at(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t)[:, None]
        rot = rotvec_to_quat(x_v[10:13] * t + 0.5 * alpha * t**2)
        q = quat_multiply(np.broadcast_to(x_v[3:7], rot.shape), rot)
        return quat_to_rotmat(q), x_v[0:3] + x_v[7:10] * t + 0.5 * accel * t**2
    return pose_at


@pytest.mark.parametrize("accelerating", [False, True])
def test_the_compensated_pixel_is_the_rolling_shutter_pixel(accelerating: bool) -> None:
    """Points seen by a camera moving during the readout (1.5 m/s, 3.5 rad/s): the
    compensated prediction is where the rolling shutter sees them, to the model's own
    error: none at constant velocity (but the fixed point's residual), and second order
    in the readout under acceleration (halving the readout quarters it), while the
    global-shutter prediction is off by the motion during the row's time offset (first
    order: halving the readout halves it)."""
    x_v = moving_camera()
    Y, is_id = features(x_v)
    accel, alpha = ((np.array([8.0, -5.0, 3.0]), np.array([40.0, -30.0, 20.0]))
                    if accelerating else (np.zeros(3), np.zeros(3)))
    pose_at = accelerating_camera(x_v, accel, alpha)
    p_w = Y[:, 0:3].copy()
    p_w[is_id] += (np.stack([np.cos(Y[is_id, 4]) * np.sin(Y[is_id, 3]), -np.sin(Y[is_id, 4]),
                             np.cos(Y[is_id, 4]) * np.cos(Y[is_id, 3])], axis=1)
                   / Y[is_id, 5:6])
    errors = {}
    for readout in (READOUT_S, READOUT_S / 2):
        camera = dataclasses.replace(GLOBAL, rolling_shutter_readout_s=readout)
        truth = np.stack([true_pixel(pose_at, p, camera, readout) for p in p_w])
        compensated = project_features(x_v, Y, is_id, camera, False)[0]
        uncompensated = project_features(x_v, Y, is_id, GLOBAL, False)[0]
        errors[readout] = (np.linalg.norm(compensated - truth, axis=1),
                           np.linalg.norm(uncompensated - truth, axis=1))
    # the first point is on the centre line, seen at the timestamp by both
    comp, uncomp = (e[1:] for e in errors[READOUT_S])
    comp_half, uncomp_half = (e[1:] for e in errors[READOUT_S / 2])
    # measured: the global-shutter error 13-20 px, halving to within 2 %
    assert uncomp.min() > 5.0
    np.testing.assert_allclose(uncomp / uncomp_half, 2.0, rtol=0.1)
    if accelerating:  # measured: 0.5-1.1 px (40 rad/s^2), quartering to within 3 %
        assert comp.max() < 0.1 * uncomp.min()
        np.testing.assert_allclose(comp / comp_half, 4.0, rtol=0.15)
    else:  # measured: below 2e-4 px (the fixed point's residual and the row interpolation)
        assert comp.max() < 2e-3


class PanningCamera:
    """A camera 3 m from the wall y = max, sliding along -x and up and panning and
    tilting at constant velocity: R(t) = R0 exp([omega_c] t) (the filter's model)."""

    START = np.array([0.3, float(ROOM.max_w[1]) - 3.0, 1.5])
    V_W = np.array([-2.0, 0.0, 0.6])
    OMEGA_C = np.array([0.4, -1.5, 0.0])

    def __init__(self) -> None:
        self.R0 = look_at_rotation(self.START[None], (self.START + [0.0, 1.0, 0.0])[None])[0]

    def state(self, t_s: float) -> np.ndarray:
        """x_v (13,) at t_s."""
        T = self.poses(np.array([t_s]))[0]
        return np.r_[T[:3, 3], rotmat_to_quat(T[:3, :3]), self.V_W, self.OMEGA_C]

    def poses(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = self.R0 @ quat_to_rotmat(rotvec_to_quat(np.outer(t, self.OMEGA_C)))
        T[:, :3, 3] = self.START + np.outer(t, self.V_W)
        return T


def test_rendered_rolling_shutter_edge_is_where_the_compensated_model_puts_it() -> None:
    """``monoslam synth`` renders a dark | bright vertical edge (world x = 0) through a
    30 ms rolling shutter while the camera slides and pans: points of the edge predicted
    with the camera's readout land on the edge's rendered column in their row; with a
    global shutter they miss it by the skew."""
    readout_ms = 30.0
    opts = SynthOptions(width=160, height=120, frames=4, fps=10.0, objects=False,
                        sensor=SensorOptions(readout_ms=readout_ms))
    texture = np.full((200, 200), 40, dtype=np.uint8)
    texture[:, 100:] = 200  # the edge at u = 1 m of the decal: world x = 0
    wall_y = float(ROOM.max_w[1])
    decal = FacePatch(np.array([-1.0, wall_y, 2.5]), np.array([1.0, 0.0, 0.0]),
                      np.array([0.0, 0.0, -1.0]), 2.0, 2.0)
    scene = build_scene(np.random.default_rng(0), ROOM, [], [(decal, 3, texture)], 100.0,
                        photos=[np.full((64, 64), 128, dtype=np.uint8)])
    motion = PanningCamera()
    seq = SyntheticSequence(opts, opts.camera(), motion, scene, None)  # type: ignore[arg-type]
    assert seq.camera.rolling_shutter_readout_s == pytest.approx(readout_ms / 1000.0)
    k = 1
    image = seq.render(k).astype(np.float64)
    x_v = motion.state(float(seq.stamps_s[k]))
    edge_w = np.stack([np.zeros(9), np.full(9, wall_y), np.linspace(0.7, 2.3, 9)], axis=1)
    Y = np.c_[edge_w, np.zeros((9, 3))]
    is_id = np.zeros(9, dtype=bool)
    errors, rows = {}, np.zeros(9)
    for name, camera in (("rolling", seq.camera),
                         ("global", dataclasses.replace(seq.camera,
                                                        rolling_shutter_readout_s=0.0))):
        uv = project_features(x_v, Y, is_id, camera, False)[0]
        measured = np.array([edge_column(image, u, v) for u, v in uv])
        errors[name], rows = np.abs(uv[:, 0] - measured), uv[:, 1]
    far = np.abs(rows - 0.5 * (seq.camera.height - 1)) > 20.0
    assert far.sum() >= 4
    # measured: rolling below 0.03 px; global 1.7-2.9 px beyond 20 rows off the centre
    assert errors["rolling"].max() < 0.1
    assert errors["global"][far].min() > 1.0


def edge_column(image: np.ndarray, u_px: float, v_px: float, half_px: int = 8) -> float:
    """The dark-to-bright edge's column at (fractional) row ``v_px`` near ``u_px``: the
    gradient-weighted centroid of each of the two rows that bracket v, interpolated."""
    cols = []
    r0 = int(np.floor(v_px))
    c0 = round(u_px) - half_px
    for r in (r0, r0 + 1):
        g = np.diff(image[r, c0:c0 + 2 * half_px + 1])
        u = c0 + np.arange(g.size) + 0.5  # a difference sits between two pixel centres
        cols.append(float((g * u).sum() / g.sum()))
    w = v_px - r0
    return (1.0 - w) * cols[0] + w * cols[1]


# ------------------------------------------------------------------ Jacobians
def test_jacobians_match_central_differences() -> None:
    """dh/dx_v (velocity columns included: they are not zero) and dh/dy of the
    compensated prediction, XYZ and inverse depth, all over a distorted image."""
    x_v = moving_camera()
    Y, is_id = features(x_v)
    _, visible, _, dh_dxv, dh_dy = project_features(x_v, Y, is_id, ROLLING)
    assert visible.all()
    num_v = central_jacobian(lambda x: project_features(x, Y, is_id, ROLLING, False)[0],
                             x_v).reshape(6, 2, 13)
    scale = np.abs(num_v).max()
    np.testing.assert_allclose(dh_dxv, num_v, atol=2e-6 * scale)
    # off the centre line the pixels move with the velocities (px per m/s, per rad/s)
    assert np.abs(dh_dxv[1:, :, 7:13]).max(axis=(1, 2)).min() > 1.0
    for i in range(6):
        num_y = central_jacobian(functools.partial(pixel_of, x_v, bool(is_id[i])), Y[i])
        size = 6 if is_id[i] else 3
        np.testing.assert_allclose(dh_dy[i, :, :size], num_y[:, :size],
                                   atol=2e-6 * np.abs(num_y).max())
    # the global-shutter Jacobian is not the rolling one
    dh_global = project_features(x_v, Y, is_id, GLOBAL)[3]
    assert not np.allclose(dh_global, dh_dxv, atol=0.01 * scale)
    assert np.all(dh_global[:, :, 7:13] == 0.0)


def test_hypotheses_are_predicted_by_the_same_model() -> None:
    """1-point RANSAC's hypotheses (H states at once) get the pixels of the prediction
    at each state."""
    x_v = moving_camera()
    Y, is_id = features(x_v)
    states = np.stack([x_v, x_v + np.r_[np.zeros(7), 0.5, 0.0, 0.0, 0.0, -1.0, 0.0]])
    uv, visible = project_hypotheses(states, np.stack([Y, Y]), is_id, ROLLING)
    for h in range(2):
        ref = project_features(states[h], Y, is_id, ROLLING, False)
        np.testing.assert_array_equal(uv[h], ref[0])
        np.testing.assert_array_equal(visible[h], ref[1])


# ------------------------------------------------------------------ new features
def test_a_new_feature_is_predicted_back_at_its_pixel() -> None:
    """init_inverse_depth anchors a new feature at the camera of its row's time, so the
    prediction from the same state puts it back at its pixel (at any depth); its
    Jacobians match central differences."""
    x_v = moving_camera()
    for uv in ([40.0, 20.0], [600.0, 470.0], [320.0, 240.0]):
        uv_px = np.array(uv)
        y, dy_dxv, dy_dm, _ = init_inverse_depth(x_v, uv_px, ROLLING, 0.5, 0.5)
        for rho in (0.5, 2.0):
            back = project_features(x_v, np.r_[y[:5], rho][None], np.array([True]),
                                    ROLLING, False)[0][0]
            # the fixed point's residual: measured 5e-4 px at 0.5 m
            np.testing.assert_allclose(back, uv_px, atol=2e-3)
        num_v = central_jacobian(functools.partial(new_feature_at, m=uv_px), x_v)
        np.testing.assert_allclose(dy_dxv, num_v, atol=1e-7)
        num_m = central_jacobian(functools.partial(new_feature_at, x_v), uv_px)
        np.testing.assert_allclose(dy_dm[:, 0:2], num_m, atol=1e-7)
    # a global shutter anchors it at the camera
    y = init_inverse_depth(x_v, np.array([40.0, 20.0]), GLOBAL, 0.5, 0.5)[0]
    np.testing.assert_array_equal(y[0:3], x_v[0:3])


# ------------------------------------------------------------------ a global shutter
def test_a_global_shutter_runs_none_of_it(monkeypatch: pytest.MonkeyPatch) -> None:
    """With no readout declared nothing of the rolling-shutter model runs: the
    predictions, hypotheses and new features are those of the global-shutter code
    (a front end on a rendered sequence never reaches rolling_shutter)."""
    from monoslam.filters.config import FrontendConfig
    from monoslam.filters.frontend import Frontend
    from monoslam.tools.io.synth import generate

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("rolling_shutter ran with a global shutter")

    for name in ("extrapolate_cameras", "solve_row_times", "row_times_s"):
        monkeypatch.setattr(rolling_shutter, name, refuse)
    seq = generate(SynthOptions(width=160, height=120, frames=8, seed=2))
    assert seq.camera.rolling_shutter_readout_s == 0.0
    front = Frontend(seq.camera, FrontendConfig(), seed=0)
    for i, (t, gray) in enumerate(seq.frames()):
        front.process(gray, t, i)
    assert front.state is not None and len(front.state.feature_id_array()) > 0
