"""Each camera's decoder and front end in its own worker process, so that N cameras use N
cores (the front end is Python: threads of one process share one interpreter lock).

    zenoh callback ─▶ [raw slot, 1] ─▶ feeder thread ─▶ shared memory + pipe ─▶ worker process
     (service process) newest wins      calibration,     (one buffer; the       CameraPipeline:
                                        one frame in      worker copies the      decode, front end,
                                        flight            frame out, acks)       sinks
    zenoh publishers ◀─ reader thread ◀─ pipe: ("put", topic, payload, attachment) ◀─┘

The service process keeps the zenoh session: the worker has none (it sends every output
to its parent, which puts it on the camera's publishers). Frames travel through
:mod:`multiprocessing.shared_memory`: the feeder writes the newest frame into the camera's
buffer, sends its length and header over the pipe and waits for the worker's ack (sent
as soon as the bytes are copied out) before it reuses the buffer; frames arriving
meanwhile replace each other in the raw slot (counted ``busy``), so newest-frame-wins
holds end to end. Workers are started with the ``spawn`` method (the zenoh runtime's
threads must not be forked) and pin BLAS to one thread (3.7x faster). A :class:`WorkerPool`
keeps one started, idle worker in reserve so that a camera taken over from another
instance does not wait for a process start (~1-2 s of imports on a loaded machine).
"""

from __future__ import annotations

import contextlib
import gc
import itertools
import logging
import multiprocessing as mp
import os
import pickle
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any

import numpy as np
from monoslam.backends.orphan_guard import exit_with_parent
from monoslam.backends.process_logging import configure_process_logging, parent_logging_level
from monoslam.backends.worker_signals import shield_from_group_signals, start_shielded
from monoslam.filters.camera import CameraModel

from .arrival import ArrivalCounter, CalibrationCache, CalibrationProvider
from .assembly import SinkFactory, TopicPut, camera_outputs, pipeline_settings, startup_backlog
from .codecs import DecodeLimits
from .config import ServiceConfig
from .errors import DropReason
from .frames import FrontendFactory, RawSample
from .ingest import LatestSlot
from .pipeline import CameraPipeline
from .standby import Standby, map_file_of
from .status import StreamStats, ThrottledLog
from .trajectory import Trajectory
from .warmup import warm_up

log = logging.getLogger(__name__)

_ACK_TIMEOUT_S = 5.0
_REQUEST_TIMEOUT_S = 2.0
STOP_TIMEOUT_S = 1.5
"""A camera's stop, its worker's last frame, sinks and map save included, at most."""
ORPHAN_EXIT_S = 0.6
"""A worker whose parent is gone exits this long after the parent's end, at the latest
(``backends/orphan_guard.exit_with_parent``), whatever it is doing (warming up, building
a front end); with a camera it first tries its orderly stop (front end, sinks, its map
worker told to save and stop). Not shorter: a process that ends while its map worker's
queue is being written can leave a half message in the pipe, on which the map worker's
read then blocks for good."""


@dataclass(frozen=True)
class WorkerJob:
    """What a worker process needs to serve one camera (pickled to it).

    Attributes:
        frontend: a picklable front-end factory (``monoslam.service.frontends.EkfFrontendSpec``,
            a class such as ``PassThroughFrontend``).
        backend: a ``BackendConfig`` or None.
        sink_factories: picklable extra sink factories.
        calibration: ``CameraModel.to_mapping()`` if already known.
    """

    camera: str
    frontend: FrontendFactory
    config: ServiceConfig
    backend: Any = None
    sink_factories: tuple[SinkFactory, ...] = ()
    calibration: dict[str, Any] | None = None


def check_picklable(obj: object, what: str) -> None:
    """Worker processes receive the front-end and sink factories pickled: fail at once,
    with a clear message, for a closure or a lambda."""
    try:
        pickle.dumps(obj)
    except Exception as exc:
        raise ValueError(
            f"{what} {obj!r} cannot be sent to a camera worker process ({exc}); use a "
            "class or a module-level callable object, or service.workers: thread") from exc


# ---------------------------------------------------------------------------- child side
def _attach(name: str) -> shared_memory.SharedMemory:
    # The parent creates and unlinks the segment. Attaching registers it with the
    # resource tracker again (Python < 3.13), but a spawned child shares its parent's
    # tracker, where the name is already registered: nothing to undo here.
    return shared_memory.SharedMemory(name=name)


