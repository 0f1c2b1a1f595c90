"""FilterState: add / remove / reparametrise keep x and P equal to a dense reference."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.inverse_depth import inverse_depth_to_xyz
from monoslam.filters.state import CAMERA_DIM, FeatureKind, FilterState


def _spd(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A @ A.T / n + 0.1 * np.eye(n)


def _dense_add(x, P, y, J_v, J_m, R_m):
    """Textbook augmentation: [x; g(x_v, m)] with J = [[I, 0], [J_v 0, J_m]]."""
    n, k, m = x.size, y.size, R_m.shape[0]
    J = np.zeros((n + k, n + m))
    J[:n, :n] = np.eye(n)
    J[n:, :CAMERA_DIM] = J_v
    J[n:, n:] = J_m
    big = np.zeros((n + m, n + m))
    big[:n, :n] = P
    big[n:, n:] = R_m
    return np.r_[x, y], J @ big @ J.T


def test_add_remove_reparametrise_match_dense_reference(rng) -> None:
    x_v = rng.normal(size=13)
    P_vv = _spd(rng, 13)
    state = FilterState(x_v, P_vv, capacity=14)  # forces several reallocations
    x_ref, P_ref = x_v.copy(), P_vv.copy()
    order: list[int] = []
    for i in range(7):
        kind = FeatureKind.INVERSE_DEPTH if i % 2 else FeatureKind.XYZ
        k = kind.value
        y = rng.normal(size=k)
        if kind is FeatureKind.INVERSE_DEPTH:
            y[5] = 0.5 + rng.uniform()
        J_v, J_m, R_m = rng.normal(size=(k, 13)), rng.normal(size=(k, 3)), _spd(rng, 3)
        order.append(state.add_feature(kind, y, J_v, J_m, R_m))
        x_ref, P_ref = _dense_add(x_ref, P_ref, y, J_v, J_m, R_m)
    np.testing.assert_allclose(state.x, x_ref)
    np.testing.assert_allclose(state.P, P_ref, atol=1e-12)
    assert state.feature_ids() == order and len(set(order)) == 7
    assert state.capacity >= state.n == 13 + 4 * 3 + 3 * 6

    # remove the third feature: marginalisation drops its rows and columns
    victim = order[2]
    sl = state.slot(victim).sl
    keep = np.r_[0:sl.start, sl.stop:state.n]
    x_ref, P_ref = state.x[keep], state.P[np.ix_(keep, keep)]  # exact: a pure deletion
    state.remove_feature(victim)
    np.testing.assert_array_equal(state.x, x_ref)
    np.testing.assert_array_equal(state.P, P_ref)
    assert victim not in state and state.feature_ids() == order[:2] + order[3:]

    # inverse depth -> XYZ in the middle of the state: y_new = g(y), J = dg/dy
    fid = order[3]
    slot = state.slot(fid)
    assert slot.kind is FeatureKind.INVERSE_DEPTH
    p_w, J = inverse_depth_to_xyz(state.x[slot.sl])
    T = np.zeros((state.n - 3, state.n))
    T[: slot.start, : slot.start] = np.eye(slot.start)
    T[slot.start : slot.start + 3, slot.sl] = J
    T[slot.start + 3 :, slot.sl.stop :] = np.eye(state.n - slot.sl.stop)
    x_ref = np.r_[x_ref[: slot.start], p_w, x_ref[slot.sl.stop :]]
    P_ref = T @ P_ref @ T.T
    state.reparametrise(fid, FeatureKind.XYZ, p_w, J)
    np.testing.assert_allclose(state.x, x_ref, atol=1e-14)
    np.testing.assert_allclose(state.P, P_ref, atol=1e-11)
    assert state.slot(fid).kind is FeatureKind.XYZ
    # later slots moved by -3, ids are unchanged
    starts = [s.start for s in state.slots()]
    sizes = [s.size for s in state.slots()]
    assert starts == list(np.cumsum([13] + sizes[:-1]))
    # positive semi-definite (each 6-d feature came from a 3-d measurement: rank deficient)
    assert np.linalg.eigvalsh(state.P).min() > -1e-10


def test_growth_in_a_reparametrisation_to_larger_size(rng) -> None:
    state = FilterState(rng.normal(size=13), _spd(rng, 13), capacity=13)
    a = state.add_feature(FeatureKind.XYZ, rng.normal(size=3), rng.normal(size=(3, 13)),
                          np.eye(3), np.eye(3))
    b = state.add_feature(FeatureKind.XYZ, rng.normal(size=3), rng.normal(size=(3, 13)),
                          np.eye(3), np.eye(3))
    P0, x0 = state.P.copy(), state.x.copy()
    J = rng.normal(size=(6, 3))
    state.reparametrise(a, FeatureKind.INVERSE_DEPTH, J @ x0[13:16], J)
    T = np.zeros((22, 19))
    T[:13, :13] = np.eye(13)
    T[13:19, 13:16] = J
    T[19:, 16:] = np.eye(3)
    np.testing.assert_allclose(state.P, T @ P0 @ T.T, atol=1e-12)
    np.testing.assert_allclose(state.x[19:], x0[16:])
    assert state.slot(b).start == 19


def test_views_are_read_only_and_updates_symmetrise(rng) -> None:
    state = FilterState(np.zeros(13), np.eye(13))
    with pytest.raises(ValueError):
        state.P[0, 0] = 2.0
    with pytest.raises(ValueError):
        state.x[0] = 1.0
    skew = np.triu(np.ones((13, 13)), 1) * 1e-3
    state.apply_update(np.ones(13), np.eye(13) + skew)
    np.testing.assert_array_equal(state.P, state.P.T)
    np.testing.assert_array_equal(state.x, np.ones(13))
    with pytest.raises(KeyError):
        state.slot(99)


def test_restore_camera_rows_undoes_a_prediction() -> None:
    from monoslam.filters.motion import MotionConfig, predict

    rng = np.random.default_rng(4)
    x_v = np.r_[rng.normal(size=3), 1.0, 0.0, 0.0, 0.0, rng.normal(size=6) * 0.1]
    state = FilterState(x_v, np.eye(13) * 0.01)
    A = rng.normal(size=(6, 6))
    state.add_feature_with_covariance(FeatureKind.INVERSE_DEPTH, rng.normal(size=6),
                                      A @ A.T + np.eye(6))
    x0, P0 = state.x.copy(), state.P.copy()
    saved = state.camera_rows()
    predict(state, 1 / 30, MotionConfig())
    assert not np.allclose(state.P, P0)
    state.restore_camera_rows(*saved)
    np.testing.assert_array_equal(state.x, x0)
    np.testing.assert_array_equal(state.P, P0)


def test_remove_features_equals_one_by_one_removal() -> None:
    rng = np.random.default_rng(7)
    state = FilterState(np.r_[np.zeros(3), 1.0, np.zeros(9)], np.eye(13) * 0.1)
    ids = []
    for k in range(8):
        kind = FeatureKind.XYZ if k % 3 == 0 else FeatureKind.INVERSE_DEPTH
        size = kind.value
        ids.append(state.add_feature(kind, rng.normal(size=size),
                                     rng.normal(size=(size, CAMERA_DIM)) * 0.1,
                                     np.eye(size), np.eye(size) * 0.5))
    one_by_one = state.copy()
    for fid in (ids[1], ids[4], ids[6]):
        one_by_one.remove_feature(fid)
    state.remove_features([ids[6], ids[1], ids[4]])
    assert state.feature_ids() == one_by_one.feature_ids()
    assert [s.start for s in state.slots()] == [s.start for s in one_by_one.slots()]
    np.testing.assert_array_equal(state.x, one_by_one.x)
    np.testing.assert_array_equal(state.P, one_by_one.P)
    with pytest.raises(KeyError):
        state.remove_features([ids[1]])
