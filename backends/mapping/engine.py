"""The keyframe map's work: insert keyframes, close loops, relocalise. One per camera.

This object runs wherever the map runs (in the caller's thread, or inside
:class:`monoslam.backends.mapping.worker.MapWorker`'s process); the front end reaches it only
through :class:`monoslam.backends.mapping.relocaliser.KeyframeRelocaliser`.

Frames: the map has its own world frame. ``ekf_to_map`` (Sim(3)) takes the EKF's current
frame into it: identity until a loop correction moves the keyframes, then the correction of
the newest keyframe; a merge (``reanchor.py``) composes the new map's Sim(3) with it. Every
pose and point that crosses between the two passes through it, so new keyframes land in
the corrected frame and a relocalisation hands the EKF a pose in its own frame. With
``loops.reanchor_ekf`` (after a merge) or ``loops.reanchor_ekf_after_loops`` (after a loop
correction) the map instead offers the front end to move its filter into the map's frame
(``take_frame_offer``); the EKF frame versions that keep keyframes in flight from being
moved twice or not at all are :class:`monoslam.backends.mapping.ekf_frames.EkfWorldFrames`.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.filters.relocalisation import MapSeed, Relocalisation
from monoslam.filters.sim3 import Sim3

from .config import KeyframeMapConfig
from .ekf_frames import EkfWorldFrames
from .files import check_arrays, from_arrays, to_arrays
from .geometry import world_to_camera
from .keyframe_map import KeyframeInput, KeyframeMap, MapKeyframe
from .local_ba import local_bundle_adjust
from .local_map import relocalise_in_local_map
from .loop_closure import LoopConstraint, correct, detect_loop, fuse
from .optimised import KeyframeUpdate
from .orb_features import OrbExtractor
from .reanchor import Anchor, agree, detect_anchor, merge

log = logging.getLogger(__name__)
UPDATE_LOG = 100_000
"""Optimised keyframe updates kept for :meth:`MapEngine.updates` (bounded: a live map's
memory stays flat; an offline run of 100 000 keyframes is far beyond the sequences)."""
_NEW_UPDATES = 64  # updates kept for take_updates() when nobody takes them


@dataclass
class EngineStats:
    """Counters and timings of one map (JSON-ready through :meth:`summary`)."""

    keyframes_added: int = 0
    relocalise_calls: int = 0
    relocalisations: int = 0
    loops_closed: int = 0
    loops_corrected: int = 0
    insert_ms: list[float] = field(default_factory=list)
    query_ms: list[float] = field(default_factory=list)
    ba_ms: list[float] = field(default_factory=list)
    loop_frames: list[tuple[int, int]] = field(default_factory=list)
    reanchors: int = 0
    reanchor_frames: list[tuple[int, int]] = field(default_factory=list)
    local_ba_ms: list[float] = field(default_factory=list)
    local_ba_skipped: int = 0
    local_ba_not_run: int = 0
    local_ba_outliers: int = 0
    local_ba_iterations: int = 0

    def summary(self, kmap: KeyframeMap) -> dict[str, Any]:
        def stat(v: list[float], q: float) -> float:
            return float(np.percentile(v, q)) if v else 0.0

        return {
            "keyframes": len(kmap), "points": len(kmap.points),
            "keyframes_added": self.keyframes_added, "keyframes_culled": kmap.n_culled,
            "relocalise_calls": self.relocalise_calls, "relocalisations": self.relocalisations,
            "loops_closed": self.loops_closed, "loops_corrected": self.loops_corrected,
            "loop_frames": [list(p) for p in self.loop_frames],
            "reanchors": self.reanchors,
            "reanchor_frames": [list(p) for p in self.reanchor_frames],
            "insert_ms_median": stat(self.insert_ms, 50), "insert_ms_p99": stat(self.insert_ms, 99),
            "insert_ms_total": float(sum(self.insert_ms)),
            "query_ms_median": stat(self.query_ms, 50), "query_ms_p99": stat(self.query_ms, 99),
            "bundle_adjustments": len(self.ba_ms), "ba_ms_total": float(sum(self.ba_ms)),
            "local_bas": len(self.local_ba_ms), "local_ba_skipped": self.local_ba_skipped,
            "local_ba_not_run": self.local_ba_not_run,
            "local_ba_outliers": self.local_ba_outliers,
            "local_ba_iterations": self.local_ba_iterations,
            "local_ba_ms_median": stat(self.local_ba_ms, 50),
            "local_ba_ms_p99": stat(self.local_ba_ms, 99),
            "local_ba_ms_total": float(sum(self.local_ba_ms)),
        }


class MapEngine:
    """Keyframe map + loop closure + relocalisation (see the module docstring)."""

    def __init__(self, camera: CameraModel, config: KeyframeMapConfig,
                 bounded: bool = False) -> None:
        """``bounded``: a live map, whose local BA stops at its time budget
        (``local_ba.time_budget_ms``); offline maps run every iteration (reproducible)."""
        self.camera = camera
        self.bounded = bounded
        self.config = config
        self.map = KeyframeMap(camera, config)
        self.orb = OrbExtractor(camera, config.orb)
        self.ekf_frames = EkfWorldFrames()
        self.loops: list[LoopConstraint] = []
        self.stats = EngineStats()
        self._segment = -1
        self._reloc_segment: int | None = None
        self._last_loop_kf = -(10**9)
        self._unanchored: set[int] = set()  # segments begun beside others (reanchor.py)
        self._pending_anchor: Anchor | None = None
        self._updates: deque[KeyframeUpdate] = deque(maxlen=UPDATE_LOG)
        self._new_updates: list[KeyframeUpdate] = []

    # ------------------------------------------------------------------ keyframes
    def add(self, inp: KeyframeInput, busy: bool = False) -> None:
        """Insert a keyframe, then close a loop or re-anchor, else run the local BA about
        it (skipped when ``busy``: keyframes wait behind this one). Every optimisation
        that moved the new keyframe leaves a :class:`KeyframeUpdate`."""
        t0 = time.perf_counter()
        loops_before = self.stats.loops_corrected
        reanchors_before = self.stats.reanchors
        self.ekf_frames.see(inp.ekf_frame)
        to_map = self.ekf_frames.to_map(inp.ekf_frame)
        segment = self._segment_for(inp)
        extra_uv = inp.ekf_uv_px if len(inp.ekf_ids) else None
        features = self.orb.extract(inp.gray, extra_uv, inp.ekf_ids)
        S_w_c = to_map.compose(Sim3.from_pose(inp.T_w_c))
        kf = self.map.insert(inp, features, S_w_c, segment, to_map)
        self._segment = segment
        self.stats.keyframes_added += 1
        if self.config.loops.enabled and not inp.restart:
            self._try_loop(kf.kf_id)
        if self.config.loops.reanchor and kf.segment in self._unanchored:
            self._try_anchor(kf)
        source = ("loop" if self.stats.loops_corrected > loops_before else
                  "reanchor" if self.stats.reanchors > reanchors_before else "")
        if not source and self.config.local_ba.enabled and kf.kf_id in self.map.keyframes:
            if busy:
                self.stats.local_ba_skipped += 1
            elif self._local_ba(kf.kf_id, t0):
                source = "local_ba"
        if source and kf.kf_id in self.map.keyframes:
            self._record_update(inp, self.map.keyframes[kf.kf_id], source)
        self.stats.insert_ms.append((time.perf_counter() - t0) * 1e3)

    def _local_ba(self, kf_id: int, t0: float) -> bool:
        """The local BA about ``kf_id`` (``local_ba.py``); True when it ran."""
        cfg = self.config.local_ba
        deadline = t0 + cfg.time_budget_ms * 1e-3 if self.bounded else None
        result = local_bundle_adjust(self.map, self.camera, kf_id, cfg, deadline,
                                     self.config.orb.scale_factor)
        if result is None:
            self.stats.local_ba_not_run += 1
            return False
        self.stats.local_ba_ms.append(result.ms)
        self.stats.local_ba_outliers += result.outliers
        self.stats.local_ba_iterations += result.iterations
        return True

    def _record_update(self, inp: KeyframeInput, kf: MapKeyframe, source: str) -> None:
        C = kf.S_w_c.compose(Sim3.from_pose(kf.T_w_c_ekf).inverse())
        update = KeyframeUpdate(int(inp.frame_index), kf.frame_index, kf.timestamp_s, C,
                                int(inp.ekf_frame), source)
        self._updates.append(update)
        self._new_updates.append(update)
        del self._new_updates[:-_NEW_UPDATES]  # nobody takes them: keep the newest

    def take_updates(self) -> list[KeyframeUpdate]:
        """The updates made since the last call (the worker sends them back live)."""
        out, self._new_updates = self._new_updates, []
        return out

    def updates(self) -> list[KeyframeUpdate]:
        """Every update of this run, oldest first (offline: the causal optimised poses)."""
        return list(self._updates)

    def _segment_for(self, inp: KeyframeInput) -> int:
        if self._reloc_segment is not None and inp.restart:
            seg, self._reloc_segment = self._reloc_segment, None
            return seg
        if self._segment < 0 or inp.restart == "new_map":
            segment = self.map.next_segment()
            if len(self.map):  # a new map beside an old one: look for the old one
                self._unanchored.add(segment)
                self._pending_anchor = None
            return segment
        return self._segment

    def _try_anchor(self, kf: MapKeyframe) -> None:
        """An unanchored segment's keyframe: on a recognition of another segment that
        agrees with the segment's previous one, merge the two (``reanchor.py``)."""
        found = detect_anchor(self.map, self.camera, kf, self.config)
        if found is None:
            return
        pending, self._pending_anchor = self._pending_anchor, found[0]
        if pending is None or not agree(pending, found[0], kf.S_w_c.t):
            return
        anchor, match = found
        constraint = merge(self.map, anchor)
        fuse(self.map, self.map.keyframes[kf.kf_id], match)
        self.loops.append(constraint)
        self.ekf_frames.moved(anchor.S_old_new, offer=self.config.loops.reanchor_ekf)
        self._segment = anchor.old_segment
        self._unanchored.discard(anchor.new_segment)
        self._pending_anchor = None
        self.stats.reanchors += 1
        old = self.map.keyframes[anchor.old_kf]
        self.stats.reanchor_frames.append((old.frame_index, kf.frame_index))
        log.info("re-anchored: segment %d (keyframe %d, frame %d) merged into segment %d "
                 "(keyframe %d, frame %d), %d inliers, scale %.3f", anchor.new_segment,
                 kf.kf_id, kf.frame_index, anchor.old_segment, old.kf_id, old.frame_index,
                 anchor.n_inliers, anchor.S_old_new.s)

    def _try_loop(self, kf_id: int) -> None:
        kf = self.map.keyframes.get(kf_id)
        if kf is None or kf_id - self._last_loop_kf < self.config.loops.min_keyframes_between:
            return  # just closed: the next keyframes see the same revisit
        found = detect_loop(self.map, self.camera, kf, self.config)
        if found is None:
            return
        constraint, match = found
        fuse(self.map, kf, match)
        self.loops.append(constraint)
        self.map.protected.update({constraint.old_kf, constraint.new_kf})
        if constraint.needs_correction:
            before = self.map.keyframes[kf_id].S_w_c
            correct(self.map, self.loops, kf.segment, self.config.loops.min_frames_back)
            if self.config.loops.bundle_adjust:
                self._bundle_adjust(kf.segment)
            after = self.map.keyframes[kf_id].S_w_c
            self.ekf_frames.moved(after.compose(before.inverse()),
                                  offer=self.config.loops.reanchor_ekf_after_loops)
            self.stats.loops_corrected += 1
        self._last_loop_kf = kf_id
        self.stats.loops_closed += 1
        self.stats.loop_frames.append((self.map.keyframes[constraint.old_kf].frame_index,
                                       kf.frame_index))
        log.info("loop closed: keyframe %d (frame %d) -> %d (frame %d), %d inliers, "
                 "scale change %.3f", kf_id, kf.frame_index, constraint.old_kf,
                 self.map.keyframes[constraint.old_kf].frame_index, constraint.n_inliers,
                 constraint.scale_change)

    def _bundle_adjust(self, segment: int) -> None:
        """Batch BA (``backends/smoother/batch.py``) over the segment's keyframes and points
        after a loop correction, started from the pose graph's result; keyframes and points
        take the optimised values (a keyframe keeps its scale). A failed BA changes
        nothing."""
        from ..smoother.config import BackendConfig
        from ..smoother.offline import smooth_keyframes
        from .offline import MAP_POINT_ID_OFFSET, map_keyframes

        t0 = time.perf_counter()
        arrays = to_arrays(self.map, self.loops, self.ekf_to_map)
        keep = arrays["kf_segment"] == segment
        kf_ids = arrays["kf_id"][np.argsort(arrays["kf_timestamp_s"], kind="stable")]
        records = map_keyframes(arrays, [])
        chosen = [r for r, k in zip(records, kf_ids) if keep[arrays["kf_id"] == k][0]]
        run = smooth_keyframes(chosen, self.camera, BackendConfig(), "batch")
        self.stats.ba_ms.append((time.perf_counter() - t0) * 1e3)
        if not run.ok:
            log.warning("map bundle adjustment failed: %s", run.error)
            return
        by_frame = {kf.frame_index: kf for kf in self.map.keyframes.values()
                    if kf.segment == segment}
        for frame, T in zip(run.frame_indices.tolist(), run.T_w_c):
            kf = by_frame.get(int(frame))
            if kf is not None:
                kf.set_pose(Sim3(kf.S_w_c.s, T[:3, :3].copy(), T[:3, 3].copy()))
        for key, p_w in run.landmarks.items():
            point = self.map.points.get(int(key) - MAP_POINT_ID_OFFSET)
            if point is not None:
                point.p_w = np.asarray(p_w, dtype=np.float64).copy()

    # ------------------------------------------------------------------ relocalisation
    @property
    def ekf_to_map(self) -> Sim3:
        """The Sim(3) from the EKF frame of the newest keyframe into the map."""
        return self.ekf_frames.ekf_to_map

    def take_frame_offer(self) -> tuple[int, Sim3] | None:
        """A new EKF frame version and the Sim(3) that takes the previous one into it (the
        map's frame), once; the caller must make the front end apply it (``ekf_frames.py``)."""
        return self.ekf_frames.take_offer()

    def can_relocalise(self) -> bool:
        return len(self.map) > 0

    def relocalise(self, gray: np.ndarray, timestamp_s: float,
                   ekf_frame: int | None = None) -> Relocalisation | None:
        """A verified pose of ``gray`` in the EKF's frame (version ``ekf_frame``, default
        the newest keyframe's), with seeds (module docstring)."""
        t0 = time.perf_counter()
        self.stats.relocalise_calls += 1
        try:
            if not len(self.map):
                return None
            query = self.orb.extract(gray)
            found = relocalise_in_local_map(self.map, self.camera, query,
                                            self.config.local_map, self.config.verification,
                                            seed=self.stats.relocalise_calls)
            if found is None:
                return None
            match, track = found
            to_ekf = (self.ekf_to_map if ekf_frame is None
                      else self.ekf_frames.to_map(ekf_frame)).inverse()
            T_map = track.pnp.T_w_c
            T_ekf = to_ekf.apply_pose(T_map)
            seeds = []
            p_map = self.map.point_positions(track.point_ids)
            p_ekf = to_ekf.apply(p_map)
            depths = world_to_camera(T_map, p_map)[:, 2]
            # the best-known points first (the front end takes the first max_seeds):
            # relative depth std, then the number of keyframes that see the point
            rel_sigma = np.array([self.map.points[int(p)].sigma for p in track.point_ids]) \
                / np.maximum(depths, 1e-9)
            n_obs = np.array([len(self.map.points[int(p)].observations)
                              for p in track.point_ids])
            order = np.lexsort((-n_obs, rel_sigma))
            for n in order:
                point = self.map.points[int(track.point_ids[n])]
                sigma = max(point.sigma, self.config.seed_sigma_rel * float(depths[n]))
                seeds.append(MapSeed(point_w=p_ekf[n],
                                     uv_px=query.uv_px[track.query_index[n]].copy(),
                                     sigma_w=sigma * to_ekf.s,
                                     landmark_id=point.point_id))
            self._reloc_segment = self.map.keyframes[match.keyframe_id].segment
            self.stats.relocalisations += 1
            log.info("relocalised at t=%.3f s on keyframe %d (frame %d): %d PnP inliers, "
                     "%d of %d local-map points, rms %.2f px", timestamp_s,
                     match.keyframe_id, self.map.keyframes[match.keyframe_id].frame_index,
                     match.pnp.inliers.size, track.query_index.size, track.n_predicted,
                     track.pnp.rms_px)
            return Relocalisation(T_w_c=T_ekf,
                                  pose_sigma_m=track.pnp.sigma_position * to_ekf.s,
                                  pose_sigma_rad=track.pnp.sigma_rotation_rad,
                                  seeds=tuple(seeds), keyframe_id=match.keyframe_id,
                                  n_inliers=int(track.query_index.size),
                                  fit_rms_px=float(track.pnp.rms_px))
        finally:
            self.stats.query_ms.append((time.perf_counter() - t0) * 1e3)

    def summary(self) -> dict[str, Any]:
        return self.stats.summary(self.map)

    # ------------------------------------------------------------------ files, results
    def export(self) -> dict[str, np.ndarray]:
        """The map as the arrays of a map file (:mod:`monoslam.backends.mapping.files`)."""
        return to_arrays(self.map, self.loops, self.ekf_to_map)

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Replace the map by a loaded file's (checked against this camera). The run
        that loads it starts in the map's frame: ``ekf_to_map`` is the identity."""
        check_arrays(arrays, self.camera)
        self.loops, _ = from_arrays(arrays, self.map)
        self.ekf_frames.reset()
        self._segment = -1
        self._unanchored = set()
        self._pending_anchor = None
