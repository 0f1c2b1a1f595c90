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
from .gating import gate_box_sides
from .klt import klt_track
from .matching import search_frame
from .motion import MotionConfig
from .motion_models import model_sigmas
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
    probe = klt_probe(state, camera, feature_ids, uv_klt_px, ok, dt_s, config, rng)
    if probe is None:
        return None
    return motion.impulse_between(state.x_v, probe.x_v, dt_s)


def klt_probe(
    state: FilterState,
    camera: CameraModel,
    feature_ids: list[int],
    uv_klt_px: np.ndarray,
    ok: np.ndarray,
    dt_s: float,
    config: FrontendConfig,
    rng: np.random.Generator,
) -> FilterState | None:
    """A throw-away copy of ``state`` (before prediction) predicted with the process
    noise inflated by ``config.klt_noise_scale`` and updated by the KLT tracks with
    1-point RANSAC, or None when too few tracks are usable or accepted (arguments as
    :func:`klt_motion_impulse`)."""
    probe = state.copy()
    # the widest of the motion models, inflated: a jolt must fit inside the probe's gates
    s_a, s_alpha = model_sigmas(config.motion).max(axis=0) * config.klt_noise_scale
    loose = dataclasses.replace(config.motion, sigma_a_mps2=float(s_a),
                                sigma_alpha_radps2=float(s_alpha))
    motion.predict(probe, dt_s, loose)
    pred = measurement.predict_measurements(probe, camera, feature_ids=feature_ids)
    S = measurement.innovation_covariances(probe, pred, config.sigma_pixel)
    usable = ok & pred.visible
    if usable.sum() < config.health.min_measured:
        return None
    res = one_point_ransac(probe, camera, pred, S, uv_klt_px, usable, config.sigma_pixel,
                           rng, config.ransac)
    if len(res.inliers) < config.health.min_measured:
        return None
    return probe


def needs_recovery(frame: FrameFeatures, min_measured: int, trigger_ratio: float) -> bool:
    """Active search failed: enough features searched, fewer than ``trigger_ratio`` found."""
    n_searched = int(frame.search.searched.sum())
    n_found = int(frame.search.found.sum())
    return n_searched >= min_measured and n_found < trigger_ratio * n_searched


def gates_are_wide(frame: FrameFeatures, gate_chi2: float, box_px: float) -> bool:
    """The median gate box side (the larger of its two) of the features predicted in
    view exceeds ``box_px``: the prediction is too uncertain to search cheaply."""
    vis = frame.pred.visible
    if not vis.any():
        return False
    sides = gate_box_sides(frame.S[vis], gate_chi2).max(axis=1)
    return bool(np.median(sides) > box_px)


def _probe_from_tracks(
    gray: np.ndarray, prev_gray: np.ndarray, store: FeatureStore, camera: CameraModel,
    dt_s: float, before_predict: tuple[np.ndarray, np.ndarray], previous_frame: int,
    config: FrontendConfig, rng: np.random.Generator,
) -> FilterState | None:
    """KLT tracks of the features seen in ``previous_frame`` (started at the current,
    predicted pixels), then the probe from the state before prediction. The state keeps
    its ordinary prediction."""
    state = store.state
    min_measured = config.health.min_measured
    ids, uv_prev = store.pixels_in(previous_frame)
    if len(ids) < min_measured:
        return None
    guess = measurement.predict_measurements(state, camera, feature_ids=ids,
                                             with_jacobians=False)
    uv_guess = np.where(guess.visible[:, None], guess.uv_px, uv_prev)
    uv_klt, ok = klt_track(prev_gray, gray, uv_prev, uv_guess, config.klt)
    if not ok.all():
        # the prediction may be what is wrong: start the failed tracks at rest instead
        retry = np.flatnonzero(~ok)
        uv_r, ok_r = klt_track(prev_gray, gray, uv_prev[retry], None, config.klt)
        uv_klt[retry[ok_r]] = uv_r[ok_r]
        ok[retry] = ok_r
    if ok.sum() < min_measured:
        return None
    predicted = state.camera_rows()
    state.restore_camera_rows(*before_predict)
    probe = klt_probe(state, camera, ids, uv_klt, ok, dt_s, config, rng)
    state.restore_camera_rows(*predicted)
    return probe


