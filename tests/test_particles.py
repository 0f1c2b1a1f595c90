"""Delayed initialisation by depth particles (Davison 2003/2007)."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.geometry import rotvec_to_quat
from monoslam.filters.inverse_depth import FeatureInitConfig
from monoslam.filters.particles import DepthParticles, xyz_from_ray
from monoslam.filters.state import FeatureKind, FilterState

from tests.numdiff import central_jacobian
from tests.pointworld import WIDE_CAMERA, project_points
from tests.test_measurement import CAMERAS

P_VV = np.diag([1e-6] * 3 + [1e-7] * 4 + [1e-2] * 6)


def _camera(t_s: float, speed_mps: float = 0.3) -> np.ndarray:
    """A camera sliding sideways along world x, looking along +z."""
    return np.r_[speed_mps * t_s, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, speed_mps, 0, 0, 0, 0, 0]


def _run(point_w: np.ndarray, n_frames: int, rng: np.random.Generator,
         speed_mps: float = 0.3, cfg: FeatureInitConfig | None = None,
         offset_px: float = 0.0) -> tuple[DepthParticles, int | None]:
    cfg = cfg or FeatureInitConfig()
    uv0, _ = project_points(point_w[None], _camera(0.0), WIDE_CAMERA)
    particles = DepthParticles(_camera(0.0), P_VV, uv0[0] + rng.normal(size=2), WIDE_CAMERA,
                               cfg, rng)
    converged_at = None
    for k in range(1, n_frames):
        x_v = _camera(k / 30, speed_mps)
        uv, ok = project_points(point_w[None], x_v, WIDE_CAMERA)
        z = uv[0] + rng.normal(size=2) + np.array([0.0, offset_px])
        particles.update(x_v, P_VV, WIDE_CAMERA, z if ok[0] else None, 1.0)
        if particles.converged and converged_at is None:
            converged_at = k
            break
        if particles.expired:
            break
    return particles, converged_at


@pytest.mark.parametrize("ratio", [0.3, 0.1])
@pytest.mark.parametrize("depth_m", [0.8, 2.5, 4.5])
def test_particles_converge_to_the_true_depth_and_promote_consistently(depth_m, ratio,
                                                                        rng) -> None:
    """Davison's ratio 0.3 promotes after a few frames with a wide (but honest) depth
    covariance; a ratio of 0.1 waits for more parallax and gets within ~10%."""
    point_w = np.array([0.3 * depth_m, -0.1 * depth_m, depth_m])
    cfg = FeatureInitConfig(particles_converged_std_ratio=ratio, particles_max_updates=90)
    particles, k = _run(point_w, 90, rng, cfg=cfg)
    assert k is not None, "no convergence within 3 s of sideways motion at 0.3 m/s"
    true_dist = float(np.linalg.norm(point_w - _camera(k / 30)[:3]))
    assert abs(particles.depth_mean_m - np.linalg.norm(point_w)) < 3 * particles.depth_std_m
    # promote into a filter state: the XYZ point and its covariance cover the truth
    x_v = _camera(k / 30)
    uv, _ = project_points(point_w[None], x_v, WIDE_CAMERA)
    state = FilterState(x_v, P_VV)
    fid = state.add_feature(FeatureKind.XYZ, *particles.to_xyz_feature(x_v, uv[0], WIDE_CAMERA,
                                                                        1.0))
    sl = state.slot(fid).sl
    err = state.x[sl] - point_w
    d2 = float(err @ np.linalg.solve(state.P[sl, sl], err))
    assert d2 < 16.3  # chi2(3) 99.9%
    dist = np.linalg.norm(state.x[sl] - x_v[:3])
    assert abs(dist - true_dist) < 3 * ratio * dist


def test_promoted_depth_errors_match_their_spread_over_seeds() -> None:
    """Consistency over 30 seeds: (d - d_true) / sigma_d has an RMS near 1. Each hypothesis
    refines its own ray (see the module docstring); with a fixed ray from the first pixel
    this RMS measured 1.48 here (overconfident), with the refinement about 0.9."""
    z = []
    for seed in range(30):
        rng = np.random.default_rng(seed)
        point_w = np.array([0.75, -0.25, 2.5])
        cfg = FeatureInitConfig(particles_converged_std_ratio=0.1, particles_max_updates=90)
        particles, k = _run(point_w, 90, rng, cfg=cfg)
        assert k is not None
        dist = np.linalg.norm(particles.points_w() - _camera(k / 30)[:3], axis=1)
        d = particles.weights @ dist
        sigma_d = np.sqrt(particles.weights @ (dist - d) ** 2)
        z.append((d - np.linalg.norm(point_w - _camera(k / 30)[:3])) / sigma_d)
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.6 < rms < 1.25, rms


def test_no_parallax_never_converges_and_expires(rng) -> None:
    cfg = FeatureInitConfig(particles_max_updates=20)
    particles, k = _run(np.array([0.5, 0.2, 3.0]), 60, rng, speed_mps=0.0, cfg=cfg)
    assert k is None and particles.expired and not particles.failed
    assert particles.depth_std_m > 0.3 * particles.depth_mean_m


def test_a_pixel_off_the_epipolar_line_fails_the_feature(rng) -> None:
    particles, k = _run(np.array([0.5, 0.2, 3.0]), 10, rng, offset_px=40.0)
    assert k is None and particles.failed and particles.expired


def test_search_box_covers_the_depth_range(rng) -> None:
    uv0 = np.array([400.0, 260.0])
    particles = DepthParticles(_camera(0.0), P_VV, uv0, WIDE_CAMERA, FeatureInitConfig(), rng)
    x_v = _camera(10 / 30)  # 10 cm to the right: the near end of the ray moves most
    box = particles.search_box(x_v, P_VV, WIDE_CAMERA, 1.0)
    assert box is not None
    u_min, v_min, u_max, v_max = box
    for depth in (0.5, 5.0):
        p_w = particles.points_w()[0 if depth == 0.5 else -1]
        uv, _ = project_points(p_w[None], x_v, WIDE_CAMERA)
        assert u_min <= uv[0, 0] <= u_max and v_min <= uv[0, 1] <= v_max
    assert u_max - u_min > 0.1 * 320 * 0.9  # a real segment: f * baseline / 0.5 m ~ 64 px


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_xyz_from_ray_jacobians(name: str) -> None:
    cam = CAMERAS[name]
    q = rotvec_to_quat(np.array([0.2, 0.5, -0.3])) * 0.99
    x_v = np.r_[0.1, 0.2, -0.3, q, np.zeros(6)]
    m = np.array([5.0, 470.0, 2.5])
    _, J_v, J_m = xyz_from_ray(x_v, m[:2], cam, m[2])
    num_v = central_jacobian(lambda xv: xyz_from_ray(xv, m[:2], cam, m[2])[0], x_v)
    num_m = central_jacobian(lambda mm: xyz_from_ray(x_v, mm[:2], cam, mm[2])[0], m, eps=1e-4)
    np.testing.assert_allclose(J_v, num_v, atol=1e-8)
    np.testing.assert_allclose(J_m, num_m, atol=1e-8)
