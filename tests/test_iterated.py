"""Iterated EKF update: equals the EKF with one iteration, and with more iterations
converges towards the MAP estimate on a strongly nonlinear case (close points, a camera
position prior of 10 cm)."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.iterated import iterated_ekf_update
from monoslam.filters.measurement import predict_measurements
from monoslam.filters.state import FeatureKind, FilterState
from monoslam.filters.update import ekf_update
from threadpoolctl import threadpool_limits

from tests.test_ransac import CAMERA, make_scene

SIGMA_PX = 0.5


@pytest.fixture(autouse=True)
def _one_blas_thread():
    """OpenBLAS threads made a dense 613x613 EKF update 20 ms instead of 5.4 ms
    single-threaded on a 2-core machine: one BLAS thread."""
    with threadpool_limits(1):
        yield


def _close_scene(rng: np.random.Generator, r_std_m: float = 0.1, depth_m: tuple = (0.3, 0.6)):
    """XYZ points 0.3-0.6 m away, known to 1 mm; the camera position known to 10 cm and
    its orientation to ~0.02 rad: the projection is far from linear over the prior."""
    n = 12
    uv = np.column_stack([rng.uniform(120, 520, n), rng.uniform(90, 390, n)])
    rays, _ = CAMERA.unproject(uv)
    p_w = rays / rays[:, 2:3] * rng.uniform(*depth_m, n)[:, None]
    x_v_true = np.r_[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, np.zeros(6)]
    std_v = np.r_[np.full(3, r_std_m), np.full(4, 0.01), np.full(6, 0.1)]
    x_v = x_v_true + std_v * rng.normal(size=13)
    state = FilterState(x_v, np.diag(std_v**2))
    std_p = 1e-3
    for p in p_w:
        state.add_feature_with_covariance(
            FeatureKind.XYZ, p + std_p * rng.normal(size=3), std_p**2 * np.eye(3))
    x_true = np.r_[x_v_true, p_w.ravel()]
    truth = predict_measurements(state, CAMERA, x=x_true, with_jacobians=False)
    z = truth.uv_px + SIGMA_PX * rng.normal(size=(n, 2))
    return state, x_true, z


def _map_cost(x: np.ndarray, x0: np.ndarray, P0: np.ndarray, state: FilterState,
              z: np.ndarray) -> float:
    """(x - x0)^T P0^-1 (x - x0) + |z - h(x)|^2 / sigma^2: the cost the IEKF minimises."""
    h = predict_measurements(state, CAMERA, x=x, with_jacobians=False).uv_px
    dx = x - x0
    return float(dx @ np.linalg.solve(P0, dx) + np.sum((z - h) ** 2) / SIGMA_PX**2)


def test_one_iteration_is_the_ekf_update() -> None:
    scene = make_scene(np.random.default_rng(2), n_features=20, outlier_fraction=0.0)
    a, b = scene.state.copy(), scene.state.copy()
    pred = predict_measurements(a, CAMERA)
    rows = np.array([0, 3, 4, 7, 11, 12, 19])
    res = iterated_ekf_update(a, CAMERA, pred, rows, scene.z_px[rows], 1.0, iterations=1)
    ekf_update(b, pred, rows, scene.z_px[rows], 1.0)
    assert res.iterations == 1 and res.step_norms.size == 0
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.P, b.P)


def test_iterations_reduce_the_error_on_a_nonlinear_case() -> None:
    rng = np.random.default_rng(2014)
    err = {1: [], 2: [], 5: []}
    cost = {1: [], 2: [], 5: []}
    for _ in range(12):
        state, x_true, z = _close_scene(rng)
        pred = predict_measurements(state, CAMERA)
        rows = np.flatnonzero(pred.visible)
        x0, P0 = state.x.copy(), state.P.copy()
        for it in err:
            s = state.copy()
            iterated_ekf_update(s, CAMERA, pred, rows, z[rows], SIGMA_PX, iterations=it)
            err[it].append(np.linalg.norm(s.x[:3] - x_true[:3]))
            cost[it].append(_map_cost(s.x, x0, P0, state, z))
    e1, e2, e5 = (np.median(err[i]) for i in (1, 2, 5))
    assert e2 < 0.7 * e1 and e5 < 0.7 * e1
    # Gauss-Newton on the MAP cost: every frame's cost goes down with the re-linearisation
    assert np.all(np.array(cost[5]) <= np.array(cost[1]) + 1e-9)
    assert np.median(cost[5]) < 0.5 * np.median(cost[1])


def test_covariance_stays_symmetric_positive_definite() -> None:
    state, _, z = _close_scene(np.random.default_rng(3))
    pred = predict_measurements(state, CAMERA)
    rows = np.flatnonzero(pred.visible)
    iterated_ekf_update(state, CAMERA, pred, rows, z[rows], SIGMA_PX, iterations=4)
    np.testing.assert_array_equal(state.P, state.P.T)
    assert np.linalg.eigvalsh(state.P).min() > 0


def test_step_tolerance_stops_a_converged_iteration() -> None:
    # far points and a tight prior: nearly linear, the second step is already tiny
    state, _, z = _close_scene(np.random.default_rng(4), r_std_m=0.001, depth_m=(4.0, 8.0))
    pred = predict_measurements(state, CAMERA)
    rows = np.flatnonzero(pred.visible)
    res = iterated_ekf_update(state, CAMERA, pred, rows, z[rows], SIGMA_PX, iterations=10,
                              step_tolerance=1e-6)
    assert res.stopped_early and res.iterations < 10
    assert res.step_norms[-1] < 1e-6
    assert np.all(np.diff(res.step_norms) < 0)  # Gauss-Newton converging


def test_rejects_zero_iterations() -> None:
    state, _, z = _close_scene(np.random.default_rng(5))
    pred = predict_measurements(state, CAMERA)
    with pytest.raises(ValueError, match="iterations"):
        iterated_ekf_update(state, CAMERA, pred, np.arange(3), z[:3], SIGMA_PX, iterations=0)
