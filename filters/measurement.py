"""Measurement model of XYZ and inverse-depth points, with analytic Jacobians.

The chain (one Jacobian per link)::

    x_v, y  --(world -> camera)-->  h_c (3)  --CameraModel.project (pinhole, distortion, K)-->  uv

XYZ point (Davison 2007 sec. 3.5):       h_c = R_wc^T (p_w - r_w)
Inverse-depth point (Civera 2008):       h_c = R_wc^T (rho (p0 - r_w) + m(theta, phi)),
    m(theta, phi) = (cos phi sin theta, -sin phi, cos phi cos theta)

The inverse-depth form is the point direction scaled by rho, so it stays finite for points
at infinity (rho -> 0); projection is scale invariant. R_wc is built from the *normalised*
quaternion, so h depends on the rotation only; the quaternion Jacobian therefore carries the
normalisation Jacobian (I - q q^T)/|q| (zero along q itself).

With a rolling shutter (``CameraModel.rolling_shutter``) each point is seen from the camera
at its row's exposure time t, the pose extrapolated by the state's velocities
(``rolling_shutter``): h = h(x_v(t), y) at the fixed point t = t(h_v), and the Jacobians
include the velocity columns (v_w through r(t), omega_c through q(t)) and the row's
dependence of t (implicit function theorem). With a global shutter none of this runs.

Everything is vectorised over the N predicted features: no per-feature Python loop (the
state's slot and noise-ratio lookups aside).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from . import rolling_shutter
from .camera import CameraModel
from .geometry import quat_normalise_jacobian, quat_to_rotmat
from .state import CAMERA_DIM, FilterState

_EMPTY = np.zeros((0,))


def direction_from_angles(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """(N, 3) unit ray m(theta, phi) of Civera 2008 (azimuth theta about world y,
    elevation phi; theta = phi = 0 is +z)."""
    cp = np.cos(phi)
    return np.stack([cp * np.sin(theta), -np.sin(phi), cp * np.cos(theta)], axis=-1)


def ddirection_dangles(theta: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """dm/dtheta, dm/dphi, each (N, 3)."""
    ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    dm_dtheta = np.stack([cp * ct, np.zeros_like(ct), -cp * st], axis=-1)
    dm_dphi = np.stack([-sp * st, -cp, -sp * ct], axis=-1)
    return dm_dtheta, dm_dphi


def drotate_dq(q: np.ndarray, v: np.ndarray, transpose: bool) -> np.ndarray:
    """Jacobian (N, 3, 4) of R(q/|q|) v (or R(q/|q|)^T v when ``transpose``) wrt q.

    For a unit q = (w, u), R v = (w^2 - u.u) v + 2 u (u.v) + 2 w u x v, hence
    d/dw = 2 (w v + u x v),  d/du = 2 ((u.v) I + u v^T - v u^T - w [v]x);
    R^T v is the same with u -> -u (the conjugate). The result is multiplied by the
    normalisation Jacobian so that it is the derivative of the normalised map.

    Args:
        q: (4,) quaternion wxyz (any norm). v: (N, 3) vectors.
    """
    qn = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    w, u = qn[0], qn[1:].copy()
    sign = -1.0 if transpose else 1.0
    u = sign * u
    v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
    N = v.shape[0]
    J = np.empty((N, 3, 4))
    J[:, :, 0] = 2.0 * (w * v + np.cross(u, v))
    uv_dot = v @ u
    Ju = np.empty((N, 3, 3))
    Ju[:] = (2.0 * uv_dot)[:, None, None] * np.eye(3)
    Ju += 2.0 * (u[None, :, None] * v[:, None, :] - v[:, :, None] * u[None, None, :])
    # -2 w [v]x
    Ju[:, 0, 1] += 2.0 * w * v[:, 2]
    Ju[:, 0, 2] -= 2.0 * w * v[:, 1]
    Ju[:, 1, 0] -= 2.0 * w * v[:, 2]
    Ju[:, 1, 2] += 2.0 * w * v[:, 0]
    Ju[:, 2, 0] += 2.0 * w * v[:, 1]
    Ju[:, 2, 1] -= 2.0 * w * v[:, 0]
    J[:, :, 1:] = sign * Ju
    return J @ quat_normalise_jacobian(q)


@dataclass
class MeasurementPrediction:
    """Predicted pixels of N features and their Jacobians.

    Attributes:
        feature_ids: (N,) int.
        uv_px: (N, 2) predicted pixels (distorted, through the CameraModel).
        dh_dxv: (N, 2, 13); empty (0,) when predicted without Jacobians.
        dh_dy: (N, 2, 6); columns 3:6 are zero for XYZ features; empty without Jacobians.
        visible: (N,) bool: in front of the camera and inside the image.
        p_c: (N, 3) point (or, for inverse depth, rho-scaled direction) in the camera frame.
        starts: (N,) int, start of each feature's slice in the state it was predicted from.
        sizes: (N,) int, 3 or 6.
        noise_ratio: (N,) each feature's pixel noise std over the frame-wide sigma_px
            (``FilterState.pixel_noise_ratios``): R_i = (sigma_px * noise_ratio_i)^2 I.
    """

    feature_ids: np.ndarray
    uv_px: np.ndarray
    dh_dxv: np.ndarray
    dh_dy: np.ndarray
    visible: np.ndarray
    p_c: np.ndarray
    starts: np.ndarray
    sizes: np.ndarray
    noise_ratio: np.ndarray

    def __len__(self) -> int:
        return int(self.feature_ids.shape[0])

    def subset(self, idx: np.ndarray) -> MeasurementPrediction:
        """The rows ``idx`` of this prediction."""
        has_j = self.dh_dxv.ndim == 3
        return MeasurementPrediction(
            self.feature_ids[idx], self.uv_px[idx],
            self.dh_dxv[idx] if has_j else self.dh_dxv,
            self.dh_dy[idx] if has_j else self.dh_dy,
            self.visible[idx], self.p_c[idx], self.starts[idx], self.sizes[idx],
            self.noise_ratio[idx],
        )

    def pixel_variances(self, sigma_px: float, idx: np.ndarray | None = None) -> np.ndarray:
        """(M,) the measurement noise variance (sigma_px * noise_ratio)^2 of the rows
        ``idx`` (all when None), px^2."""
        ratio = self.noise_ratio if idx is None else self.noise_ratio[idx]
        # sigma^2 first, as a Python float: exactly sigma_px**2 where the ratio is 1
        return np.asarray(sigma_px**2 * ratio**2)


def feature_columns(starts: np.ndarray, n: int) -> np.ndarray:
    """(N, 6) state indices of each feature's 6-wide column window, clipped to n - 1.
    Columns beyond an XYZ feature's 3 meet zero Jacobian columns, so reading a neighbour's
    (or a clipped) entry there is harmless and keeps the gathers rectangular."""
    return np.minimum(starts[:, None] + np.arange(6)[None, :], n - 1)


def _visible(p_c: np.ndarray, uv: np.ndarray, camera: CameraModel,
             margin_px: float) -> np.ndarray:
    """(N,) in front (for inverse depth: the rho-scaled direction, valid for rho -> 0)
    and in view, of (N, 3) camera-frame points at (N, 2) pixels."""
    return np.asarray((p_c[:, 2] > 1e-9 * np.linalg.norm(p_c, axis=1))
                      & camera.in_image(uv, margin_px))


def project_hypotheses(x_v: np.ndarray, Y: np.ndarray, is_inverse_depth: np.ndarray,
                       camera: CameraModel, margin_px: float = 0.0
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of the same C features under H alternative states (1-point RANSAC's
    hypotheses): cameras ``x_v`` (H, 13), features ``Y`` (H, C, 6). The model of
    :func:`project_features` without Jacobians (the same compiled chain per hypothesis),
    batched over H. Returns uv_px (H, C, 2) and visible (H, C)."""
    x_v = np.ascontiguousarray(x_v, dtype=np.float64).reshape(-1, CAMERA_DIM)
    H, C = Y.shape[0], Y.shape[1]
    Y = np.ascontiguousarray(Y, dtype=np.float64).reshape(H, C, 6)
    is_id = np.ascontiguousarray(is_inverse_depth, dtype=np.bool_).reshape(C)
    R = np.ascontiguousarray(quat_to_rotmat(x_v[:, 3:7]))
    p_c = np.empty((H, C, 3))
    _hypotheses_kernel(x_v, R, Y, is_id, p_c)
    flat = p_c.reshape(H * C, 3)
    uv, _ = camera.project(flat)
    if camera.rolling_shutter:  # from the global-shutter rows (module docstring)
        uv, flat, _, _ = _project_rolling(np.repeat(x_v, C, axis=0), Y.reshape(H * C, 6),
                                          np.tile(is_id, H), camera, False, uv[:, 1])
    return uv.reshape(H, C, 2), _visible(flat, uv, camera, margin_px).reshape(H, C)


