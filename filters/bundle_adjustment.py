"""Bundle adjustment of a few views and their points, and the covariance it gives.

Unknowns: the poses T_c_w of views 1..F-1 (view 0 is the world frame and is held fixed)
and N points p_w. A pose is updated as R <- Exp(dtheta) R, t <- t + dt (the rotation
perturbed on the camera side), a point as p <- p + dp. The residual of point i in view f
is the pixel error through the project's camera model (distortion included),

    r_fi = (pi(R_f p_i + t_f) - uv_fi) / sigma,

with the analytic Jacobians d p_c / d dtheta = -[R p]_x, d p_c / d dt = I,
d p_c / d p = R chained with ``CameraModel.project``'s d uv / d p_c (Hartley and
Zisserman 2004 app. 6; Triggs et al. 2000). Levenberg-Marquardt steps solve the normal
equations by the Schur complement on the points (3x3 blocks, Triggs et al. 2000 sec. 6.1).

The gauge. Holding view 0 fixes six of the seven degrees of freedom of a monocular
reconstruction; the scale is fixed by the distance of the last view from the first,
g(x) = |c_{F-1}|, held at its initial value (a prior residual during the solve). The
covariance is the one of the estimate in that gauge: with the information matrix
A = J^T J (singular along the scale) and G = dg/dx, M = A + gamma G^T G is invertible and
the constrained estimate dx = M^-1 J^T r satisfies G dx = 0, so its covariance is
M^-1 A M^-1 = M^-1 - gamma w w^T with w = M^-1 G^T, for any gamma > 0 (the
bordered-system covariance of Triggs et al. 2000 sec. 9, "gauge freedom"). G touches
only the last pose, so M keeps the block-arrow structure and its inverse comes from the
same Schur complement.

The pixel noise std of the covariance is estimated from the final residuals (their sum
over the residual degrees of freedom), but not below ``min_sigma_px``: KLT errors persist
over neighbouring frames (a template whose appearance changes slowly), the adjustment
absorbs most of such errors into the structure and motion, and its residuals then
understate them several times over.

Outliers: the first iterations weigh each residual by Huber's function; then every point
with an observation beyond the chi2 bound of ``outlier_probability`` (Bonferroni over its
views) is dropped and the rest is solved without weights.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .camera import CameraModel
from .configuration import setting
from .gating import chi2_quantile
from .geometry import quat_to_rotmat, rotvec_to_quat, skew
from .triangulation import camera_centres_w, points_in_cameras

POSE_DIM = 6  # (dtheta, dt)


@dataclass(frozen=True)
class BundleConfig:
    """Settings of the start's bundle adjustment."""

    robust_iterations: int = setting(8, low=0, high=200,
                                     doc="LM iterations with Huber weights")
    iterations: int = setting(10, low=1, high=200,
                              doc="LM iterations after the outliers are dropped")
    huber_px: float = setting(1.0, low=0.01, high=100.0, doc="Huber threshold, px")
    outlier_probability: float = setting(
        0.99, low=0.5, high=0.999999,
        doc="a point is dropped when one observation exceeds the chi2 quantile of this "
            "probability shared over its views (Bonferroni)")
    outlier_min_sigma_px: float = setting(
        0.02, low=1e-4, high=10.0,
        doc="least residual std of the outlier test, px (the test uses the residuals' "
            "own robust scale: a track no rigid scene explains stands out from them)")
    min_sigma_px: float = setting(
        0.25, low=1e-4, high=10.0,
        doc="least pixel noise std of the covariance (else estimated from the residuals, "
            "which understate tracks whose errors persist over frames)")


