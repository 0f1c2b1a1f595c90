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
        1, low=1, high=100, doc="good frames in a row before initialising -> tracking "
        "(1: the first frame whose update accepted min_measured mutually consistent "
        "matches; at 7.5 Hz three frames would be 0.4 s reported as not tracking)"
    )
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
        self.state = TrackingState.INITIALISING
        self._good = 0
        self._bad = 0

    def reset(self) -> None:
        self.state = TrackingState.INITIALISING
        self._good = 0
        self._bad = 0

    def update(self, n_accepted: int, mean_nis: float | None) -> TrackingState:
        """Feed one frame: ``n_accepted`` inlier matches with mean NIS ``mean_nis``."""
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
            if self._good >= cfg.frames_to_track:
                self.state = TrackingState.TRACKING
            elif self._bad >= cfg.frames_to_lose:
                self.state = TrackingState.LOST
        elif self.state == TrackingState.TRACKING and self._bad >= cfg.frames_to_lose:
            self.state = TrackingState.LOST
        return self.state