def _repredict(store: FeatureStore, camera: CameraModel, dt_s: float, probe: FilterState,
               motion_config: MotionConfig, sigma_px: float) -> FrameFeatures:
    """Predict the state again, from before this frame's prediction, with the probe's
    mean impulse; a new working set."""
    state = store.state
    mean_impulse = motion.impulse_between(state.x_v, probe.x_v, dt_s)
    motion.predict(state, dt_s, motion_config, mean_impulse=mean_impulse)
    frame = predict_frame(store, camera, sigma_px)
    frame.klt_recovered = True
    frame.mean_impulse = mean_impulse
    return frame


def klt_recover(
    gray: np.ndarray,
    prev_gray: np.ndarray,
    store: FeatureStore,
    camera: CameraModel,
    dt_s: float,
    before_predict: tuple[np.ndarray, np.ndarray],
    previous_frame: int,
    config: FrontendConfig,
    motion_config: MotionConfig,
    rng: np.random.Generator,
) -> FrameFeatures | None:
    """Liu et al. 2014: estimate the sudden velocity change from KLT tracks of the
    features seen in the previous processed frame (``previous_frame``), use it as the
    mean of the process noise, predict again and search again.

    Args:
        before_predict: ``state.camera_rows()`` taken before this frame's prediction.
        motion_config: the motion model of this frame's prediction (``motion_models``).
    Returns:
        the new, searched working set, or None (the state then holds the ordinary
        prediction).
    """
    probe = _probe_from_tracks(gray, prev_gray, store, camera, dt_s, before_predict,
                               previous_frame, config, rng)
    if probe is None:
        return None
    store.state.restore_camera_rows(*before_predict)
    frame = _repredict(store, camera, dt_s, probe, motion_config, config.sigma_pixel)
    search_frame(frame, gray, store, camera, config.search, config.patches,
                 config.max_searched_per_frame)
    return frame


def klt_search_prior(
    frame: FrameFeatures,
    gray: np.ndarray,
    prev_gray: np.ndarray,
    store: FeatureStore,
    camera: CameraModel,
    dt_s: float,
    before_predict: tuple[np.ndarray, np.ndarray],
    previous_frame: int,
    config: FrontendConfig,
    rng: np.random.Generator,
) -> bool:
    """The KLT search prior (module docstring) on this frame's working set ``frame``
    (the ordinary prediction, which stays the filter's prior): search centred on the
    probe's predicted pixels inside the probe's gates, S_probe + ``klt.prior_floor_px``^2
    I (the prediction and S where the probe has none). Returns False, with ``frame``
    untouched and unsearched, when the probe failed."""
    probe = _probe_from_tracks(gray, prev_gray, store, camera, dt_s, before_predict,
                               previous_frame, config, rng)
    if probe is None:
        return False
    p_pred = measurement.predict_measurements(probe, camera)
    S_probe = measurement.innovation_covariances(probe, p_pred, config.sigma_pixel)
    S_probe = S_probe + np.eye(2) * config.klt.prior_floor_px**2
    usable = (np.asarray(p_pred.visible, bool) & np.all(np.isfinite(p_pred.uv_px), axis=1)
              & np.all(np.isfinite(S_probe), axis=(1, 2)))
    frame.S_search = np.where(usable[:, None, None], S_probe, frame.S)
    frame.uv_search = np.where(usable[:, None], p_pred.uv_px, frame.pred.uv_px)
    frame.klt_recovered = True
    search_frame(frame, gray, store, camera, config.search, config.patches,
                 config.max_searched_per_frame)
    return True
