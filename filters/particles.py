"""Davison's delayed feature initialisation: a 1-d particle set of depths along a ray.

Davison 2003 (ICCV) sec. 5 / Davison et al. 2007 (PAMI) sec. 3.6: when a new feature is
first seen, its 3D position is only known to lie on the ray through its pixel. The depth
along that ray is represented by N hypotheses (about 100, spread over 0.5-5 m). Each frame,
each hypothesis i is projected into the new view; with its innovation covariance S_i the
matched pixel z re-weights it by the likelihood N(z; h_i, S_i). When the depth spread
(std / mean) falls below a ratio (Davison: 0.3), the distribution is approximated by a
Gaussian and the feature enters the EKF as a fully initialised XYZ point.

Departures from the textbook, and why:
- The partial feature is not in the EKF state (SceneLib keeps the ray there with its
  cross-covariances). Instead each hypothesis carries its own Gaussian estimate of the
  ray (r0, theta, phi) (5-d), started from the first pixel and the camera covariance, and
  refined by a small Kalman update with every match (a Rao-Blackwellised particle: depth
  sampled, ray marginalised exactly for the linearised model). Without that, the error
  of the first pixel would bias every later likelihood in the same direction while being
  counted as fresh evidence each frame, and the depth would converge confidently to the
  wrong value. The current camera's covariance enters each S_i; its correlation with
  the old ray is ignored. On promotion the point is re-initialised from the *current*
  camera and pixel, with the depth from the particles, so its cross-covariances with the
  state are exact to first order (``to_xyz_feature`` gives g(x_v, m) for
  ``FilterState.add_feature``).
- Resampling (ENSTA MonoSLAM): when the effective sample size drops below half, the
  particles are resampled from their weights with a small jitter, and a fraction (25%) is
  re-drawn uniformly over the depth range so that a set that collapsed on a wrong depth
  can still recover. Without resampling (Davison's fixed grid) the set is a histogram
  whose resolution is the grid spacing; with it, particles concentrate where it matters.
  The uniform draws enter with a small weight (1e-3 of a resampled particle's): they are
  a defensive mixture that revives the set when the main cluster is contradicted, not
  posterior mass that would inflate the spread and delay convergence (the ENSTA failure).

Intended use by the front end (at most one or a few partial features at a time, SceneLib)::

    parts = DepthParticles(state.x_v, state.P_vv, uv, camera, cfg.features, rng, sigma_px)
    # each later frame, after the EKF update:
    box = parts.search_box(state.x_v, state.P_vv, camera, sigma_px)   # where to search
    parts.update(state.x_v, state.P_vv, camera, uv_found_or_None, sigma_px)
    if parts.converged:
        fid = state.add_feature(FeatureKind.XYZ,
                                *parts.to_xyz_feature(state.x_v, uv_found, camera, sigma_px))
    elif parts.expired:
        drop it
"""

from __future__ import annotations

import numpy as np

from .camera import CameraModel
from .geometry import quat_to_rotmat
from .inverse_depth import FeatureInitConfig, init_inverse_depth
from .measurement import direction_from_angles, drotate_dq, project_features
from .state import CAMERA_DIM


