"""The feature store: the one owner of every map feature of one filter run.

A feature is one thing with several parts, all kept here under its stable id:

- its slot in the EKF state (through :class:`~monoslam.filters.state.FilterState`, still
  the only writer of x and P): inverse depth (Civera et al. 2008) or XYZ;
- its appearance (the patch and the pose it was cut at, Davison 2007 sec. 3.6);
- its track counters (attempts, matches, last processed frame it was matched in and
  where), the input of map management (Davison 2007 sec. 3.7) and KLT recovery;
- or, before it has a slot, a partial particle set of depth hypotheses (Davison 2003
  sec. 5; :mod:`~monoslam.filters.delayed_init`).

Its only operations are :meth:`FeatureStore.add`, :meth:`~FeatureStore.remove`,
:meth:`~FeatureStore.convert` (inverse depth -> XYZ), :meth:`~FeatureStore.start_partial`
and :meth:`~FeatureStore.step_partials` (partial -> XYZ), :meth:`~FeatureStore.change_frame`
(a new world frame for everything, after the keyframe map re-anchored it), plus
:meth:`~FeatureStore.record_frame` for the counters. Each change of the slots bumps
:attr:`FeatureStore.layout` (and :attr:`~FeatureStore.members` when features come or go);
a per-frame working set (:mod:`~monoslam.filters.frame`) remembers both: its rows are
valid for the state (slots, Jacobians) while ``layout`` is unchanged, and its pixels
describe the current features while ``members`` is unchanged (a conversion does not move a
feature in the image).

Frames are counted by the front end (processed frames, not the caller's frame index).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from .change_of_frame import change_state_frame, transform_appearance
from .delayed_init import DelayedInitialiser
from .patches import FeatureAppearance
from .sim3 import Sim3
from .state import FeatureKind, FilterState


@dataclass
class FeatureRecord:
    """The image-side part and track counters of one map feature.

    Attributes:
        feature_id: id of the feature's slot in the filter state.
        appearance: its patches at the first observation and the pose then.
        uv_init_px: (2,) pixel of the first observation.
        frame_init: processed-frame count when it was added.
        attempts: frames in which it was predicted in view and searched.
        matches: frames in which it was matched and accepted as an inlier.
        last_seen_frame: processed-frame count of the last accepted match (-1: never).
        last_uv_px: (2,) pixel of the last accepted match (for KLT), or None.
        known: a feature of the start-up target (never deleted).
        estimated_frame: processed-frame count of ``estimated_uv_px`` (-1: none).
        estimated_uv_px: (2,) the feature projected from the updated state in that frame,
            a KLT start when it was not matched there (``record_estimated_pixels``).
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
    estimated_frame: int = -1
    estimated_uv_px: np.ndarray | None = None

    @property
    def match_ratio(self) -> float:
        return self.matches / self.attempts if self.attempts else 1.0