@dataclass(frozen=True)
class BundleResult:
    """Adjusted views and points.

    Attributes:
        T_c_w: (F, 4, 4) poses (view 0 unchanged).
        points_w: (N', 3) the points kept.
        kept: (N,) bool, which input points were kept (the others were outliers).
        sigma_px: pixel noise std estimated from the final residuals (at least
            ``min_sigma_px``).
        rms_px: root mean square of the final pixel residuals (per coordinate).
        cost: final sum of squared pixel residuals, px^2.
    """

    T_c_w: np.ndarray
    points_w: np.ndarray
    kept: np.ndarray
    sigma_px: float
    rms_px: float
    cost: float


def exp_rotations(phi: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) rotations Exp(phi)."""
    return np.asarray(quat_to_rotmat(rotvec_to_quat(np.asarray(phi, dtype=np.float64))))


def _project_all(T_c_w: np.ndarray, points_w: np.ndarray, camera: CameraModel
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """R p (F, N, 3), p_c (F, N, 3), pixels (F, N, 2) and d uv / d p_c (F, N, 2, 3) of
    every point in every view."""
    n_views, n_points = T_c_w.shape[0], points_w.shape[0]
    Rp = points_w @ T_c_w[:, :3, :3].transpose(0, 2, 1)
    p_c = Rp + T_c_w[:, None, :3, 3]
    uv, duv_dpc = camera.project(p_c.reshape(-1, 3))
    return (Rp, p_c, uv.reshape(n_views, n_points, 2),
            duv_dpc.reshape(n_views, n_points, 2, 3))


def residuals_px(T_c_w: np.ndarray, points_w: np.ndarray, uv_px: np.ndarray,
                 camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Pixel residuals pi(p_c) - uv (F, N, 2) of the points (N, 3) in the views
    T_c_w (F, 4, 4), seen at ``uv_px`` (F, N, 2), and the points' depths (F, N)."""
    _, p_c, uv, _ = _project_all(T_c_w, points_w, camera)
    return uv - uv_px, p_c[..., 2]