def project_features(
    x_v: np.ndarray,
    Y: np.ndarray,
    is_inverse_depth: np.ndarray,
    camera: CameraModel,
    with_jacobians: bool = True,
    margin_px: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The measurement model on plain arrays (no state): features ``Y`` (N, 6) (XYZ rows
    use columns 0:3) seen from camera ``x_v`` (13,).

    The chain up to the camera frame and its Jacobians is one compiled loop over the
    features (:func:`_camera_chain_kernel`), the projection the camera model's, and the
    chain rule duv/dpc dpc/d(x_v, y) a second loop (:func:`_pixel_jacobians_kernel`): as
    array operations they were some fifty small numpy calls per prediction. The sums are
    those of the array form in another order (equal to rounding;
    ``tests/test_measurement_kernels.py`` keeps the array form as the reference).

    With a rolling shutter (module docstring) p_c is the point in the camera at its
    row's exposure time.

    Returns:
        uv_px (N, 2), visible (N,), p_c (N, 3), dh_dxv (N, 2, 13), dh_dy (N, 2, 6);
        the Jacobians are empty (0,) arrays when ``with_jacobians`` is False.
    """
    # a writable copy: a read-only view (state.x) would be another numba signature
    x_v = np.array(x_v, dtype=np.float64).reshape(CAMERA_DIM)
    Y = np.ascontiguousarray(Y, dtype=np.float64).reshape(-1, 6)
    N = Y.shape[0]
    is_id = np.ascontiguousarray(is_inverse_depth, dtype=np.bool_).reshape(N)
    # with a rolling shutter, the global-shutter rows without Jacobians first
    jacobians_here = with_jacobians and not camera.rolling_shutter
    q = x_v[3:7]
    R = quat_to_rotmat(q)
    # drotate_dq's (w, u) with u -> -u (R^T v), and the normalisation Jacobian of q
    qn = q / np.linalg.norm(q)
    p_c = np.empty((N, 3))
    dpc_dxv = np.empty((N, 3, 7)) if jacobians_here else np.empty((0, 3, 7))
    dpc_dy = np.empty((N, 3, 6)) if jacobians_here else np.empty((0, 3, 6))
    _camera_chain_kernel(x_v, R, qn, quat_normalise_jacobian(q), Y, is_id, jacobians_here,
                         p_c, dpc_dxv, dpc_dy)
    uv, duv_dpc = camera.project(p_c)
    if camera.rolling_shutter:
        uv, p_c, dh_dxv, dh_dy = _project_rolling(np.repeat(x_v[None], N, axis=0), Y, is_id,
                                                  camera, with_jacobians, uv[:, 1])
        return uv, _visible(p_c, uv, camera, margin_px), p_c, dh_dxv, dh_dy
    visible = _visible(p_c, uv, camera, margin_px)
    if not with_jacobians:
        return uv, visible, p_c, _EMPTY, _EMPTY
    dh_dxv = np.zeros((N, 2, CAMERA_DIM))
    dh_dy = np.empty((N, 2, 6))
    _pixel_jacobians_kernel(np.ascontiguousarray(duv_dpc), dpc_dxv, dpc_dy, dh_dxv, dh_dy)
    return uv, visible, p_c, dh_dxv, dh_dy


def _project_rolling(x_v: np.ndarray, Y: np.ndarray, is_id: np.ndarray, camera: CameraModel,
                     with_jacobians: bool, v0_px: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixels of M points ``Y`` (M, 6) (``is_id`` (M,)), each seen by its own camera
    ``x_v`` (M, 13) at its row's exposure time (``rolling_shutter.solve_row_times``: from
    the rows ``v0_px`` (M,) at t = 0, the global shutter's, the rows at a first estimate,
    then the prediction at the fixed point).

    Returns:
        uv_px (M, 2), p_c (M, 3), dh_dxv (M, 2, 13), dh_dy (M, 2, 6) (the Jacobians
        empty (0,) without ``with_jacobians``): dh/dx = dh/dx|_t + dh/dt dt/dx.
    """
    t_s, free = rolling_shutter.solve_row_times(
        lambda t: _project_at_times(x_v, t, Y, is_id, camera, False)[0][:, 1], v0_px, camera)
    uv, p_c, dh_dxv, dh_dy, duv_dt = _project_at_times(x_v, t_s, Y, is_id, camera,
                                                       with_jacobians)
    if with_jacobians:
        dt_dxv = rolling_shutter.implicit_time_gradient(dh_dxv[:, 1], duv_dt[:, 1], free,
                                                        camera)
        dt_dy = rolling_shutter.implicit_time_gradient(dh_dy[:, 1], duv_dt[:, 1], free, camera)
        dh_dxv = dh_dxv + duv_dt[:, :, None] * dt_dxv[:, None, :]
        dh_dy = dh_dy + duv_dt[:, :, None] * dt_dy[:, None, :]
    return uv, p_c, dh_dxv, dh_dy


def _project_at_times(x_v: np.ndarray, t_s: np.ndarray, Y: np.ndarray, is_id: np.ndarray,
                      camera: CameraModel, with_jacobians: bool
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixels of M points ``Y`` (M, 6) seen by cameras ``x_v`` (M, 13) moved on by
    ``t_s`` (M,) s (``rolling_shutter.extrapolate_cameras``), by the compiled chain of
    :func:`project_features` per point.

    Returns:
        uv_px (M, 2), p_c (M, 3), and with Jacobians (else empty (0,)) dh_dxv (M, 2, 13)
        and dh_dy (M, 2, 6) with t held, and duv_dt (M, 2), the pixels' rate, px/s.
    """
    r_w, q, dpose_dxv, dpose_dt = rolling_shutter.extrapolate_cameras(x_v, t_s,
                                                                      with_jacobians)
    M = x_v.shape[0]
    m = M if with_jacobians else 0
    qn, Nq = np.empty((m, 4)), np.empty((m, 4, 4))
    if with_jacobians:
        norm = np.linalg.norm(q, axis=1)
        qn = q / norm[:, None]
        # quat_normalise_jacobian per point: (I - qn qn^T) / |q|
        Nq = (np.eye(4)[None] - qn[:, :, None] * qn[:, None, :]) / norm[:, None, None]
    p_c = np.empty((M, 3))
    dpc_dxv, dpc_dy = np.empty((m, 3, 7)), np.empty((m, 3, 6))
    _posed_chain_kernel(np.ascontiguousarray(r_w), np.ascontiguousarray(quat_to_rotmat(q)),
                        qn, Nq, Y, is_id, p_c, dpc_dxv, dpc_dy)
    uv, duv_dpc = camera.project(p_c)
    if not with_jacobians:
        return uv, p_c, _EMPTY, _EMPTY, _EMPTY
    dh_pose = np.zeros((M, 2, CAMERA_DIM))
    dh_dy = np.empty((M, 2, 6))
    _pixel_jacobians_kernel(np.ascontiguousarray(duv_dpc), dpc_dxv, dpc_dy, dh_pose, dh_dy)
    dh_dpose = dh_pose[:, :, 0:7]
    dh_dxv = np.einsum("mrk,mkc->mrc", dh_dpose, dpose_dxv)
    duv_dt = np.einsum("mrk,mk->mr", dh_dpose, dpose_dt)
    return uv, p_c, dh_dxv, dh_dy, duv_dt


@njit(cache=True, nogil=True)
def _posed_chain_kernel(r_w: np.ndarray, R: np.ndarray, qn: np.ndarray, Nq: np.ndarray,
                        Y: np.ndarray, is_id: np.ndarray, p_c: np.ndarray,
                        dpc_dxv: np.ndarray, dpc_dy: np.ndarray) -> None:
    """:func:`_camera_chain_kernel` for M points each with its own camera: position
    r_w[i] (3,), R[i] (3, 3), qn[i] (4,), Nq[i] (4, 4); with Jacobians when ``dpc_dxv``
    (M, 3, 7) and ``dpc_dy`` (M, 3, 6) have rows (else (0, 3, 7), (0, 3, 6), and qn, Nq
    are not read). Without Jacobians its first lines, p_c = R^T (rho d + m), inline: a
    call per point costs more than the point."""
    with_jacobians = dpc_dxv.shape[0] > 0
    for i in range(Y.shape[0]):
        if with_jacobians:
            _camera_chain_kernel(r_w[i], R[i], qn[i], Nq[i], Y[i:i + 1], is_id[i:i + 1],
                                 True, p_c[i:i + 1], dpc_dxv[i:i + 1], dpc_dy[i:i + 1])
            continue
        if is_id[i]:
            rho, th, ph = Y[i, 5], Y[i, 3], Y[i, 4]
            cp = np.cos(ph)
            m0, m1, m2 = cp * np.sin(th), -np.sin(ph), cp * np.cos(th)
        else:
            rho = 1.0
            m0 = m1 = m2 = 0.0
        v0 = rho * (Y[i, 0] - r_w[i, 0]) + m0
        v1 = rho * (Y[i, 1] - r_w[i, 1]) + m1
        v2 = rho * (Y[i, 2] - r_w[i, 2]) + m2
        for k in range(3):
            p_c[i, k] = v0 * R[i, 0, k] + v1 * R[i, 1, k] + v2 * R[i, 2, k]


@njit(cache=True, nogil=True)
def _camera_chain_kernel(x_v: np.ndarray, R: np.ndarray, qn: np.ndarray, Nq: np.ndarray,
                         Y: np.ndarray, is_id: np.ndarray, with_jacobians: bool,
                         p_c: np.ndarray, dpc_dxv: np.ndarray, dpc_dy: np.ndarray) -> None:
    """Per feature i of ``Y`` (N, 6): p_c[i] = R^T (rho d + m), with rho = 1 and m = 0 for
    XYZ rows, d = p0 - r (p - r), m = m(theta, phi) (module docstring), and,
    with Jacobians, dpc_dy[i] (3, 6) = [rho R^T, R^T dm/dtheta, R^T dm/dphi, R^T d]
    (XYZ: [R^T, 0, 0, 0]) and dpc_dxv[i] (3, 7) = [-rho R^T, drotate_dq(q, v_w, True)].
    R (3, 3) = R(q / |q|), qn (4,) = q / |q|, Nq (4, 4) the Jacobian of q / |q|."""
    w = qn[0]
    # drotate_dq with transpose: u -> -u, and the result times sign = -1
    u0, u1, u2 = -qn[1], -qn[2], -qn[3]
    Ju = np.empty((3, 3))
    J = np.empty((3, 4))
    for i in range(Y.shape[0]):
        if is_id[i]:
            rho = Y[i, 5]
            th, ph = Y[i, 3], Y[i, 4]
            ct, st, cp, sp = np.cos(th), np.sin(th), np.cos(ph), np.sin(ph)
            m0, m1, m2 = cp * st, -sp, cp * ct
        else:
            rho = 1.0
            m0 = m1 = m2 = 0.0
        d0, d1, d2 = Y[i, 0] - x_v[0], Y[i, 1] - x_v[1], Y[i, 2] - x_v[2]
        v0, v1, v2 = rho * d0 + m0, rho * d1 + m1, rho * d2 + m2
        for k in range(3):
            p_c[i, k] = v0 * R[0, k] + v1 * R[1, k] + v2 * R[2, k]
        if not with_jacobians:
            continue
        for k in range(3):
            for j in range(3):
                dpc_dy[i, k, j] = rho * R[j, k]
                dpc_dxv[i, k, j] = -(rho * R[j, k])
        if is_id[i]:
            # dm/dtheta = (cp ct, 0, -cp st), dm/dphi = (-sp st, -cp, -sp ct)
            a0, a2 = cp * ct, -cp * st
            b0, b1, b2 = -sp * st, -cp, -sp * ct
            for k in range(3):
                dpc_dy[i, k, 3] = a0 * R[0, k] + 0.0 * R[1, k] + a2 * R[2, k]
                dpc_dy[i, k, 4] = b0 * R[0, k] + b1 * R[1, k] + b2 * R[2, k]
                dpc_dy[i, k, 5] = d0 * R[0, k] + d1 * R[1, k] + d2 * R[2, k]
        else:
            for k in range(3):
                dpc_dy[i, k, 3] = 0.0
                dpc_dy[i, k, 4] = 0.0
                dpc_dy[i, k, 5] = 0.0
        # drotate_dq(q, v_w, transpose=True): d/dw = 2 (w v + u x v),
        # d/du = 2 ((u.v) I + u v^T - v u^T - w [v]x), times sign, then times Nq
        J[0, 0] = 2.0 * (w * v0 + (u1 * v2 - u2 * v1))
        J[1, 0] = 2.0 * (w * v1 + (u2 * v0 - u0 * v2))
        J[2, 0] = 2.0 * (w * v2 + (u0 * v1 - u1 * v0))
        uv_dot = v0 * u0 + v1 * u1 + v2 * u2
        uu = (u0, u1, u2)
        vv = (v0, v1, v2)
        for r in range(3):
            for c in range(3):
                diag = 2.0 * uv_dot if r == c else 0.0
                Ju[r, c] = diag + 2.0 * (uu[r] * vv[c] - vv[r] * uu[c])
        Ju[0, 1] += 2.0 * w * v2
        Ju[0, 2] -= 2.0 * w * v1
        Ju[1, 0] -= 2.0 * w * v2
        Ju[1, 2] += 2.0 * w * v0
        Ju[2, 0] += 2.0 * w * v1
        Ju[2, 1] -= 2.0 * w * v0
        for r in range(3):
            for c in range(3):
                J[r, c + 1] = -Ju[r, c]
        for r in range(3):
            for c in range(4):
                dpc_dxv[i, r, 3 + c] = (J[r, 0] * Nq[0, c] + J[r, 1] * Nq[1, c]
                                        + J[r, 2] * Nq[2, c] + J[r, 3] * Nq[3, c])


@njit(cache=True, nogil=True)
def _hypotheses_kernel(x_v: np.ndarray, R: np.ndarray, Y: np.ndarray, is_id: np.ndarray,
                       p_c: np.ndarray) -> None:
    """p_c[h] (C, 3) of the features Y[h] (C, 6) seen from camera x_v[h] (13,) with
    R[h] = R(q_h / |q_h|), by :func:`_camera_chain_kernel` without Jacobians."""
    no_q = np.zeros(4)
    no_Nq = np.zeros((4, 4))
    no_dxv = np.empty((0, 3, 7))
    no_dy = np.empty((0, 3, 6))
    # a runtime bool, not the literal False: the call then reuses the kernel's compiled
    # bool signature instead of compiling a literal-specialised copy (seconds, once)
    with_jacobians = no_dxv.shape[0] > 0
    for h in range(x_v.shape[0]):
        _camera_chain_kernel(x_v[h], R[h], no_q, no_Nq, Y[h], is_id, with_jacobians,
                             p_c[h], no_dxv, no_dy)


@njit(cache=True, nogil=True)
def _pixel_jacobians_kernel(duv_dpc: np.ndarray, dpc_dxv: np.ndarray, dpc_dy: np.ndarray,
                            dh_dxv: np.ndarray, dh_dy: np.ndarray) -> None:
    """dh_dxv[i, :, 0:7] = duv_dpc[i] dpc_dxv[i] and dh_dy[i] = duv_dpc[i] dpc_dy[i]
    ((N, 2, 3) times (N, 3, 7) and (N, 3, 6); dh_dxv's columns 7:13 stay as given)."""
    for i in range(duv_dpc.shape[0]):
        for r in range(2):
            a0, a1, a2 = duv_dpc[i, r, 0], duv_dpc[i, r, 1], duv_dpc[i, r, 2]
            for c in range(7):
                dh_dxv[i, r, c] = a0 * dpc_dxv[i, 0, c] + a1 * dpc_dxv[i, 1, c] \
                    + a2 * dpc_dxv[i, 2, c]
            for c in range(6):
                dh_dy[i, r, c] = a0 * dpc_dy[i, 0, c] + a1 * dpc_dy[i, 1, c] \
                    + a2 * dpc_dy[i, 2, c]


def predict_measurements(
    state: FilterState,
    camera: CameraModel,
    feature_ids: np.ndarray | list[int] | None = None,
    x: np.ndarray | None = None,
    with_jacobians: bool = True,
    margin_px: float = 0.0,
) -> MeasurementPrediction:
    """Predict the pixels of features (all when ``feature_ids`` is None).

    ``x`` overrides ``state.x`` (same layout), for 1-point RANSAC hypotheses.
    ``margin_px``: a feature closer than this to the image border is not ``visible``.
    """
    ids = np.asarray(state.feature_id_array() if feature_ids is None else feature_ids,
                     dtype=np.intp)
    xs = state.x if x is None else np.asarray(x, dtype=np.float64)
    starts, sizes = state.feature_starts(ids)
    if ids.shape[0] == 0:
        return MeasurementPrediction(
            ids, np.zeros((0, 2)), np.zeros((0, 2, CAMERA_DIM)), np.zeros((0, 2, 6)),
            np.zeros(0, dtype=bool), np.zeros((0, 3)), starts, sizes, np.ones(0),
        )
    Y = xs[feature_columns(starts, xs.shape[0])]  # (N, 6)
    uv, visible, p_c, dh_dxv, dh_dy = project_features(
        xs[:CAMERA_DIM], Y, sizes == 6, camera, with_jacobians, margin_px
    )
    return MeasurementPrediction(ids, uv, dh_dxv, dh_dy, visible, p_c, starts, sizes,
                                 state.pixel_noise_ratios(ids))


def innovation_covariances(
    state: FilterState, pred: MeasurementPrediction, sigma_px: float
) -> np.ndarray:
    """S_i = H_i P H_i^T + R_i for each predicted feature, (N, 2, 2); R_i = (sigma_px *
    noise_ratio_i)^2 I.

    H_i touches only the camera block and feature i's block, so
    S_i = Hv Pvv Hv^T + Hv Pvy Hy^T + (.)^T + Hy Pyy Hy^T, read from P in place per
    feature (:func:`_innovation_kernel`; the array form's sums in another order).
    """
    N = len(pred)
    if N == 0:
        return np.zeros((0, 2, 2))
    cols = feature_columns(pred.starts, state.n)  # (N, 6)
    S = np.empty((N, 2, 2))
    _innovation_kernel(state.P, np.ascontiguousarray(pred.dh_dxv),
                       np.ascontiguousarray(pred.dh_dy), cols,
                       np.ascontiguousarray(pred.pixel_variances(sigma_px), dtype=np.float64),
                       S)
    return S


@njit(cache=True, nogil=True)
def _innovation_kernel(P: np.ndarray, Hv: np.ndarray, Hy: np.ndarray, cols: np.ndarray,
                       r2: np.ndarray, S: np.ndarray) -> None:
    """S[i] (2, 2) = Hv Pvv Hv^T + C + C^T + Hy Pyy Hy^T with C = (Hv P[cam, cols_i]) Hy^T,
    symmetrised as 0.5 (S + S^T), plus r2[i] on the diagonal; Hv (N, 2, 13), Hy (N, 2, 6),
    cols (N, 6) each feature's state columns."""
    A = np.empty((2, 13))
    B = np.empty((2, 6))
    C = np.empty((2, 6))
    s = np.empty((2, 2))
    x = np.empty((2, 2))
    y = np.empty((2, 2))
    for i in range(Hv.shape[0]):
        for r in range(2):
            for c in range(13):
                acc = 0.0
                for k in range(13):
                    acc += Hv[i, r, k] * P[k, c]
                A[r, c] = acc
            for c in range(6):
                acc = 0.0
                for k in range(13):
                    acc += Hv[i, r, k] * P[k, cols[i, c]]
                B[r, c] = acc
                acc = 0.0
                for k in range(6):
                    acc += Hy[i, r, k] * P[cols[i, k], cols[i, c]]
                C[r, c] = acc
        for r in range(2):
            for c in range(2):
                a = 0.0
                for k in range(13):
                    a += A[r, k] * Hv[i, c, k]
                b = 0.0
                e = 0.0
                for k in range(6):
                    b += B[r, k] * Hy[i, c, k]
                    e += C[r, k] * Hy[i, c, k]
                x[r, c] = b
                s[r, c] = a
                y[r, c] = e
        for r in range(2):  # ((Hv Pvv Hv^T + X) + X^T) + Hy Pyy Hy^T, the array form's order
            for c in range(2):
                s[r, c] = ((s[r, c] + x[r, c]) + x[c, r]) + y[r, c]
        off = 0.5 * (s[0, 1] + s[1, 0])
        S[i, 0, 0] = s[0, 0] + r2[i]
        S[i, 1, 1] = s[1, 1] + r2[i]
        S[i, 0, 1] = off
        S[i, 1, 0] = off


def compile_kernels() -> None:
    """Load (or compile) the measurement model's numba kernels now, on a tiny input (the
    first call in a process costs numba's start-up and the cache load)."""
    x_v = np.zeros(CAMERA_DIM)
    x_v[3] = 1.0
    Y = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 1.0], [0.0, 0.0, 2.0, 0.0, 0.0, 0.0]])
    p_c = np.empty((2, 3))
    dxv, dy = np.empty((2, 3, 7)), np.empty((2, 3, 6))
    _camera_chain_kernel(x_v, np.eye(3), x_v[3:7].copy(), np.eye(4), Y,
                         np.array([True, False]), True, p_c, dxv, dy)
    dh_dxv, dh_dy = np.zeros((2, 2, CAMERA_DIM)), np.empty((2, 2, 6))
    _pixel_jacobians_kernel(np.ones((2, 2, 3)), dxv, dy, dh_dxv, dh_dy)
    _hypotheses_kernel(x_v[None], np.eye(3)[None], Y[None], np.array([True, False]),
                       np.empty((1, 2, 3)))
    for m in (2, 0):  # with and without Jacobians
        _posed_chain_kernel(np.zeros((2, 3)), np.repeat(np.eye(3)[None], 2, axis=0),
                            np.repeat(x_v[None, 3:7], m, axis=0),
                            np.repeat(np.eye(4)[None], m, axis=0), Y, np.array([True, False]),
                            np.empty((2, 3)), np.empty((m, 3, 7)), np.empty((m, 3, 6)))
    rolling_shutter.compile_kernels()
    # P as innovation_covariances passes it: FilterState.P, a read-only strided view
    P = np.eye(CAMERA_DIM + 12)[: CAMERA_DIM + 9, : CAMERA_DIM + 9]
    P.flags.writeable = False
    _innovation_kernel(P, dh_dxv, dh_dy, np.minimum(13 + np.arange(6), 21)[None].repeat(2, 0),
                       np.ones(2), np.empty((2, 2, 2)))
