"""The EKF update's products against the dense forms they replace.

- ``FilterState.apply_update``'s downdate P - B B^T, made in a reused buffer, is
  bit-identical to ``P - B @ B.T``;
- ``joint_innovation_covariance`` (H P H^T on the rows H touches) equals the product
  with the full (2M, n) H to rounding (the order of the sums differs), on random mixed
  states.
"""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.measurement import predict_measurements
from monoslam.filters.state import CAMERA_DIM
from monoslam.filters.update import (
    ekf_update,
    joint_innovation_covariance,
    lower_triangular_inverse,
)
from threadpoolctl import threadpool_limits

from tests.test_ransac import CAMERA, SIGMA_PX
from tests.test_ransac_vectorised import _mixed_scene


@pytest.fixture(autouse=True)
def _one_blas_thread():
    with threadpool_limits(1):
        yield


def _dense_joint_S(state, pred, idx, sigma_px):
    Hv, Hy = pred.dh_dxv[idx].reshape(-1, CAMERA_DIM), pred.dh_dy[idx]
    cols = np.minimum(pred.starts[idx][:, None] + np.arange(6), state.n - 1)
    M = idx.size
    H = np.zeros((2 * M, state.n))
    H[:, :CAMERA_DIM] = Hv
    for j in range(M):
        np.add.at(H[2 * j:2 * j + 2], (slice(None), cols[j]), Hy[j])
    S = H @ np.asarray(state.P) @ H.T
    S = 0.5 * (S + S.T)
    S[np.diag_indices(2 * M)] += np.repeat(pred.pixel_variances(sigma_px, idx), 2)
    return S


@pytest.mark.parametrize("seed", range(6))
def test_joint_innovation_covariance_equals_the_dense_product(seed: int) -> None:
    scene, rng = _mixed_scene(seed, 0.2)
    state = scene.state
    pred = predict_measurements(state, CAMERA)
    idx = np.sort(rng.choice(len(pred), 5 + seed * 5, replace=False))
    S = joint_innovation_covariance(state, pred, idx, SIGMA_PX)
    ref = _dense_joint_S(state, pred, idx, SIGMA_PX)
    assert np.allclose(S, ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
    assert np.array_equal(S, S.T)
    assert joint_innovation_covariance(state, pred, idx[:0], SIGMA_PX).shape == (0, 0)


@pytest.mark.parametrize("seed", range(4))
def test_update_downdate_is_bit_identical_to_the_dense_product(seed: int) -> None:
    scene, rng = _mixed_scene(seed, 0.0)
    state = scene.state
    pred = predict_measurements(state, CAMERA)
    rows = np.flatnonzero(pred.visible)[: 10 + 5 * seed]
    B = rng.normal(size=(state.n, 2 * rows.size)) * 1e-3
    dx = rng.normal(size=state.n) * 1e-3
    ref_P = np.asarray(state.P).copy()
    ref_x = np.asarray(state.x).copy()
    work = state.copy()
    for _ in range(2):  # the second update reuses the buffer
        ref_P = ref_P - B @ B.T
        ref_x = ref_x + dx
        work.apply_update(dx, downdate=B)
        assert np.array_equal(work.P, ref_P) and np.array_equal(work.x, ref_x)
    # a full update, then a larger state: the buffer grows
    ekf_update(state, pred, rows, scene.z_px[rows], SIGMA_PX)
    assert np.array_equal(state.P, state.P.T)


@pytest.mark.parametrize("m", [1, 2, 7, 50, 116])
def test_lower_triangular_inverse_equals_the_general_inverse(m: int) -> None:
    rng = np.random.default_rng(m)
    A = rng.normal(size=(m, m))
    L = np.linalg.cholesky(A @ A.T + m * np.eye(m))
    X = lower_triangular_inverse(L)
    ref = np.linalg.inv(L)
    assert np.all(np.abs(X - ref) <= 1e-12 * np.abs(ref).max())
    assert not np.triu(X, 1).any()  # lower triangular, exactly
    assert np.allclose(X @ L, np.eye(m), atol=1e-12)