def _answer(pipeline: CameraPipeline, what: str) -> Any:
    if what == "status":
        return pipeline.status()
    if what == "map":
        return pipeline.map_message()
    if what == "trajectory":
        traj = pipeline.trajectory()
        return (traj.stamps_s, traj.positions_w, traj.quats_wxyz)
    raise ValueError(f"unknown request {what!r}")


def worker_main(conn: Connection, log_level: int = logging.INFO,
                warmup_frames: int = 0) -> None:
    """Entry point of a worker process: warm up, announce readiness, wait for a
    :class:`WorkerJob`, then serve frames until ``close`` or until the parent goes away
    (EOF). ``log_level`` is the parent's logging level (a spawned process starts
    unconfigured); ``warmup_frames``: frames of a throw-away front end first
    (:func:`monoslam.service.warmup.warm_up`). The terminal's SIGINT and a SIGTERM to
    the process group are left to the parent, which stops the worker
    (:mod:`monoslam.backends.worker_signals`); once the parent is gone the worker tries
    its orderly stop for at most ``ORPHAN_EXIT_S``."""
    from threadpoolctl import threadpool_limits

    shield_from_group_signals()
    configure_process_logging(log_level)
    # a hard bound, busy or not (warming up, building a front end): the pipe's EOF below
    # starts the orderly stop, this ends the process if that takes longer
    exit_with_parent("camera worker", ORPHAN_EXIT_S)

    send_lock = threading.Lock()
    parent_gone = threading.Event()

    def send(message: tuple[Any, ...]) -> None:
        """To the parent; once its end of the pipe is gone (it was killed) nothing is
        sent (the receiving loop notices the EOF and ends this process)."""
        if parent_gone.is_set():
            return
        with send_lock:
            try:
                conn.send(message)
            except (BrokenPipeError, ConnectionResetError, EOFError):
                parent_gone.set()

    # Warm up before announcing readiness, so that a camera's first frames are not
    # superseded while its worker is still importing or collecting garbage.
    import monoslam.filters.frontend  # noqa: F401  (the EKF front end's modules)

    with threadpool_limits(limits=1):
        warm_up(warmup_frames)
    gc.collect()
    gc.freeze()  # as in the service process: no full collections over library objects
    send(("ready", os.getpid()))
    standby: Standby | None = None
    while True:  # until a job: a standby front end may be prepared meanwhile
        try:
            if standby is not None and not conn.poll(standby.refresh_s):
                standby.refresh()  # idle: follow the owner's saves, now and then
                continue
            first = conn.recv()
        except (EOFError, OSError):  # the parent is gone (exit_with_parent bounds this)
            if standby is not None:
                standby.close()
            return
        if first[0] == "prepare":
            if standby is not None:
                standby.close()
            standby = _prepare(first[1])
        elif first[0] == "refresh":  # the owner is gone: this camera may come next
            if standby is not None:
                standby.claimed(first[1], DecodeLimits(first[2], first[3]))
        elif first[0] == "job":
            break
        else:  # "close": a spare no longer needed
            _end_children()
            return
    job: WorkerJob = first[1]
    cfg = job.config
    frontend = (standby.factory_for(job.camera, job.frontend) if standby is not None
                else job.frontend)

    def put(topic: str, payload: bytes, attachment: bytes | None) -> None:
        send(("put", topic, payload, attachment))

    with threadpool_limits(limits=1):
        handlers, sinks = camera_outputs(job.camera, cfg, put, backend=job.backend,
                                         sink_factories=job.sink_factories)
        calibration = (CameraModel.from_mapping(job.calibration)
                       if job.calibration is not None else None)
        pipeline = CameraPipeline(
            job.camera, frontend,
            limits=DecodeLimits(cfg.max_payload_bytes, cfg.max_image_pixels),
            calibration=calibration, result_handlers=handlers, sinks=sinks,
            **pipeline_settings(cfg))
        shm: shared_memory.SharedMemory | None = None
        try:
            while True:
                try:
                    message = conn.recv()
                except (EOFError, OSError):  # the parent is gone (killed, crashed)
                    log.warning("camera %s: the service process is gone; exiting",
                                job.camera)
                    break  # the orderly stop, cut short by exit_with_parent
                kind = message[0]
                if kind == "frame":
                    _, name, n, sample_kind, attachment, received_ns = message
                    if shm is None or shm.name != name:
                        if shm is not None:
                            shm.close()
                        shm = _attach(name)
                    payload = bytes(shm.buf[:n])  # type: ignore[index]
                    send(("ack",))
                    pipeline.decode_and_offer(RawSample(job.camera, sample_kind, payload,
                                                        attachment, received_ns))
                elif kind == "calibration":
                    pipeline.set_calibration(CameraModel.from_mapping(message[1]))
                elif kind == "reset":
                    pipeline.request_reset()
                elif kind == "request":
                    _, request_id, what = message
                    try:
                        send(("reply", request_id, _answer(pipeline, what)))
                    except Exception as exc:  # a reply must never end the worker
                        send(("reply", request_id, {"error": f"{type(exc).__name__}: {exc}"}))
                elif kind == "close":
                    break
        finally:
            pipeline.close(0.5)  # its threads and sinks; the map's last save is bounded too
            if shm is not None:
                shm.close()
            killed = _end_children()
            with contextlib.suppress(Exception):
                send(("closed",))
            if killed:  # a thread may still wait on the killed child: end here, at once
                logging.shutdown()
                os._exit(0)


