"""A camera's front end with its keyframe map in the live service: :class:`MappedFrontend`.

    frontend = MappedFrontend.open(camera_model, frontend_config, map_config,
                                   map_file="maps/cam0.npz", save_period_s=1.0, seed=0)
    frontend.process(gray, t_s, seq)    # the EKF; the map is fed and queried from it
    frontend.optimised_pose(estimate)   # the frame's optimised pose (optimised.py)
    frontend.status_fields()            # relocalisations, loops_closed, keyframe_map {...}
    frontend.close()                    # saves the map, stops its worker process

The map itself is ``monoslam.backends.mapping.relocaliser.KeyframeRelocaliser`` (lossy: a keyframe
the map worker cannot take at once is dropped, so the front end never waits for it) with
its own worker process, started when the front end is built (the camera's first frame)
and stopped with it. Only the front end's thread touches the EKF, and nothing it calls
per frame waits for the map worker (:class:`LiveRelocaliser`): keyframes are enqueued
(dropped when the worker's queue is full), relocalisation requests go on the worker's own
relocalisation channel (the newest wins) and an answer is applied on the frame where it
has come, carried forward from the frame it was about. A background thread of this module
refreshes the map's counters for the status (a round trip to the map worker, behind its
queued keyframes: the status never waits for it). The map worker saves the map itself
(``backends/mapping/worker.MapAutosave``), at most ``save_period_s`` after each change
(a keyframe added, a loop closed) and when it stops, so that an instance taking the
camera over after this one was killed finds it; an inline map
(``keyframe_map.worker: inline``) is saved by the background thread. The calls that wait
for a reply (summary, export) are serialised by a lock here.

Saved maps are written to a temporary file and renamed (``os.replace``), so a reader (the
instance that takes the camera over) sees the previous or the new map, never half of one.
A map with no keyframe is never saved (it would replace a good map by an empty one). A
file that cannot be loaded (not a map, another camera) is logged and the camera starts
with an empty map; its next save replaces the file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from monoslam.backends.mapping.config import KeyframeMapConfig
from monoslam.filters.camera import CameraModel
from monoslam.filters.config import FrontendConfig
from monoslam.filters.estimate import Estimate
from monoslam.filters.relocalisation import Relocalisation
from monoslam.filters.sim3 import Sim3

log = logging.getLogger(__name__)

_REFRESH_S = 1.0
CLOSE_TIMEOUT_S = 0.4
MAX_ANSWER_AGE_S = 1.0
"""A relocalisation answer about a frame older than this (frame time) is not applied."""



class LiveRelocaliser:
    """The front end's view of the relocaliser in a live service (module docstring): no
    call of the per-frame path waits for the map worker.

    ``relocalise`` sends the frame to the map's relocalisation channel (the newest
    request wins) and returns the answer to an earlier request once it has come, carried
    forward to this frame (:func:`carry_forward`); ``observe`` only enqueues. With an
    inline map (``keyframe_map.worker: inline``) the calls run on the caller's thread,
    under ``lock`` (shared with the status thread's summary and the saves).

    Args:
        relocaliser: the ``KeyframeRelocaliser``.
        lock: serialises the reply-waiting calls of an inline map.
        camera: the frames' camera (for :func:`carry_forward`).
        max_age_s: an answer about a frame older than this (frame time) is dropped.
    """

    def __init__(self, relocaliser: Any, lock: threading.Lock, camera: CameraModel,
                 max_age_s: float = MAX_ANSWER_AGE_S) -> None:
        self._inner = relocaliser
        self._lock = lock
        self._camera = camera
        self._max_age_s = max_age_s
        self.answers_dropped = 0
        self.answers_applied = 0

    @property
    def _worker(self) -> Any:
        """The relocaliser's MapWorker (None for an inline map). ``KeyframeRelocaliser``
        keeps it as ``_engine``: a public accessor there would be cleaner."""
        engine = getattr(self._inner, "_engine", None)
        return engine if hasattr(engine, "submit_relocalisation") else None

    def observe(self, gray: np.ndarray, estimate: Estimate) -> None:
        self._inner.observe(gray, estimate)

    def can_relocalise(self) -> bool:
        return bool(self._inner.can_relocalise())

    def relocalise(self, gray: np.ndarray, timestamp_s: float) -> Relocalisation | None:
        worker = self._worker
        if worker is None:
            with self._lock:
                result: Relocalisation | None = self._inner.relocalise(gray, timestamp_s)
            return result
        if not self._inner.can_relocalise():
            return None
        try:
            worker.submit_relocalisation(gray, timestamp_s, self._inner.ekf_frame)
            answer = worker.take_relocalisation()
        except Exception as exc:  # the map must never stop the front end
            self._inner._fail(exc)
            return None
        if answer is None or answer.found is None:
            return None
        if timestamp_s - answer.timestamp_s > self._max_age_s:
            self.answers_dropped += 1
            return None
        carried = carry_forward(self._camera, answer.found, answer.gray, gray)
        if carried is None:
            self.answers_dropped += 1
        else:
            self.answers_applied += 1
        return carried

    def take_frame_change(self) -> Sim3 | None:
        change: Sim3 | None = self._inner.take_frame_change()  # never waits
        return change

    def busy(self) -> dict[str, Any]:
        """What the status says about the map's load: keyframes waiting for its worker,
        seconds the relocalisation request in flight has waited, and ``busy`` when
        either is non-zero."""
        worker = self._worker
        if worker is None:
            return {"busy": False, "queued": 0, "relocalisation_wait_s": 0.0}
        queued = int(worker.queued())
        wait_s = float(worker.relocalisation_pending_s())
        return {"busy": queued > 0 or wait_s > 0.0, "queued": queued,
                "relocalisation_wait_s": round(wait_s, 3)}


_CARRY_GATE_PX = 4.0


def carry_forward(camera: CameraModel, found: Relocalisation, then: np.ndarray,
                  now: np.ndarray) -> Relocalisation | None:
    """Move a relocalisation of frame ``then`` to frame ``now`` (both (H, W) uint8): its
    seeds' pixels are tracked with pyramidal Lucas-Kanade (forward and back, within
    1 px), then the pose is refined on the tracked seeds from the old pose
    (``backends/mapping/geometry.refine_pose``, inliers within 4 px). The front end cuts
    its feature patches from ``now`` at the seeds' pixels, so they must be ``now``'s.
    None when fewer than 6 seeds survive."""
    import cv2
    from monoslam.backends.mapping.geometry import refine_pose

    if then is now or (then.shape == now.shape and np.array_equal(then, now)):
        return found
    if then.shape != now.shape or len(found.seeds) < 6:
        return None
    p0 = np.array([s.uv_px for s in found.seeds], dtype=np.float32).reshape(-1, 1, 2)
    lk = {"winSize": (21, 21), "maxLevel": 3}
    p1, ok1, _ = cv2.calcOpticalFlowPyrLK(then, now, p0, None, **lk)  # type: ignore[call-overload]
    back, ok2, _ = cv2.calcOpticalFlowPyrLK(now, then, p1, None, **lk)  # type: ignore[call-overload]
    uv = p1.reshape(-1, 2).astype(np.float64)
    good = ((ok1.ravel() == 1) & (ok2.ravel() == 1)
            & (np.linalg.norm(back.reshape(-1, 2) - p0.reshape(-1, 2), axis=1) < 1.0)
            & camera.in_image(uv))
    idx = np.flatnonzero(good)
    if len(idx) < 6:
        return None
    rays, _ = camera.unproject(uv[idx])
    p_w = np.array([found.seeds[i].point_w for i in idx])
    fit = refine_pose(camera, rays[:, :2], p_w, found.T_w_c, _CARRY_GATE_PX)
    if fit is None:
        return None
    seeds = tuple(dataclasses.replace(found.seeds[idx[j]], uv_px=uv[idx[j]].copy())
                  for j in fit.inliers)
    return Relocalisation(fit.T_w_c, max(found.pose_sigma_m, fit.sigma_position),
                          max(found.pose_sigma_rad, fit.sigma_rotation_rad), seeds,
                          found.keyframe_id, len(seeds))


def load_checked(path: str, camera: CameraModel) -> str | None:
    """``path`` when it holds a keyframe map of this camera, else None (logged; a missing
    file is the normal first start and only noted)."""
    from monoslam.backends.mapping.files import load_map

    if not path or not Path(path).is_file():
        if path:
            log.info("keyframe map %s does not exist yet: starting an empty map", path)
        return None
    try:
        load_map(path, camera)
    except Exception as exc:  # MapFileError, or anything else a bad file raises
        log.error("keyframe map not loaded, starting an empty one (the file is replaced "
                  "at the next save): %s", exc)
        return None
    return path


class MappedFrontend:
    """The EKF front end with a keyframe map (module docstring); a ``FrontendLike`` with
    ``close`` and ``status_fields``.

    Args:
        frontend: a ``monoslam.filters.frontend.Frontend`` built with
            ``relocaliser=LiveRelocaliser(relocaliser, lock, camera)``.
        relocaliser: its ``KeyframeRelocaliser``.
        lock: the lock of the ``LiveRelocaliser``.
        map_file: where the map is saved ("" : never).
        save_period_s: a changed map is saved at most this long after the change, s
            (0: only on close).
        loaded: the map file it was started from, or None.
    """

    def __init__(self, frontend: Any, relocaliser: Any, lock: threading.Lock, *,
                 map_file: str = "", save_period_s: float = 0.0,
                 loaded: str | None = None) -> None:
        self.frontend = frontend
        self.relocaliser = relocaliser
        self._lock = lock
        self._map_file = map_file
        self._save_period_s = save_period_s
        self.loaded = loaded
        self._summary: dict[str, Any] = {}
        self._saved_signature: tuple[int, int, int, int] | None = None
        self.saves = 0
        self.save_errors = 0
        self.last_save_keyframes = 0
        self._stop = threading.Event()
        self._closed = False
        self._live: LiveRelocaliser | None = getattr(frontend, "relocaliser", None)
        self._thread = threading.Thread(target=self._background, name="keyframe-map",
                                        daemon=True)
        self._thread.start()

    @classmethod
    def open(cls, camera: CameraModel, frontend_config: FrontendConfig,
             map_config: KeyframeMapConfig, *, map_file: str = "",
             save_period_s: float = 0.0, seed: int = 0) -> MappedFrontend:
        """Build the front end and its map (loading ``map_file`` when it holds one)."""
        from monoslam.backends.mapping.relocaliser import KeyframeRelocaliser
        from monoslam.filters.frontend import Frontend

        loaded = load_checked(map_file, camera)
        relocaliser = KeyframeRelocaliser(camera, map_config, map_file=loaded)
        lock = threading.Lock()
        try:
            live = LiveRelocaliser(relocaliser, lock, camera)
            frontend = Frontend(camera, frontend_config, seed=seed, relocaliser=live)
        except Exception:
            relocaliser.close()
            raise
        if loaded:
            log.info("keyframe map loaded from %s (%d keyframes)", loaded,
                     relocaliser.summary().get("keyframes_loaded", 0))
        if map_file and live._worker is not None:
            live._worker.autosave(map_file, save_period_s)
        return cls(frontend, relocaliser, lock, map_file=map_file,
                   save_period_s=save_period_s, loaded=loaded)

    # ------------------------------------------------------------------ FrontendLike
    def process(self, gray: np.ndarray, timestamp_s: float, frame_index: int) -> Estimate:
        estimate: Estimate = self.frontend.process(gray, timestamp_s, frame_index)
        return estimate

    def optimised_pose(self, estimate: Estimate) -> Any:
        """The optimised pose of the frame just processed
        (``backends/mapping/optimised.OptimisedPose``), from the keyframe poses the map
        worker had sent back by the time the front end observed it; never waits."""
        return self.relocaliser.optimised_pose(estimate)

    def reset(self) -> None:
        """Reset the filter; the keyframe map stays, so the next frames relocalise in it
        (same world frame) when they recognise a place, else a new map starts after the
        front end's relocalisation timeout."""
        self.frontend.reset()

    @property
    def n_relocalisations(self) -> int:
        return int(self.frontend.n_relocalisations)

    # ------------------------------------------------------------------ map
    def reload_map(self, arrays: dict[str, np.ndarray], path: str) -> None:
        """Replace the map held by the running map worker by ``arrays`` (loaded from
        ``path`` with ``files.load_map``). Under this object's lock: the status thread's
        round trips to the map worker would otherwise take this call's reply."""
        with self._lock:
            self.relocaliser.load(arrays)
        self.loaded = path

    def prioritise_map(self, urgent: bool) -> None:
        """The map worker at this process's priority (``urgent``: a take-over waits on
        its answer) or back at its live niceness (``MapWorker.prioritise``); logged when
        the system refuses; nothing for an inline map."""
        worker = self._worker
        if worker is not None and not worker.prioritise(urgent):
            log.debug("keyframe map worker: priority not changed (urgent %s)", urgent)

    def refresh(self, timeout_s: float | None = None) -> dict[str, Any]:
        """Fetch the map's counters now (a round trip to its worker; with ``timeout_s``,
        at most that long, else the counters as they were)."""
        worker = self._worker
        if not self._lock.acquire(timeout=-1 if timeout_s is None else timeout_s):
            return self._summary
        try:
            if timeout_s is not None and worker is not None:
                summary = {**self._summary, **worker.summary(timeout_s=timeout_s)}
            else:
                summary = dict(self.relocaliser.summary())
        finally:
            self._lock.release()
        self._summary = summary
        return summary

    def save(self, timeout_s: float | None = None) -> bool:
        """Write the map to its file (atomically) if it has keyframes and changed since
        the last save; with ``timeout_s``, each round trip to the map worker waits at most
        that long. True when written."""
        if not self._map_file or self._worker is not None:  # the worker saves its map
            return False
        summary = self.refresh(timeout_s)
        if summary.get("failed"):
            return False
        signature = self._signature(summary)
        if signature[0] == 0 or signature == self._saved_signature:
            return False
        path = Path(self._map_file)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            if not self._lock.acquire(timeout=-1 if timeout_s is None else timeout_s):
                raise TimeoutError("the map is busy")
            try:
                arrays = self.relocaliser.export()
            finally:
                self._lock.release()
            from monoslam.backends.mapping.files import save_map

            save_map(tmp, arrays)
            os.replace(tmp, path)
        except Exception as exc:  # a full disk must not stop the camera
            self.save_errors += 1
            log.error("keyframe map not saved to %s: %s: %s", path, type(exc).__name__, exc)
            with contextlib.suppress(OSError):
                tmp.unlink()
            return False
        self._saved_signature = signature
        self.saves += 1
        self.last_save_keyframes = len(arrays.get("kf_id", ()))
        log.debug("keyframe map saved to %s (%d keyframes)", path, self.last_save_keyframes)
        return True

    @property
    def _worker(self) -> Any:
        """The map's worker process (None: an inline map)."""
        return self._live._worker if isinstance(self._live, LiveRelocaliser) else None

    def _background(self) -> None:
        """Refresh the counters every ``_REFRESH_S`` (faster while saving: a change is
        saved at most ``save_period_s`` after it)."""
        tick = (min(_REFRESH_S, self._save_period_s / 2) if self._save_period_s > 0
                else _REFRESH_S)
        changed_at: float | None = None
        while not self._stop.wait(tick):
            try:
                summary = self.refresh()
                if (not self._map_file or self._save_period_s <= 0
                        or self._worker is not None):
                    continue
                if self._signature(summary) == self._saved_signature:
                    changed_at = None
                    continue
                now = time.monotonic()
                changed_at = now if changed_at is None else changed_at
                if now - changed_at + tick >= self._save_period_s:
                    self.save()
                    changed_at = None
            except Exception as exc:  # the counters are informative; never fatal
                log.debug("keyframe map refresh: %s: %s", type(exc).__name__, exc)

    @staticmethod
    def _signature(summary: dict[str, Any]) -> tuple[int, int, int, int]:
        return (int(summary.get("keyframes", 0)), int(summary.get("points", 0)),
                int(summary.get("loops_closed", 0)), int(summary.get("reanchors", 0)))

    def status_fields(self) -> dict[str, Any]:
        """What the camera's status message carries about relocalisation and the map (the
        map's counters as of the last refresh, at most ~1 s old)."""
        s = self._summary
        return {
            "relocalisations": self.n_relocalisations,
            "loops_closed": int(s.get("loops_closed", 0)),
            "reanchors": int(s.get("reanchors", 0)),
            "keyframe_map": {
                "keyframes": int(s.get("keyframes", 0)),
                "points": int(s.get("points", 0)),
                "keyframes_dropped": int(s.get("keyframes_dropped", 0)),
                "keyframes_loaded": int(s.get("keyframes_loaded", 0)),
                "loaded_from": self.loaded,
                "saves": int(s.get("saves", self.saves)),
                "save_errors": int(s.get("save_errors", self.save_errors)),
                "saved_keyframes": int(s.get("saved_keyframes", self.last_save_keyframes)),
                "failed": s.get("failed"),
                **(self._live.busy() if isinstance(self._live, LiveRelocaliser) else {}),
                "relocalisation_answers_dropped": (self._live.answers_dropped
                                                   if isinstance(self._live, LiveRelocaliser)
                                                   else 0),
            },
        }

    def begin_close(self) -> None:
        """A service's stop begins: the map worker saves its map and ends now, while the
        rest of the stop runs (``MapWorker.request_stop``); :meth:`close` waits for it.
        Nothing for an inline map (saved by :meth:`close`)."""
        worker = self._worker
        if worker is not None:
            worker.request_stop()

    def close(self, timeout_s: float | None = None) -> None:
        """Stop the background thread, save the map, stop the map's worker process.
        ``timeout_s`` None: the worker takes every keyframe queued before it saves and
        stops (offline, tests); else it stops after its call in progress, saves what it
        has and is killed after ``timeout_s`` (a service's stop has 2 s for every
        process; the map was saved within ``save_period_s`` of its changes already)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(CLOSE_TIMEOUT_S)
        worker = self._worker
        if worker is None:
            try:
                self.save(timeout_s)
            except Exception as exc:
                log.error("keyframe map: final save failed: %s: %s", type(exc).__name__,
                          exc)
        else:
            worker.close(120.0 if timeout_s is None else timeout_s, drain=timeout_s is None)
        self.relocaliser.close()


def close_frontend(frontend: object, timeout_s: float | None = None) -> None:
    """Close a front end that has a ``close`` (a :class:`MappedFrontend`: see its
    ``timeout_s``); logs errors."""
    close = getattr(frontend, "close", None)
    if close is None:
        return
    try:
        if isinstance(frontend, MappedFrontend):
            frontend.close(timeout_s)
        else:
            close()
    except Exception as exc:
        log.error("closing the front end: %s: %s", type(exc).__name__, exc)
