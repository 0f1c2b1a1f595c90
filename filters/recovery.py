"""The camera motion of one frame measured from KLT tracks (Liu et al. 2014, sec. III).

Under a sudden motion the constant-velocity prediction is so wrong that active search
fails. KLT tracks from the previous frame do not depend on the prediction; a camera-only
update from them measures where the camera went. The difference between that pose and the
nominal prediction, as an impulse (V_w, Omega_c), becomes the mean of the process noise
of a second prediction, after which active search runs again.

:func:`needs_recovery` is the trigger, :func:`klt_recover` the stage over the working set
(tracks from the previous *processed* frame, whatever the caller's frame numbers).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from . import measurement, motion
from .camera import CameraModel
from .features import FeatureStore
from .frame import FrameFeatures, predict_frame
from .klt import klt_track
from .matching import search_frame
from .ransac import one_point_ransac
from .state import FilterState

if TYPE_CHECKING:
    from .config import FrontendConfig


def klt_motion_impulse(
    state: FilterState,
    camera: CameraModel,
    feature_ids: list[int],
    uv_klt_px: np.ndarray,
    ok: np.ndarray,
    dt_s: float,
    config: FrontendConfig,
    rng: np.random.Generator,
) -> np.ndarray | None:
    """The mean impulse (6,) that explains the KLT tracks, or None when too few tracks
    are usable.

    Args:
        state: the filter *before* this frame's prediction (not modified: the estimate
            runs on a copy, predicted with the process noise inflated by
            ``config.klt_noise_scale`` so that the jolt fits inside the gates, and updated
            by the tracks with 1-point RANSAC).
        feature_ids: (N,) features tracked from the previous frame.
        uv_klt_px: (N, 2) their KLT positions in this frame.
        ok: (N,) bool, which tracks converged.
    """
    probe = state.copy()
    scale = config.klt_noise_scale
    loose = dataclasses.replace(
        config.motion,
        sigma_a_mps2=config.motion.sigma_a_mps2 * scale,
        sigma_alpha_radps2=config.motion.sigma_alpha_radps2 * scale,
    )
    motion.predict(probe, dt_s, loose)
    pred = measurement.predict_measurements(probe, camera, feature_ids=feature_ids)
    S = measurement.innovation_covariances(probe, pred, config.sigma_pixel)
    usable = ok & pred.visible
    if usable.sum() < config.health.min_measured:
        return None
    one_point_ransac(probe, camera, pred, S, uv_klt_px, usable, config.sigma_pixel, rng,
                     config.ransac)
    return motion.impulse_between(state.x_v, probe.x_v, dt_s)


def needs_recovery(frame: FrameFeatures, min_measured: int, trigger_ratio: float) -> bool:
    """Active search failed: enough features searched, fewer than ``trigger_ratio`` found."""
    n_searched = int(frame.search.searched.sum())
    n_found = int(frame.search.found.sum())
    return n_searched >= min_measured and n_found < trigger_ratio * n_searched


def klt_recover(
    gray: np.ndarray,
    prev_gray: np.ndarray,
    store: FeatureStore,
    camera: CameraModel,
    dt_s: float,
    before_predict: tuple[np.ndarray, np.ndarray],
    previous_frame: int,
    config: FrontendConfig,
    rng: np.random.Generator,
) -> FrameFeatures | None:
    """Liu et al. 2014: estimate the sudden velocity change from KLT tracks of the
    features matched in the previous processed frame (``previous_frame``), use it as the
    mean of the process noise, predict again and search again.

    Args:
        before_predict: ``state.camera_rows()`` taken before this frame's prediction.
    Returns:
        the new working set, or None (the state then holds the ordinary prediction).
    """
    state = store.state
    min_measured = config.health.min_measured
    ids = store.seen_in(previous_frame)
    if len(ids) < min_measured:
        return None
    uv_prev = np.array([store[f].last_uv_px for f in ids])
    guess = measurement.predict_measurements(state, camera, feature_ids=ids,
                                             with_jacobians=False)
    uv_guess = np.where(guess.visible[:, None], guess.uv_px, uv_prev)
    uv_klt, ok = klt_track(prev_gray, gray, uv_prev, uv_guess, config.klt)
    if ok.sum() < min_measured:
        return None
    state.restore_camera_rows(*before_predict)
    mean_impulse = klt_motion_impulse(state, camera, ids, uv_klt, ok, dt_s, config, rng)
    if mean_impulse is None:
        motion.predict(state, dt_s, config.motion)
        return None
    motion.predict(state, dt_s, config.motion, mean_impulse=mean_impulse)
    frame = predict_frame(store, camera, config.sigma_pixel)
    search_frame(frame, gray, store, camera, config.search, config.patches,
                 config.max_searched_per_frame)
    frame.klt_recovered = True
    return frame