class FeatureStore:
    """Every feature of one filter run: state slots, appearance, counters, partials.

    Args:
        state: the filter (camera already set up); the store adds and removes its features.
        delayed: the particle initialiser when ``features.method`` is ``particles``.
    """

    def __init__(self, state: FilterState, delayed: DelayedInitialiser | None = None) -> None:
        self.state = state
        self.delayed = delayed
        self._records: dict[int, FeatureRecord] = {}
        self.layout = 0  # bumped by every change of the slots (add, remove, convert)
        self.members = 0  # bumped when features come or go (add, remove), not on convert

    # ------------------------------------------------------------------ read access
    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[int]:
        return iter(self._records)

    def __getitem__(self, feature_id: int) -> FeatureRecord:
        return self._records[feature_id]

    @property
    def records(self) -> Mapping[int, FeatureRecord]:
        """Read-only mapping id -> record, in the order features were added."""
        return MappingProxyType(self._records)

    def kind(self, feature_id: int) -> FeatureKind:
        return self.state.slot(feature_id).kind

    def n_partial(self) -> int:
        return len(self.delayed.partials) if self.delayed is not None else 0

    def partial_pixels(self) -> np.ndarray:
        """(K, 2) last pixels of the partial features (new corners keep away from them)."""
        return self.delayed.pixels() if self.delayed is not None else np.zeros((0, 2))

    def seen_in(self, frame: int) -> list[int]:
        """Ids matched in processed frame ``frame`` with a known pixel, in store order."""
        return [fid for fid, r in self._records.items()
                if r.last_seen_frame == frame and r.last_uv_px is not None]

    def pixels_in(self, frame: int) -> tuple[list[int], np.ndarray]:
        """Ids with a pixel in processed frame ``frame`` and those pixels (K, 2): matched
        there (``last_uv_px``), added there and not matched since (``uv_init_px``; right
        after a map starts, every feature is such a one), or else projected there from
        the updated state (``estimated_uv_px``, recorded after a frame with few matches,
        so that KLT can still start on the next frame)."""
        ids: list[int] = []
        uv: list[np.ndarray] = []
        for fid, r in self._records.items():
            if r.last_seen_frame == frame and r.last_uv_px is not None:
                ids.append(fid)
                uv.append(r.last_uv_px)
            elif r.frame_init == frame and r.last_seen_frame < 0:
                ids.append(fid)
                uv.append(r.uv_init_px)
            elif r.estimated_frame == frame and r.estimated_uv_px is not None:
                ids.append(fid)
                uv.append(r.estimated_uv_px)
        return ids, np.array(uv, dtype=np.float64).reshape(-1, 2)

    # ------------------------------------------------------------------ operations
    def add(
        self,
        kind: FeatureKind,
        y: np.ndarray,
        dy_dxv: np.ndarray,
        dy_dm: np.ndarray,
        R_m: np.ndarray,
        appearance: FeatureAppearance,
        uv_px: np.ndarray,
        frame: int,
        known: bool = False,
    ) -> int:
        """Add a feature ``y = g(x_v, m)`` (``FilterState.add_feature``) with its patch,
        first seen at ``uv_px`` (2,) in processed frame ``frame``. Returns its id."""
        fid = self.state.add_feature(kind, y, dy_dxv, dy_dm, R_m)
        self._records[fid] = FeatureRecord(fid, appearance,
                                           np.asarray(uv_px, float).copy(), frame, known=known)
        self.layout += 1
        self.members += 1
        return fid

    def remove(self, feature_ids: list[int]) -> None:
        """Delete features from the state (one compaction) and their records."""
        if not feature_ids:
            return
        self.state.remove_features(feature_ids)
        for fid in feature_ids:
            del self._records[fid]
        self.layout += 1
        self.members += 1

    def convert(self, feature_id: int, kind: FeatureKind, y_new: np.ndarray,
                dynew_dy: np.ndarray) -> None:
        """Change a feature's parametrisation in place (``FilterState.reparametrise``)."""
        self.state.reparametrise(feature_id, kind, y_new, dynew_dy)
        self.layout += 1

    def convert_many(self, changes: Sequence[tuple[int, FeatureKind, np.ndarray, np.ndarray]]
                     ) -> None:
        """Several :meth:`convert` calls ``(id, kind, y_new, dynew_dy)`` at once, one
        compaction (``FilterState.reparametrise_many``)."""
        if not changes:
            return
        self.state.reparametrise_many(changes)
        self.layout += 1

    def change_frame(self, change: Sim3) -> None:
        """Move the filter and every feature's patch geometry into a new world frame
        (``change_of_frame.py``). Partial (particle) features are dropped: their depth
        hypotheses are not part of the state; new corners replace them."""
        change_state_frame(change, self.state)
        for rec in self._records.values():
            rec.appearance = transform_appearance(change, rec.appearance)
        if self.delayed is not None:
            self.delayed.partials = []
        self.layout += 1  # a working set's Jacobians were taken in the old frame

    def start_partial(self, uv_px: np.ndarray, appearance: FeatureAppearance) -> None:
        """Begin Davison's delayed initialisation of a corner at ``uv_px`` (2,)."""
        assert self.delayed is not None
        self.delayed.start(self.state.x_v, self.state.P_vv, uv_px, appearance)

    def step_partials(self, gray: np.ndarray, frame: int, room: int) -> int:
        """Search and re-weight the partial features; add at most ``room`` converged ones
        as XYZ features. Returns how many were added."""
        if self.delayed is None:
            return 0
        promoted = self.delayed.step(gray, self.state.x_v, self.state.P_vv)
        n = min(len(promoted), max(room, 0))
        for p in promoted[:n]:
            self.add(FeatureKind.XYZ, p.y, p.dy_dxv, p.dy_dm, p.R_m, p.appearance, p.uv_px,
                     frame)
        return n

    def record_estimated_pixels(self, feature_ids: np.ndarray, uv_px: np.ndarray,
                                frame: int) -> None:
        """The (N, 2) pixels of (N,) features projected from the updated state in
        processed frame ``frame`` (KLT starts for the next frame, ``pixels_in``)."""
        for fid, uv in zip(feature_ids, uv_px):
            rec = self._records[int(fid)]
            rec.estimated_frame = frame
            rec.estimated_uv_px = np.asarray(uv, dtype=np.float64).copy()

    def record_frame(self, feature_ids: np.ndarray, searched: np.ndarray,
                     accepted: np.ndarray, uv_px: np.ndarray, frame: int) -> None:
        """Count one frame's outcome for (N,) features: searched (N,) bool, accepted (N,)
        bool at (N, 2) pixels, in processed frame ``frame``."""
        # Python ints and bools once (indexing numpy arrays element by element is slow)
        was_searched = np.asarray(searched, dtype=bool).tolist()
        was_accepted = np.asarray(accepted, dtype=bool).tolist()
        for row, fid in enumerate(np.asarray(feature_ids).tolist()):
            rec = self._records[fid]
            if was_searched[row]:
                rec.attempts += 1
            if was_accepted[row]:
                rec.matches += 1
                rec.last_seen_frame = frame
                rec.last_uv_px = uv_px[row].copy()
