"""Rolling shutter: when each image row was exposed, and the camera pose at that time.

A camera with ``CameraModel.rolling_shutter_readout_s`` = T > 0 exposes its H rows one
after another. Row v (a pixel row of the image the filter is given, distortion included,
0 = top) is exposed at

    t(v) = (v - (H - 1) / 2) * T / H        relative to the frame's timestamp,

so the frame's timestamp is the exposure of the image's centre line, and the filter's
camera state x_v is the camera at that time. This is how ``monoslam synth`` renders a
rolling shutter (``tools/io/synth_sensor.py``, step 2: row r at
t0 + r T / H, t0 = t_k - (H - 1) / 2 T / H, ground truth at the centre line).

A point observed on row v was seen by the camera at t(v): its pose extrapolated from x_v
by the motion model's own constant-velocity step over t (``motion.f_cv`` without
impulse, Davison et al. 2007 sec. 3.3; for t < 0 the same step backwards):

    r(t) = r + v_w t,        q(t) = q x q(omega_c t).

This is the first-order rolling-shutter model of Hedborg et al. 2012 (CVPR, constant
velocity over the readout) and Li and Mourikis 2013 (ICRA, "Vision-aided inertial
navigation for resource-constrained systems": the pose at the row's time from the
state's velocities): the predicted pixel is h(x_v(t), y). Extrapolating the pose rather
than adding t dh/dx_v x_dot to the global-shutter pixel is the same to first order in T,
costs no Jacobian where a prediction needs none (1-point RANSAC's hypotheses), and its
Jacobian is the exact derivative of what is predicted by the chain rule through the
same projection; the Taylor form's exact Jacobian needs second derivatives of h.

The row a point lands on depends on the time and the time on the row: the prediction is
the fixed point v = h_v(x_v(t(v)), y) (:func:`solve_row_times`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numba import njit

from .camera import CameraModel

# below this |1 - dt/dv * dh_v/dt| the row of a point would move nearly as fast as the
# shutter (over 3/4 of the image height per readout time): the fixed point is then not
# unique and the row's time is held at its first estimate (no implicit term)
_MIN_SHUTTER_GAIN = 0.25


def seconds_per_row(camera: CameraModel) -> float:
    """T / H, s per image row (0 for a global shutter)."""
    return camera.rolling_shutter_readout_s / camera.height


def row_times_s(v_px: np.ndarray, camera: CameraModel) -> np.ndarray:
    """(N,) exposure time t(v) of image rows ``v_px`` (N,) relative to the frame's
    timestamp, s (module docstring), clipped to the exposed rows' range
    [-(H - 1) / 2, (H - 1) / 2] T / H; non-finite rows (points behind the camera) 0."""
    k = seconds_per_row(camera)
    half = 0.5 * (camera.height - 1)
    v = np.asarray(v_px, dtype=np.float64)
    t = np.clip((v - half) * k, -half * k, half * k)
    return np.asarray(np.where(np.isfinite(t), t, 0.0))


def solve_row_times(rows_at: Callable[[np.ndarray], np.ndarray], v0_px: np.ndarray,
                    camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """The exposure times t (N,) of N points with t = t(v(t)) (module docstring), where
    ``rows_at(t)`` (N,) -> (N,) is each point's predicted row with the camera at t and
    ``v0_px`` (N,) the rows at t = 0.

    One secant step: t1 = t(v0); the row's rate s = (v(t1) - v0) / t1 (the image's
    vertical velocity); t = t1 / (1 - k s), k = T / H, the root of the linearised
    equation t = k (v0 + s t - (H - 1) / 2). It leaves a residual of order
    k * (image acceleration) * t^2, far below a pixel (tests/test_rolling_shutter.py).

    Returns:
        t (N,) s, and free (N,) bool: t is the interior fixed point (not clipped to the
        image's rows nor held where the gain 1 - k s is below ``_MIN_SHUTTER_GAIN``), so
        its derivative is the implicit one (:func:`implicit_time_gradient`).
    """
    k = seconds_per_row(camera)
    half = 0.5 * (camera.height - 1)
    v0 = np.asarray(v0_px, dtype=np.float64)
    t1 = row_times_s(v0, camera)
    v1 = np.asarray(rows_at(t1), dtype=np.float64)
    moved = (t1 != 0.0) & np.isfinite(v1)
    rate = np.where(moved, (v1 - v0) / np.where(moved, t1, 1.0), 0.0)
    gain = 1.0 - k * rate
    solvable = np.isfinite(v0) & (gain > _MIN_SHUTTER_GAIN)
    t_root = np.where(solvable, (v0 - half) * k / np.where(solvable, gain, 1.0), t1)
    free = solvable & (np.abs(t_root) < half * k)
    # outside the image's rows its nearest exposed row's time; t1 where not solvable
    t = np.where(solvable, np.clip(t_root, -half * k, half * k), t1)
    return np.asarray(t), np.asarray(free)


def implicit_time_gradient(dv_dx: np.ndarray, dv_dt: np.ndarray, free: np.ndarray,
                           camera: CameraModel) -> np.ndarray:
    """(N, D) derivative of the row times t (N,) of :func:`solve_row_times` with respect
    to D parameters: t = k (v(x, t) - (H - 1) / 2) gives dt/dx = k dv/dx / (1 - k dv/dt)
    (implicit function theorem); zero where t is not ``free``.

    Args:
        dv_dx: (N, D) the row's partial derivatives with the time held.
        dv_dt: (N,) the row's rate with the parameters held, px/s.
        free: (N,) bool from :func:`solve_row_times`.
    """
    k = seconds_per_row(camera)
    gain = 1.0 - k * np.asarray(dv_dt, dtype=np.float64)
    ok = free & (gain > _MIN_SHUTTER_GAIN)
    scale = np.where(ok, k / np.where(ok, gain, 1.0), 0.0)
    return np.asarray(scale[:, None] * dv_dx)


def extrapolate_cameras(x_v: np.ndarray, t_s: np.ndarray, with_jacobians: bool
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The poses of N cameras ``x_v`` (N, 13) moved on by ``t_s`` (N,) seconds with
    their own velocities (module docstring; ``motion.f_cv`` rows 0:7 without impulse).

    Returns:
        r_w (N, 3), q_wc (N, 4) (not normalised: |q(t)| = |q|), and with Jacobians
        dpose_dxv (N, 7, 13) = d(r, q)(t) / dx_v (``motion.df_dxv`` rows 0:7) and
        dpose_dt (N, 7) = d(r, q)(t) / dt; without them those two have no rows.
    """
    x_v = np.ascontiguousarray(x_v, dtype=np.float64).reshape(-1, 13)
    t_s = np.ascontiguousarray(t_s, dtype=np.float64).reshape(x_v.shape[0])
    n = x_v.shape[0]
    pose = np.empty((n, 7))
    m = n if with_jacobians else 0
    dpose_dxv = np.zeros((m, 7, 13))
    dpose_dt = np.empty((m, 7))
    _extrapolation_kernel(x_v, t_s, pose, dpose_dxv, dpose_dt)
    return pose[:, 0:3], pose[:, 3:7], dpose_dxv, dpose_dt


@njit(cache=True, nogil=True)
def _extrapolation_kernel(x_v: np.ndarray, t_s: np.ndarray, pose: np.ndarray,
                          dpose_dxv: np.ndarray, dpose_dt: np.ndarray) -> None:
    """pose[i] (7,) = (r + v t, q x dq), dq = q(theta), theta = omega t, the rotation
    vector quaternion (``geometry.rotvec_to_quat``); when ``dpose_dxv`` has rows, also
    dpose_dxv[i] (7, 13) = [[I, 0, t I, 0], [0, R(dq), 0, L(q) D(theta) t]] and
    dpose_dt[i] (7,) = (v, L(q) D(theta) omega), with R(.), L(.) the right and left
    multiplication matrices and D = d q(theta) / d theta (``geometry.quat_right_matrix``,
    ``quat_left_matrix``, ``drotvec_quat_dtheta``; ``motion.df_dxv`` writes the same)."""
    with_jacobians = dpose_dxv.shape[0] > 0
    D = np.empty((4, 3))
    for i in range(x_v.shape[0]):
        t = t_s[i]
        w0, x0, y0, z0 = x_v[i, 3], x_v[i, 4], x_v[i, 5], x_v[i, 6]
        th0, th1, th2 = x_v[i, 10] * t, x_v[i, 11] * t, x_v[i, 12] * t
        a = np.sqrt(th0 * th0 + th1 * th1 + th2 * th2)
        # rotvec_to_quat: sin(a/2)/a -> 1/2 - a^2/48 as a -> 0
        sk = 0.5 - a * a / 48.0 if a < 1e-8 else np.sin(0.5 * a) / a
        dw, dx, dy, dz = np.cos(0.5 * a), th0 * sk, th1 * sk, th2 * sk
        for j in range(3):
            pose[i, j] = x_v[i, j] + x_v[i, 7 + j] * t
        # q x dq (geometry.quat_multiply)
        pose[i, 3] = w0 * dw - x0 * dx - y0 * dy - z0 * dz
        pose[i, 4] = w0 * dx + x0 * dw + y0 * dz - z0 * dy
        pose[i, 5] = w0 * dy - x0 * dz + y0 * dw + z0 * dx
        pose[i, 6] = w0 * dz + x0 * dy - y0 * dx + z0 * dw
        if not with_jacobians:
            continue
        # drotvec_quat_dtheta, with its series below a = 1e-3
        if a < 1e-3:
            s = 0.5 - a * a / 48.0 + a**4 / 3840.0
            c = -1.0 / 24.0 + a * a / 960.0
        else:
            s = np.sin(0.5 * a) / a
            c = (0.5 * a * np.cos(0.5 * a) - np.sin(0.5 * a)) / a**3
        th = (th0, th1, th2)
        for j in range(3):
            D[0, j] = -0.5 * s * th[j]
            for r in range(3):
                D[1 + r, j] = (s if r == j else 0.0) + c * th[r] * th[j]
        L = ((w0, -x0, -y0, -z0), (x0, w0, -z0, y0), (y0, z0, w0, -x0), (z0, -y0, x0, w0))
        Rm = ((dw, -dx, -dy, -dz), (dx, dw, dz, -dy), (dy, -dz, dw, dx), (dz, dy, -dx, dw))
        for j in range(3):
            dpose_dxv[i, j, j] = 1.0
            dpose_dxv[i, j, 7 + j] = t
            dpose_dt[i, j] = x_v[i, 7 + j]
        for r in range(4):
            for c4 in range(4):
                dpose_dxv[i, 3 + r, 3 + c4] = Rm[r][c4]
            rate = 0.0
            for j in range(3):
                ld = (L[r][0] * D[0, j] + L[r][1] * D[1, j] + L[r][2] * D[2, j]
                      + L[r][3] * D[3, j])
                dpose_dxv[i, 3 + r, 10 + j] = ld * t
                rate += ld * x_v[i, 10 + j]
            dpose_dt[i, 3 + r] = rate


def compile_kernels() -> None:
    """Load (or compile) this module's numba kernel now, on a tiny input."""
    x_v = np.zeros((1, 13))
    x_v[0, 3] = 1.0
    for m in (1, 0):  # with and without Jacobians
        _extrapolation_kernel(x_v, np.zeros(1), np.empty((1, 7)), np.zeros((m, 7, 13)),
                              np.empty((m, 7)))
