"""Rolling-shutter correction of a multi-view start's tracks.

The two-view test, the resections and the bundle adjustment of ``multiview_start`` model
a global shutter: every pixel of a view is seen by one camera pose. With a rolling
shutter (``CameraModel.rolling_shutter_readout_s`` = T > 0) row v of view k was exposed
at t_k + t(v), t(v) = (v - (H - 1) / 2) T / H (``rolling_shutter.row_times_s``), by the
camera moved on from its pose at t_k; a hand-held camera turning at 1 rad/s with a 20 ms
readout shifts the top row against the bottom one by 10 px at a 500 px focal length, which
the global-shutter reconstruction absorbs as wrong depths and poses.

The correction (:func:`corrected_pixels`) takes a reconstruction of the same tracks and
moves every observation to where the global-shutter camera of its view, the pose at
t_k, would have seen it:

    u_gs = u + h(T_k, X) - h(T_k(t(v)), X),

with X the track's point triangulated from the reconstruction's poses, h the camera's
projection (distortion included), and T_k(t) the view's pose moved on by t at its
velocity (constant-velocity extrapolation, as the filter's ``rolling_shutter`` does:
c(t) = c_k + v_w t, R_wc(t) = R_wc_k Exp(omega_c t)). The velocities come from the
neighbouring views' poses (central differences, one-sided at the ends). The correction
is the difference of two predictions at the current estimate, so the corrected pixels
carry the measurement's own noise; reconstructing again from them and correcting the
raw pixels again with the new estimate is a fixed-point iteration of a rolling-shutter
adjustment under the constant-velocity model (Hedborg et al. 2012, first order in T),
which converges in a few passes because the correction is a small, smooth function of
the poses. The global-shutter reconstruction then gives the poses at the frames'
timestamps, the convention of the filter's state and of the ground truth.
"""

from __future__ import annotations

import numpy as np

from .camera import CameraModel
from .geometry import quat_to_rotmat, quat_to_rotvec, rotmat_to_quat, rotvec_to_quat
from .rolling_shutter import row_times_s
from .triangulation import points_in_cameras, triangulate


def view_velocities(T_w_c: np.ndarray, timestamps_s: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Velocities of F >= 2 views (F, 4, 4) T_w_c at times (F,) s, by central differences
    (one-sided at the first and last view): v_w (F, 3) in the world, and omega_c (F, 3)
    rad/s in each view's own camera frame. Raises ValueError unless the times
    increase."""
    if not np.all(np.diff(timestamps_s) > 0):
        raise ValueError("view velocities: the views' times must increase")
    n = T_w_c.shape[0]
    k = np.arange(n)
    prev, nxt = np.maximum(k - 1, 0), np.minimum(k + 1, n - 1)
    dt = (timestamps_s[nxt] - timestamps_s[prev])[:, None]
    c = T_w_c[:, :3, 3]
    R = T_w_c[:, :3, :3]
    v_w = (c[nxt] - c[prev]) / dt
    # rotation prev -> next in prev's frame, carried into view k's frame
    R_rel = np.einsum("nji,njk->nik", R[prev], R[nxt])
    phi_prev = quat_to_rotvec(rotmat_to_quat(R_rel))
    R_k_prev = np.einsum("nji,njk->nik", R, R[prev])
    omega_c = np.einsum("nij,nj->ni", R_k_prev, phi_prev) / dt
    return np.asarray(v_w), np.asarray(omega_c)


def corrected_pixels(uv_px: np.ndarray, T_w_c: np.ndarray, timestamps_s: np.ndarray,
                     camera: CameraModel) -> np.ndarray:
    """The observations (F, K, 2) of K tracks in F views moved to the global-shutter
    camera of their view (module docstring), given a reconstruction's poses (F, 4, 4)
    T_w_c at ``timestamps_s`` (F,). Tracks that do not triangulate in front of every
    view keep their pixels. Without a rolling shutter the pixels are returned as they
    are."""
    uv_px = np.asarray(uv_px, dtype=np.float64)
    if not camera.rolling_shutter:
        return uv_px
    n_views, n_tracks = uv_px.shape[:2]
    rays, _ = camera.unproject(uv_px.reshape(-1, 2))
    m = rays[:, :2].reshape(n_views, n_tracks, 2)
    T_c_w = np.linalg.inv(T_w_c)
    points, ok = triangulate(T_c_w, m, np.ones((n_views, n_tracks), dtype=bool))
    safe = np.where(ok[:, None], points, 0.0)
    p_gs = points_in_cameras(T_c_w, safe)  # (F, K, 3)
    v_w, omega_c = view_velocities(T_w_c, np.asarray(timestamps_s, dtype=np.float64))
    t = row_times_s(uv_px[..., 1].reshape(-1), camera).reshape(n_views, n_tracks)
    c_t = T_w_c[:, None, :3, 3] + v_w[:, None, :] * t[..., None]  # (F, K, 3)
    R_t = np.einsum("fij,fkjl->fkil", T_w_c[:, :3, :3],
                    quat_to_rotmat(rotvec_to_quat(omega_c[:, None, :] * t[..., None])))
    p_rs = np.einsum("fkji,fkj->fki", R_t, safe[None] - c_t)
    front = ok[None, :] & (p_gs[..., 2] > 0) & (p_rs[..., 2] > 0)
    uv_gs = camera.project(p_gs.reshape(-1, 3))[0].reshape(n_views, n_tracks, 2)
    uv_rs = camera.project(p_rs.reshape(-1, 3))[0].reshape(n_views, n_tracks, 2)
    use = np.all(front, axis=0)[None, :, None]
    return np.asarray(np.where(use, uv_px + uv_gs - uv_rs, uv_px))
