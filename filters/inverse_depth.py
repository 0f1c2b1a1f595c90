"""Inverse-depth points: undelayed initialisation, conversion to XYZ, linearity index.

Montiel, Civera, Davison 2006 (RSS); Civera, Davison, Montiel 2008 (TRO) "Inverse depth
parametrization for monocular SLAM". A point is y = (x0, y0, z0, theta, phi, rho): the
optical centre it was first seen from, the azimuth/elevation of its world ray and the
inverse depth along that ray, p_w = p0 + m(theta, phi) / rho.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import numpy as np

from . import rolling_shutter
from .camera import CameraModel
from .configuration import setting
from .geometry import quat_to_rotmat
from .measurement import ddirection_dangles, direction_from_angles, drotate_dq
from .state import CAMERA_DIM


@dataclass(frozen=True)
class FeatureInitConfig:
    """How new features enter the map.

    ``method``: ``inverse_depth`` (undelayed, Montiel et al. 2006) or ``particles``
    (Davison's delayed initialisation with a 1-d set of depth hypotheses, see
    ``monoslam.filters.particles``).

    Inverse-depth prior: Civera 2008 uses rho0 = 0.1, sigma_rho = 0.5 for outdoor/large
    scenes so that the 95% interval [rho0 - 2 sigma, rho0 + 2 sigma] includes rho = 0
    (infinity). For indoor scenes at 0.5-5 m we keep that property but centre it on 1 m:
    rho0 = 1 m^-1, sigma_rho = 0.5 m^-1 gives the 95% interval [0, 2] m^-1, i.e. depths
    from 0.5 m to infinity, with the prior mode at 1 m (the middle of 0.5-5 m in inverse
    depth is ~1.1 m^-1).
    """

    method: Literal["inverse_depth", "particles"] = setting(
        "inverse_depth", choices=("inverse_depth", "particles"), doc="initialisation"
    )
    rho0_inv_m: float = setting(1.0, low=1e-4, high=100.0, doc="initial inverse depth, 1/m")
    sigma_rho_inv_m: float = setting(0.5, low=1e-4, high=100.0, doc="its std, 1/m")
    adaptive_depth_prior: bool = setting(
        True, doc="centre new features' inverse depth on the depth of the mapped features "
                  "(map_management.inverse_depth_prior); off: rho0_inv_m, sigma_rho_inv_m")
    prior_max_rel_sigma: float = setting(
        0.05, low=0.0, high=10.0,
        doc="inverse-depth features with sigma_rho / rho below this also centre the "
            "adaptive depth prior (0: only XYZ features)")
    linearity_threshold: float = setting(
        0.1, low=1e-4, high=10.0, doc="convert inverse depth to XYZ below this L_d (Civera 2008)"
    )
    particles_n: int = setting(100, low=5, high=10000, doc="depth hypotheses per feature")
    particles_depth_min_m: float = setting(0.5, low=1e-3, high=1e4, doc="nearest hypothesis")
    particles_depth_max_m: float = setting(5.0, low=1e-3, high=1e5, doc="farthest hypothesis")
    particles_uniform_fraction: float = setting(
        0.25, low=0.0, high=1.0, doc="fraction re-drawn uniformly when resampling (ENSTA)"
    )
    particles_converged_std_ratio: float = setting(
        0.3, low=1e-3, high=1.0, doc="promote when depth std / mean below (Davison 2003: 0.3)"
    )
    particles_max_updates: int = setting(
        30, low=1, high=10000, doc="give up a partial feature after this many frames"
    )

    def validate(self) -> None:
        if self.particles_depth_min_m >= self.particles_depth_max_m:
            raise ValueError(
                f"particles_depth_min_m ({self.particles_depth_min_m}) must be below "
                f"particles_depth_max_m ({self.particles_depth_max_m})"
            )


def angles_from_direction(h_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """theta, phi of world rays (N, 3) (Civera 2008): theta = atan2(x, z),
    phi = atan2(-y, sqrt(x^2 + z^2))."""
    h_w = np.asarray(h_w, dtype=np.float64).reshape(-1, 3)
    x, y, z = h_w[:, 0], h_w[:, 1], h_w[:, 2]
    return np.arctan2(x, z), np.arctan2(-y, np.hypot(x, z))


def dangles_ddirection(h_w: np.ndarray) -> np.ndarray:
    """(N, 2, 3) Jacobian of (theta, phi) with respect to the world ray h_w."""
    h_w = np.asarray(h_w, dtype=np.float64).reshape(-1, 3)
    x, y, z = h_w[:, 0], h_w[:, 1], h_w[:, 2]
    # the parametrisation is singular for rays along world y (phi = +-90 deg, Civera 2008);
    # keep the Jacobian finite there rather than NaN
    s2 = np.maximum(x * x + z * z, 1e-24)
    s = np.sqrt(s2)
    n2 = s2 + y * y
    J = np.zeros((h_w.shape[0], 2, 3))
    J[:, 0, 0] = z / s2
    J[:, 0, 2] = -x / s2
    J[:, 1, 0] = x * y / (n2 * s)
    J[:, 1, 1] = -s / n2
    J[:, 1, 2] = z * y / (n2 * s)
    return J


def init_inverse_depth(
    x_v: np.ndarray,
    uv_px: np.ndarray,
    camera: CameraModel,
    rho0: float,
    sigma_rho: float,
    sigma_px: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A new inverse-depth point from one (distorted) pixel (Civera 2008 sec. III-C).

    y = (r_w, theta(h_w), phi(h_w), rho0) with h_w = R_wc unproject(uv). With a rolling
    shutter the pixel's row was exposed at t(v) (``rolling_shutter``): the anchor and
    the ray are the camera's at that time (:func:`_init_rolling`).

    Returns:
        y (6,), dy_dxv (6, 13), dy_dm (6, 3) with m = (u, v, rho), R_m (3, 3) =
        diag(sigma_px^2, sigma_px^2, sigma_rho^2); ready for ``FilterState.add_feature``.
    """
    x_v = np.asarray(x_v, dtype=np.float64)
    if camera.rolling_shutter:
        return _init_rolling(x_v, uv_px, camera, rho0, sigma_rho, sigma_px)
    q = x_v[3:7]
    R = quat_to_rotmat(q)
    ray_c, dray_duv = camera.unproject(np.asarray(uv_px, dtype=np.float64).reshape(1, 2))
    h_w = ray_c @ R.T  # (1, 3)
    theta, phi = angles_from_direction(h_w)
    dang_dh = dangles_ddirection(h_w)[0]  # (2, 3)
    y = np.r_[x_v[0:3], theta[0], phi[0], rho0]
    dy_dxv = np.zeros((6, CAMERA_DIM))
    dy_dxv[0:3, 0:3] = np.eye(3)
    dy_dxv[3:5, 3:7] = dang_dh @ drotate_dq(q, ray_c, transpose=False)[0]
    dy_dm = np.zeros((6, 3))
    dy_dm[3:5, 0:2] = dang_dh @ R @ dray_duv[0]
    dy_dm[5, 2] = 1.0
    R_m = np.diag([sigma_px**2, sigma_px**2, sigma_rho**2])
    return y, dy_dxv, dy_dm, R_m


