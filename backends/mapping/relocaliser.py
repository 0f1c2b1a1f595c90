"""The front end's :class:`~monoslam.filters.relocalisation.Relocaliser`, backed by the
keyframe map: :class:`KeyframeRelocaliser`.

    relocaliser = KeyframeRelocaliser(camera, config.keyframe_map)         # or map_file=...
    frontend = Frontend(camera, config.frontend, relocaliser=relocaliser)
    ...
    relocaliser.summary()          # keyframes, points, relocalisations, loops_closed, timings
    relocaliser.save("room.map")   # the map file (backends/mapping/files.py)
    relocaliser.close()

``observe`` runs the keyframe selection on the caller's thread (numpy, ~0.1 ms) and hands
a keyframe to the map (``keyframe_map.worker``: ``process``, a :class:`MapWorker`, or
``inline``, the caller's thread); ``relocalise`` is a synchronous query (it runs only while
the front end is lost). A failure of the map (a bug, its worker gone) is logged once and
switches the map off (``summary()["failed"]``); the front end is never stopped by it.

``optimised_pose`` gives the frame just processed its optimised pose from the keyframe
poses the map sent back (local BA, loop corrections: ``optimised.py``); ``updates`` lists
all of them (offline).

``take_frame_change`` hands the front end the map's offer to move the EKF into the map's
frame (``loops.reanchor_ekf``), once; from then on this object tags the keyframes it sends
with the new EKF frame version (``backends/mapping/ekf_frames.py``).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.filters.estimate import Estimate
from monoslam.filters.relocalisation import Relocalisation
from monoslam.filters.sim3 import Sim3

from .config import KeyframeMapConfig
from .engine import MapEngine
from .files import load_map, save_map
from .keyframes import KeyframeSelector
from .optimised import KeyframeUpdate, OptimisedPose, OptimisedPoseTracker
from .worker import MapWorker

log = logging.getLogger(__name__)

OBSERVE_SAMPLES = 10_000  # about 5.5 min at 30 Hz


class KeyframeRelocaliser:
    """See the module docstring.

    Args:
        camera: the camera of the frames.
        config: the ``keyframe_map`` section.
        map_file: a saved map to localise in (its frame becomes the run's frame).
        lossless: with a worker, wait instead of dropping a keyframe when its queue is
            full (offline runs, for reproducible results).
    """

    def __init__(self, camera: CameraModel, config: KeyframeMapConfig,
                 map_file: str | Path | None = None, lossless: bool = False) -> None:
        self.camera = camera
        self.config = config
        self.lossless = lossless
        self.selector = KeyframeSelector(config.keyframes)
        self._engine: MapEngine | MapWorker
        if config.worker == "process":
            self._engine = MapWorker(camera, config, lossless=lossless)
        else:
            self._engine = MapEngine(camera, config, bounded=not lossless)
        self.tracker = OptimisedPoseTracker()
        self._n_sent = 0
        self._n_loaded = 0
        self._first_run_kf_id = 0  # keyframes of this run have ids from here on
        self.n_dropped = 0
        self.ekf_frame = 0  # the version of the front end's world frame (ekf_frames.py)
        self.n_frame_changes = 0
        self.frame_change_stamps_s: list[float] = []  # last frame before each change
        self._last_stamp_s: float | None = None
        self.failed: str | None = None
        # The newest observe() times only: bounded, so a live camera's memory stays flat;
        # the summary's observe_ms_* cover the last OBSERVE_SAMPLES frames.
        self.observe_ms: deque[float] = deque(maxlen=OBSERVE_SAMPLES)
        if map_file is not None:
            self.load(load_map(map_file, camera))

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Replace the map the engine holds by a saved one (``files.load_map``'s arrays):
        at start-up, or later in a running worker (a standby taking a newer file).
        Keyframes of this run are numbered after the loaded ones."""
        self._engine.load(arrays)
        self._n_loaded = len(arrays["kf_id"])
        self._first_run_kf_id = 1 + int(max(arrays["kf_id"], default=-1))

    @property
    def mode(self) -> str:
        return "process" if isinstance(self._engine, MapWorker) else "inline"

    def observe(self, gray: np.ndarray, estimate: Estimate) -> None:
        t0 = time.perf_counter()
        self._last_stamp_s = float(estimate.timestamp)
        inp = (self.selector.consider(estimate, gray, self.ekf_frame)
               if self.failed is None else None)
        if inp is not None:
            try:
                added = self._engine.add(inp)
            except Exception as exc:  # the map must never stop the front end
                self._fail(exc)
                added = False
            if added is False:
                self.selector.forget(inp)
                self.n_dropped += 1
            else:
                self._n_sent += 1
        if self.failed is None:
            self._take_updates()  # every frame: the worker's queue never fills up
        self.observe_ms.append((time.perf_counter() - t0) * 1e3)

    def optimised_pose(self, estimate: Estimate) -> OptimisedPose:
        """The optimised pose of the frame just processed (``optimised.py``): from the
        updates the map had sent back by the time the frame was observed (never waits)."""
        return self.tracker.pose(estimate)

    def _take_updates(self) -> None:
        try:
            for update in self._engine.take_updates():
                self.tracker.give(update)
        except Exception as exc:  # the map must never stop the front end
            self._fail(exc)

    def updates(self) -> list[KeyframeUpdate]:
        """Every optimised keyframe pose of the run (offline: the causal stream)."""
        return self._engine.updates()

    def can_relocalise(self) -> bool:
        return self.failed is None and self._n_sent + self._n_loaded > 0

    def relocalise(self, gray: np.ndarray, timestamp_s: float) -> Relocalisation | None:
        if not self.can_relocalise():
            return None
        try:
            if self.lossless and isinstance(self._engine, MapWorker):
                # the worker answers relocalisations before its queued keyframes; offline,
                # the map must hold every keyframe sent before this frame (reproducible
                # runs): a call through the queue waits for them
                self._engine.summary()
            return self._engine.relocalise(gray, timestamp_s, self.ekf_frame)
        except Exception as exc:  # the map must never stop the front end
            self._fail(exc)
            return None

    def take_frame_change(self) -> Sim3 | None:
        """The map's offer to move the EKF into its frame, once (the caller applies it to
        the whole filter); None most of the time."""
        if self.failed is not None:
            return None
        try:
            offer = self._engine.take_frame_offer()
        except Exception as exc:  # the map must never stop the front end
            self._fail(exc)
            return None
        if offer is None:
            return None
        version, S = offer
        if version != self.ekf_frame + 1:  # one offer at a time: cannot happen
            log.error("ignored an offer of EKF frame %d in frame %d", version, self.ekf_frame)
            return None
        self.ekf_frame = version
        self.selector.change_frame(S)
        self.tracker.frame_changed(version, S)
        self.n_frame_changes += 1
        if self._last_stamp_s is not None:
            self.frame_change_stamps_s.append(self._last_stamp_s)
        log.info("EKF re-anchored into the map's frame (version %d, scale %.3f)", version, S.s)
        return S

    def _fail(self, exc: Exception) -> None:
        """The map broke (a bug, or its worker died): log it once and switch it off; the
        front end goes on as without a map (lost means a new map)."""
        if self.failed is None:
            log.error("keyframe map switched off: %s: %s", type(exc).__name__, exc)
            self.failed = f"{type(exc).__name__}: {exc}"

    def summary(self) -> dict[str, Any]:
        """The map's counters and timings, with the caller-side ones (``observe_ms_*``,
        ``keyframes_dropped``, ``mode``)."""
        try:
            out = dict(self._engine.summary())
        except Exception as exc:  # a dead worker: what the caller side knows
            self._fail(exc)
            out = {"keyframes": 0, "points": 0, "relocalisations": 0, "loops_closed": 0,
                   "loop_frames": []}
        ms = np.asarray(self.observe_ms)
        out.update(mode=self.mode, keyframes_dropped=self.n_dropped, failed=self.failed,
                   keyframes_loaded=self._n_loaded, first_run_kf_id=self._first_run_kf_id,
                   ekf_frame_changes=self.n_frame_changes,
                   ekf_frame_change_stamps_s=list(self.frame_change_stamps_s),
                   observe_ms_median=float(np.median(ms)) if ms.size else 0.0,
                   observe_ms_p99=float(np.percentile(ms, 99)) if ms.size else 0.0,
                   # offline (lossless) this includes waiting for room in the worker's queue
                   observe_ms_total=float(ms.sum()))
        return out

    def export(self) -> dict[str, np.ndarray]:
        """The map's arrays (see :mod:`monoslam.backends.mapping.files`)."""
        return self._engine.export()

    def save(self, path: str | Path) -> None:
        save_map(path, self.export())

    def close(self) -> None:
        if isinstance(self._engine, MapWorker):
            self._engine.close()

    def __enter__(self) -> KeyframeRelocaliser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