def jacobians(T_c_w: np.ndarray, points_w: np.ndarray, uv_px: np.ndarray,
              camera: CameraModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals (F, N, 2) px and their Jacobians with respect to the observing view's
    pose (F, N, 2, 6) (dtheta, dt) and to the point (F, N, 2, 3) (module docstring)."""
    Rp, _, uv, duv_dpc = _project_all(T_c_w, points_w, camera)
    return (uv - uv_px, *_jacobians_at(Rp, duv_dpc, T_c_w))


def _jacobians_at(Rp: np.ndarray, duv_dpc: np.ndarray, T_c_w: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """J_pose (F, N, 2, 6) and J_point (F, N, 2, 3) from R p (F, N, 3) and
    d uv / d p_c (F, N, 2, 3) (:func:`_project_all`) of the views T_c_w (F, 4, 4)."""
    n_views, n_points = Rp.shape[:2]
    if (Rp.shape != (n_views, n_points, 3) or duv_dpc.shape != (n_views, n_points, 2, 3)
            or T_c_w.shape != (n_views, 4, 4)):
        raise ValueError(f"shapes {Rp.shape}, {duv_dpc.shape}, {T_c_w.shape} do not match")
    J_pose = np.empty(duv_dpc.shape[:3] + (POSE_DIM,))
    J_point = np.empty(duv_dpc.shape[:3] + (3,))
    _jacobians_kernel(np.ascontiguousarray(Rp), np.ascontiguousarray(duv_dpc),
                      np.ascontiguousarray(T_c_w[:, :3, :3]), J_pose, J_point)
    return J_pose, J_point


@njit(cache=True, nogil=True)
def _jacobians_kernel(Rp: np.ndarray, duv: np.ndarray, R: np.ndarray, J_pose: np.ndarray,
                      J_point: np.ndarray) -> None:
    """Fills J_pose (F, N, 2, 6) and J_point (F, N, 2, 3): for each row j of
    d uv / d p_c (F, N, 2, 3), j (-[Rp]_x) = Rp x j, j and j R (module docstring). A
    compiled loop: as array operations the same products cost a dozen (F, N, 2, 3)
    temporaries per LM step."""
    for f in range(Rp.shape[0]):
        for i in range(Rp.shape[1]):
            x, y, z = Rp[f, i, 0], Rp[f, i, 1], Rp[f, i, 2]
            for a in range(2):
                d0, d1, d2 = duv[f, i, a, 0], duv[f, i, a, 1], duv[f, i, a, 2]
                J_pose[f, i, a, 0] = y * d2 - z * d1
                J_pose[f, i, a, 1] = z * d0 - x * d2
                J_pose[f, i, a, 2] = x * d1 - y * d0
                J_pose[f, i, a, 3] = d0
                J_pose[f, i, a, 4] = d1
                J_pose[f, i, a, 5] = d2
                for k in range(3):
                    J_point[f, i, a, k] = d0 * R[f, 0, k] + d1 * R[f, 1, k] + d2 * R[f, 2, k]


def update_poses(T_c_w: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Poses (F, 4, 4) with their perturbations (F, 6) (dtheta, dt) applied."""
    out = T_c_w.copy()
    out[:, :3, :3] = exp_rotations(delta[:, :3]) @ T_c_w[:, :3, :3]
    out[:, :3, 3] = T_c_w[:, :3, 3] + delta[:, 3:]
    return out


def baseline_gauge(T_c_w_last: np.ndarray) -> tuple[float, np.ndarray]:
    """g = |c| of the last view's centre c = -R^T t and dg / d(dtheta, dt) (6,)."""
    R, t = T_c_w_last[:3, :3], T_c_w_last[:3, 3]
    c = -R.T @ t
    g = float(np.linalg.norm(c))
    u = c / max(g, 1e-300)
    # c(dtheta, dt) = -R^T Exp(-dtheta) (t + dt): dc/dtheta = -R^T [t]_x, dc/dt = -R^T
    return g, np.r_[u @ (-R.T @ skew(t)), u @ (-R.T)]


@dataclass(frozen=True)
class NormalEquations:
    """J^T J and J^T r of the free poses (F-1 of them) and the points, in blocks:
    U (F-1, 6, 6), V (N, 3, 3), W (F-1, N, 6, 3), b_c (F-1, 6), b_p (N, 3)."""

    U: np.ndarray
    V: np.ndarray
    W: np.ndarray
    b_c: np.ndarray
    b_p: np.ndarray


def normal_equations(r: np.ndarray, J_pose: np.ndarray, J_point: np.ndarray,
                     weights: np.ndarray, sigma_px: float) -> NormalEquations:
    """Blocks of the weighted normal equations of residuals (F, N, 2) px with their
    Jacobians (F, N, 2, 6) and (F, N, 2, 3), weights (F, N) (Huber), whitened by
    ``sigma_px``. View 0 is held fixed."""
    n_views, n_points = r.shape[:2]
    # the kernel reads without bounds checks: a mismatch must not reach it
    if (r.shape != (n_views, n_points, 2) or J_pose.shape != (n_views, n_points, 2, POSE_DIM)
            or J_point.shape != (n_views, n_points, 2, 3)
            or np.shape(weights) != (n_views, n_points)):
        raise ValueError(f"shapes {r.shape}, {J_pose.shape}, {J_point.shape}, "
                         f"{np.shape(weights)} do not match")
    U = np.zeros((n_views - 1, POSE_DIM, POSE_DIM))
    V = np.zeros((n_points, 3, 3))
    W = np.empty((n_views - 1, n_points, POSE_DIM, 3))
    b_c = np.zeros((n_views - 1, POSE_DIM))
    b_p = np.zeros((n_points, 3))
    s = np.ascontiguousarray(weights, dtype=np.float64) / sigma_px**2
    _normal_equations_kernel(np.ascontiguousarray(r, dtype=np.float64),
                             np.ascontiguousarray(J_pose, dtype=np.float64),
                             np.ascontiguousarray(J_point, dtype=np.float64), s,
                             U, V, W, b_c, b_p)
    return NormalEquations(U, V, W, b_c, b_p)


@njit(cache=True, nogil=True)
def _normal_equations_kernel(r: np.ndarray, J_pose: np.ndarray, J_point: np.ndarray,
                             s: np.ndarray, U: np.ndarray, V: np.ndarray, W: np.ndarray,
                             b_c: np.ndarray, b_p: np.ndarray) -> None:
    """Accumulates :func:`normal_equations`' blocks (zeroed by the caller; W written) over
    every observation, weight s (F, N) = w / sigma^2: the 6x6, 3x3 and 6x3 products of
    its two Jacobian rows. A compiled loop: as batched matrix products the blocks cost
    several transposed copies of the Jacobians per LM step."""
    for f in range(r.shape[0]):
        for i in range(r.shape[1]):
            w = s[f, i]
            for p in range(3):
                for q in range(3):
                    V[i, p, q] += w * (J_point[f, i, 0, p] * J_point[f, i, 0, q]
                                       + J_point[f, i, 1, p] * J_point[f, i, 1, q])
                b_p[i, p] += w * (J_point[f, i, 0, p] * r[f, i, 0]
                                  + J_point[f, i, 1, p] * r[f, i, 1])
            if f == 0:
                continue  # view 0 is held fixed
            for p in range(6):
                c0, c1 = w * J_pose[f, i, 0, p], w * J_pose[f, i, 1, p]
                for q in range(6):
                    U[f - 1, p, q] += c0 * J_pose[f, i, 0, q] + c1 * J_pose[f, i, 1, q]
                for q in range(3):
                    W[f - 1, i, p, q] = c0 * J_point[f, i, 0, q] + c1 * J_point[f, i, 1, q]
                b_c[f - 1, p] += c0 * r[f, i, 0] + c1 * r[f, i, 1]


def compile_kernels() -> None:
    """Load (or compile) the adjustment's numba kernels now, on a tiny input."""
    J_pose, J_point = np.empty((2, 1, 2, 6)), np.empty((2, 1, 2, 3))
    _jacobians_kernel(np.ones((2, 1, 3)), np.ones((2, 1, 2, 3)), np.ones((2, 3, 3)),
                      J_pose, J_point)
    normal_equations(np.ones((2, 1, 2)), J_pose, J_point, np.ones((2, 1)), 1.0)


def _flat_w(W: np.ndarray) -> np.ndarray:
    """(F', N, 6, 3) -> (6 F', 3 N)."""
    n_f, n_p = W.shape[:2]
    return W.transpose(0, 2, 1, 3).reshape(POSE_DIM * n_f, 3 * n_p)


def _block_diag(blocks: np.ndarray) -> np.ndarray:
    n, k, _ = blocks.shape
    out = np.zeros((n * k, n * k))
    for j in range(n):
        out[j * k:(j + 1) * k, j * k:(j + 1) * k] = blocks[j]
    return out


def _gauge_row(T_c_w: np.ndarray) -> tuple[float, np.ndarray]:
    """g and its row (6 F',) over the free poses (only the last pose's columns)."""
    g, dg = baseline_gauge(T_c_w[-1])
    G = np.zeros(POSE_DIM * (T_c_w.shape[0] - 1))
    G[-POSE_DIM:] = dg
    return g, G


def _solve_step(ne: NormalEquations, lam: float, G: np.ndarray, g_res: float,
                gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """LM step (dc (F', 6), dp (N, 3)) of the damped normal equations with the gauge
    prior gamma (g(x) - g0)^2 (Schur complement on the points)."""
    n_f = ne.U.shape[0]
    V = ne.V * (1.0 + lam * np.eye(3))
    V_inv = np.linalg.inv(V)
    U = _block_diag(ne.U)
    U += lam * np.diag(np.diag(U)) + gamma * np.outer(G, G)
    b_c = ne.b_c.reshape(-1) + gamma * G * g_res
    W = _flat_w(ne.W)
    Y = _flat_w(ne.W @ V_inv)  # W V^-1
    S = U - Y @ W.T
    rhs = -(b_c - Y @ ne.b_p.reshape(-1))
    dc = np.linalg.solve(S, rhs)
    dp = (V_inv @ (-ne.b_p - (W.T @ dc).reshape(-1, 3))[:, :, None])[..., 0]
    return dc.reshape(n_f, POSE_DIM), dp


def _huber_weights(r: np.ndarray, delta_px: float | None) -> np.ndarray:
    """Huber's weights rho'(|r|) / 2|r| (F, N) of residuals (F, N, 2); ones without a
    threshold."""
    norm = np.linalg.norm(r, axis=-1)
    if delta_px is None:
        return np.ones(norm.shape)
    return np.asarray(np.where(norm <= delta_px, 1.0, delta_px / np.maximum(norm, 1e-300)))


def _huber_cost(r: np.ndarray, delta_px: float | None) -> float:
    """Sum of Huber's rho over residuals (F, N, 2): |r|^2 inside the threshold,
    2 delta |r| - delta^2 outside (plain squares without a threshold)."""
    norm2 = np.sum(r**2, axis=-1)
    if delta_px is None:
        return float(np.sum(norm2))
    norm = np.sqrt(norm2)
    return float(np.sum(np.where(norm <= delta_px, norm2, 2 * delta_px * norm - delta_px**2)))


def _levenberg_marquardt(T_c_w: np.ndarray, points_w: np.ndarray, uv_px: np.ndarray,
                         camera: CameraModel, iterations: int, huber_px: float | None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """``iterations`` LM iterations (Huber weights when ``huber_px`` is given), the
    baseline held (module docstring). A trial step's projection keeps d uv / d p_c
    (``CameraModel.project`` gives it with the pixels), so an accepted step is linearised
    without projecting again; a rejected one costs its projection only."""
    g0, _ = _gauge_row(T_c_w)

    def cost_of(T: np.ndarray, r: np.ndarray) -> float:
        g, _ = _gauge_row(T)
        return _huber_cost(r, huber_px) + 1e6 * (g - g0) ** 2

    lam = 1e-4
    Rp, _, uv, duv_dpc = _project_all(T_c_w, points_w, camera)
    r = uv - uv_px
    cost = cost_of(T_c_w, r)
    for _ in range(iterations):
        J_pose, J_point = _jacobians_at(Rp, duv_dpc, T_c_w)
        ne = normal_equations(r, J_pose, J_point, _huber_weights(r, huber_px), 1.0)
        g, G = _gauge_row(T_c_w)
        converged = False
        for _ in range(10):
            dc, dp = _solve_step(ne, lam, G, g - g0, 1e6)
            T_new = update_poses(T_c_w, np.vstack([np.zeros(POSE_DIM), dc]))
            P_new = points_w + dp
            Rp_new, _, uv_new, duv_new = _project_all(T_new, P_new, camera)
            r_new = uv_new - uv_px
            new_cost = cost_of(T_new, r_new)
            if new_cost < cost:
                converged = cost - new_cost < 1e-8 * cost
                T_c_w, points_w, cost = T_new, P_new, new_cost
                Rp, duv_dpc, r = Rp_new, duv_new, r_new
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 10.0
        else:
            break  # no decrease: converged (or stuck)
        if converged:
            break
    return T_c_w, points_w


def bundle_adjust(T_c_w: np.ndarray, points_w: np.ndarray, uv_px: np.ndarray,
                  camera: CameraModel, config: BundleConfig) -> BundleResult:
    """Adjust views 1..F-1 (T_c_w (F, 4, 4)) and points (N, 3) to their pixels in every
    view, uv_px (F, N, 2) (module docstring): robust iterations, outlier points dropped,
    plain iterations."""
    T, P = _levenberg_marquardt(T_c_w, points_w, uv_px, camera, config.robust_iterations,
                                config.huber_px)
    r, z = residuals_px(T, P, uv_px, camera)
    e2 = np.sum(r**2, axis=-1)
    # robust scale of the residuals: |r|^2 / sigma^2 is chi2(2), whose median is 2 ln 2
    sigma2 = max(float(np.median(e2)) / (2 * np.log(2.0)), config.outlier_min_sigma_px**2)
    n_views = uv_px.shape[0]
    bound = chi2_quantile(1.0 - (1.0 - config.outlier_probability) / n_views)
    kept = ~np.any((e2 / sigma2 > bound) | (z <= 0), axis=0)
    T, P = _levenberg_marquardt(T, P[kept], uv_px[:, kept], camera, config.iterations, None)
    r, _ = residuals_px(T, P, uv_px[:, kept], camera)
    n_res = r.size
    n_par = POSE_DIM * (T.shape[0] - 1) + 3 * P.shape[0] - 1
    cost = float(np.sum(r**2))
    sigma = max(np.sqrt(cost / max(n_res - n_par, 1)), config.min_sigma_px)
    return BundleResult(T, P, kept, float(sigma), float(np.sqrt(cost / n_res)), cost)


@dataclass(frozen=True)
class BundleCovariance:
    """Covariance of the free poses and the points in the gauge of the module docstring.

    Attributes:
        C_cc: (6 F', 6 F') of the poses 1..F-1, (dtheta, dt) each.
        C_cp: (6 F', 3 N) cross-covariance of poses and points.
        C_pp: (3 N, 3 N) of the points (point i in rows 3i..3i+2).
    """

    C_cc: np.ndarray
    C_cp: np.ndarray
    C_pp: np.ndarray

    def point_blocks(self) -> np.ndarray:
        """(N, 3, 3) each point's marginal covariance."""
        n = self.C_pp.shape[0] // 3
        idx = np.arange(n)
        blocks = self.C_pp.reshape(n, 3, n, 3)
        return np.asarray(blocks[idx, :, idx, :])


def gauge_covariance(T_c_w: np.ndarray, points_w: np.ndarray, uv_px: np.ndarray,
                     camera: CameraModel, sigma_px: float) -> BundleCovariance:
    """The covariance M^-1 - gamma w w^T of the module docstring at the estimate
    (views T_c_w (F, 4, 4), points (N, 3) seen at uv_px (F, N, 2)), for pixel noise std
    ``sigma_px``."""
    r, J_pose, J_point = jacobians(T_c_w, points_w, uv_px, camera)
    ne = normal_equations(r, J_pose, J_point, np.ones(r.shape[:2]), sigma_px)
    _, G = _gauge_row(T_c_w)
    U = _block_diag(ne.U)
    gamma = float(np.trace(U)) / max(U.shape[0] * float(G @ G), 1e-300)
    V_inv = np.linalg.inv(ne.V)
    W = _flat_w(ne.W)
    Y = _flat_w(ne.W @ V_inv)  # W V^-1
    S = U + gamma * np.outer(G, G) - Y @ W.T
    S_inv = np.linalg.inv(S)
    S_inv = 0.5 * (S_inv + S_inv.T)
    w_c = S_inv @ G
    w_p = -Y.T @ w_c
    C_cc = S_inv - gamma * np.outer(w_c, w_c)
    C_cp = -S_inv @ Y - gamma * np.outer(w_c, w_p)
    C_pp = _block_diag(V_inv) + Y.T @ S_inv @ Y - gamma * np.outer(w_p, w_p)
    return BundleCovariance(C_cc, C_cp, 0.5 * (C_pp + C_pp.T))


def centres_and_depths(T_c_w: np.ndarray, points_w: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3) optical centres and (F, N) depths of the points in every view."""
    return camera_centres_w(T_c_w), points_in_cameras(T_c_w, points_w)[..., 2]
