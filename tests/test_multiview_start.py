"""The multi-view start on point worlds (monoslam.filters.multiview_start and its parts).

Points in front of a first camera are seen from a few views along a known path, through
the project's camera model (radial-tangential distortion included), with no noise or with
0.5 px of it. The reconstruction must give back the poses, the points and the scale
convention (median depth 1 m in the last view) to rounding without noise, within stated
tolerances with it, with a covariance whose NEES is consistent; a camera that only
rotates, or moves too little, must get no start; a planar scene must start through the
homography. Jacobians are checked against central differences.
"""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.bundle_adjustment import (
    POSE_DIM,
    BundleConfig,
    BundleResult,
    _jacobians_at,
    baseline_gauge,
    bundle_adjust,
    gauge_covariance,
    jacobians,
    normal_equations,
    residuals_px,
    update_poses,
)
from monoslam.filters.camera import CameraModel
from monoslam.filters.gating import chi2_quantile
from monoslam.filters.geometry import invert_pose, quat_to_rotmat, rotvec_to_quat
from monoslam.filters.multiview_start import (
    MultiViewStartConfig,
    hypothesis_cost,
    reconstruct,
)
from monoslam.filters.start_state import camera_state, inverse_depth_from_points
from monoslam.filters.state import CAMERA_DIM, FeatureKind
from monoslam.filters.triangulation import camera_centres_w, points_in_cameras, triangulate
from monoslam.filters.two_view_model import (
    LITTLE_PARALLAX,
    TwoViewConfig,
    two_view_reconstruction,
)

from tests.numdiff import central_jacobian

PINHOLE = CameraModel(320, 240, 250.0, 250.0, 159.5, 119.5)
RADTAN = CameraModel(320, 240, 250.0, 250.0, 159.5, 119.5, "radtan",
                     (-0.25, 0.07, 0.001, -0.0015))
FPS = 30.0
MARGIN_PX = 16.0


