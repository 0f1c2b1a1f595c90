"""Map management and output read the layout as arrays; each equals the per-slot form it
replaces, bit for bit, on random mixed states (XYZ and inverse-depth features):

- ``map_points`` (world points and covariances of every feature, the output stage);
- ``convert_low_linearity`` (inverse depth -> XYZ, deletion behind the camera);
- ``FilterState.remove_features``' compaction, against ``P[np.ix_(keep, keep)]``.
"""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.inverse_depth import (
    inverse_depth_to_xyz,
    inverse_depths_to_xyz,
    linearity_indices,
)
from monoslam.filters.map_management import convert_low_linearity
from monoslam.filters.map_points import map_points
from monoslam.filters.state import CAMERA_DIM, FeatureKind, FilterState

from tests.test_ransac_vectorised import _mixed_scene


def _ref_map_points(state: FilterState):
    slots = state.slots()
    p_w, cov, kinds = [], [], []
    x, P = np.asarray(state.x), np.asarray(state.P)
    for sl in slots:
        idx = np.arange(sl.start, sl.start + sl.size)
        if sl.kind == FeatureKind.INVERSE_DEPTH:
            y = x[idx].copy()
            y[5] = max(y[5], 1e-6)
            p, J = inverse_depths_to_xyz(y[None])
            p_w.append(p[0])
            cov.append((J @ P[np.ix_(idx, idx)][None] @ np.swapaxes(J, 1, 2))[0])
            kinds.append("inverse_depth")
        else:
            p_w.append(x[idx])
            cov.append(P[np.ix_(idx, idx)])
            kinds.append("xyz")
    return np.array(p_w).reshape(-1, 3), np.array(cov).reshape(-1, 3, 3), kinds


class _Store:
    """What convert_low_linearity uses of a FeatureStore: the state, remove, convert,
    convert_many."""

    def __init__(self, state: FilterState) -> None:
        self.state = state

    def remove(self, ids: list[int]) -> None:
        assert all(isinstance(i, int) for i in ids)
        self.state.remove_features(ids)

    def convert(self, fid: int, kind: FeatureKind, y, J) -> None:
        self.state.reparametrise(fid, kind, y, J)

    def convert_many(self, changes) -> None:
        self.state.reparametrise_many(changes)


def _ref_convert(store: _Store, threshold: float) -> None:
    state = store.state
    slots = [sl for sl in state.slots() if sl.kind == FeatureKind.INVERSE_DEPTH]
    if not slots:
        return
    starts = np.array([sl.start for sl in slots])
    Y = state.x[starts[:, None] + np.arange(6)]
    var_rho = state.P[starts + 5, starts + 5]
    L = linearity_indices(Y, var_rho, state.x_v[0:3])
    store.remove([sl.feature_id for sl, y in zip(slots, Y) if y[5] <= 0.0])
    for fid in [sl.feature_id for sl, y, li in zip(slots, Y, L)
                if y[5] > 0.0 and li < threshold]:
        y = state.x[state.slot(fid).sl]
        p_w, dp_dy = inverse_depth_to_xyz(y)
        store.convert(fid, FeatureKind.XYZ, p_w, dp_dy)


def _scene_state(seed: int) -> FilterState:
    scene, rng = _mixed_scene(seed, 0.0)
    state = scene.state
    # some inverse depths behind the camera (rho <= 0), some exactly 0
    dx = np.zeros(state.n)
    for start, size in zip(*state.slot_arrays()[1:]):
        if size == 6 and rng.random() < 0.25:
            rho = state.x[start + 5]
            dx[start + 5] = -2.0 * rho if rng.random() < 0.7 else -rho
    state.apply_update(dx)  # mean only
    return state


@pytest.mark.parametrize("seed", range(8))
def test_map_points_equal_the_per_slot_form(seed: int) -> None:
    state = _scene_state(seed)
    p, c, k = map_points(state)
    p_ref, c_ref, k_ref = _ref_map_points(state)
    assert k == k_ref and set(k) == {"xyz", "inverse_depth"}
    assert np.array_equal(p, p_ref) and np.array_equal(c, c_ref)


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("threshold", [0.0, 0.05, 0.3, np.inf])
def test_convert_low_linearity_equals_the_per_slot_form(seed: int, threshold: float) -> None:
    state = _scene_state(seed)
    ref, new = _Store(state.copy()), _Store(state.copy())
    _ref_convert(ref, threshold)
    convert_low_linearity(new, threshold)  # type: ignore[arg-type]
    assert new.state.feature_ids() == ref.state.feature_ids()
    assert [s.kind for s in new.state.slots()] == [s.kind for s in ref.state.slots()]
    assert new.state.n_features < state.n_features  # the ones behind went
    assert np.array_equal(new.state.x, ref.state.x) and np.array_equal(new.state.P, ref.state.P)


@pytest.mark.parametrize("seed", range(6))
def test_remove_features_is_the_submatrix_of_the_kept_rows(seed: int) -> None:
    state = _scene_state(seed)
    rng = np.random.default_rng(seed)
    ids, starts, sizes = state.slot_arrays()
    gone = rng.choice(ids, size=1 + seed * 3, replace=False)
    keep = np.concatenate([np.arange(CAMERA_DIM)] + [
        np.arange(s, s + k) for f, s, k in zip(ids, starts, sizes) if f not in gone])
    x_ref, P_ref = np.asarray(state.x)[keep], np.asarray(state.P)[np.ix_(keep, keep)]
    state.remove_features(gone.tolist())
    assert np.array_equal(state.x, x_ref) and np.array_equal(state.P, P_ref)
    assert state.feature_ids() == [int(f) for f in ids if f not in gone]
