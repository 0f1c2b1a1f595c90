"""The frame's shared gain terms (``gain_terms``) against the direct computation.

The reference is the straightforward form they replace: P H^T and S of the subset computed
on their own (``gain_terms.gain_terms`` of the subset, and the dense product with the full
(2M, n) H), the EKF update and 1-point RANSAC without shared terms; on random mixed
states (inverse depth and XYZ, per-feature pixel noise).
"""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.gain_terms import _add_feature_columns, gain_terms, shared_gain
from monoslam.filters.measurement import innovation_covariances, predict_measurements
from monoslam.filters.ransac import RansacConfig, one_point_ransac
from monoslam.filters.state import CAMERA_DIM, FeatureKind
from monoslam.filters.update import ekf_update, joint_innovation_covariance
from threadpoolctl import threadpool_limits

from tests.test_ransac import CAMERA, SIGMA_PX
from tests.test_ransac_vectorised import _mixed_scene
from tests.test_update_vectorised import _dense_joint_S


@pytest.fixture(autouse=True)
def _one_blas_thread():
    with threadpool_limits(1):
        yield


def _dense_PHt(state, pred, idx):
    """(n, 2M) P H^T with the full H."""
    cols = np.minimum(pred.starts[idx][:, None] + np.arange(6), state.n - 1)
    H = np.zeros((2 * idx.size, state.n))
    H[:, :CAMERA_DIM] = pred.dh_dxv[idx].reshape(-1, CAMERA_DIM)
    for j in range(idx.size):
        np.add.at(H[2 * j:2 * j + 2], (slice(None), cols[j]), pred.dh_dy[idx][j])
    return np.asarray(state.P) @ H.T


@pytest.mark.parametrize("seed", range(4))
def test_the_feature_columns_kernel_equals_the_einsum(seed: int) -> None:
    scene, rng = _mixed_scene(seed, 0.0)
    state = scene.state
    pred = predict_measurements(state, CAMERA)
    idx = np.sort(rng.choice(len(pred), 5 + 5 * seed, replace=False))
    cols = np.minimum(pred.starts[idx][:, None] + np.arange(6), state.n - 1)
    Hy = pred.dh_dy[idx]
    base = rng.normal(size=(state.n, 2 * idx.size))
    ref = base + np.einsum("nmk,mik->nmi", np.asarray(state.P)[:, cols], Hy).reshape(
        state.n, 2 * idx.size)
    got = base.copy()
    _add_feature_columns(np.asarray(state.P), cols.astype(np.intp), Hy, got)
    assert _close(got, ref)


def _close(a, b):
    return np.allclose(a, b, rtol=1e-9, atol=1e-9 * max(np.abs(b).max(), 1e-300))