def rot(rotvec: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    return np.asarray(quat_to_rotmat(rotvec_to_quat(np.asarray(rotvec, dtype=np.float64))))


def scene_points(rng: np.random.Generator, n: int, depth_m: tuple[float, float] = (2.0, 6.0),
                 plane: bool = False) -> np.ndarray:
    """(n, 3) points in the first camera's view; on the plane z = 3 + 0.3 x - 0.2 y when
    ``plane``."""
    x = rng.uniform(-0.6, 0.6, n)
    y = rng.uniform(-0.45, 0.45, n)
    if plane:  # the ray (x, y, 1) meets the plane at z = 3 / (1 - 0.3 x + 0.2 y)
        z = 3.0 / (1.0 - 0.3 * x + 0.2 * y)
    else:
        z = rng.uniform(*depth_m, n)
    return np.c_[x * z, y * z, z]


def view_path(n_views: int, end_centre_w: tuple[float, float, float],
              end_rotvec: tuple[float, float, float]) -> np.ndarray:
    """(F, 4, 4) T_w_c from the identity to the end pose, centre and rotation vector
    growing as s^1.5 (an accelerating start), with a small wobble."""
    T = np.tile(np.eye(4), (n_views, 1, 1))
    for k in range(n_views):
        s = (k / (n_views - 1)) ** 1.5
        wobble = 0.002 * np.sin(2.0 * k) * (k > 0)
        T[k, :3, :3] = rot(s * np.asarray(end_rotvec) + wobble)
        T[k, :3, 3] = s * np.asarray(end_centre_w)
    return T


def observe(camera: CameraModel, T_w_c: np.ndarray, points_w: np.ndarray, noise_px: float,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (F, K, 2) of the points in view in every frame (with noise) and those
    points (K, 3)."""
    p_c = points_in_cameras(invert_pose(T_w_c), points_w)
    uv = camera.project(p_c.reshape(-1, 3))[0].reshape(p_c.shape[0], -1, 2)
    inside = np.all((p_c[..., 2] > 0.1) & (uv[..., 0] > MARGIN_PX)
                    & (uv[..., 0] < camera.width - 1 - MARGIN_PX)
                    & (uv[..., 1] > MARGIN_PX) & (uv[..., 1] < camera.height - 1 - MARGIN_PX),
                    axis=0)
    uv = uv[:, inside] + rng.normal(0.0, noise_px, uv[:, inside].shape)
    return uv, points_w[inside]


def run(camera: CameraModel, T_w_c: np.ndarray, points_w: np.ndarray, noise_px: float,
        seed: int, config: MultiViewStartConfig | None = None):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    uv, pts = observe(camera, T_w_c, points_w, noise_px, rng)
    n = T_w_c.shape[0]
    out = reconstruct(uv, np.arange(n) / FPS, np.arange(n), camera,
                      config or MultiViewStartConfig(), 1.0)
    return out, pts


def truth_in_gauge(T_w_c: np.ndarray, points_w: np.ndarray, est_last_centre_w: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The true poses and points scaled into the estimate's gauge: the first view is the
    world (true by construction) and the baseline to the last view is the estimate's."""
    k = np.linalg.norm(est_last_centre_w) / np.linalg.norm(T_w_c[-1, :3, 3])
    T = T_w_c.copy()
    T[:, :3, 3] *= k
    return T, points_w * k


SIDEWAYS = ((0.3, 0.02, 0.08), (0.02, -0.06, 0.01))  # end centre (m), end rotation vector


# ------------------------------------------------------------------ Jacobians
@pytest.mark.parametrize("camera", [PINHOLE, RADTAN], ids=["pinhole", "radtan"])
def test_bundle_jacobians_match_central_differences(camera: CameraModel) -> None:
    rng = np.random.default_rng(3)
    T_w_c = view_path(4, *SIDEWAYS)
    uv, pts = observe(camera, T_w_c, scene_points(rng, 40), 0.0, rng)
    T_c_w = invert_pose(T_w_c)
    seen = uv + 0.3
    _, J_pose, J_point = jacobians(T_c_w, pts, seen, camera)
    for view in (1, 3):
        def residual_of_pose(d: np.ndarray, view: int = view) -> np.ndarray:
            delta = np.zeros((T_c_w.shape[0], POSE_DIM))
            delta[view] = d
            return residuals_px(update_poses(T_c_w, delta), pts, seen, camera)[0][view]
        numeric = central_jacobian(residual_of_pose, np.zeros(POSE_DIM))
        analytic = J_pose[view].reshape(-1, POSE_DIM)
        assert np.allclose(analytic, numeric, atol=1e-5 * np.abs(numeric).max())
    for point in (0, 17):
        def residual_of_point(p: np.ndarray, point: int = point) -> np.ndarray:
            moved = pts.copy()
            moved[point] = p
            return residuals_px(T_c_w, moved, seen, camera)[0][:, point]
        numeric = central_jacobian(residual_of_point, pts[point].copy())
        analytic = J_point[:, point].reshape(-1, 3)
        assert np.allclose(analytic, numeric, atol=1e-5 * np.abs(numeric).max())


def test_gauge_and_camera_state_jacobians_match_central_differences() -> None:
    T_w_c = view_path(6, *SIDEWAYS)
    T_c_w = invert_pose(T_w_c)
    a, b = T_c_w[-2], T_c_w[-1]

    def perturbed(T: np.ndarray, d: np.ndarray) -> np.ndarray:
        return update_poses(T[None], d[None])[0]

    _, dg = baseline_gauge(b)
    numeric = central_jacobian(lambda d: np.array([baseline_gauge(perturbed(b, d))[0]]),
                               np.zeros(6))
    assert np.allclose(dg, numeric[0], atol=1e-8)
    x_v, J = camera_state(a, b, 1.0 / FPS)
    numeric = central_jacobian(
        lambda d: camera_state(perturbed(a, d[:6]), perturbed(b, d[6:]), 1.0 / FPS)[0],
        np.zeros(12))
    assert np.allclose(J, numeric, atol=1e-6 * np.abs(numeric).max())
    # the state itself: position, orientation, finite-difference velocities
    assert np.allclose(x_v[0:3], T_w_c[-1, :3, 3])
    assert np.allclose(quat_to_rotmat(x_v[3:7]), T_w_c[-1, :3, :3])
    assert np.allclose(x_v[7:10], (T_w_c[-1, :3, 3] - T_w_c[-2, :3, 3]) * FPS)
    R_ab = T_w_c[-2, :3, :3].T @ T_w_c[-1, :3, :3]
    assert np.allclose(rot(x_v[10:13] / FPS), R_ab, atol=1e-12)


def test_inverse_depth_coordinates_and_their_jacobian() -> None:
    rng = np.random.default_rng(5)
    pts = scene_points(rng, 5)
    anchor = np.array([0.1, -0.2, 0.05])
    Y, J = inverse_depth_from_points(pts, anchor)
    for k in range(5):
        theta, phi, rho = Y[k, 3:]
        m = np.array([np.cos(phi) * np.sin(theta), -np.sin(phi), np.cos(phi) * np.cos(theta)])
        assert np.allclose(Y[k, :3] + m / rho, pts[k])  # Civera 2008's p = x0 + m / rho
        numeric = central_jacobian(
            lambda p: inverse_depth_from_points(p[None], anchor)[0][0], pts[k].copy())
        assert np.allclose(J[k], numeric, atol=1e-7)


def test_the_adjustment_ends_where_the_gradient_vanishes() -> None:
    """On noisy tracks (0.5 px, radtan lens) the adjusted views and points are a
    stationary point: the gradient J^T r over the free poses and the points ends more
    than 1e5 times below where it started, which needs each LM step linearised at the
    state it accepted."""
    rng = np.random.default_rng(13)
    T_w_c = view_path(6, *SIDEWAYS)
    uv, pts = observe(RADTAN, T_w_c, scene_points(rng, 60), 0.5, rng)
    T_c_w = invert_pose(T_w_c)
    start_w = pts + rng.normal(0.0, 0.01, pts.shape)

    def gradient(T: np.ndarray, points: np.ndarray, seen: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        r, J_pose, J_point = jacobians(T, points, seen, RADTAN)
        ne = normal_equations(r, J_pose, J_point, np.ones(r.shape[:2]), 1.0)
        return ne.b_c, ne.b_p

    b_c0, b_p0 = gradient(T_c_w, start_w, uv)
    ba = bundle_adjust(T_c_w, start_w, uv, RADTAN, BundleConfig())
    assert ba.kept.sum() >= 0.9 * len(pts)
    b_c, b_p = gradient(ba.T_c_w, ba.points_w, uv[:, ba.kept])
    assert np.abs(b_c).max() < 1e-5 * np.abs(b_c0).max()
    assert np.abs(b_p).max() < 1e-5 * np.abs(b_p0).max()


def test_normal_equations_equal_the_sums_over_observations() -> None:
    """The batched blocks against the straightforward sums, one observation at a time,
    on random residuals, Jacobians and weights."""
    rng = np.random.default_rng(11)
    n_views, n_points = 4, 7
    r = rng.normal(size=(n_views, n_points, 2))
    J_pose = rng.normal(size=(n_views, n_points, 2, POSE_DIM))
    J_point = rng.normal(size=(n_views, n_points, 2, 3))
    w = rng.uniform(0.1, 1.0, size=(n_views, n_points))
    sigma = 0.7
    ne = normal_equations(r, J_pose, J_point, w, sigma)
    U = np.zeros((n_views, POSE_DIM, POSE_DIM))
    V = np.zeros((n_points, 3, 3))
    W = np.zeros((n_views, n_points, POSE_DIM, 3))
    b_c = np.zeros((n_views, POSE_DIM))
    b_p = np.zeros((n_points, 3))
    for f in range(n_views):
        for i in range(n_points):
            s = w[f, i] / sigma**2
            U[f] += s * J_pose[f, i].T @ J_pose[f, i]
            V[i] += s * J_point[f, i].T @ J_point[f, i]
            W[f, i] = s * J_pose[f, i].T @ J_point[f, i]
            b_c[f] += s * J_pose[f, i].T @ r[f, i]
            b_p[i] += s * J_point[f, i].T @ r[f, i]
    # view 0 is held fixed: its blocks are not among the unknowns
    for got, want in ((ne.U, U[1:]), (ne.V, V), (ne.W, W[1:]), (ne.b_c, b_c[1:]),
                      (ne.b_p, b_p)):
        assert got.shape == want.shape
        assert np.allclose(got, want, rtol=1e-12, atol=1e-12)
    # the compiled accumulation reads without bounds checks: mismatched shapes are refused
    with pytest.raises(ValueError, match="do not match"):
        normal_equations(r, J_pose[:, :-1], J_point, w, sigma)
    T_c_w = np.tile(np.eye(4), (n_views, 1, 1))
    with pytest.raises(ValueError, match="do not match"):
        _jacobians_at(np.zeros((n_views, n_points, 2)), J_point, T_c_w)


def test_gauge_covariance_is_the_bordered_system_inverse() -> None:
    rng = np.random.default_rng(7)
    T_w_c = view_path(4, *SIDEWAYS)
    uv, pts = observe(PINHOLE, T_w_c, scene_points(rng, 15), 0.0, rng)
    T_c_w = invert_pose(T_w_c)
    sigma = 0.5
    cov = gauge_covariance(T_c_w, pts, uv, PINHOLE, sigma)
    # dense information matrix of the free poses and the points, and the gauge row
    r, J_pose, J_point = jacobians(T_c_w, pts, uv, PINHOLE)
    ne = normal_equations(r, J_pose, J_point, np.ones(r.shape[:2]), sigma)
    n_c, n_p = 6 * ne.U.shape[0], 3 * ne.V.shape[0]
    A = np.zeros((n_c + n_p, n_c + n_p))
    for k in range(ne.U.shape[0]):
        A[6 * k:6 * k + 6, 6 * k:6 * k + 6] = ne.U[k]
    for k in range(ne.V.shape[0]):
        A[n_c + 3 * k:n_c + 3 * k + 3, n_c + 3 * k:n_c + 3 * k + 3] = ne.V[k]
    W = ne.W.transpose(0, 2, 1, 3).reshape(n_c, n_p)
    A[:n_c, n_c:] = W
    A[n_c:, :n_c] = W.T
    G = np.zeros(n_c + n_p)
    G[n_c - 6:n_c] = baseline_gauge(T_c_w[-1])[1]
    assert np.linalg.matrix_rank(A, tol=1e-9 * np.abs(A).max()) == n_c + n_p - 1  # scale
    bordered = np.block([[A, G[:, None]], [G[None, :], np.zeros((1, 1))]])
    expected = np.linalg.inv(bordered)[:-1, :-1]
    C = np.block([[cov.C_cc, cov.C_cp], [cov.C_cp.T, cov.C_pp]])
    assert np.allclose(C, expected, atol=1e-9 * np.abs(expected).max())
    assert np.allclose(G @ C, 0.0, atol=1e-9 * np.abs(C).max())


def test_triangulation_from_several_views_is_exact_without_noise() -> None:
    rng = np.random.default_rng(11)
    T_w_c = view_path(5, *SIDEWAYS)
    pts = scene_points(rng, 50)
    T_c_w = invert_pose(T_w_c)
    p_c = points_in_cameras(T_c_w, pts)
    m = p_c[..., :2] / p_c[..., 2:3]
    seen = rng.uniform(size=m.shape[:2]) < 0.7
    seen[0] = seen[-1] = True
    found, ok = triangulate(T_c_w, m, seen)
    assert ok.all()
    assert np.allclose(found, pts, atol=1e-9)


# ------------------------------------------------------------------ reconstruction
@pytest.mark.parametrize("camera", [PINHOLE, RADTAN], ids=["pinhole", "radtan"])
def test_noise_free_views_give_poses_points_and_scale(camera: CameraModel) -> None:
    T_w_c = view_path(10, *SIDEWAYS)
    out, pts = run(camera, T_w_c, scene_points(np.random.default_rng(1), 300), 0.0, 1)
    assert not isinstance(out, str), out
    assert out.model == "essential"
    assert len(out.points_w) >= 0.95 * len(pts)
    # the scale convention: median depth 1 m in the last view
    depth_last = points_in_cameras(invert_pose(out.T_w_c[-1:]), out.points_w)[0, :, 2]
    assert np.median(depth_last) == pytest.approx(1.0, abs=1e-12)
    k = 1.0 / np.median(points_in_cameras(invert_pose(T_w_c[-1:]), pts)[0, :, 2])
    assert np.allclose(out.T_w_c[:, :3, 3], k * T_w_c[:, :3, 3], atol=1e-8)
    assert np.allclose(out.T_w_c[:, :3, :3], T_w_c[:, :3, :3], atol=1e-8)
    assert np.allclose(out.points_w, k * pts[out.track_index], atol=1e-7)
    assert np.allclose(out.x_v[7:10], k * (T_w_c[-1, :3, 3] - T_w_c[-2, :3, 3]) * FPS,
                       atol=1e-6)
    assert np.array_equal(out.uv_px, observe(camera, T_w_c, pts, 0.0,
                                             np.random.default_rng(0))[0][-1, out.track_index])


NOISE_SEEDS = range(8)


def mean_nees_bounds(total_dof: int, dof_per_sample: int) -> tuple[float, float]:
    """95 % bounds of the mean NEES per sample of ``dof_per_sample``, chi2(total) * dof /
    total, by the Wilson-Hilferty approximation of the chi2 quantiles."""
    z, a = 1.96, 2.0 / (9.0 * total_dof)
    return (dof_per_sample * (1 - a - z * np.sqrt(a)) ** 3,
            dof_per_sample * (1 - a + z * np.sqrt(a)) ** 3)


def test_noisy_views_within_tolerance_and_consistent_covariance() -> None:
    """0.5 px of noise: the last camera within 2 % of the baseline and 0.3 deg, the
    points' joint NEES over the seeds inside its 95 % chi2 bounds (mean near 3 per
    point), the last camera's position NEES too."""
    T_w_c = view_path(10, *SIDEWAYS)
    nees_points, dof_points, nees_camera = 0.0, 0, []
    per_point = []
    for seed in NOISE_SEEDS:
        out, pts = run(RADTAN, T_w_c, scene_points(np.random.default_rng(100 + seed), 300),
                       0.5, seed)
        assert not isinstance(out, str), out
        assert out.sigma_px == pytest.approx(0.5, rel=0.15)  # the residuals' estimate
        T_true, p_true = truth_in_gauge(T_w_c, pts, out.T_w_c[-1, :3, 3])
        baseline = np.linalg.norm(T_true[-1, :3, 3])
        assert np.linalg.norm(out.x_v[:3] - T_true[-1, :3, 3]) < 0.02 * baseline
        R_err = out.T_w_c[-1, :3, :3].T @ T_true[-1, :3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.3
        e = (out.points_w - p_true[out.track_index]).reshape(-1)
        C_pp = out.P[CAMERA_DIM:, CAMERA_DIM:]
        nees_points += float(e @ np.linalg.solve(C_pp, e))
        dof_points += e.size
        blocks = out.point_covariances()
        e3 = e.reshape(-1, 3)
        per_point.append(np.einsum("ni,ni->n", e3,
                                   np.linalg.solve(blocks, e3[:, :, None])[..., 0]))
        e_r = out.x_v[:3] - T_true[-1, :3, 3]
        nees_camera.append(float(e_r @ np.linalg.pinv(out.P_vv[:3, :3], rcond=1e-9) @ e_r))
    lo, hi = mean_nees_bounds(dof_points, 3)
    assert lo <= 3.0 * nees_points / dof_points <= hi
    assert 2.0 <= float(np.mean(np.concatenate(per_point))) <= 4.0
    # the baseline gauge leaves the last centre two degrees of freedom (across c)
    lo, hi = mean_nees_bounds(2 * len(nees_camera), 2)
    assert lo <= float(np.mean(nees_camera)) <= hi


def test_filter_coordinates_carry_the_covariance() -> None:
    T_w_c = view_path(10, *SIDEWAYS)
    out, _ = run(RADTAN, T_w_c, scene_points(np.random.default_rng(2), 300), 0.5, 2)
    assert not isinstance(out, str), out
    fc = out.filter_coordinates()
    assert 0 < out.xyz.sum() < len(out.xyz)  # both kinds present at this parallax
    assert len(fc.kinds) == len(out.points_w)
    assert fc.x.shape == (CAMERA_DIM + sum(k.value for k in fc.kinds),)
    assert np.array_equal(fc.P[:CAMERA_DIM, :CAMERA_DIM], out.P_vv)
    row = CAMERA_DIM
    Y, J = inverse_depth_from_points(out.points_w, np.zeros(3))
    for i, kind in enumerate(fc.kinds):
        block = fc.P[row:row + kind.value, row:row + kind.value]
        if kind == FeatureKind.XYZ:
            assert np.allclose(fc.x[row:row + 3], out.points_w[i])
            assert np.allclose(block, out.point_covariances()[i])
        else:
            assert np.allclose(fc.x[row:row + 6], Y[i])
            assert np.allclose(block, J[i] @ out.point_covariances()[i] @ J[i].T)
            assert np.allclose(block[:3], 0.0)  # the anchor: the first view's centre
        row += kind.value
    assert np.all(np.linalg.eigvalsh(fc.P) > -1e-12 * np.abs(fc.P).max())


# ------------------------------------------------------------------ degenerate motions
@pytest.mark.parametrize("noise_px", [0.0, 0.5])
def test_pure_rotation_gives_no_start(noise_px: float) -> None:
    T_w_c = view_path(10, (0.0, 0.0, 0.0), (0.03, 0.12, 0.02))
    out, _ = run(PINHOLE, T_w_c, scene_points(np.random.default_rng(3), 300), noise_px, 3)
    assert out == LITTLE_PARALLAX


def test_too_little_parallax_gives_no_start() -> None:
    # 5 mm at 2-6 m: 0.05-0.14 deg of parallax, under 9 noise stds of 0.25 px (0.52 deg)
    T_w_c = view_path(10, (0.005, 0.0, 0.002), (0.0, -0.02, 0.0))
    out, _ = run(PINHOLE, T_w_c, scene_points(np.random.default_rng(4), 300), 0.5, 4)
    assert out == LITTLE_PARALLAX


def test_planar_scene_starts_through_the_homography() -> None:
    T_w_c = view_path(10, *SIDEWAYS)
    rng = np.random.default_rng(6)
    pts = scene_points(rng, 300, plane=True)
    uv, pts = observe(PINHOLE, T_w_c, pts, 0.0, rng)
    rays, _ = PINHOLE.unproject(uv.reshape(-1, 2))
    m = rays[:, :2].reshape(uv.shape)
    found = two_view_reconstruction(m[0], m[-1], PINHOLE.focal_px, TwoViewConfig())
    assert found.model == "homography" and found.ratio_h > 0.45
    out, pts = run(PINHOLE, T_w_c, pts, 0.0, 6)
    assert not isinstance(out, str), out
    assert out.model == "homography"
    T_true, p_true = truth_in_gauge(T_w_c, pts, out.T_w_c[-1, :3, 3])
    assert np.allclose(out.T_w_c, T_true, atol=1e-7)
    assert np.allclose(out.points_w, p_true[out.track_index], atol=1e-6)


def test_depth_variation_selects_the_essential_matrix() -> None:
    T_w_c = view_path(10, *SIDEWAYS)
    rng = np.random.default_rng(8)
    uv, _ = observe(PINHOLE, T_w_c, scene_points(rng, 300, depth_m=(1.0, 8.0)), 0.5, rng)
    rays, _ = PINHOLE.unproject(uv.reshape(-1, 2))
    m = rays[:, :2].reshape(uv.shape)
    found = two_view_reconstruction(m[0], m[-1], PINHOLE.focal_px, TwoViewConfig())
    assert found.failure is None
    assert found.model == "essential" and found.ratio_h < 0.45


def test_outlier_tracks_are_dropped() -> None:
    T_w_c = view_path(10, *SIDEWAYS)
    rng = np.random.default_rng(9)
    uv, pts = observe(PINHOLE, T_w_c, scene_points(rng, 300), 0.3, rng)
    # a tenth of the tracks jump by 3 px in some frame (a KLT track that slips onto a
    # neighbouring corner) and stay there
    bad = np.arange(0, uv.shape[1], 10)
    jump_frame = rng.integers(2, 10, bad.size)
    angle = rng.uniform(0.0, 2 * np.pi, bad.size)
    for k, j, a in zip(bad, jump_frame, angle):
        uv[j:, k] += 3.0 * np.array([np.cos(a), np.sin(a)])
    out = reconstruct(uv, np.arange(10) / FPS, np.arange(10), PINHOLE,
                      MultiViewStartConfig(bundle=BundleConfig()), 1.0)
    assert not isinstance(out, str), out
    assert np.isin(out.track_index, bad).sum() <= 0.1 * bad.size
    T_true, _ = truth_in_gauge(T_w_c, pts, out.T_w_c[-1, :3, 3])
    assert np.linalg.norm(out.x_v[:3] - T_true[-1, :3, 3]) < 0.02 * np.linalg.norm(
        T_true[-1, :3, 3])
    assert camera_centres_w(invert_pose(out.T_w_c)).shape == (10, 3)


def _adjusted(n_kept: int, n_tracks: int, rms_px: float, n_views: int) -> BundleResult:
    """A BundleResult with ``n_kept`` of ``n_tracks`` points and that RMS residual."""
    kept = np.arange(n_tracks) < n_kept
    cost = rms_px**2 * 2 * n_views * n_kept
    return BundleResult(np.tile(np.eye(4), (n_views, 1, 1)), np.zeros((n_kept, 3)), kept,
                        0.25, rms_px, cost)


def test_hypothesis_cost_counts_the_tracks_a_hypothesis_drops() -> None:
    """A hypothesis that fits a subset more tightly and drops the rest (a wrong planar
    solution) must cost more than one that explains every track within the noise; among
    hypotheses keeping the same tracks the smaller residual wins."""
    config = BundleConfig()
    n_tracks, n_views, sigma = 300, 10, 0.25
    right = _adjusted(290, n_tracks, 0.2, n_views)
    wrong = _adjusted(150, n_tracks, 0.05, n_views)
    assert right.cost > wrong.cost
    c_right = hypothesis_cost(right, n_tracks, n_views, sigma, config)
    c_wrong = hypothesis_cost(wrong, n_tracks, n_views, sigma, config)
    assert c_right < c_wrong
    bound = chi2_quantile(config.outlier_probability, 2 * n_views)
    assert np.isclose(c_wrong, wrong.cost / sigma**2 + 150 * bound)
    tight = _adjusted(290, n_tracks, 0.1, n_views)
    assert hypothesis_cost(tight, n_tracks, n_views, sigma, config) < c_right
