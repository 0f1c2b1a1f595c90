"""The keyframe map in its own process: :class:`MapWorker`, with the calls of
:class:`monoslam.backends.mapping.engine.MapEngine`.

Keyframe insertion (ORB extraction, matching, triangulation, loop detection and the Sim(3)
pose graph) costs ~10-40 ms per keyframe, too much to run on the front end's thread, and
gtsam holds the GIL (``backends/smoother/worker.py``). So the map runs in a spawned process fed by
one bounded FIFO queue: ``add`` enqueues a keyframe without blocking (when the queue is
full it is dropped and counted, unless ``lossless``, used offline for reproducible runs,
where it waits); ``summary``, ``export`` and ``load`` are calls through the same queue (each
with an id, so that a reply that comes after its caller gave up is never taken for the
next call's), and see every keyframe queued before them. Relocalisation has a channel of
its own, which the worker reads before every message of the queue, so that a live front
end never waits behind queued keyframes: ``submit_relocalisation`` sends a request
without waiting (one in flight; a request made meanwhile replaces the one waiting to be
sent: the newest wins) and ``take_relocalisation`` returns an answer once it has come.
The synchronous ``relocalise`` (offline runs) is built on the two. The worker has one
OpenCV and one BLAS thread; live (not lossless) it runs at a lower priority (nice 10 by
default, ``KeyframeMapConfig.worker_niceness``; set by the parent right after the start,
so that its own start-up runs at it too): on a loaded machine the front end keeps the
CPU and the map falls behind instead (its queue absorbs that, then keyframes are
dropped). A lossless worker keeps the normal priority: the
front end waits for it when its queue is full, and a starved worker would stall the run.
The worker ends by itself when its parent process dies (SIGKILL included:
:mod:`monoslam.backends.orphan_guard`: within a poll slice, 0.2 s, plus the call in
progress) and ignores the terminal's SIGINT and a SIGTERM to its process group (its
parent stops it: :mod:`monoslam.backends.worker_signals`). An offer to move the EKF
into the map's frame (``MapEngine.take_frame_offer``, ``backends/mapping/ekf_frames.py``)
made while adding a keyframe travels back on a queue of its own, read without waiting by
:meth:`MapWorker.take_frame_offer`, and so do the optimised keyframe poses
(``optimised.KeyframeUpdate``: local BA, loop corrections) by :meth:`MapWorker.take_updates`.
A live worker skips a keyframe's local BA while more keyframes wait in its queue, and stops
it at its time budget (``keyframe_map.local_ba``); a lossless one runs it in full.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import multiprocessing as mp
import os
import queue
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.filters.relocalisation import Relocalisation
from monoslam.filters.sim3 import Sim3

from ..orphan_guard import abandon_queues, exit_with_parent, parent_alive, parent_sentinel
from ..process_logging import configure_process_logging, parent_logging_level
from ..worker_signals import shield_from_group_signals
from .config import KeyframeMapConfig
from .keyframe_map import KeyframeInput
from .optimised import KeyframeUpdate

log = logging.getLogger(__name__)
_POLL_S = 0.02  # the relocalisation channel is read at least this often while idle
_PARENT_POLL_S = 0.2  # the parent's sentinel is checked this often
_ORPHAN_SAVE_S = 1.0
"""An orphaned worker ends this long after its parent, at the latest: time for the
call in progress and the map's last save (the instance taking over loads it)."""


class MapWorkerError(RuntimeError):
    """The map worker failed a call or is gone."""


@dataclass(frozen=True)
class RelocalisationAnswer:
    """The map's answer to one relocalisation request.

    Attributes:
        gray: (H, W) uint8, the frame of the request.
        timestamp_s: its capture time, s.
        found: its pose in the map with seeds, or None (not recognised).
    """

    gray: np.ndarray
    timestamp_s: float
    found: Relocalisation | None


