"""Tracking health: ``initialising`` -> ``tracking`` -> ``lost``.

The ENSTA MATLAB MonoSLAM fails silently: when its depth particles converge too slowly it
loses every landmark and drifts on the motion model forever. Here the filter is declared
``lost`` when, for several consecutive frames, too few features were accepted by the
update, or the normalised innovation squared (NIS) of the accepted matches is far above its
chi2 expectation (the filter is inconsistent with what it sees). The front end then
re-initialises.
"""

from __future__ import annotations

from dataclasses import dataclass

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


class HealthMonitor:
    """Counts good and bad frames and reports the tracking state."""

    def __init__(self, config: HealthConfig) -> None:
        self._config = config
        self.reset()

    def reset(self) -> None:
        self.state = TrackingState.INITIALISING
        self._good = 0
        self._bad = 0
        self._start_s: float | None = None

    def update(self, n_accepted: int, mean_nis: float | None,
               timestamp_s: float | None = None) -> TrackingState:
        """Feed one frame: ``n_accepted`` inlier matches with mean NIS ``mean_nis``, at
        ``timestamp_s`` (the first frame fed after a reset starts the clock of
        ``seconds_to_track``; without timestamps only the frame count applies)."""
        if timestamp_s is not None and self._start_s is None:
            self._start_s = timestamp_s
        long_enough = (timestamp_s is None or self._start_s is None
                       or timestamp_s - self._start_s >= self._config.seconds_to_track)
        cfg = self._config
        good = n_accepted >= cfg.min_measured and (
            mean_nis is None or mean_nis <= cfg.max_mean_nis
        )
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
        return self.state
