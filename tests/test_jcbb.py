"""JCBB (Neira & Tardos 2001): planted compatible sets, brute-force agreement, the sparse
joint innovation covariance, and the node budget."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from monoslam.filters.configuration import ConfigError, section_from_mapping
from monoslam.filters.gating import chi2_quantiles_even_dof
from monoslam.filters.jcbb import (
    JcbbConfig,
    jcbb,
    jcbb_matches,
    jcbb_search,
    joint_innovation_covariance,
)
from monoslam.filters.measurement import innovation_covariances, predict_measurements
from monoslam.filters.state import FeatureKind, FilterState
from threadpoolctl import threadpool_limits

from tests.test_ransac import CAMERA, SIGMA_PX, make_scene


@pytest.fixture(autouse=True)
def _one_blas_thread():
    """OpenBLAS threads made a dense 613x613 EKF update 20 ms instead of 5.4 ms
    single-threaded on a 2-core machine: one BLAS thread."""
    with threadpool_limits(1):
        yield


def _joint_nis(nu: np.ndarray, S: np.ndarray, subset: np.ndarray) -> float:
    rows = np.concatenate([[2 * j, 2 * j + 1] for j in subset]).astype(int)
    v = nu[subset].ravel()
    return float(v @ np.linalg.solve(S[np.ix_(rows, rows)], v))


def _brute_force_max_size(nu: np.ndarray, S: np.ndarray, probability: float) -> int:
    """Largest jointly compatible subset of the individually compatible candidates."""
    N = nu.shape[0]
    thr = chi2_quantiles_even_dof(N, probability)
    indiv = [j for j in range(N) if _joint_nis(nu, S, np.array([j])) < thr[0]]
    for size in range(len(indiv), 0, -1):
        for subset in itertools.combinations(indiv, size):
            if _joint_nis(nu, S, np.array(subset)) < thr[size - 1]:
                return size
    return 0


def _shared_error_problem(
    rng: np.random.Generator, n_in: int, n_out: int, shift_px: float = 8.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Innovations dominated by a common camera error (std 10 px, correlation ~0.98).

    Inliers share the error +shift in u; outliers have -shift. Every candidate alone is well
    inside its 99% gate, only the joint test can tell the groups apart.
    """
    N = n_in + n_out
    H_cam = np.tile(np.eye(2), (N, 1))  # (2N, 2)
    S = 100.0 * H_cam @ H_cam.T + 2.0 * np.eye(2 * N)
    nu = rng.normal(0.0, 1.0, (N, 2))
    nu[:n_in, 0] += shift_px
    nu[n_in:, 0] -= shift_px
    perm = rng.permutation(N)
    rows = (2 * perm[:, None] + np.array([0, 1])).ravel()
    inlier = np.arange(N) < n_in
    return nu[perm], S[np.ix_(rows, rows)], inlier[perm]


def _random_problem(rng: np.random.Generator, N: int) -> tuple[np.ndarray, np.ndarray]:
    """Correlated S from a random sparse-ish H and a random prior; mixed innovations."""
    n = 13 + 3 * N
    A = rng.normal(size=(n, n)) / np.sqrt(n)
    P = A @ A.T + 0.1 * np.eye(n)
    H = np.zeros((2 * N, n))
    for j in range(N):
        H[2 * j : 2 * j + 2, :13] = rng.normal(size=(2, 13))
        H[2 * j : 2 * j + 2, 13 + 3 * j : 16 + 3 * j] = rng.normal(size=(2, 3))
    S = H @ P @ H.T + np.eye(2 * N)
    L = np.linalg.cholesky(S)
    nu = (L @ rng.normal(size=2 * N)).reshape(N, 2)
    bad = rng.random(N) < 0.4
    scale = np.sqrt(np.einsum("nii->n", S.reshape(N, 2, N, 2)[np.arange(N), :, np.arange(N)]))
    nu[bad] += rng.choice([-1.0, 1.0], (bad.sum(), 2)) * 1.6 * scale[bad, None]
    return nu, S