def _init_rolling(x_v: np.ndarray, uv_px: np.ndarray, camera: CameraModel, rho0: float,
                  sigma_rho: float, sigma_px: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`init_inverse_depth` from the camera ``x_v`` (13,) moved on to the exposure
    time t(v) of the pixel's row (``rolling_shutter.extrapolate_cameras``):
    y = g(x_v(t(v)), u, v, rho0), so dy/dx_v = dg/dpose dpose/dx_v (velocity columns
    included) and dy/dv gains dg/dpose dpose/dt dt/dv (dt/dv = T / H inside the image)."""
    uv = np.asarray(uv_px, dtype=np.float64).reshape(2)
    t = rolling_shutter.row_times_s(uv[1:2], camera)
    r_w, q, dpose_dxv, dpose_dt = rolling_shutter.extrapolate_cameras(x_v[None], t, True)
    x_t = x_v.copy()
    x_t[0:3], x_t[3:7] = r_w[0], q[0]
    y, dy_dpose, dy_dm, R_m = init_inverse_depth(
        x_t, uv, dataclasses.replace(camera, rolling_shutter_readout_s=0.0), rho0, sigma_rho,
        sigma_px)
    dy_dpose = dy_dpose[:, 0:7]  # the global-shutter g depends on the pose only
    dy_dxv = dy_dpose @ dpose_dxv[0]
    half = 0.5 * (camera.height - 1)
    if abs(uv[1] - half) < half:  # inside the exposed rows: t follows v
        dy_dm[:, 1] += (dy_dpose @ dpose_dt[0]) * rolling_shutter.seconds_per_row(camera)
    return y, dy_dxv, dy_dm, R_m


def inverse_depths_to_xyz(Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`inverse_depth_to_xyz`: Y (N, 6) -> p_w (N, 3), dp_dy (N, 3, 6)."""
    Y = np.asarray(Y, dtype=np.float64).reshape(-1, 6)
    theta, phi, rho = Y[:, 3], Y[:, 4], Y[:, 5]
    m = direction_from_angles(theta, phi)
    dm_dth, dm_dph = ddirection_dangles(theta, phi)
    inv_rho = 1.0 / rho
    J = np.zeros((Y.shape[0], 3, 6))
    J[:, 0, 0] = J[:, 1, 1] = J[:, 2, 2] = 1.0
    J[:, :, 3] = dm_dth * inv_rho[:, None]
    J[:, :, 4] = dm_dph * inv_rho[:, None]
    J[:, :, 5] = -m * (inv_rho**2)[:, None]
    return Y[:, 0:3] + m * inv_rho[:, None], J


def inverse_depth_to_xyz(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """p_w = p0 + m(theta, phi) / rho (3,) and dp_dy (3, 6) (Civera 2008 sec. II)."""
    p_w, J = inverse_depths_to_xyz(np.asarray(y, dtype=np.float64).reshape(1, 6))
    return p_w[0], J[0]


def linearity_indices(Y: np.ndarray, var_rho: np.ndarray, r_w: np.ndarray) -> np.ndarray:
    """Vectorised :func:`linearity_index`: Y (N, 6), var_rho (N,) = P_yy[5, 5] -> (N,)."""
    Y = np.asarray(Y, dtype=np.float64).reshape(-1, 6)
    rho = Y[:, 5]
    positive = rho > 0.0
    safe_rho = np.where(positive, rho, 1.0)
    m = direction_from_angles(Y[:, 3], Y[:, 4])
    d = Y[:, 0:3] + m / safe_rho[:, None] - np.asarray(r_w, dtype=np.float64)
    d1 = np.linalg.norm(d, axis=1)
    sigma_d = np.sqrt(np.maximum(np.asarray(var_rho, dtype=np.float64), 0.0)) / safe_rho**2
    cos_alpha = np.einsum("ni,ni->n", m, d) / d1
    L = 4.0 * sigma_d / d1 * np.abs(cos_alpha)
    # at or beyond infinity: never linear in XYZ
    return np.where(positive, L, np.inf)


def linearity_index(y: np.ndarray, P_yy: np.ndarray, r_w: np.ndarray) -> float:
    """Civera 2008 TRO, the linearity index of the depth: L_d = 4 sigma_d / d1 * |cos alpha|.

    sigma_d = sigma_rho / rho^2 (depth std), d1 = |p_w - r_w| the distance from the current
    camera, alpha the angle between the feature's ray m and the current viewing ray.
    Below ~0.1 the XYZ parametrisation is linear enough to switch to (Civera 2008).
    """
    y = np.asarray(y, dtype=np.float64).reshape(1, 6)
    return float(linearity_indices(y, np.array([P_yy[5, 5]]), r_w)[0])