def _end_children() -> bool:
    """Kill the child processes still alive after the orderly stop (a keyframe map's
    worker still starting while its front end was being built, or a standby's): at exit
    multiprocessing would SIGTERM and then wait for them, and a worker takes SIGTERM as
    "stop within 1.5 s" (``backends/worker_signals.py``), which would hold up the stop.
    A map worker that had anything to save was told to save and stop already. True
    when one was killed."""
    children = mp.active_children()
    for child in children:
        log.info("%s %s still running after the stop; killing it", child.name, child.pid)
        child.kill()
        child.join(0.5)
    return bool(children)


def _prepare(job: WorkerJob) -> Standby | None:
    """The standby front end of ``job``'s camera (:mod:`monoslam.service.standby`), None
    when it cannot be built (logged: the camera is then built as usual if it comes)."""
    from threadpoolctl import threadpool_limits

    if job.calibration is None:
        return None
    try:
        with threadpool_limits(limits=1):
            return Standby(job.camera, job.frontend, CameraModel.from_mapping(job.calibration),
                           map_file_of(job.frontend), job.config.standby_refresh_s)
    except Exception as exc:
        log.warning("camera %s: no standby front end: %s: %s", job.camera,
                    type(exc).__name__, exc)
        return None


# ---------------------------------------------------------------------------- parent side
class WorkerHandle:
    """A started worker process and the parent's end of its pipe. Every message to the
    worker goes through :meth:`send` (one lock: two threads writing one pipe at once
    would interleave their bytes, and the worker would read garbage or wait for ever
    for the rest of a message)."""

    def __init__(self, context: Any, warmup_frames: int = 0) -> None:
        parent, child = context.Pipe(duplex=True)
        self.conn: Connection = parent
        self._send_lock = threading.Lock()
        self.process: BaseProcess = context.Process(
            target=worker_main, args=(child, parent_logging_level(), warmup_frames),
            name="monoslam-worker", daemon=False)
        start_shielded(self.process)  # no traceback from a Ctrl-C during its imports
        child.close()
        self.pid = self.process.pid
        self.standby_for: str | None = None  # the camera it has a front end ready for

    def send(self, message: tuple[Any, ...]) -> None:
        """Send ``message`` to the worker; raises OSError / ValueError once the pipe is
        closed or broken."""
        with self._send_lock:
            self.conn.send(message)

    def wait_ready(self, timeout_s: float) -> bool:
        """True once the worker has started (its first message); False after
        ``timeout_s``, or at once when the worker died or was stopped meanwhile."""
        try:
            if not self.conn.poll(timeout_s):
                return False
            message = self.conn.recv()
        except (EOFError, OSError):  # stopped by another thread (the pool's close)
            return False
        return bool(message and message[0] == "ready")

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask the worker to close, wait ``timeout_s``, then kill it: it is gone when
        this returns (every stop of a worker ends here, so that no worker outlives the
        service: multiprocessing joins its non-daemon children at exit, for ever)."""
        with contextlib.suppress(Exception):
            self.send(("close",))
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(1.0)
        # a pool thread may still be waiting on this connection for a worker that is
        # starting (wait_ready); closing under it is the point of the stop
        with contextlib.suppress(OSError):
            self.conn.close()


class WorkerPool:
    """Starts worker processes, keeping ``spare`` of them started in advance, each
    warmed up with ``warmup_frames`` frames before it is ready (a worker started because
    no spare was ready is not: a camera waits for it)."""

    def __init__(self, spare: int = 1, start_timeout_s: float = 60.0,
                 warmup_frames: int = 0) -> None:
        self._context = mp.get_context("spawn")
        self._spare = spare
        self._warmup_frames = warmup_frames
        self._start_timeout_s = start_timeout_s
        self._lock = threading.Lock()
        self._ready: list[WorkerHandle] = []
        self._starting: WorkerHandle | None = None  # being started by the refill thread
        self._taking: set[WorkerHandle] = set()  # being started by take() for a camera
        self._closed = False
        self._refill = threading.Thread(target=self._fill, name="worker-pool", daemon=True)
        self._refill.start()

    def _fill(self) -> None:
        while True:
            with self._lock:
                if self._closed or len(self._ready) >= self._spare:
                    return
            with self._lock:
                if self._closed:
                    return
                handle = WorkerHandle(self._context, self._warmup_frames)
                self._starting = handle
            ok = handle.wait_ready(self._start_timeout_s)
            with self._lock:
                self._starting = None
                if self._closed or not ok:
                    handle.stop(0.2)
                    return
                self._ready.append(handle)

    def prepare(self, camera: str, job: WorkerJob) -> bool:
        """Have a ready spare worker build ``job``'s front end for ``camera`` in advance
        (:mod:`monoslam.service.standby`: a camera another instance serves, which this
        one may take over). True when a spare has it (already, or now); False when no
        spare without a standby of its own is ready."""
        with self._lock:
            if any(h.standby_for == camera for h in self._ready):
                return True
            handle = next((h for h in self._ready if h.standby_for is None), None)
            if handle is None or self._closed:
                return False
            try:
                handle.send(("prepare", job))
            except (OSError, ValueError):
                return False
            handle.standby_for = camera
            return True

    def refresh(self, camera: str, newest: RawSample | None = None,
                limits: DecodeLimits | None = None) -> None:
        """The owner of ``camera`` vanished: its standby (if any) loads the map file
        again now, while the claim settles, and relocalises ``newest``, the camera's
        newest frame (decoded within ``limits``)."""
        lim = limits or DecodeLimits(0, 0)
        with self._lock:
            for h in self._ready:
                if h.standby_for == camera:
                    with contextlib.suppress(OSError, ValueError):
                        h.send(("refresh", newest, lim.max_payload_bytes,
                                lim.max_image_pixels))

    @property
    def standbys(self) -> list[str]:
        """The cameras a ready spare worker has a front end prepared for."""
        with self._lock:
            return sorted(h.standby_for for h in self._ready if h.standby_for is not None)

    def _pick(self, camera: str | None) -> WorkerHandle | None:
        """The ready spare for ``camera``: the one prepared for it, else one prepared for
        none, else any (its standby is then discarded). The caller holds the lock."""
        for wanted in (camera, None):
            for h in self._ready:
                if h.standby_for == wanted:
                    self._ready.remove(h)
                    return h
        return self._ready.pop(0) if self._ready else None

    def take(self, camera: str | None = None) -> WorkerHandle:
        """A started worker for ``camera`` (a ready spare, preferably the one prepared for
        it, else a new one); refills the spares."""
        with self._lock:
            if self._closed:
                raise RuntimeError("worker pool is closed")
            handle = self._pick(camera)
            if handle is None:
                # a camera is waiting for this one: no warm-up frames (they would delay
                # its first frame by ~0.1-0.2 s to save it less than that later). Kept
                # in _taking while it starts: a close meanwhile stops it too
                handle = WorkerHandle(self._context, 0)
                self._taking.add(handle)
                started = False
            else:
                started = True
        if not started:
            ready = handle.wait_ready(self._start_timeout_s)
            with self._lock:
                self._taking.discard(handle)
                closed = self._closed
            if closed or not ready:
                handle.stop(1.0)
                raise RuntimeError("worker pool is closed" if closed
                                   else "a camera worker process did not start")
        if self._spare and not self._refill.is_alive():
            self._refill = threading.Thread(target=self._fill, name="worker-pool",
                                            daemon=True)
            self._refill.start()
        return handle

    def wait_spare(self, timeout_s: float) -> bool:
        """Block until the spare workers have started (True) or the timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if len(self._ready) >= self._spare or self._closed:
                    return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        """Stop the spare workers, and the one being started (it would keep the process
        from exiting: worker processes are not daemons)."""
        with self._lock:
            self._closed = True
            ready, self._ready = self._ready, []
            starting, self._starting = self._starting, None
            taking, self._taking = list(self._taking), set()
        stoppers = [threading.Thread(target=h.stop, args=(0.5,), daemon=True)
                    for h in ready]
        stoppers += [threading.Thread(target=h.stop, args=(0.2,), daemon=True)
                     for h in [*([starting] if starting is not None else []), *taking]]
        for t in stoppers:
            t.start()
        for t in stoppers:
            t.join(2.0)  # stop() itself ends in a kill: bounded