def test_config_section_validates_ranges() -> None:
    assert section_from_mapping(JcbbConfig, {"max_nodes": 200}).max_nodes == 200
    with pytest.raises(ConfigError, match=r"jcbb\.max_nodes"):
        section_from_mapping(JcbbConfig, {"max_nodes": 0}, prefix="jcbb")


def test_finds_planted_compatible_set() -> None:
    rng = np.random.default_rng(3)
    for _ in range(5):
        nu, S, inlier = _shared_error_problem(rng, n_in=7, n_out=3)
        res = jcbb_search(nu, S)
        assert res.complete
        np.testing.assert_array_equal(res.compatible, inlier)
        assert res.joint_nis == pytest.approx(_joint_nis(nu, S, np.flatnonzero(inlier)))


def test_agrees_with_brute_force() -> None:
    rng = np.random.default_rng(11)
    for trial in range(30):
        N = 4 + trial % 7  # 4..10
        nu, S = _random_problem(rng, N)
        res = jcbb_search(nu, S, config=JcbbConfig(probability=0.99))
        assert res.complete
        best = _brute_force_max_size(nu, S, 0.99)
        chosen = np.flatnonzero(res.compatible)
        assert chosen.size == best, trial
        if best:
            thr = chi2_quantiles_even_dof(best, 0.99)[-1]
            assert _joint_nis(nu, S, chosen) < thr
            assert res.joint_nis == pytest.approx(_joint_nis(nu, S, chosen), rel=1e-9)


def test_candidates_mask_and_lazy_columns() -> None:
    rng = np.random.default_rng(5)
    nu, S, inlier = _shared_error_problem(rng, n_in=6, n_out=2)
    cand = np.ones(8, bool)
    cand[np.flatnonzero(inlier)[0]] = False  # one feature has no candidate
    calls: list[int] = []

    def column(j: int) -> np.ndarray:
        calls.append(j)
        return S[:, 2 * j : 2 * j + 2]

    a = jcbb(nu, S, cand)
    b = jcbb(nu, column, cand)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, inlier & cand)
    assert len(calls) == len(set(calls))  # each column block evaluated once
    assert not np.isin(np.flatnonzero(~cand), calls).any()


def test_individually_incompatible_candidate_is_never_paired() -> None:
    nu = np.array([[0.5, 0.0], [40.0, 0.0], [-0.3, 0.2]])
    S = np.eye(6) * 4.0
    np.testing.assert_array_equal(jcbb(nu, S), [True, False, True])


def test_node_budget_bounds_work_and_keeps_compatibility() -> None:
    rng = np.random.default_rng(9)
    nu, S, _ = _shared_error_problem(rng, n_in=12, n_out=12, shift_px=6.0)
    full = jcbb_search(nu, S, config=JcbbConfig(max_nodes=10_000_000))
    capped = jcbb_search(nu, S, config=JcbbConfig(max_nodes=30))
    assert capped.nodes <= 30 and not capped.complete
    chosen = np.flatnonzero(capped.compatible)
    assert chosen.size >= 1
    assert _joint_nis(nu, S, chosen) < chi2_quantiles_even_dof(chosen.size, 0.99)[-1]
    assert full.complete and full.compatible.sum() >= chosen.size


def test_all_compatible_visits_about_n_nodes() -> None:
    rng = np.random.default_rng(2)
    nu, S, _ = _shared_error_problem(rng, n_in=60, n_out=0)
    res = jcbb_search(nu, S)
    assert res.compatible.all() and res.complete
    assert res.nodes <= 61


def _dense_h(pred, n: int) -> np.ndarray:
    """The dense (2N, n) H, for checking the sparse products."""
    H = np.zeros((2 * len(pred), n))
    for i in range(len(pred)):
        H[2 * i : 2 * i + 2, :13] = pred.dh_dxv[i]
        k = int(pred.sizes[i])
        H[2 * i : 2 * i + 2, pred.starts[i] : pred.starts[i] + k] = pred.dh_dy[i, :, :k]
    return H


