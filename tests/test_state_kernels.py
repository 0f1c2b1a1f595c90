"""FilterState's in-place compaction (removals, a conversion to a smaller block) against
numpy's gather it replaced: bit-identical x and P, zeros left behind in the storage."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.inverse_depth import inverse_depth_to_xyz
from monoslam.filters.state import CAMERA_DIM, FeatureKind, FilterState


def _state(rng: np.random.Generator, n_features: int) -> FilterState:
    state = FilterState(np.r_[rng.normal(size=3), 1.0, np.zeros(9)], np.eye(CAMERA_DIM) * 0.1,
                        capacity=CAMERA_DIM + 6 * n_features + 5)
    for k in range(n_features):
        kind = FeatureKind.XYZ if k % 4 == 0 else FeatureKind.INVERSE_DEPTH
        y = rng.normal(size=kind.value)
        if kind is FeatureKind.INVERSE_DEPTH:
            y[5] = rng.uniform(0.2, 2.0)
        state.add_feature(kind, y, rng.normal(size=(kind.value, CAMERA_DIM)) * 0.1,
                          np.eye(kind.value), np.eye(kind.value) * 0.5)
    return state


def _storage_beyond_n_is_zero(state: FilterState) -> bool:
    n = state.n
    x, P = state._x, state._P  # the storage itself: what later additions build on
    return bool(not x[n:].any() and not P[n:, :].any() and not P[:, n:].any())


@pytest.mark.parametrize("seed", range(4))
def test_removals_and_conversions_equal_the_gather(seed: int) -> None:
    rng = np.random.default_rng(seed)
    state = _state(rng, 30)
    ids = state.feature_ids()
    gone = [int(i) for i in rng.choice(ids, 7, replace=False)]
    keep = np.concatenate([np.arange(CAMERA_DIM)] + [
        np.arange(s.start, s.start + s.size) for s in state.slots() if s.feature_id not in gone])
    x_ref, P_ref = np.array(state.x)[keep], np.array(state.P)[np.ix_(keep, keep)]
    state.remove_features(gone)
    assert np.array_equal(state.x, x_ref) and np.array_equal(state.P, P_ref)
    assert _storage_beyond_n_is_zero(state)
    # inverse depth -> XYZ in the middle: the rest of x and P moves, bit for bit
    fid = next(s.feature_id for s in state.slots()[len(state.slots()) // 2:]
               if s.kind is FeatureKind.INVERSE_DEPTH)
    sl = state.slot(fid).sl
    rest = np.r_[0:sl.start, sl.stop:state.n]
    x_rest, P_rest = np.array(state.x)[rest], np.array(state.P)[np.ix_(rest, rest)]
    p_w, J = inverse_depth_to_xyz(np.array(state.x[sl]))
    cross = J @ np.array(state.P)[sl][:, rest]
    state.reparametrise(fid, FeatureKind.XYZ, p_w, J)
    new = np.arange(sl.start, sl.start + 3)
    rest2 = np.r_[0:sl.start, sl.start + 3:state.n]
    assert np.array_equal(state.x[rest2], x_rest) and np.array_equal(state.x[new], p_w)
    assert np.array_equal(state.P[np.ix_(rest2, rest2)], P_rest)
    assert np.array_equal(state.P[np.ix_(new, rest2)], cross)
    assert np.array_equal(state.P, state.P.T)
    assert _storage_beyond_n_is_zero(state)
