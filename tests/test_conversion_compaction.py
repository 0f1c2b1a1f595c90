"""Map management's batched steps against the one-by-one forms they replace.

``FilterState.reparametrise_many`` (one compaction for every inverse-depth -> XYZ
conversion of a frame) against one ``reparametrise`` per feature, on random mixed states.
"""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.inverse_depth import inverse_depth_to_xyz
from monoslam.filters.state import FeatureKind
from threadpoolctl import threadpool_limits

from tests.test_ransac_vectorised import _mixed_scene


@pytest.fixture(autouse=True)
def _one_blas_thread():
    with threadpool_limits(1):
        yield


def _conversions(state, ids):
    out = []
    for fid in ids:
        p_w, J = inverse_depth_to_xyz(np.asarray(state.x[state.slot(fid).sl]))
        out.append((fid, FeatureKind.XYZ, p_w, J))
    return out


@pytest.mark.parametrize("seed", range(8))
def test_conversions_at_once_equal_conversions_one_by_one(seed: int) -> None:
    scene, rng = _mixed_scene(seed, 0.0)
    state = scene.state
    inverse = [f for f in state.feature_ids()
               if state.slot(f).kind == FeatureKind.INVERSE_DEPTH]
    ids = [int(f) for f in rng.permutation(inverse)[: 1 + seed * 2]]
    ref, work = state.copy(), state.copy()
    for change in _conversions(ref, ids):
        ref.reparametrise(*change)
    work.reparametrise_many(_conversions(work, ids))
    assert work.n == ref.n
    assert work.slots() == ref.slots()
    assert np.allclose(work.x, ref.x, rtol=1e-12, atol=0.0)
    assert np.allclose(work.P, ref.P, rtol=1e-9, atol=1e-12 * np.abs(ref.P).max())
    assert np.array_equal(work.P, work.P.T)
    assert work.feature_starts(np.asarray(ids))[0].tolist() == [ref.slot(f).start for f in ids]
    # the storage beyond the state is clean (a later add writes only its own rows)
    cap = work.capacity
    assert not np.any(work._P[work.n:, :]) and not np.any(work._P[:cap, work.n:])


def test_a_feature_converted_twice_is_refused_before_anything_changes() -> None:
    scene, _ = _mixed_scene(0, 0.0)
    state = scene.state
    fid = next(f for f in state.feature_ids() if state.slot(f).kind == FeatureKind.INVERSE_DEPTH)
    change = _conversions(state, [fid])[0]
    before = state.copy()
    with pytest.raises(ValueError):
        state.reparametrise_many([change, change])
    assert np.array_equal(state.P, before.P) and state.slots() == before.slots()
    state.reparametrise_many([])
    assert state.slots() == before.slots()