def test_joint_innovation_covariance_matches_dense_product() -> None:
    rng = np.random.default_rng(8)
    x_v = np.r_[0.1, -0.05, 0.0, 1.0, 0.02, -0.01, 0.0, np.zeros(6)]
    A = rng.normal(size=(13, 13)) * 0.01
    state = FilterState(x_v, A @ A.T + 1e-6 * np.eye(13))
    kinds = [FeatureKind.INVERSE_DEPTH, FeatureKind.XYZ] * 4 + [FeatureKind.XYZ]  # XYZ last
    for kind in kinds:
        J_v = rng.normal(size=(kind.value, 13)) * 0.1  # correlated with the camera
        if kind is FeatureKind.XYZ:
            y = np.r_[rng.uniform(-1, 1, 2), rng.uniform(2, 5)]
        else:
            y = np.r_[rng.normal(0, 0.05, 3), rng.normal(0, 0.3, 2), rng.uniform(0.2, 0.5)]
        state.add_feature(kind, y, J_v, np.eye(kind.value), 1e-4 * np.eye(kind.value))
    pred = predict_measurements(state, CAMERA)
    idx = np.array([8, 0, 3, 5, 1])  # any order, the XYZ feature at the end of the state first
    S = joint_innovation_covariance(state, pred, idx, 1.5)
    H = _dense_h(pred, state.n)
    rows = (2 * idx[:, None] + np.array([0, 1])).ravel()
    dense = H[rows] @ state.P @ H[rows].T + 1.5**2 * np.eye(rows.size)
    np.testing.assert_allclose(S, dense, rtol=1e-10, atol=1e-12 * np.abs(dense).max())
    assert np.array_equal(S, S.T)
    S_diag = innovation_covariances(state, pred, 1.5)[idx]
    for c in range(idx.size):
        np.testing.assert_allclose(S[2 * c : 2 * c + 2, 2 * c : 2 * c + 2], S_diag[c],
                                   rtol=1e-10)


def test_jcbb_matches_maps_back_to_prediction_rows() -> None:
    rng = np.random.default_rng(21)
    scene = make_scene(rng, n_features=30)
    pred = predict_measurements(scene.state, CAMERA)
    matched = np.ones(30, bool)
    matched[::4] = False
    res = jcbb_matches(scene.state, pred, scene.z_px, matched, SIGMA_PX)
    assert res.compatible.shape == (30,)
    assert not (res.compatible & ~matched).any()
    np.testing.assert_array_equal(res.compatible, matched & ~scene.outlier)


def _ekf_matches(rng: np.random.Generator, lo_px: float, hi_px: float):
    scene = make_scene(rng, n_features=40)
    pred = predict_measurements(scene.state, CAMERA)
    truth = predict_measurements(scene.state, CAMERA, x=scene.x_true, with_jacobians=False)
    z = truth.uv_px + SIGMA_PX * rng.normal(size=truth.uv_px.shape)
    n_out = int(scene.outlier.sum())
    angle = rng.uniform(0, 2 * np.pi, n_out)
    z[scene.outlier] += rng.uniform(lo_px, hi_px, n_out)[:, None] * np.column_stack(
        [np.cos(angle), np.sin(angle)])
    S = joint_innovation_covariance(scene.state, pred, np.arange(len(pred)), SIGMA_PX)
    return z - pred.uv_px, S, scene.outlier


@pytest.mark.parametrize(("lo_px", "hi_px", "min_precision", "min_recall"),
                         [(20.0, 80.0, 1.0, 0.97), (8.0, 15.0, 0.95, 0.85)])
def test_rejects_outliers_on_an_ekf_prediction(
    lo_px: float, hi_px: float, min_precision: float, min_recall: float
) -> None:
    """30 % outliers on a camera-dominated prior (S about 5 px). Gross ones (20-80 px) are
    mostly outside their gates; 8-15 px ones sit inside and only the joint test sees them
    (measured with the default 1000-node budget: precision 0.985, recall 0.93)."""
    rng = np.random.default_rng(14)
    tp = fp = fn = 0
    for _ in range(5):
        nu, S, outlier = _ekf_matches(rng, lo_px, hi_px)
        keep = jcbb(nu, S)
        tp += int((keep & ~outlier).sum())
        fp += int((keep & outlier).sum())
        fn += int((~keep & ~outlier).sum())
    assert tp / (tp + fp) >= min_precision
    assert tp / (tp + fn) >= min_recall