def merge_status(worker: dict[str, Any], parent: dict[str, Any]) -> dict[str, Any]:
    """One status message from the worker's (processing, its drops) and the parent's
    (arrival: received, sequence gaps, frames superseded before the handover, no
    calibration) counters."""
    out = dict(worker)
    for key in ("uptime_s", "fps_in", "frames_received", "sequence_gaps"):
        out[key] = parent[key]
    dropped: Counter[str] = Counter(worker.get("dropped") or {})
    dropped.update(parent.get("dropped") or {})
    out["dropped"] = dict(sorted(dropped.items()))
    out["frames_dropped"] = int(sum(dropped.values()))
    return out


class ProcessPipeline:
    """The service process's side of one camera served by a worker process; the same
    interface the node uses for an in-process :class:`CameraPipeline` (``submit``,
    ``request_reset``, ``status``, ``trajectory``, ``map_message``, ``close``).

    Args:
        job: what the worker runs (its calibration is filled in here).
        pool: where worker processes come from (also after a worker died).
        put: publishes a worker's output (the camera's zenoh publishers).
        calibration: known calibration, else ``calibration_provider`` is asked (at most
            every ``calibration_retry_s``) before frames are handed over.
    """

    def __init__(self, job: WorkerJob, pool: WorkerPool, put: TopicPut, *,
                 calibration: CameraModel | None = None,
                 calibration_provider: CalibrationProvider | None = None,
                 calibration_retry_s: float = 2.0) -> None:
        self.camera = job.camera
        self._job = job
        self._pool = pool
        self._put = put
        self._calibration = CalibrationCache(job.camera, calibration, calibration_provider,
                                             calibration_retry_s)
        self.stats = StreamStats(job.camera, job.config.latency_window)
        self._warn = ThrottledLog(log, job.config.log_every_s)
        self._arrival = ArrivalCounter(self.stats)
        # the first frames in order for startup_backlog_s: the worker's own slot decides
        # when its front end has caught up (a late ack here must not drop them)
        self._raw: LatestSlot[RawSample] = LatestSlot(
            self._on_busy, startup=startup_backlog(job.config).handing_on())
        self._ack = threading.Event()
        self._handover_lock = threading.Lock()
        self._calibration_sent = threading.Event()
        self._replies: dict[int, Any] = {}
        self._reply_events: dict[int, threading.Event] = {}
        self._request_ids = itertools.count()
        self._closing = threading.Event()  # the reader thread ends
        self._stopping = threading.Event()  # close() began: a dying worker stays dead
        self._shm: shared_memory.SharedMemory | None = None
        self.worker_restarts = 0
        self._last_worker_status: dict[str, Any] | None = None
        self._worker: WorkerHandle | None = None
        self._worker_lock = threading.Lock()  # _worker set, or the stop taking it
        self._worker_ready = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name=f"reader-{job.camera}",
                                        daemon=True)
        self._feeder = threading.Thread(target=self._feed_loop, name=f"feeder-{job.camera}",
                                        daemon=True)
        self._feeder.start()  # it starts the worker (never in the caller's zenoh thread)

    # ------------------------------------------------------------------ worker
    def _start_worker(self) -> WorkerHandle:
        handle = self._pool.take(self.camera)
        if handle.standby_for == self.camera:
            log.info("camera %s: taking the worker with its front end prepared",
                     self.camera)
        model = self._calibration.model
        calibration = model.to_mapping() if model is not None else None
        job = WorkerJob(self._job.camera, self._job.frontend, self._job.config,
                        self._job.backend, self._job.sink_factories, calibration)
        try:
            handle.send(("job", job))
        except Exception:
            handle.stop(1.0)
            raise
        with self._worker_lock:
            if self._stopping.is_set():  # close() came while it started: not used
                handle.stop(0.2)
                raise RuntimeError("the camera is stopping")
            self._worker = handle
        self._ack.set()  # the (new) worker holds no buffer
        log.info("camera %s: worker process %s", self.camera, handle.pid)
        return handle

    def _send(self, message: tuple[Any, ...]) -> bool:
        worker = self._worker
        if worker is None:
            return False
        try:
            worker.send(message)
            return True
        except (OSError, ValueError, EOFError):
            return False

    def _read_loop(self) -> None:
        while not self._closing.is_set():
            assert self._worker is not None
            try:
                message = self._worker.conn.recv()
            except (EOFError, OSError):
                if self._closing.is_set() or self._stopping.is_set():
                    return  # stopping: a worker that dies now is not replaced
                self._restart_worker()
                continue
            try:
                self._dispatch(message)
            except Exception as exc:  # a bad output must not stop the camera
                self._warn.warning("reader", f"camera {self.camera}: {type(exc).__name__}: "
                                   f"{exc}")

    def _dispatch(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "put":
            _, topic, payload, attachment = message
            self._put(topic, payload, attachment)
        elif kind == "ack":
            self._ack.set()
        elif kind == "reply":
            _, request_id, value = message
            event = self._reply_events.get(request_id)
            if event is not None:
                self._replies[request_id] = value
                event.set()

    def _restart_worker(self) -> None:
        """The worker died (killed, crashed): count it, start another one."""
        self.worker_restarts += 1
        self.stats.dropped(DropReason.WORKER_LOST)  # the frame it may have held
        dead = self._worker
        assert dead is not None
        log.error("camera %s: worker process %s ended unexpectedly (exit code %s); "
                  "starting another", self.camera, dead.pid, dead.process.exitcode)
        with contextlib.suppress(Exception):
            dead.stop(1.0)
        while not (self._closing.is_set() or self._stopping.is_set()):
            try:
                self._start_worker()
                return
            except Exception as exc:
                if self._stopping.is_set():
                    return
                self._warn.warning("restart", f"camera {self.camera}: no worker: {exc}")
                time.sleep(0.5)

    def _request(self, what: str, timeout_s: float = _REQUEST_TIMEOUT_S) -> Any:
        request_id = next(self._request_ids)
        event = threading.Event()
        self._reply_events[request_id] = event
        try:
            if not self._send(("request", request_id, what)) or not event.wait(timeout_s):
                return None
            return self._replies.pop(request_id, None)
        finally:
            self._reply_events.pop(request_id, None)

    # ------------------------------------------------------------------ frames
    def submit(self, sample: RawSample) -> None:
        """Called from the transport's thread; never blocks (as CameraPipeline.submit).
        When the worker is idle the frame is handed over right here (one copy into
        shared memory), else it waits in the slot for the feeder thread."""
        self._arrival.count(sample)
        if (self._worker_ready.is_set() and self._ack.is_set()
                and self._calibration_sent.is_set()
                and self._handover_lock.acquire(blocking=False)):
            try:
                if self._ack.is_set() and self._raw.empty():
                    self._hand_over(sample)
                    return
            finally:
                self._handover_lock.release()
        self._raw.put(sample)

    def _on_busy(self, _item: object) -> None:
        self.stats.dropped(DropReason.BUSY)

    def _camera_model(self) -> CameraModel | None:
        known = self._calibration.model
        model = self._calibration.get()
        if model is not None and known is None:
            self._send(("calibration", model.to_mapping()))
        if model is not None:
            self._calibration_sent.set()  # the worker has it (in its job or sent now)
        return model

    def _buffer(self, n: int) -> shared_memory.SharedMemory:
        if self._shm is None or self._shm.size < n:
            old = self._shm
            self._shm = shared_memory.SharedMemory(create=True, size=max(n, 1 << 20))
            if old is not None:  # the worker acked the last frame in it
                old.close()
                old.unlink()
        return self._shm

    def _feed_loop(self) -> None:
        while self._worker is None and not self._raw.closed:
            try:
                self._start_worker()
            except Exception as exc:
                if self._stopping.is_set():
                    return
                self._warn.warning("start", f"camera {self.camera}: no worker: {exc}")
                time.sleep(0.5)
        if self._worker is None:  # closed before a worker started
            return
        self._reader.start()
        self._worker_ready.set()
        while not self._raw.closed:
            sample = self._raw.take(0.25)
            if sample is None:
                continue
            if self._camera_model() is None:
                self.stats.dropped(DropReason.NO_CALIBRATION)
                self._warn.warning("no-calibration", f"camera {self.camera}: dropped a "
                                   "frame: no calibration for this camera yet")
                continue
            if not self._ack.wait(_ACK_TIMEOUT_S):
                self.stats.dropped(DropReason.WORKER_LOST)
                continue
            with self._handover_lock:
                self._hand_over(sample)

    def _hand_over(self, sample: RawSample) -> None:
        """Copy the frame into shared memory and tell the worker (the caller holds the
        hand-over lock and has seen the previous frame acked)."""
        n = len(sample.payload)
        shm = self._buffer(n)
        shm.buf[:n] = sample.payload  # type: ignore[index]
        self._ack.clear()
        if not self._send(("frame", shm.name, n, sample.kind, sample.attachment,
                           sample.received_ns)):
            self._ack.set()
            self.stats.dropped(DropReason.WORKER_LOST)

    # ------------------------------------------------------------------ interface
    def request_reset(self) -> None:
        self._send(("reset",))

    def status(self) -> dict[str, object]:
        parent = self.stats.snapshot()
        worker = self._request("status")
        if isinstance(worker, dict) and "schema" in worker:
            self._last_worker_status = worker
        base = self._last_worker_status or parent
        message = merge_status(base, parent)
        message["worker"] = {"pid": self._worker.pid if self._worker else None,
                             "restarts": self.worker_restarts,
                             "responsive": worker is not None}
        return message

    def trajectory(self, timeout_s: float = _REQUEST_TIMEOUT_S) -> Trajectory:
        reply = self._request("trajectory", timeout_s)
        if not isinstance(reply, tuple):
            return Trajectory(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)))
        return Trajectory(*reply)

    def map_message(self) -> dict[str, object]:
        reply = self._request("map")
        return reply if isinstance(reply, dict) else {"camera": self.camera, "features": []}

    def close(self, timeout_s: float = STOP_TIMEOUT_S) -> Trajectory:
        """Stop the feeder, fetch the camera's trajectory, let the worker finish its frame,
        sinks and map save, stop it (killed after ``timeout_s``); returns the trajectory.
        A worker that dies meanwhile is not restarted."""
        deadline = time.monotonic() + timeout_s
        self._stopping.set()
        self._raw.close()
        self._feeder.join(max(0.0, min(0.3, deadline - time.monotonic())))
        traj = self.trajectory(max(0.05, min(0.5, deadline - time.monotonic())))
        with self._worker_lock:  # a worker that starts from now on is stopped at once
            worker = self._worker
        if worker is not None:
            worker.stop(max(0.05, deadline - time.monotonic()))
        self._closing.set()
        if self._reader.is_alive():
            self._reader.join(0.5)
        if self._shm is not None:
            self._shm.close()
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()
            self._shm = None
        return traj


def start_process_pipeline(camera: str, pool: WorkerPool, put: TopicPut, *,
                           frontend: FrontendFactory, config: ServiceConfig,
                           backend: Any = None, sink_factories: Sequence[SinkFactory] = (),
                           calibration: CameraModel | None = None,
                           calibration_provider: Callable[[str], CameraModel | None]
                           | None = None) -> ProcessPipeline:
    """A :class:`ProcessPipeline` for ``camera``."""
    job = WorkerJob(camera, frontend, config, backend, tuple(sink_factories))
    return ProcessPipeline(job, pool, put, calibration=calibration,
                           calibration_provider=calibration_provider)