class MapAutosave:
    """Writes the map to ``path`` at most ``period_s`` after it changed (0: only when
    :meth:`flush` is called at the stop), atomically: a temporary file renamed over the
    old one (``os.replace``), so that a reader (the instance taking the camera over) sees
    the previous or the new map, never half of one. A map with no keyframe is never
    written (it would replace a good map by an empty one). Failures are logged and
    counted, never raised."""

    def __init__(self, path: str, period_s: float) -> None:
        self.path = path
        self.period_s = period_s
        self.changed_at_s: float | None = None
        self.saves = 0
        self.save_errors = 0
        self.saved_keyframes = 0

    def note_change(self, now_s: float) -> None:
        if self.changed_at_s is None:
            self.changed_at_s = now_s

    def due(self, now_s: float) -> bool:
        return (self.changed_at_s is not None and self.period_s > 0
                and now_s - self.changed_at_s >= self.period_s)

    def flush(self, export: Any) -> bool:
        """Write ``export()``'s arrays if the map changed since the last write; True when
        written."""
        if self.changed_at_s is None or not self.path:
            return False
        self.changed_at_s = None
        from .files import save_map

        path = Path(self.path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            arrays = export()
            n_keyframes = len(arrays.get("kf_id", ()))
            if n_keyframes == 0:
                return False
            path.parent.mkdir(parents=True, exist_ok=True)
            save_map(tmp, arrays)
            os.replace(tmp, path)
        except Exception as exc:  # a full disk must not stop the map
            self.save_errors += 1
            log.error("keyframe map not saved to %s: %s: %s", path, type(exc).__name__, exc)
            with contextlib.suppress(OSError):
                tmp.unlink()
            return False
        self.saves += 1
        self.saved_keyframes = n_keyframes
        log.debug("keyframe map saved to %s (%d keyframes)", path, n_keyframes)
        return True

    def counters(self) -> dict[str, Any]:
        return {"saves": self.saves, "save_errors": self.save_errors,
                "saved_keyframes": self.saved_keyframes, "save_file": self.path}


def _relocalise_pending(engine: Any, reloc_in: Any, reloc_out: Any) -> None:
    """Answer the relocalisation request waiting on ``reloc_in``, if any."""
    try:
        request_id, gray, timestamp_s, ekf_frame = reloc_in.get_nowait()
    except queue.Empty:
        return
    try:
        answer: tuple[str, Any] = ("ok", engine.relocalise(gray, timestamp_s, ekf_frame))
    except Exception as exc:  # a bug must not kill the worker silently
        log.exception("map worker: relocalise")
        answer = ("error", f"{type(exc).__name__}: {exc}")
    reloc_out.put((request_id, *answer))


def _serve(camera: CameraModel, config: KeyframeMapConfig, inbox: Any, outbox: Any,
           log_level: int = logging.INFO, watch_parent: bool = False, offers: Any = None,
           reloc_in: Any = None, reloc_out: Any = None, stopping: Any = None,
           updates: Any = None, lossless: bool = True) -> None:
    """The worker loop; ends on "stop", once ``stopping`` (an Event) is set (the queued
    keyframes are then abandoned) or, when ``watch_parent``, once its parent is gone; the
    map is saved (``autosave`` call) before it ends. ``offers``: the queue that takes the
    engine's offers to move the EKF (``add``); ``reloc_in`` / ``reloc_out``: the
    relocalisation channel, read before every message of ``inbox``; ``updates``: the
    queue of the optimised keyframe poses (``optimised.KeyframeUpdate``); ``lossless``:
    an offline map (every local BA runs in full). Calls are
    ``(op, call_id, *args)``, replies ``(kind, call_id, value)``."""
    from threadpoolctl import threadpool_limits

    configure_process_logging(log_level)  # spawned: the root logger starts unconfigured
    shield_from_group_signals()
    if watch_parent:
        # the loop below notices a dead parent between two messages and saves the map;
        # this ends the process even when it cannot (a read blocked for good on half a
        # message its dying parent left in the inbox's pipe)
        exit_with_parent("map worker", _ORPHAN_SAVE_S)

    from .engine import MapEngine

    threadpool_limits(1)
    cv2.setNumThreads(1)
    engine = MapEngine(camera, config, bounded=not lossless)
    autosave = MapAutosave("", 0.0)
    add_errors = 0
    outbox.put(("ready", -1, None))
    sentinel = parent_sentinel(watch_parent)
    checked_parent_s = time.monotonic()
    while stopping is None or not stopping.is_set():
        now_s = time.monotonic()
        if autosave.due(now_s):
            autosave.flush(engine.export)
        if reloc_in is not None:
            _relocalise_pending(engine, reloc_in, reloc_out)
        if now_s - checked_parent_s >= _PARENT_POLL_S:
            # checked every 0.2 s, idle or busy (a busy worker notices after its call)
            checked_parent_s = now_s
            if not parent_alive(sentinel):
                abandon_queues("map worker", inbox, outbox, offers, reloc_in, reloc_out,
                               updates)
                autosave.flush(engine.export)  # the instance taking over loads it
                return
        try:
            msg = inbox.get(timeout=_POLL_S)
        except queue.Empty:
            continue
        op = msg[0]
        if op == "stop":
            break
        if op == "add":
            try:
                # a live map skips its local BA while keyframes wait (ORB-SLAM aborts it)
                engine.add(msg[1], busy=not lossless and _waiting(inbox))
                autosave.note_change(time.monotonic())
                offer = engine.take_frame_offer()
                if offer is not None and offers is not None:
                    offers.put(offer)
                for update in engine.take_updates():
                    if updates is not None:
                        updates.put(update)
            except Exception:  # a bug must not kill the worker silently
                log.exception("map worker: add")
                add_errors += 1
            continue
        call_id = msg[1]
        try:
            reply: Any = None
            if op == "summary":
                reply = {**engine.summary(), "add_errors": add_errors,
                         **autosave.counters()}
            elif op == "export":
                reply = engine.export()
            elif op == "updates":
                reply = engine.updates()
            elif op == "load":
                engine.load(msg[2])
            elif op == "autosave":
                autosave = MapAutosave(msg[2], msg[3])
            else:
                raise ValueError(f"unknown map worker call {op!r}")
            if call_id >= 0:
                outbox.put(("ok", call_id, reply))
        except Exception as exc:  # a bug must not kill the worker silently
            log.exception("map worker: %s", op)
            outbox.put(("error", call_id, f"{type(exc).__name__}: {exc}"))
    autosave.flush(engine.export)
    outbox.put(("closed", -1, None))
    for q in (outbox, offers, reloc_out, updates):
        if q is not None:  # a parent that stopped reading must not hang the exit
            q.cancel_join_thread()


def _waiting(inbox: Any) -> bool:
    """Messages wait in ``inbox`` (False where the platform cannot tell)."""
    try:
        return bool(inbox.qsize() > 0)
    except NotImplementedError:
        return False


def _set_niceness(pid: int | None, niceness: int) -> bool:
    """The scheduling niceness of process ``pid``; False when the system refused it
    (lowering a niceness needs the privilege to: CAP_SYS_NICE or RLIMIT_NICE)."""
    if pid is None:
        return False
    try:
        os.setpriority(os.PRIO_PROCESS, pid, niceness)
    except (OSError, AttributeError):
        return False
    return True


def _lower_priority(pid: int | None, niceness: int) -> None:
    """Live: on a busy machine the front end, not the map, gets the CPU (``niceness``
    above this process's: ``KeyframeMapConfig.worker_niceness``). Set by the
    parent right after the start, so that the worker's start-up too (~0.65 s of CPU:
    numpy, OpenCV and the map's modules imported, the engine built) runs at the lower
    priority instead of competing with the camera's first frames; its own process
    could lower it only once those imports were done."""
    with contextlib.suppress(OSError, AttributeError):
        _set_niceness(pid, min(os.getpriority(os.PRIO_PROCESS, 0) + niceness, 19))


class MapWorker:
    """A :class:`MapEngine` in a spawned process (module docstring)."""

    def __init__(self, camera: CameraModel, config: KeyframeMapConfig,
                 lossless: bool = False) -> None:
        ctx = mp.get_context("spawn")
        self.lossless = lossless
        self._niceness = config.worker_niceness
        self._inbox: Any = ctx.Queue(maxsize=config.queue_size)
        self._outbox: Any = ctx.Queue()
        self._offers: Any = ctx.Queue()
        self._reloc_in: Any = ctx.Queue()
        self._reloc_out: Any = ctx.Queue()
        self._stopping: Any = ctx.Event()
        self._updates: Any = ctx.Queue()
        self._process = ctx.Process(target=_serve, args=(camera, config, self._inbox,
                                                         self._outbox,
                                                         parent_logging_level(),
                                                         True, self._offers,
                                                         self._reloc_in, self._reloc_out,
                                                         self._stopping, self._updates,
                                                         lossless),
                                    daemon=True, name="monoslam-keyframe-map")
        self._process.start()
        if not lossless:
            _lower_priority(self._process.pid, config.worker_niceness)
        self._ready = False
        self._closed = False
        self._call_ids = itertools.count()
        self._reloc_ids = itertools.count()
        self._reloc_in_flight: int | None = None  # the request the worker has
        self._reloc_sent_s = 0.0
        self._reloc_frame: tuple[np.ndarray, float] = (np.zeros((0, 0), np.uint8), 0.0)
        self._reloc_waiting: tuple[np.ndarray, float, int | None] | None = None

    @property
    def pid(self) -> int | None:
        """The worker process's id (None before it started)."""
        pid: int | None = self._process.pid
        return pid

    def alive(self) -> bool:
        return bool(self._process.is_alive())

    def prioritise(self, urgent: bool) -> bool:
        """A live worker's priority: ``urgent``, that of this process (a take-over's
        first pose waits on the map's answer: the claim's load and relocalisation must
        not starve at nice 10 on a busy machine), else its live niceness again (module
        docstring). True when set; False for a lossless worker (never niced) or when the
        system refuses (raising the priority again needs the privilege to)."""
        if self.lossless or not self._process.is_alive():
            return False
        base = os.getpriority(os.PRIO_PROCESS, 0)
        live = min(base + self._niceness, 19)
        return _set_niceness(self._process.pid, base if urgent else live)

    def add(self, inp: KeyframeInput) -> bool:
        """Queue a keyframe; False when the queue was full and it was dropped."""
        if self._closed:
            raise MapWorkerError("MapWorker.add after close()")
        if self.lossless:
            while True:  # wait for room, but not for a worker that is gone
                try:
                    self._inbox.put(("add", inp), timeout=0.5)
                    return True
                except queue.Full:
                    if not self._process.is_alive():
                        raise MapWorkerError("the map worker process is gone") from None
        try:
            self._inbox.put_nowait(("add", inp))
        except queue.Full:
            return False
        return True

    def queued(self) -> int:
        """Keyframes and calls waiting for the worker (approximate; 0 where the platform
        cannot tell)."""
        try:
            return int(self._inbox.qsize())
        except NotImplementedError:
            return 0

    def _call(self, op: str, *args: Any, timeout_s: float = 120.0) -> Any:
        """Send ``op`` and wait up to ``timeout_s`` for its reply (never on a live
        front end's per-frame path: the status thread and the saves use it)."""
        if self._closed:
            raise MapWorkerError(f"MapWorker.{op} after close()")
        call_id = next(self._call_ids)
        deadline = time.monotonic() + timeout_s
        while True:  # wait for room in slices: a worker that is gone never makes room
            try:
                self._inbox.put((op, call_id, *args), timeout=0.5)
                break
            except queue.Full:
                if not self._process.is_alive():
                    raise MapWorkerError("the map worker process is gone") from None
                if time.monotonic() > deadline:
                    raise MapWorkerError(f"map worker: {op}: its queue stayed full") from None
        while True:
            try:
                kind, reply_id, value = self._outbox.get(timeout=0.1)
            except queue.Empty:
                if not self._process.is_alive():
                    raise MapWorkerError("the map worker process is gone") from None
                if time.monotonic() > deadline:
                    raise MapWorkerError(f"map worker: {op} timed out") from None
                continue
            if kind == "ready":
                self._ready = True
                continue
            if reply_id != call_id:  # the late reply of a call that timed out
                continue
            if kind == "error":
                raise MapWorkerError(f"map worker: {op}: {value}")
            return value

    # ------------------------------------------------------------------ relocalisation
    def submit_relocalisation(self, gray: np.ndarray, timestamp_s: float,
                              ekf_frame: int | None = None) -> None:
        """Ask for a relocalisation of this (H, W) uint8 frame; never waits. With a
        request in flight, this one waits here for its answer, replacing any request
        that waited before it (the newest wins)."""
        if self._closed:
            raise MapWorkerError("MapWorker.submit_relocalisation after close()")
        self._reloc_waiting = (np.ascontiguousarray(gray), float(timestamp_s), ekf_frame)
        if self._reloc_in_flight is None:
            self._send_waiting()

    def _send_waiting(self) -> None:
        if self._reloc_waiting is None:
            return
        gray, timestamp_s, ekf_frame = self._reloc_waiting
        self._reloc_waiting = None
        request_id = next(self._reloc_ids)
        self._reloc_in_flight = request_id
        self._reloc_sent_s = time.monotonic()
        self._reloc_frame = (gray, timestamp_s)
        self._reloc_in.put((request_id, gray, timestamp_s, ekf_frame))

    def relocalisation_pending_s(self) -> float:
        """Seconds the request in flight has waited for its answer (0: none)."""
        if self._reloc_in_flight is None:
            return 0.0
        return time.monotonic() - self._reloc_sent_s

    def take_relocalisation(self) -> RelocalisationAnswer | None:
        """The answer to the request in flight, once it has come; None while none has
        come. Never
        waits; sends the request that waited meanwhile. Raises MapWorkerError for a
        failed request or a worker that is gone."""
        if self._reloc_in_flight is None:
            return None
        try:
            request_id, kind, value = self._reloc_out.get_nowait()
        except queue.Empty:
            if not self._process.is_alive():
                raise MapWorkerError("the map worker process is gone") from None
            return None
        if request_id != self._reloc_in_flight:  # cannot happen: one in flight
            return None
        self._reloc_in_flight = None
        gray, timestamp_s = self._reloc_frame
        self._send_waiting()
        if kind == "error":
            raise MapWorkerError(f"map worker: relocalise: {value}")
        return RelocalisationAnswer(gray, timestamp_s, value)

    def relocalise(self, gray: np.ndarray, timestamp_s: float,
                   ekf_frame: int | None = None, timeout_s: float = 120.0) -> (
            Relocalisation | None):
        """A synchronous relocalisation (offline runs): submit, then wait for this very
        request's answer."""
        while self._reloc_in_flight is not None:  # an earlier request: let it finish
            self._wait_relocalisation(timeout_s)
        self.submit_relocalisation(gray, timestamp_s, ekf_frame)
        return self._wait_relocalisation(timeout_s).found

    def _wait_relocalisation(self, timeout_s: float) -> RelocalisationAnswer:
        deadline = time.monotonic() + timeout_s
        while True:
            answer = self.take_relocalisation()
            if answer is not None:
                return answer
            if time.monotonic() > deadline:
                raise MapWorkerError("map worker: relocalise timed out")
            time.sleep(0.002)

    def take_frame_offer(self) -> tuple[int, Sim3] | None:
        """The worker's newest offer to move the EKF (``MapEngine.take_frame_offer``), or
        None; never waits."""
        try:
            offer: tuple[int, Sim3] = self._offers.get_nowait()
        except queue.Empty:
            return None
        return offer

    def take_updates(self) -> list[KeyframeUpdate]:
        """The optimised keyframe poses the worker sent back since the last call; never
        waits."""
        out: list[KeyframeUpdate] = []
        while True:
            try:
                out.append(self._updates.get_nowait())
            except queue.Empty:
                return out

    def updates(self, timeout_s: float = 120.0) -> list[KeyframeUpdate]:
        """Every optimised keyframe pose of the run (``MapEngine.updates``), after every
        keyframe queued before."""
        result: list[KeyframeUpdate] = self._call("updates", timeout_s=timeout_s)
        return result

    def summary(self, timeout_s: float = 120.0) -> dict[str, Any]:
        result: dict[str, Any] = self._call("summary", timeout_s=timeout_s)
        return result

    def export(self, timeout_s: float = 120.0) -> dict[str, np.ndarray]:
        result: dict[str, np.ndarray] = self._call("export", timeout_s=timeout_s)
        return result

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        self._call("load", arrays)

    def autosave(self, path: str, period_s: float) -> None:
        """Have the worker write the map to ``path`` at most ``period_s`` after each
        change and when it stops (:class:`MapAutosave`); never waits for the worker."""
        if self._closed:
            raise MapWorkerError("MapWorker.autosave after close()")
        try:
            self._inbox.put(("autosave", -1, str(path), float(period_s)), timeout=1.0)
        except queue.Full:
            raise MapWorkerError("map worker: autosave: its queue stayed full") from None

    def request_stop(self) -> None:
        """Begin a service's stop without waiting: the worker ends after its call in
        progress (the queued keyframes are abandoned) and saves its map, at this
        process's priority (its last save must not starve at nice 10); :meth:`close`
        (``drain=False``) then waits for it. The rest of the stop (the front end's last
        frame, the sinks) runs meanwhile."""
        if self._closed:
            return
        self._stopping.set()
        self.prioritise(True)

    def close(self, timeout_s: float = 10.0, drain: bool = True) -> None:
        """Stop the worker: with ``drain`` after every keyframe and call queued before,
        else after its call in progress (the queued keyframes are abandoned: a service's
        stop; :meth:`request_stop`). It saves its map first (:meth:`autosave`); killed
        after ``timeout_s``."""
        if self._closed:
            return
        if not drain:
            self.request_stop()
        self._closed = True
        with contextlib.suppress(queue.Full):
            self._inbox.put(("stop",), timeout=timeout_s if drain else 0.0)
        self._process.join(timeout=timeout_s)
        if self._process.is_alive():
            log.warning("map worker did not stop in %.1f s; killing it", timeout_s)
            self._process.kill()  # it takes SIGTERM as "stop soon" (worker_signals.py)
            self._process.join(timeout=1.0)
        for q in (self._inbox, self._outbox, self._offers, self._reloc_in, self._reloc_out,
                  self._updates):
            q.cancel_join_thread()  # a stopped reader: never wait on a full pipe
            q.close()
