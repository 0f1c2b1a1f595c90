"""Map management: which features to keep, delete, evict and how many to add.

Policy from Davison et al. 2007 (sec. 3.7): a feature is deleted when, after more than a
minimum number of attempted measurements, it was matched in fewer than half of them; new
features are added while fewer than a target number are measured (Civera et al. 2010 keep
about 25). The state size is bounded: when full, the least useful feature (lowest match
ratio among those not seen recently) is evicted to make room.

The image-side record of a feature (its patch, where it was first seen) lives here too,
outside the filter state: the EKF state holds only the geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .configuration import setting
from .patches import FeatureAppearance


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


@dataclass
class FeatureTrack:
    """Image-side record of one map feature.

    Attributes:
        feature_id: id of the feature's slice in the filter state.
        appearance: its patches at the first observation and the pose then (for warping
            the patch to the predicted view, Davison 2007 sec. 3.6).
        uv_init_px: (2,) pixel of the first observation.
        frame_init: frame index of the first observation.
        attempts: frames in which the feature was predicted in view and searched.
        matches: frames in which it was matched and accepted as an inlier.
        last_seen_frame: frame index of the last accepted match.
        last_uv_px: (2,) pixel of the last accepted match (for KLT), or None.
        known: a feature of the start-up target (never deleted).
    """

    feature_id: int
    appearance: FeatureAppearance
    uv_init_px: np.ndarray
    frame_init: int
    attempts: int = 0
    matches: int = 0
    last_seen_frame: int = -1
    last_uv_px: np.ndarray | None = None
    known: bool = False

    @property
    def match_ratio(self) -> float:
        return self.matches / self.attempts if self.attempts else 1.0


def features_to_delete(tracks: dict[int, FeatureTrack], config: MapConfig) -> list[int]:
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
    tracks: dict[int, FeatureTrack], n_needed: int, frame_index: int, config: MapConfig
) -> list[int]:
    """Up to ``n_needed`` ids to evict to make room: features unseen for
    ``unseen_frames_evictable`` frames, the longest unseen first."""
    if n_needed <= 0:
        return []
    stale = [
        (frame_index - t.last_seen_frame, fid)
        for fid, t in tracks.items()
        if not t.known and frame_index - max(t.last_seen_frame, t.frame_init)
        >= config.unseen_frames_evictable
    ]
    stale.sort(reverse=True)
    return [fid for _, fid in stale[:n_needed]]


def n_features_to_add(n_measured: int, n_in_state: int, config: MapConfig) -> int:
    """How many new features to initialise this frame."""
    wanted = config.target_measured - n_measured
    room = config.max_features - n_in_state
    return max(0, min(wanted, room, config.max_new_per_frame))
