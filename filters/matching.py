"""Active search over the working set (Davison 2007 sec. 3.4-3.6).

The selected features' patches are warped to the predicted view (``patches``) and matched
by NCC inside their chi2 gates (``search.active_search``); the outcome lands in the rows of
the :class:`~monoslam.filters.frame.FrameFeatures`. A different search strategy (coarse to
fine, active matching) replaces :func:`search_frame` with the same signature.
"""

from __future__ import annotations

import numpy as np

from .camera import CameraModel
from .features import FeatureStore
from .frame import FrameFeatures, empty_search
from .geometry import pose_matrix
from .map_points import points_w
from .patches import PatchConfig, predict_templates
from .search import SearchConfig, active_search
from .selection import select_for_search


def search_frame(frame: FrameFeatures, gray: np.ndarray, store: FeatureStore,
                 camera: CameraModel, search: SearchConfig, patches: PatchConfig,
                 max_searched: int) -> None:
    """Select at most ``max_searched`` of the frame's N features and search them in
    ``gray`` ((H, W) uint8) inside ``frame.gates`` ((N, 2, 2) innovation covariances of
    the search gates) around ``frame.gate_centres`` ((N, 2) px). Fills
    ``frame.selected`` ((N,) bool) and ``frame.search`` (a ``SearchResult`` with one row
    per feature: ``found`` (N,), ``uv_px`` (N, 2), ``score`` (N,), ``searched`` (N,),
    ``ambiguous`` (N,)). The store's layout must be the frame's."""
    assert frame.is_current(store), "the working set was built for another layout"
    pred = frame.pred
    gates = frame.gates
    frame.selected = select_for_search(pred.visible, gates, max_searched,
                                       search.gate_chi2, search.max_box_px,
                                       frame.noise_excess_px2)
    rows = np.flatnonzero(frame.selected)
    ids = pred.feature_ids[rows]
    state = store.state
    appearances = [store[int(fid)].appearance for fid in ids]
    T_w_c = pose_matrix(state.x_v[0:3], state.x_v[3:7])
    templates, _ = predict_templates(appearances, camera, T_w_c, points_w(state, ids), patches)
    sub = active_search(gray, frame.gate_centres[rows], gates[rows], templates, search)
    full = empty_search(frame.n)
    for name in ("found", "uv_px", "score", "searched", "ambiguous"):
        getattr(full, name)[rows] = getattr(sub, name)
    frame.search = full
