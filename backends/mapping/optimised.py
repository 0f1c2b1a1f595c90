"""The optimised pose of every frame, causally: :class:`OptimisedPoseTracker`.

A frame's optimised pose is the newest optimised keyframe pose composed with the EKF's
motion since that keyframe (``backends/smoother/offline.corrected_poses``'s causal mode, as
a Sim(3) since the map's keyframes carry a scale):

    T_opt_t = C_k (T_ekf_t),   C_k = S_w_c_k o inv(T_ekf_k),

with S_w_c_k the keyframe's pose in the map after the map's last optimisation of it (local
BA, a loop correction, a re-anchoring; or iSAM2's keyframe when the GTSAM backend runs)
and T_ekf_k the pose the EKF reported for that frame. The map sends one
:class:`KeyframeUpdate` per optimisation (its newest keyframe's correction). Causality:
a frame uses only the updates the tracker was given before that frame; live these are the
updates the map worker had sent back when the frame was processed; offline
(:func:`causal_optimised_poses`) the updates computed from keyframes up to that frame, as
an inline map would have.

Which updates apply: a correction takes one EKF world frame into the map, so it is only
used while the EKF stays in that frame: a re-initialisation of the filter (a new map,
``Estimate.reinitialised``) after the keyframe makes it unusable until an update of a
keyframe after it comes (the frame's optimised pose is then the EKF's, ``source`` "ekf");
a move of the EKF into the map's frame (``loops.reanchor_ekf``, EKF frame versions of
``ekf_frames.py``) is composed in (C_k o inv(S_change)).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from monoslam.filters.estimate import Estimate
from monoslam.filters.sim3 import Sim3

SOURCES = ("ekf", "local_ba", "loop", "reanchor", "isam2")


@dataclass(frozen=True)
class KeyframeUpdate:
    """One optimised keyframe pose sent back by the map (or a smoother).

    Attributes:
        basis_frame: the newest keyframe (frame index) the optimisation had seen: a frame
            before it cannot use the update offline.
        frame_index, timestamp_s: the keyframe whose correction this is.
        correction: C_k, the Sim(3) from the keyframe's EKF frame into the map.
        ekf_frame: the EKF frame version the keyframe's EKF pose is in.
        source: ``local_ba``, ``loop``, ``reanchor`` or ``isam2``.
    """

    basis_frame: int
    frame_index: int
    timestamp_s: float
    correction: Sim3
    ekf_frame: int
    source: str


@dataclass(frozen=True)
class OptimisedPose:
    """The optimised pose of one frame.

    Attributes:
        T_w_c: (4, 4) camera-to-world in the map's frame (rigid part; ``scale`` is the
            correction's scale, map units per EKF unit).
        source: ``ekf`` (no usable update yet: the EKF's pose) or the update's source.
        keyframe_frame, keyframe_stamp_s: the keyframe it rests on (None for ``ekf``).
        keyframe_age_s: the frame's time minus the keyframe's, s (None for ``ekf``).
    """

    T_w_c: np.ndarray
    source: str
    scale: float = 1.0
    keyframe_frame: int | None = None
    keyframe_stamp_s: float | None = None
    keyframe_age_s: float | None = None


class OptimisedPoseTracker:
    """Holds the newest usable update and gives each frame its optimised pose (module
    docstring). Not thread-safe: the front end's thread calls it."""

    def __init__(self) -> None:
        self._update: KeyframeUpdate | None = None
        self._restart_s: float | None = None  # the newest re-initialisation of the EKF
        self._ekf_frame = 0
        self._changes: dict[int, Sim3] = {}  # version v: the Sim(3) from v - 1 into v
        self.n_updates = 0

    def give(self, update: KeyframeUpdate) -> None:
        """A new update (the newest keyframe wins; an older one never replaces it)."""
        self.n_updates += 1
        if self._update is None or update.timestamp_s >= self._update.timestamp_s:
            self._update = update

    def frame_changed(self, version: int, S_new_old: Sim3) -> None:
        """The EKF moved into frame ``version`` (``S_new_old``: previous frame to it)."""
        self._changes[version] = S_new_old
        self._ekf_frame = version

    @property
    def ekf_frame(self) -> int:
        return self._ekf_frame

    def drop_updates(self, version: int) -> None:
        """The EKF is in frame ``version`` by a move not known here: forget the update."""
        self._ekf_frame = version
        self._update = None

    def pose(self, estimate: Estimate) -> OptimisedPose:
        """The optimised pose of ``estimate`` (the frame just processed)."""
        T_ekf = np.asarray(estimate.T_w_c, dtype=np.float64)
        t = float(estimate.timestamp)
        if estimate.reinitialised:
            self._restart_s = t
        u = self._update
        if u is None or (self._restart_s is not None and u.timestamp_s < self._restart_s) \
                or u.ekf_frame > self._ekf_frame:
            return OptimisedPose(T_ekf.copy(), "ekf")
        C = u.correction
        for v in range(u.ekf_frame + 1, self._ekf_frame + 1):  # the EKF moved since
            C = C.compose(self._changes.get(v, Sim3.identity()).inverse())
        return OptimisedPose(C.apply_pose(T_ekf), u.source, float(C.s), u.frame_index,
                             u.timestamp_s, t - u.timestamp_s)


def causal_optimised_poses(estimates: Sequence[Estimate],
                           updates: Sequence[KeyframeUpdate],
                           frame_changes_s: Sequence[float] = ()) -> list[OptimisedPose]:
    """Every estimate's optimised pose as an inline map would have published it: frame t
    uses the updates whose ``basis_frame`` is at most t's index (in the order they were
    made). ``frame_changes_s``: stamps of the last frames before each move of the EKF
    into the map's frame; an update of an older EKF frame is then not used (the moves'
    Sim(3)s are not recorded offline)."""
    tracker = OptimisedPoseTracker()
    changes = np.sort(np.asarray(frame_changes_s, dtype=np.float64))
    order = sorted(range(len(updates)), key=lambda n: (updates[n].basis_frame, n))
    nxt = 0
    out = []
    for est in estimates:
        version = int(np.searchsorted(changes, float(est.timestamp), side="left"))
        if version > tracker.ekf_frame:  # the EKF moved: older updates do not apply
            tracker.drop_updates(version)
        while nxt < len(order) and updates[order[nxt]].basis_frame <= int(est.frame_index):
            update = updates[order[nxt]]
            if update.ekf_frame == version:
                tracker.give(update)
            nxt += 1
        out.append(tracker.pose(est))
    return out
