"""The camera motion of one frame measured from KLT tracks (Liu et al. 2014, sec. III).

Under a sudden motion the constant-velocity prediction is so wrong that active search
fails. KLT tracks from the previous frame do not depend on the prediction; a camera-only
update from them measures where the camera went. The difference between that pose and the
nominal prediction, as an impulse (V_w, Omega_c), becomes the mean of the process noise
of a second prediction, after which active search runs again.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from . import measurement, motion
from .camera import CameraModel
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
