"""Health monitor transitions: initialising -> tracking -> lost, the NIS check, and frames
without information (black, saturated, uniform; blind searches)."""

from __future__ import annotations

import cv2
import numpy as np
from monoslam.filters.estimate import TrackingState
from monoslam.filters.health import (
    HealthConfig,
    HealthMonitor,
    blind_search,
    carries_information,
    frame_contrast,
)

CFG = HealthConfig(min_measured=5, frames_to_track=3, frames_to_lose=4, max_mean_nis=30.0)


def test_initialising_until_enough_good_frames_then_tracking() -> None:
    h = HealthMonitor(CFG)
    assert [h.update(10, 2.0) for _ in range(3)] == [
        TrackingState.INITIALISING, TrackingState.INITIALISING, TrackingState.TRACKING]


def test_a_bad_frame_restarts_the_good_count() -> None:
    h = HealthMonitor(CFG)
    states = [h.update(n, None) for n in (10, 10, 4, 10, 10)]
    assert set(states) == {TrackingState.INITIALISING}
    assert h.update(10, None) == TrackingState.TRACKING


def test_lost_after_consecutive_bad_frames_only() -> None:
    h = HealthMonitor(CFG)
    for _ in range(3):
        h.update(10, 2.0)
    # 3 bad, one good, 3 bad: never 4 in a row
    for n in (0, 0, 0, 10, 0, 0, 0):
        assert h.update(n, None) == TrackingState.TRACKING
    assert h.update(0, None) == TrackingState.LOST


def test_high_nis_counts_as_bad_even_with_many_matches() -> None:
    h = HealthMonitor(CFG)
    for _ in range(3):
        h.update(20, 2.0)
    states = [h.update(20, 31.0) for _ in range(4)]
    assert states[-2] == TrackingState.TRACKING and states[-1] == TrackingState.LOST
    h.reset()
    assert h.state == TrackingState.INITIALISING
    assert h.update(20, 30.0) == TrackingState.INITIALISING  # at the threshold: good


def test_initialising_that_never_tracks_is_lost() -> None:
    h = HealthMonitor(CFG)
    assert [h.update(1, None) for _ in range(4)][-1] == TrackingState.LOST


def test_start_up_takes_the_same_time_at_any_frame_rate() -> None:
    """seconds_to_track 0.09: the third frame at 30 Hz, the first after the start at
    10 Hz and 7.5 Hz (timestamps from the first frame fed)."""
    cfg = HealthConfig(min_measured=5, frames_to_track=1, seconds_to_track=0.09)
    for rate_hz, first_tracking in ((30.0, 3), (15.0, 2), (10.0, 1), (7.5, 1)):
        monitor = HealthMonitor(cfg)
        monitor.update(0, None, 0.0)  # the frame that starts the map
        states = [monitor.update(20, 2.0, k / rate_hz) for k in range(1, 5)]
        assert states.index(TrackingState.TRACKING) + 1 == first_tracking, rate_hz
    # without timestamps, only the frame count applies
    monitor = HealthMonitor(cfg)
    assert monitor.update(20, 2.0) == TrackingState.TRACKING


# ---------------------------------------------------------------- frames without information
def _rendered_frame():  # type: ignore[no-untyped-def]
    from tests.mapworld import smooth_sequence
    return smooth_sequence(2, seed=1).render(0)


def test_black_saturated_and_uniform_frames_carry_no_information() -> None:
    cfg = HealthConfig()
    rng = np.random.default_rng(3)
    noisy_grey = np.clip(128 + rng.normal(0, 5.0, (240, 320)), 0, 255).astype(np.uint8)
    for blank in (np.zeros((240, 320), np.uint8), np.full((240, 320), 255, np.uint8),
                  np.full((240, 320), 128, np.uint8), noisy_grey):
        assert frame_contrast(blank) < cfg.min_contrast
        assert not carries_information(blank, cfg)
    lit = _rendered_frame()
    assert frame_contrast(lit) > 10 * cfg.min_contrast
    assert carries_information(lit, cfg)
    # the same room a twentieth as bright (dusk, a short exposure) is still a picture
    dim = (lit.astype(np.float64) / 20).round().astype(np.uint8)
    assert carries_information(dim, cfg)