class DepthParticles:
    """Depth hypotheses along the ray of one partially initialised feature.

    Args:
        x_v: (13,) camera state when the feature was first seen.
        P_vv: (13, 13) its covariance.
        uv_px: (2,) the (distorted) pixel it was seen at.
        camera: the camera model.
        config: ``particles_*`` fields of :class:`FeatureInitConfig`.
        rng: random generator (resampling).
        sigma_px: pixel noise std.
    """

    def __init__(
        self,
        x_v: np.ndarray,
        P_vv: np.ndarray,
        uv_px: np.ndarray,
        camera: CameraModel,
        config: FeatureInitConfig,
        rng: np.random.Generator,
        sigma_px: float = 1.0,
    ) -> None:
        y, J_v, J_m, R_m = init_inverse_depth(x_v, uv_px, camera, 1.0, 1.0, sigma_px)
        # the ray (r0, theta, phi): first five inverse-depth components; rho is per particle
        J_v5, J_m5 = J_v[:5], J_m[:5, :2]
        ray_cov = J_v5 @ P_vv @ J_v5.T + J_m5 @ R_m[:2, :2] @ J_m5.T
        self.config = config
        self.rng = rng
        n = config.particles_n
        # per-hypothesis ray estimate (N, 5) and covariance (N, 5, 5)
        self.rays = np.repeat(y[None, :5], n, axis=0)
        self.ray_covs = np.repeat(ray_cov[None], n, axis=0)
        # Davison: hypotheses evenly spaced in depth over the range, equal weights
        self.depths_m = np.linspace(config.particles_depth_min_m,
                                    config.particles_depth_max_m, n)
        self.weights = np.full(n, 1.0 / n)
        self.n_updates = 0
        self.n_matched = 0
        self.failed = False

    # ------------------------------------------------------------------ statistics
    @property
    def depth_mean_m(self) -> float:
        return float(self.weights @ self.depths_m)

    @property
    def depth_std_m(self) -> float:
        mean = self.depth_mean_m
        var = float(self.weights @ (self.depths_m - mean) ** 2)
        return float(np.sqrt(max(var, 0.0)))

    @property
    def converged(self) -> bool:
        """Depth std / mean below ``particles_converged_std_ratio`` (Davison 2003: 0.3)."""
        return (not self.failed) and self.n_matched > 0 and (
            self.depth_std_m < self.config.particles_converged_std_ratio * self.depth_mean_m
        )

    @property
    def expired(self) -> bool:
        """Failed, or still unconverged after ``particles_max_updates`` frames: drop it."""
        return self.failed or (
            self.n_updates >= self.config.particles_max_updates and not self.converged
        )

    def hypotheses(self) -> np.ndarray:
        """(N, 6) inverse-depth points (r0, theta, phi, 1/depth), one per particle."""
        Y = np.empty((self.depths_m.size, 6))
        Y[:, :5] = self.rays
        Y[:, 5] = 1.0 / self.depths_m
        return Y

    def points_w(self) -> np.ndarray:
        """(N, 3) world positions of the hypotheses."""
        m = direction_from_angles(self.rays[:, 3], self.rays[:, 4])
        return np.asarray(self.rays[:, :3] + self.depths_m[:, None] * m)

    # ------------------------------------------------------------------ per frame
    def _predict(
        self, x_v: np.ndarray, P_vv: np.ndarray, camera: CameraModel, sigma_px: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """uv (N, 2), S (N, 2, 2), visible (N,) and the ray Jacobians Hr (N, 2, 5)."""
        Y = self.hypotheses()
        uv, visible, _, Hv, Hy = project_features(
            np.asarray(x_v, dtype=np.float64), Y, np.ones(Y.shape[0], bool), camera)
        Hr = Hy[:, :, :5]
        S = Hv @ P_vv @ Hv.transpose(0, 2, 1) + Hr @ self.ray_covs @ Hr.transpose(0, 2, 1)
        S = 0.5 * (S + S.transpose(0, 2, 1))
        S[:, 0, 0] += sigma_px**2
        S[:, 1, 1] += sigma_px**2
        return uv, S, visible, Hr

    def predict(
        self, x_v: np.ndarray, P_vv: np.ndarray, camera: CameraModel, sigma_px: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Predicted pixel (N, 2), innovation covariance S (N, 2, 2) and visibility (N,) of
        each hypothesis: S_i = Hv P_vv Hv^T + Hr_i C_i Hr_i^T + sigma^2 I. The front end
        searches the union of these ellipses (a segment of the epipolar line)."""
        uv, S, visible, _ = self._predict(x_v, P_vv, camera, sigma_px)
        return uv, S, visible

    def search_box(
        self, x_v: np.ndarray, P_vv: np.ndarray, camera: CameraModel, sigma_px: float,
        n_sigma: float = 3.0,
    ) -> tuple[float, float, float, float] | None:
        """(u_min, v_min, u_max, v_max) bounding the n-sigma ellipses of the hypotheses with
        non-negligible weight, or None when none is visible."""
        uv, S, visible = self.predict(x_v, P_vv, camera, sigma_px)
        use = visible & (self.weights > 1e-3 / self.weights.size)
        if not use.any():
            return None
        du = n_sigma * np.sqrt(S[use, 0, 0])
        dv = n_sigma * np.sqrt(S[use, 1, 1])
        return (float((uv[use, 0] - du).min()), float((uv[use, 1] - dv).min()),
                float((uv[use, 0] + du).max()), float((uv[use, 1] + dv).max()))

    def update(
        self,
        x_v: np.ndarray,
        P_vv: np.ndarray,
        camera: CameraModel,
        uv_px: np.ndarray | None,
        sigma_px: float,
    ) -> None:
        """Re-weight the hypotheses by the likelihood of the matched pixel ``uv_px`` (2,),
        or count a miss when it is None. Hypotheses behind the camera or outside the image
        get zero weight. If the pixel is incompatible with every hypothesis the set is
        marked ``failed``."""
        self.n_updates += 1
        if uv_px is None or self.failed:
            return
        z = np.asarray(uv_px, dtype=np.float64).reshape(2)
        uv, S, visible, Hr = self._predict(x_v, P_vv, camera, sigma_px)
        nu = z - uv
        det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] ** 2
        # nu^T S^-1 nu for 2x2 S in closed form
        d2 = (S[:, 1, 1] * nu[:, 0] ** 2 - 2 * S[:, 0, 1] * nu[:, 0] * nu[:, 1]
              + S[:, 0, 0] * nu[:, 1] ** 2) / det
        log_lik = -0.5 * d2 - 0.5 * np.log(det)
        log_lik = np.where(visible, log_lik, -np.inf)
        # a pixel outside every hypothesis' 99.99% gate (chi2(2): 18.4) is a mismatch
        if not np.any(visible & (d2 < 18.4)):
            self.failed = True
            return
        # each hypothesis' ray: Kalman update with gain K_i = C_i Hr_i^T S_i^-1 (5x2)
        S_inv = np.empty_like(S)
        S_inv[:, 0, 0] = S[:, 1, 1] / det
        S_inv[:, 1, 1] = S[:, 0, 0] / det
        S_inv[:, 0, 1] = S_inv[:, 1, 0] = -S[:, 0, 1] / det
        CHt = self.ray_covs @ Hr.transpose(0, 2, 1)  # (N, 5, 2)
        K = CHt @ S_inv
        ok = visible[:, None]
        self.rays = self.rays + np.where(ok, (K @ nu[:, :, None])[:, :, 0], 0.0)
        C = self.ray_covs - np.where(ok[:, :, None], K @ CHt.transpose(0, 2, 1), 0.0)
        self.ray_covs = 0.5 * (C + C.transpose(0, 2, 1))
        log_w = np.log(np.maximum(self.weights, 1e-300)) + log_lik
        log_w -= log_w.max()
        w = np.exp(log_w)
        self.weights = w / w.sum()
        self.n_matched += 1
        if 1.0 / float(self.weights @ self.weights) < 0.5 * self.weights.size:
            self._resample()

    def _resample(self) -> None:
        """Systematic resampling with jitter, plus a uniform fraction over the range."""
        cfg = self.config
        n = self.weights.size
        n_uniform = round(cfg.particles_uniform_fraction * n)
        n_keep = n - n_uniform
        std = self.depth_std_m
        positions = (self.rng.uniform() + np.arange(n_keep)) / n_keep
        cdf = np.cumsum(self.weights)
        cdf[-1] = 1.0
        src = np.searchsorted(cdf, positions)
        # the fresh uniform draws take the ray of a random kept particle
        src_all = np.r_[src, self.rng.choice(src, size=n_uniform)]
        self.rays = self.rays[src_all]
        self.ray_covs = self.ray_covs[src_all]
        kept = self.depths_m[src]
        # kernel jitter (bandwidth ~ n^-1/5 of the spread, Silverman) so copies differ
        kept = kept + self.rng.normal(scale=1.06 * std * n_keep ** -0.2 + 1e-9, size=n_keep)
        fresh = self.rng.uniform(cfg.particles_depth_min_m, cfg.particles_depth_max_m,
                                 size=n_uniform)
        self.depths_m = np.clip(np.r_[kept, fresh], cfg.particles_depth_min_m,
                                cfg.particles_depth_max_m)
        self.weights = np.full(n, 1.0 / n)
        # the uniform fraction is a fresh prior sample: give it the weight of one
        # frame's worth of doubt rather than the posterior mass, so that the spread
        # statistics are not dominated by it until the next match tests it
        if n_uniform:
            self.weights[n_keep:] *= 1e-3
            self.weights /= self.weights.sum()

    # ------------------------------------------------------------------ promotion
    def to_xyz_feature(
        self,
        x_v: np.ndarray,
        uv_px: np.ndarray,
        camera: CameraModel,
        sigma_px: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The converged feature as an XYZ point seen now at ``uv_px`` from ``x_v``:
        p_w = r_w + d R_wc u(uv), u the unit ray, d the particles' mean distance from the
        current camera. m = (u, v, d) with R_m = diag(sigma_px^2, sigma_px^2, sigma_d^2),
        sigma_d the particles' spread of that distance.

        Returns y (3,), dy_dxv (3, 13), dy_dm (3, 3), R_m (3, 3) for
        ``FilterState.add_feature(FeatureKind.XYZ, ...)``.
        """
        x_v = np.asarray(x_v, dtype=np.float64)
        dist = np.linalg.norm(self.points_w() - x_v[0:3], axis=1)
        d = float(self.weights @ dist)
        sigma_d = float(np.sqrt(max(float(self.weights @ (dist - d) ** 2), 0.0)))
        p_w, dy_dxv, dy_dm = xyz_from_ray(x_v, uv_px, camera, d)
        R_m = np.diag([sigma_px**2, sigma_px**2, sigma_d**2])
        return p_w, dy_dxv, dy_dm, R_m


def xyz_from_ray(
    x_v: np.ndarray, uv_px: np.ndarray, camera: CameraModel, distance_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """p_w = r_w + d R_wc u(uv): the point at distance d along the ray of a pixel.

    Returns p_w (3,), dp_dxv (3, 13), dp_dm (3, 3) with m = (u, v, d).
    """
    x_v = np.asarray(x_v, dtype=np.float64)
    r_w, q = x_v[0:3], x_v[3:7]
    R = quat_to_rotmat(q)
    d = float(distance_m)
    ray, dray_duv = camera.unproject(np.asarray(uv_px, dtype=np.float64).reshape(1, 2))
    nr = float(np.linalg.norm(ray[0]))
    u = ray[0] / nr
    du_dray = (np.eye(3) - np.outer(u, u)) / nr
    p_w = r_w + d * (R @ u)
    dp_dxv = np.zeros((3, CAMERA_DIM))
    dp_dxv[:, 0:3] = np.eye(3)
    dp_dxv[:, 3:7] = d * drotate_dq(q, u[None], transpose=False)[0]
    dp_dm = np.zeros((3, 3))
    dp_dm[:, 0:2] = d * R @ du_dray @ dray_duv[0]
    dp_dm[:, 2] = R @ u
    return p_w, dp_dxv, dp_dm
