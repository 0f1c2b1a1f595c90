"""Health monitor transitions: initialising -> tracking -> lost, and the NIS check."""

from __future__ import annotations

from monoslam.filters.estimate import TrackingState
from monoslam.filters.health import HealthConfig, HealthMonitor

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
