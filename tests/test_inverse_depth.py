"""Inverse-depth initialisation, conversion to XYZ and the linearity index."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.configuration import ConfigError, section_from_mapping
from monoslam.filters.geometry import rotvec_to_quat
from monoslam.filters.inverse_depth import (
    FeatureInitConfig,
    init_inverse_depth,
    inverse_depth_to_xyz,
    linearity_index,
)
from monoslam.filters.measurement import predict_measurements
from monoslam.filters.state import FeatureKind, FilterState

from tests.numdiff import central_jacobian
from tests.test_measurement import CAMERAS

PIXELS = [(320.0, 240.0), (1.0, 2.0), (637.0, 478.0), (600.0, 30.0)]


def _x_v() -> np.ndarray:
    q = rotvec_to_quat(np.array([0.5, -0.3, 0.8])) * 1.01
    return np.r_[0.4, -1.0, 2.0, q, 0.1, 0.2, 0.3, 0.0, 0.1, 0.2]


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_init_inverse_depth_jacobians(name: str) -> None:
    cam = CAMERAS[name]
    x_v = _x_v()
    for uv in PIXELS:
        uv_a = np.array(uv)
        y, dy_dxv, dy_dm, R_m = init_inverse_depth(x_v, uv_a, cam, 0.7, 0.5, sigma_px=2.0)

        def g(m: np.ndarray) -> np.ndarray:
            return init_inverse_depth(x_v, m[:2], cam, float(m[2]), 0.5)[0]

        def g_v(xv: np.ndarray, uv_a: np.ndarray = uv_a) -> np.ndarray:
            return init_inverse_depth(xv, uv_a, cam, 0.7, 0.5)[0]

        num_v = central_jacobian(g_v, x_v)
        num_m = central_jacobian(g, np.r_[uv_a, 0.7], eps=1e-4)
        np.testing.assert_allclose(dy_dxv, num_v, atol=1e-8)
        np.testing.assert_allclose(dy_dm, num_m, atol=1e-8)
        np.testing.assert_allclose(R_m, np.diag([4.0, 4.0, 0.25]))
        assert y[5] == 0.7


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_initialised_point_projects_back_to_its_pixel(name: str) -> None:
    cam = CAMERAS[name]
    x_v = _x_v()
    state = FilterState(x_v, 1e-4 * np.eye(13))
    ids = [state.add_feature(FeatureKind.INVERSE_DEPTH,
                             *init_inverse_depth(x_v, np.array(uv), cam, 1.0, 0.5))
           for uv in PIXELS]
    pred = predict_measurements(state, cam, ids)
    np.testing.assert_allclose(pred.uv_px, PIXELS, atol=1e-7)
    # any depth along the ray projects to the same pixel from the anchor
    y = state.x[state.slot(ids[0]).sl]
    p_w, _ = inverse_depth_to_xyz(y)
    np.testing.assert_allclose(np.linalg.norm(p_w - x_v[:3]), 1.0)


@pytest.mark.parametrize("rho", [1e-4, 0.3, 2.0])
def test_inverse_depth_to_xyz_jacobian(rho: float) -> None:
    y = np.array([0.1, -0.2, 0.3, 0.7, -0.4, rho])
    _, J = inverse_depth_to_xyz(y)
    # eps 1e-7: truncation error ~ eps^2 / rho^2 relative, rounding ~ 1e-16 / (rho eps)
    num = central_jacobian(lambda v: inverse_depth_to_xyz(v)[0], y, eps=1e-7)
    np.testing.assert_allclose(J, num, rtol=1e-5, atol=1e-4)


def test_linearity_index_values() -> None:
    # a point 2 m straight ahead of its anchor, seen from the anchor: cos(alpha) = 1
    y = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5])
    P = np.diag([0, 0, 0, 0, 0, 0.01**2])
    sigma_d = 0.01 / 0.5**2
    assert linearity_index(y, P, np.zeros(3)) == pytest.approx(4 * sigma_d / 2.0)
    # seen from the side at 90 degrees the depth uncertainty is perpendicular: L = 0
    assert linearity_index(y, P, np.array([2.0, 0.0, 2.0])) == pytest.approx(0.0, abs=1e-12)
    # a large depth uncertainty is far from linear
    assert linearity_index(y, np.diag([0, 0, 0, 0, 0, 0.5**2]), np.zeros(3)) > 1.0


def test_feature_init_config_defaults_and_validation() -> None:
    cfg = FeatureInitConfig()
    assert cfg.method == "inverse_depth" and cfg.linearity_threshold == 0.1
    # the 95% prior interval reaches infinity and 0.5 m
    assert cfg.rho0_inv_m - 2 * cfg.sigma_rho_inv_m <= 0.0
    assert 1 / (cfg.rho0_inv_m + 2 * cfg.sigma_rho_inv_m) == pytest.approx(0.5)
    with pytest.raises(ConfigError, match=r"init\.method"):
        section_from_mapping(FeatureInitConfig, {"method": "magic"}, prefix="init")
    with pytest.raises(ConfigError, match="particles_depth_min_m"):
        section_from_mapping(FeatureInitConfig, {"particles_depth_min_m": 9.0}, prefix="init")


def test_degenerate_inputs_stay_finite() -> None:
    # rho <= 0: beyond infinity, never converted
    y = np.array([0.0, 0.0, 0.0, 0.1, 0.2, -0.01])
    assert linearity_index(y, np.eye(6), np.ones(3)) == float("inf")
    # a ray straight down the world y axis (phi = -90 deg): finite, if huge, Jacobians
    x_v = np.r_[np.zeros(3), rotvec_to_quat(np.array([np.pi / 2, 0.0, 0.0])), np.zeros(6)]
    y, dy_dxv, dy_dm, _ = init_inverse_depth(x_v, np.array([320.0, 240.0]),
                                             CAMERAS["pinhole"], 1.0, 0.5)
    assert np.all(np.isfinite(y)) and np.all(np.isfinite(dy_dxv)) and np.all(np.isfinite(dy_dm))
