"""Tracking health: ``initialising`` -> ``tracking`` -> ``lost``.

The ENSTA MATLAB MonoSLAM fails silently: when its depth particles converge too slowly it
loses every landmark and drifts on the motion model forever. Here the filter is declared
``lost`` when, for several consecutive frames, too few features were accepted by the
update, or the normalised innovation squared (NIS) of the accepted matches is far above its
chi2 expectation (the filter is inconsistent with what it sees). The front end then
re-initialises.

A frame that carries no information at all is a different case: a black, saturated or
uniform image (a covered lens, the lights out), or one where the search found nothing in
gates so tight that a visible feature could not be missed. Waiting ``frames_to_lose``
frames then only lets the filter coast on its motion model; such frames are counted apart
and the filter is lost after ``blind_frames_to_lose`` of them in a row
(:func:`carries_information`, :func:`blind_search`; Williams, Klein and Reid 2007 detect
failure on the first frame of a covered camera the same way, from the measurements
instead of the motion model).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .configuration import setting
from .estimate import TrackingState


@dataclass(frozen=True)
class HealthConfig:
    """Health-monitor parameters (the ``frontend.health`` section)."""

    min_measured: int = setting(
        5, low=1, high=100, doc="accepted matches per frame needed to count as tracking"
    )
    frames_to_track: int = setting(
        1, low=1, high=100, doc="good frames in a row before initialising -> tracking"
    )
    seconds_to_track: float = setting(
        0.09, low=0.0, high=100.0,
        doc="and at least this long since the map started, s (about 3 frames at 30 Hz, "
            "one at 10 Hz or less: the same start-up time at any frame rate)")
    frames_to_lose: int = setting(
        10, low=1, high=1000, doc="bad frames in a row before tracking -> lost"
    )
    max_mean_nis: float = setting(
        30.0, low=2.0, high=1e6, doc="mean NIS per match (2-dof, expectation 2) counted bad"
    )
    blind_frames_to_lose: int = setting(
        2, low=1, high=100,
        doc="frames in a row without information (black, saturated, uniform, or a blind "
            "search) before the filter is lost")
    min_contrast: float = setting(
        1.0, low=0.0, high=255.0,
        doc="std of the frame's block means (CONTRAST_BLOCK_PX blocks), grey levels, below "
            "which it carries no information; pixel noise averages out in the blocks")
    resume_after_dark: bool = setting(
        True, doc="a filter lost on frames without information is kept aside: the first "
                  "informative frame relocalises in the map, or else resumes it (predicted "
                  "over the gap) instead of starting a new map")
    blind_min_searched: int = setting(
        8, low=1, high=1000,
        doc="a search with nothing found is blind when at least this many features were "
            "searched in tight gates")
    blind_gate_px: float = setting(
        6.0, low=0.0, high=1000.0,
        doc="a gate is tight when its radius along the innovation's larger axis is at "
            "most this many pixels (0: searches are never called blind)")


# 8 x 8 pixel blocks: sensor noise of std s leaves s / 8 in a block mean, while texture at
# the scale of the front end's 11 px patches survives.
CONTRAST_BLOCK_PX = 8


def frame_contrast(gray: np.ndarray) -> float:
    """Std of the means of ``CONTRAST_BLOCK_PX`` square blocks of the (H, W) uint8
    ``gray``, grey levels: 0 for a black, saturated or uniform frame."""
    h, w = gray.shape
    size = (max(1, w // CONTRAST_BLOCK_PX), max(1, h // CONTRAST_BLOCK_PX))
    blocks = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    return float(blocks.std())


def carries_information(gray: np.ndarray, config: HealthConfig) -> bool:
    """False for a (H, W) uint8 frame with nothing to match: its block contrast
    (:func:`frame_contrast`) below ``min_contrast``.

    The decision is :func:`frame_contrast`'s, mostly without computing it: the variance of
    all N block means is at least k / N times the variance of any k of them (the sum of
    squared deviations over all blocks from their mean exceeds that over k of them from
    theirs), so when every ``_SAMPLE_STEP``-th row of blocks alone shows enough spread the
    frame carries information; only a frame that this sample does not settle (dim,
    uniform, or an image size that is not a multiple of the block) takes the full
    computation."""
    threshold = config.min_contrast
    h, w = gray.shape
    b = CONTRAST_BLOCK_PX
    rows_b = h // b
    if h % b == 0 and w % b == 0 and rows_b >= 2 * _SAMPLE_STEP and threshold > 0:
        # the sampled block rows' pixels, contiguous: the same block means as the full
        # INTER_AREA resize (blocks of an exact integer scale are averaged one by one)
        band = np.ascontiguousarray(gray.reshape(rows_b, b, w)[::_SAMPLE_STEP]).reshape(-1, w)
        sample = cv2.resize(band, (w // b, band.shape[0] // b), interpolation=cv2.INTER_AREA)
        var_bound = float(sample.var()) * sample.size / (rows_b * (w // b))
        if var_bound >= threshold**2 * (1.0 + 1e-9):  # margin for the rounding of var
            return True
    return frame_contrast(gray) >= threshold


# rows of blocks sampled by carries_information's shortcut: a quarter of them
_SAMPLE_STEP = 4


def blind_search(searched: np.ndarray, found: np.ndarray, S: np.ndarray, gate_chi2: float,
                 config: HealthConfig) -> bool:
    """True when a frame's search saw nothing it could not have missed: no feature found,
    and at least ``blind_min_searched`` searched in tight gates (the larger axis of the
    chi2 gate ``gate_chi2`` of the (N, 2, 2) innovation covariance S within
    ``blind_gate_px``). ``searched``, ``found``: (N,) bool per predicted feature."""
    searched = np.asarray(searched, dtype=bool)
    if config.blind_gate_px <= 0 or np.any(np.asarray(found, dtype=bool) & searched):
        return False
    if not searched.any():
        return False
    largest = np.linalg.eigvalsh(np.asarray(S)[searched])[:, -1]
    radius_px = np.sqrt(gate_chi2 * np.maximum(largest, 0.0))
    return int(np.count_nonzero(radius_px <= config.blind_gate_px)) >= config.blind_min_searched


class HealthMonitor:
    """Counts good and bad frames and reports the tracking state."""

    def __init__(self, config: HealthConfig) -> None:
        self._config = config
        self.reset()

    def reset(self) -> None:
        self.state = TrackingState.INITIALISING
        self._good = 0
        self._bad = 0
        self._blind = 0
        self._start_s: float | None = None

    def update(self, n_accepted: int, mean_nis: float | None,
               timestamp_s: float | None = None, informative: bool = True) -> TrackingState:
        """Feed one frame: ``n_accepted`` inlier matches with mean NIS ``mean_nis``, at
        ``timestamp_s`` (the first frame fed after a reset starts the clock of
        ``seconds_to_track``; without timestamps only the frame count applies).
        ``informative`` False: the frame carried no information (module docstring); it
        counts as bad, and ``blind_frames_to_lose`` of them in a row lose the filter."""
        if timestamp_s is not None and self._start_s is None:
            self._start_s = timestamp_s
        long_enough = (timestamp_s is None or self._start_s is None
                       or timestamp_s - self._start_s >= self._config.seconds_to_track)
        cfg = self._config
        good = informative and n_accepted >= cfg.min_measured and (
            mean_nis is None or mean_nis <= cfg.max_mean_nis
        )
        self._blind = 0 if informative else self._blind + 1
        if good:
            self._good += 1
            self._bad = 0
        else:
            self._bad += 1
            self._good = 0
        if self.state == TrackingState.INITIALISING:
            if self._good >= cfg.frames_to_track and long_enough:
                self.state = TrackingState.TRACKING
            elif self._bad >= cfg.frames_to_lose:
                self.state = TrackingState.LOST
        elif self.state == TrackingState.TRACKING and self._bad >= cfg.frames_to_lose:
            self.state = TrackingState.LOST
        if self._blind >= cfg.blind_frames_to_lose:
            self.state = TrackingState.LOST
        return self.state
