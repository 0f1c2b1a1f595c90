"""The feature store's counters and the working set's layout rule."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.config import FrontendConfig
from monoslam.filters.frame import predict_frame
from monoslam.filters.inverse_depth import inverse_depth_to_xyz
from monoslam.filters.matching import search_frame
from monoslam.filters.state import FeatureKind

from tests.test_map_management import CAMERA, _filled, image  # noqa: F401  (fixture)


def test_record_frame_counts_attempts_matches_and_last_sighting(image: np.ndarray) -> None:  # noqa: F811
    store = _filled(image, FrontendConfig(), 3)
    ids = np.array(list(store))
    uv = np.array([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]])
    store.record_frame(ids, np.array([True, True, False]), np.array([True, False, False]),
                       uv, frame=7)
    store.record_frame(ids, np.array([True, True, True]), np.array([False, True, False]),
                       uv + 1, frame=8)
    a, b, c = (store[int(f)] for f in ids)
    assert (a.attempts, a.matches, a.last_seen_frame) == (2, 1, 7)
    assert (b.attempts, b.matches, b.last_seen_frame) == (2, 1, 8)
    assert (c.attempts, c.matches, c.last_seen_frame, c.last_uv_px) == (1, 0, -1, None)
    np.testing.assert_array_equal(b.last_uv_px, [31.0, 41.0])
    assert store.seen_in(8) == [int(ids[1])] and store.seen_in(7) == [int(ids[0])]
    assert a.match_ratio == 0.5


def test_a_working_set_belongs_to_one_layout(image: np.ndarray) -> None:  # noqa: F811
    config = FrontendConfig()
    store = _filled(image, config, 5)
    frame = predict_frame(store, CAMERA, config.sigma_pixel)
    assert frame.is_current(store) and frame.n == 5
    np.testing.assert_array_equal(frame.feature_ids, store.state.feature_ids())
    fid = int(frame.feature_ids[0])
    p_w, J = inverse_depth_to_xyz(store.state.x[store.state.slot(fid).sl])
    store.convert(fid, FeatureKind.XYZ, p_w, J)  # same ids, but slots moved
    assert not frame.is_current(store) and frame.has_same_features(store)
    with pytest.raises(AssertionError, match="another layout"):
        search_frame(frame, image, store, CAMERA, config.search, config.patches, 30)
    fresh = predict_frame(store, CAMERA, config.sigma_pixel)
    store.remove([int(fresh.feature_ids[-1])])
    assert not fresh.has_same_features(store)
    fresh = predict_frame(store, CAMERA, config.sigma_pixel)
    search_frame(fresh, image, store, CAMERA, config.search, config.patches, 30)
    # the camera has not moved: every visible feature is found where it was detected
    found = fresh.search.found
    assert found.sum() >= 4
    uv0 = np.array([store[int(f)].uv_init_px for f in fresh.feature_ids])
    np.testing.assert_allclose(fresh.search.uv_px[found], uv0[found], atol=0.3)
