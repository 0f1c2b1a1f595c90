"""Map management: which features to keep, delete, evict and how many to add.

Policy from Davison et al. 2007 (sec. 3.7): a feature is deleted when, after more than a
minimum number of attempted measurements, it was matched in fewer than half of them; new
features are added while fewer than a target number are measured (Civera et al. 2010 keep
about 25). The state size is bounded: when full, features out of view and features not seen
recently are evicted to make room, the longest unseen first.

The policy functions read the feature store's records; :func:`manage_map` is the
front end's map stage over the store and the frame's working set, and
:func:`add_new_features` starts new features (also used to start a map). Frame numbers are
the front end's processed-frame counts.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass

import numpy as np

from .camera import CameraModel
from .configuration import setting
from .detection import DetectionConfig, detect_corners
from .features import FeatureRecord, FeatureStore
from .frame import FrameFeatures, predict_pixels
from .geometry import pose_matrix
from .inverse_depth import (
    FeatureInitConfig,
    init_inverse_depth,
    inverse_depth_to_xyz,
    linearity_indices,
)
from .measurement import MeasurementPrediction
from .patches import PatchConfig, make_appearance
from .state import FeatureKind, FilterState


@dataclass(frozen=True)
class MapConfig:
    """Map-management parameters (the ``frontend.map`` section)."""

    target_measured: int = setting(
        25, low=3, high=500, doc="add features while fewer than this are measured per frame"
    )
    max_features: int = setting(120, low=5, high=1000, doc="bound on features in the state")
    max_new_per_frame: int = setting(8, low=1, high=200, doc="features added per frame at most")
    delete_min_attempts: int = setting(
        8, low=2, high=1000, doc="attempts before a feature can be judged"
    )
    delete_min_ratio: float = setting(
        0.5, low=0.0, high=1.0, doc="delete when matched/attempted falls below this"
    )
    unseen_frames_evictable: int = setting(
        30, low=1, high=100000, doc="a feature unseen this long may be evicted when full"
    )
    max_partial_features: int = setting(
        8, low=1, high=200,
        doc="features in delayed (particle) initialisation at once (features.method: "
            "particles; the first map is undelayed inverse depth unless a target starts it)",
    )


def features_to_delete(tracks: Mapping[int, FeatureRecord], config: MapConfig) -> list[int]:
    """Ids of features matched in fewer than ``delete_min_ratio`` of more than
    ``delete_min_attempts`` attempts (Davison 2007). Known target features are kept."""
    return [
        fid
        for fid, t in tracks.items()
        if not t.known
        and t.attempts >= config.delete_min_attempts
        and t.match_ratio < config.delete_min_ratio
    ]


def features_to_evict(
    tracks: Mapping[int, FeatureRecord], n_needed: int, frame_index: int, config: MapConfig,
    in_view: Collection[int] | None = None,
) -> list[int]:
    """Up to ``n_needed`` ids to evict to make room, the longest unseen first: features
    predicted outside the image (or behind the camera) this frame, i.e. not in ``in_view``
    (when given), and features unseen for ``unseen_frames_evictable`` processed frames
    (``frame_index`` is the current processed-frame count).

    Departure from a pure age rule: the state is full and fewer than the target are
    measured, so the camera needs features where it looks now; a feature out of view
    cannot be measured at all. Under forward motion (a vehicle) features leave the image
    for good within a few frames, and with the age rule alone the state fills up with
    them while the features in view run out (until tracking is lost)."""
    if n_needed <= 0:
        return []
    stale = [
        (frame_index - t.last_seen_frame, fid)
        for fid, t in tracks.items()
        if not t.known and (
            (in_view is not None and fid not in in_view)
            or frame_index - max(t.last_seen_frame, t.frame_init)
            >= config.unseen_frames_evictable)
    ]
    stale.sort(reverse=True)
    return [fid for _, fid in stale[:n_needed]]


def n_features_to_add(n_measured: int, n_in_state: int, config: MapConfig) -> int:
    """How many new features to initialise this frame."""
    wanted = config.target_measured - n_measured
    room = config.max_features - n_in_state
    return max(0, min(wanted, room, config.max_new_per_frame))


def convert_low_linearity(store: FeatureStore, threshold: float) -> None:
    """Inverse depth -> XYZ when the linearity index is low (Civera et al. 2008, sec. V).
    An inverse-depth feature whose inverse depth went negative (behind the camera that
    first saw it) is deleted: no consistent point explains it."""
    state = store.state
    ids, starts, sizes = state.slot_arrays()
    inverse_depth = sizes == FeatureKind.INVERSE_DEPTH.value
    if not inverse_depth.any():
        return
    ids, starts = ids[inverse_depth], starts[inverse_depth]  # state order
    Y = state.x[starts[:, None] + np.arange(6)]
    var_rho = state.P[starts + 5, starts + 5]
    linearity = linearity_indices(Y, var_rho, state.x_v[0:3])
    store.remove(ids[Y[:, 5] <= 0.0].tolist())
    # one compaction for all of them (a feature's y does not change with the others')
    changes = []
    for fid in ids[(Y[:, 5] > 0.0) & (linearity < threshold)].tolist():
        p_w, dp_dy = inverse_depth_to_xyz(state.x[state.slot(fid).sl])
        changes.append((fid, FeatureKind.XYZ, p_w, dp_dy))
    store.convert_many(changes)


def inverse_depth_prior(pred: MeasurementPrediction, state: FilterState,
                        features: FeatureInitConfig) -> tuple[float, float]:
    """Prior (rho0, sigma_rho) of a new inverse-depth feature, 1/m.

    Departure from Civera et al. 2008, who use one fixed prior: a new feature most
    likely lies at the depth of the scene already mapped, so rho0 is the inverse of the
    median depth of the visible mapped features, with the configured relative spread.
    "Mapped" is every XYZ feature (the start-up target, converted features,
    relocalisation seeds) and every inverse-depth feature whose inverse depth is known to
    ``features.prior_max_rel_sigma`` of itself (std over mean; a new feature starts at
    ``sigma_rho_inv_m / rho0_inv_m``, 0.5). A prior far from the scene's depth biases
    every new feature the same way, and the filter then explains their image motion with
    a wrongly scaled translation (with a metric target start, a translation several times
    too short). Inverse-depth features count because under forward motion few become
    linear enough for XYZ: most initialisations would then find no visible XYZ feature and
    fall back to the configured depth while the camera approaches the scene, and the scale
    drifts. A feature converted to XYZ on this frame is still inverse depth in ``pred``
    and XYZ in ``state``, so it counts in neither list (left as measured). Without three such
    features the configured prior holds (its value then sets the map's arbitrary scale).

    ``pred`` may predate this frame's conversions: the kinds are the prediction's own
    (``pred.sizes == 3``), because the z of a feature converted to XYZ since then is that
    of its inverse-depth prediction, the depth times rho, not its depth (reading the
    current kind would mix those in). An inverse-depth feature's depth is its
    prediction's z (depth times rho) over its current rho in ``state``.

    Args:
        pred: a prediction of (some of) its features: ``feature_ids`` (N,), ``p_c``
            (N, 3), ``visible`` (N,), ``sizes`` (N,) (3 XYZ, 6 inverse depth).
        state: the filter state, for the inverse depths and their variances.
        features: the ``features`` section (``adaptive_depth_prior`` and the prior).
    """
    cfg = features
    if not cfg.adaptive_depth_prior:
        return cfg.rho0_inv_m, cfg.sigma_rho_inv_m
    visible = np.asarray(pred.visible, bool)
    depths = [pred.p_c[visible & (pred.sizes == 3), 2]]
    if cfg.prior_max_rel_sigma > 0:
        depths.append(_determined_inverse_depth_depths(
            pred, state, visible & (pred.sizes == 6), cfg.prior_max_rel_sigma))
    all_depths = np.concatenate(depths)
    all_depths = all_depths[all_depths > 0]
    if all_depths.size < 3:
        return cfg.rho0_inv_m, cfg.sigma_rho_inv_m
    rho0 = 1.0 / max(float(np.median(all_depths)), 1e-6)
    return rho0, rho0 * cfg.sigma_rho_inv_m / cfg.rho0_inv_m


def _determined_inverse_depth_depths(pred: MeasurementPrediction, state: FilterState,
                                     rows: np.ndarray, max_rel_sigma: float) -> np.ndarray:
    """(K,) depths (m, along the predicting camera's z) of the inverse-depth features of
    ``pred`` at ``rows`` (N,) bool that are still inverse depth in ``state`` with a
    positive rho and sqrt(P_rho) / rho below ``max_rel_sigma``."""
    idx = np.array([i for i in np.flatnonzero(rows) if int(pred.feature_ids[i]) in state],
                   dtype=np.intp)
    starts, sizes = state.feature_starts(pred.feature_ids[idx])
    inverse_depth = sizes == FeatureKind.INVERSE_DEPTH.value
    idx, k = idx[inverse_depth], starts[inverse_depth] + 5  # rho's index in the state
    rho = state.x[k]
    sigma_rho = np.sqrt(np.maximum(state.P[k, k], 0.0))
    known = (rho > 0) & (sigma_rho < max_rel_sigma * rho)
    return np.asarray(pred.p_c[idx[known], 2] / rho[known])


def add_new_features(
    store: FeatureStore,
    gray: np.ndarray,
    camera: CameraModel,
    rng: np.random.Generator,
    n_wanted: int,
    frame_no: int,
    frame: FrameFeatures | None = None,
    delayed: bool = False,
    *,
    map_config: MapConfig,
    features: FeatureInitConfig,
    detection: DetectionConfig,
    patches: PatchConfig,
    sigma_pixel: float,
) -> None:
    """Detect up to ``n_wanted`` corners away from the current features and start them:
    undelayed inverse-depth features (Civera et al. 2008), or (``delayed``) particle sets
    (Davison 2003). ``frame``: this frame's working set; its (prior) predictions place
    the corners while it holds the same features (``has_same_features``), otherwise the
    current map is predicted. The sections are the front end's ``map``, ``features``,
    ``detection`` and ``patches``; ``sigma_pixel`` is the pixel noise std a new feature's
    ray starts with, px."""
    state = store.state
    pred = (frame.pred if frame is not None and frame.has_same_features(store)
            else predict_pixels(store, camera))
    avoid = pred.uv_px[pred.visible] if len(pred.feature_ids) else np.zeros((0, 2))
    if store.delayed is not None:
        avoid = np.concatenate([avoid, store.partial_pixels()])
        if delayed:
            n_wanted = min(n_wanted, map_config.max_partial_features - store.n_partial())
            if n_wanted <= 0:
                return
    corners = detect_corners(gray, n_wanted, avoid, detection, rng)
    rho0, sigma_rho = inverse_depth_prior(pred, state, features)
    T_w_c = pose_matrix(state.x_v[0:3], state.x_v[3:7])
    for uv in corners[:n_wanted]:
        appearance = make_appearance(gray, uv, camera, T_w_c, patches)
        if appearance is None:
            continue
        if delayed:
            store.start_partial(uv, appearance)
            continue
        y, dy_dxv, dy_dm, R_m = init_inverse_depth(
            state.x_v, uv, camera, rho0, sigma_rho, sigma_pixel,
        )
        store.add(FeatureKind.INVERSE_DEPTH, y, dy_dxv, dy_dm, R_m, appearance, uv, frame_no)


def manage_map(store: FeatureStore, frame: FrameFeatures, gray: np.ndarray,
               camera: CameraModel, rng: np.random.Generator, frame_no: int, *,
               map_config: MapConfig, features: FeatureInitConfig,
               detection: DetectionConfig, patches: PatchConfig,
               sigma_pixel: float) -> None:
    """The map stage of one frame (Davison 2007 sec. 3.7, Civera et al. 2010): delete
    features found in fewer than half of their attempts, convert linear inverse-depth
    features to XYZ, evict stale features when the state is full, promote converged
    partial features, and add new ones while fewer than the target are measured
    (sections and ``sigma_pixel`` as in :func:`add_new_features`)."""
    cfg = map_config
    store.remove(features_to_delete(store.records, cfg))
    convert_low_linearity(store, features.linearity_threshold)
    n_measured = frame.n_accepted
    n_add = n_features_to_add(n_measured, len(store), cfg)
    wanted = cfg.target_measured - n_measured
    if wanted > n_add and len(store) >= cfg.max_features:
        in_view = {fid for fid, v in zip(np.asarray(frame.pred.feature_ids).tolist(),
                                         np.asarray(frame.pred.visible).tolist()) if v}
        store.remove(features_to_evict(store.records, wanted - n_add, frame_no, cfg, in_view))
        n_add = n_features_to_add(n_measured, len(store), cfg)
    if store.delayed is not None:
        n_add -= store.step_partials(gray, frame_no, cfg.max_features - len(store))
    if n_add > 0:
        add_new_features(store, gray, camera, rng, n_add, frame_no, frame,
                         delayed=store.delayed is not None, map_config=cfg, features=features,
                         detection=detection, patches=patches, sigma_pixel=sigma_pixel)