def test_blind_frames_lose_the_filter_on_the_second() -> None:
    cfg = HealthConfig(min_measured=5, frames_to_track=1, seconds_to_track=0.0,
                       frames_to_lose=10, blind_frames_to_lose=2)
    h = HealthMonitor(cfg)
    assert h.update(20, 2.0) == TrackingState.TRACKING
    # one blank frame (a glitch), then light again: still tracking
    assert h.update(0, None, informative=False) == TrackingState.TRACKING
    assert h.update(20, 2.0) == TrackingState.TRACKING
    # the lights go out: lost on the second black frame, not after frames_to_lose
    assert h.update(0, None, informative=False) == TrackingState.TRACKING
    assert h.update(0, None, informative=False) == TrackingState.LOST
    # the same frames with matches failing but the image fine take frames_to_lose
    h.reset()
    h.update(20, 2.0)
    states = [h.update(0, None) for _ in range(cfg.frames_to_lose)]
    assert states.count(TrackingState.LOST) == 1 and states[-1] == TrackingState.LOST
    # a filter started on a blank frame (initialising) is lost as fast
    h.reset()
    assert [h.update(0, None, informative=False) for _ in range(2)][-1] == TrackingState.LOST


def test_a_search_is_blind_only_with_nothing_found_in_enough_tight_gates() -> None:
    cfg = HealthConfig(blind_min_searched=8, blind_gate_px=6.0)
    chi2 = 5.99  # 95 % of a 2-dof innovation
    n = 10
    tight = np.tile(np.diag([1.5**2, 1.0]), (n, 1, 1))  # radius sqrt(5.99) 1.5 = 3.7 px
    wide = np.tile(np.diag([5.0**2, 1.0]), (n, 1, 1))   # 12 px
    searched = np.ones(n, bool)
    nothing = np.zeros(n, bool)
    assert blind_search(searched, nothing, tight, chi2, cfg)
    one = nothing.copy()
    one[4] = True
    assert not blind_search(searched, one, tight, chi2, cfg)
    assert not blind_search(searched, nothing, wide, chi2, cfg)
    few = searched.copy()
    few[:3] = False  # 7 searched
    assert not blind_search(few, nothing, tight, chi2, cfg)
    # a feature marked found without being searched does not count
    unsearched = searched.copy()
    unsearched[0] = False
    marked = nothing.copy()
    marked[0] = True
    assert blind_search(unsearched, marked, tight, chi2, cfg)
    off = HealthConfig(blind_gate_px=0.0)
    assert not blind_search(searched, nothing, tight, chi2, off)


def test_carries_information_decides_as_the_full_block_contrast() -> None:
    """The sampled shortcut never changes the decision of frame_contrast >= min_contrast:
    textured, dim, noisy-uniform, half-black frames and contrasts right at the threshold,
    at a block-multiple size and at one that is not."""
    cfg = HealthConfig()
    rng = np.random.default_rng(5)
    decided = []
    for shape in ((480, 640), (370, 1226)):
        for k in range(60):
            amplitude = [0.0, 0.5, 1.0, 1.3, 2.0, 8.0, 60.0][k % 7]
            base = rng.normal(0.0, 1.0, (shape[0] // 8 + 1, shape[1] // 8 + 1))
            img = 100.0 + amplitude * cv2.resize(base, shape[::-1], interpolation=cv2.INTER_NEAREST)
            img += rng.normal(0.0, 2.0, shape)
            if k % 5 == 0:
                img[: shape[0] // 2] = 0.0  # half the frame black
            gray = np.clip(img, 0, 255).astype(np.uint8)
            want = frame_contrast(gray) >= cfg.min_contrast
            assert carries_information(gray, cfg) == want
            decided.append(want)
    assert any(decided) and not all(decided)