@pytest.mark.parametrize("seed", range(6))
def test_a_subset_of_the_shared_terms_equals_the_subset_computed_alone(seed: int) -> None:
    scene, rng = _mixed_scene(seed, 0.2)
    state = scene.state
    pred = predict_measurements(state, CAMERA)
    rows = np.flatnonzero(pred.visible)
    shared = shared_gain(state, pred, rows, SIGMA_PX)
    assert _close(shared.PHt, _dense_PHt(state, pred, rows))
    assert _close(shared.S, _dense_joint_S(state, pred, rows, SIGMA_PX))
    assert _close(shared.S, joint_innovation_covariance(state, pred, rows, SIGMA_PX))
    for size in (1, rows.size // 2, rows.size):
        idx = np.sort(rng.choice(rows, size, replace=False))
        got = shared.restricted(state, pred, idx, SIGMA_PX)
        assert got is not None
        PHt, S = gain_terms(state, pred, idx, SIGMA_PX)
        assert _close(got[0], PHt) and _close(got[1], S)
        assert np.array_equal(got[1], got[1].T)
        assert not (got[0].flags.writeable or got[1].flags.writeable) or size < rows.size


def test_the_shared_terms_refuse_what_they_do_not_hold() -> None:
    scene, _ = _mixed_scene(0, 0.0)
    state = scene.state
    pred = predict_measurements(state, CAMERA)
    rows = np.flatnonzero(pred.visible)
    shared = shared_gain(state, pred, rows[1:], SIGMA_PX)
    assert shared.restricted(state, pred, rows[1:3], SIGMA_PX) is not None
    assert shared.restricted(state, pred, rows[:3], SIGMA_PX) is None  # a row not held
    assert shared.restricted(state, pred, rows[1:3], 2 * SIGMA_PX) is None
    other = predict_measurements(state, CAMERA)
    assert shared.restricted(state, other, rows[1:3], SIGMA_PX) is None
    copy = state.copy()
    assert shared.restricted(copy, pred, rows[1:3], SIGMA_PX) is None
    state.apply_update(np.zeros(state.n))  # any write: the terms no longer hold
    assert shared.restricted(state, pred, rows[1:3], SIGMA_PX) is None


def test_every_writer_of_the_state_changes_its_version() -> None:
    scene, _ = _mixed_scene(1, 0.0)
    state = scene.state
    seen = {state.version}

    def changed() -> None:
        assert state.version not in seen
        seen.add(state.version)

    ids = state.feature_ids()
    state.set_pixel_noise_ratios(np.asarray(ids[:1]), np.array([1.5]))
    changed()
    x_v, rows = state.camera_rows()
    state.apply_camera_transition(np.asarray(state.x_v), np.eye(CAMERA_DIM),
                                  np.zeros((CAMERA_DIM, CAMERA_DIM)))
    changed()
    state.restore_camera_rows(x_v, rows)
    changed()
    state.apply_update(np.zeros(state.n), downdate=np.zeros((state.n, 2)))
    changed()
    state.add_feature(FeatureKind.XYZ, np.ones(3), np.zeros((3, CAMERA_DIM)), np.eye(3),
                      np.eye(3))
    changed()
    state.remove_features(ids[:2])
    changed()
    state.remove_feature(ids[2])
    changed()
    fid = next(f for f in state.feature_ids()
               if state.slot(f).kind == FeatureKind.INVERSE_DEPTH)
    state.reparametrise(fid, FeatureKind.XYZ, np.ones(3), np.zeros((3, 6)))
    changed()
    state.replace_velocity_prior(np.zeros(3), np.zeros(3), np.eye(6))
    changed()
    state.apply_change_of_coordinates(np.asarray(state.x), np.eye(state.n))
    changed()


@pytest.mark.parametrize("seed", range(6))
def test_the_update_with_shared_terms_equals_the_update_without(seed: int) -> None:
    scene, rng = _mixed_scene(seed, 0.0)
    pred = predict_measurements(scene.state, CAMERA)
    rows = np.flatnonzero(pred.visible)
    idx = np.sort(rng.choice(rows, max(1, rows.size - 4), replace=False))
    ref, work = scene.state.copy(), scene.state.copy()
    ekf_update(ref, pred, idx, scene.z_px[idx], SIGMA_PX)
    ekf_update(work, pred, idx, scene.z_px[idx], SIGMA_PX,
               shared_gain(work, pred, rows, SIGMA_PX))
    assert _close(work.x, ref.x) and _close(work.P, ref.P)
    assert np.array_equal(work.P, work.P.T)
    # stale terms (the state was updated since) are not used: the update is the direct one
    stale = shared_gain(work, pred, rows, SIGMA_PX)
    again_ref = ref.copy()
    pred2 = predict_measurements(ref, CAMERA)
    ekf_update(again_ref, pred2, idx, scene.z_px[idx], SIGMA_PX)
    work.apply_update(np.zeros(work.n))
    ekf_update(work, pred2, idx, scene.z_px[idx], SIGMA_PX, stale)
    assert _close(work.x, again_ref.x) and _close(work.P, again_ref.P)


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("outliers", [0.0, 0.3])
def test_ransac_with_shared_terms_equals_ransac_without(seed: int, outliers: float) -> None:
    scene, _ = _mixed_scene(seed, outliers)
    results = []
    for share in (False, True):
        state = scene.state.copy()
        pred = predict_measurements(state, CAMERA)
        S = innovation_covariances(state, pred, SIGMA_PX)
        matched = pred.visible.copy()
        gain = shared_gain(state, pred, np.flatnonzero(matched), SIGMA_PX) if share else None
        res = one_point_ransac(state, CAMERA, pred, S, scene.z_px, matched, SIGMA_PX,
                               np.random.default_rng(seed), RansacConfig(),
                               shared_gain=gain)
        results.append((state, res))
    (ref, ref_res), (work, res) = results
    assert np.array_equal(res.inliers, ref_res.inliers)
    assert np.array_equal(res.rescued, ref_res.rescued)
    assert _close(work.x, ref.x) and _close(work.P, ref.P)
