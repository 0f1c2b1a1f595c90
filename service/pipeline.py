"""One camera's live pipeline: newest-frame-wins ingestion, decoding, the front end.

Three threads touch it, and none waits for another:

- the zenoh callback thread calls :meth:`CameraPipeline.submit` with the raw sample; it
  only stores it in a one-item slot (an unconsumed older sample is dropped as ``busy``);
- the decoder thread takes the newest raw sample, decodes and validates it (header,
  payload, calibration size, timestamp order) and stores the frame in a second slot;
- the worker thread takes the newest decoded frame and runs the front end on it, records
  the pose, gives the frame its optimised pose (a front end with a keyframe map: from the
  optimised keyframes its map worker had sent back by then), calls the result handlers
  (the pose publishers) and offers the result to the sinks (map, annotated image,
  backend), each behind its own bounded queue.

So the front end always works on the newest frame, never on a backlog, and the latency of
a pose is bounded by one decode plus one front-end step.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.filters.geometry import rotmat_to_quat

from .arrival import ArrivalCounter, CalibrationCache, CalibrationProvider
from .codecs import DecodeLimits, decode_gray
from .errors import DropReason, InputError
from .frames import (
    SAMPLE_MONOSLAM,
    SAMPLE_ROS2_COMPRESSED,
    DecodedFrame,
    FrontendFactory,
    FrontendLike,
    ProcessedFrame,
    RawSample,
)
from .ingest import LatestSlot, StartupBacklog, StreamGate
from .map_link import close_frontend
from .messages import has_pose, map_message
from .ros2 import COMPRESSED_IMAGE, IMAGE, Ros2Codec, unpack_rmw_attachment
from .sinks import QueuedSink
from .status import StreamStats, ThrottledLog
from .trajectory import Trajectory
from .wire import unpack_header

log = logging.getLogger(__name__)
_REPLACE_TIMEOUT_S = 0.5
"""A front end replaced on the live loop (new calibration): its map worker gets this long
to save and stop."""

ResultHandler = Callable[[ProcessedFrame], None]


class PoseTrack:
    """The processed poses, 64 bytes each in one (N, 8) array: stamp (s), position (3),
    q_wc (w, x, y, z). It grows up to ``max_poses``, then keeps the newest ``max_poses``
    (a ring: memory stays bounded however long the service runs; ``dropped`` counts the
    oldest poses forgotten). Not thread-safe; the pipeline holds its lock."""

    def __init__(self, max_poses: int = 36_000, capacity: int = 1024) -> None:
        self._max = max_poses
        self._rows = np.empty((min(capacity, max_poses), 8))
        self._start = 0  # index of the oldest pose once the ring is full
        self._n = 0
        self.dropped = 0

    def append(self, stamp_s: float, position_w: np.ndarray, q_wc_wxyz: np.ndarray) -> None:
        if self._n == len(self._rows) and self._n < self._max:
            grown = min(2 * len(self._rows), self._max)
            self._rows = np.concatenate([self._rows, np.empty((grown - self._n, 8))])
        if self._n < len(self._rows):
            row = self._rows[self._n]
            self._n += 1
        else:  # full: overwrite the oldest
            row = self._rows[self._start]
            self._start = (self._start + 1) % self._n
            self.dropped += 1
        row[0] = stamp_s
        row[1:4] = position_w
        row[4:8] = q_wc_wxyz

    def clear(self) -> None:
        self._n = 0
        self._start = 0

    def __len__(self) -> int:
        return self._n

    def trajectory(self) -> Trajectory:
        rows = np.roll(self._rows[: self._n], -self._start, axis=0)
        return Trajectory(rows[:, 0].copy(), rows[:, 1:4].copy(), rows[:, 4:8].copy())


class CameraPipeline:
    """Ingestion, decoding and the front end of one camera (see the module docstring)."""

    def __init__(
        self,
        camera: str,
        frontend_factory: FrontendFactory,
        *,
        limits: DecodeLimits,
        calibration: CameraModel | None = None,
        calibration_provider: CalibrationProvider | None = None,
        result_handlers: Sequence[ResultHandler] = (),
        sinks: Sequence[QueuedSink] = (),
        latency_window: int = 1000,
        publisher_timeout_s: float = 2.0,
        restart_backjump_s: float = 1.0,
        max_timestamp_jump_s: float = 5.0,
        restart_confirm_frames: int = 3,
        log_every_s: float = 5.0,
        calibration_retry_s: float = 2.0,
        trajectory_max_poses: int = 36_000,
        frontend_queue_frames: int = 1,
        startup: StartupBacklog | None = None,
        ros2_codec: Ros2Codec | None = None,
    ) -> None:
        self.camera = camera
        self.stats = StreamStats(camera, latency_window)
        self._factory = frontend_factory
        self._limits = limits
        self._calibration = CalibrationCache(camera, calibration, calibration_provider,
                                             calibration_retry_s)
        self._handlers = list(result_handlers)
        self.sinks = list(sinks)
        self._gate = StreamGate(publisher_timeout_s, restart_backjump_s,
                                max_jump_s=max_timestamp_jump_s,
                                confirm_frames=restart_confirm_frames)
        self._arrival = ArrivalCounter(self.stats)
        self._local_seq = 0
        self._ros2 = ros2_codec or Ros2Codec()
        self._warn = ThrottledLog(log, log_every_s)
        # both slots keep the first frames in order (the start-up backlog, ingest.py);
        # the front end's slot decides when it has caught up, the decoder's only hands on
        self._raw: LatestSlot[RawSample] = LatestSlot(
            self._on_busy, startup=startup.handing_on() if startup else None)
        # 1: the newest frame wins; more: a short backlog in order (service config)
        self._decoded: LatestSlot[DecodedFrame] = LatestSlot(self._on_busy,
                                                             frontend_queue_frames,
                                                             startup=startup)
        self._reset_requested = threading.Event()
        self._forget_stream = threading.Event()  # set with a reset, read by the decoder
        self._run = 0  # bumped whenever the front end starts over (new map and world frame)
        self._lock = threading.Lock()
        self._track = PoseTrack(trajectory_max_poses)
        self._latest: ProcessedFrame | None = None
        self._frontend: FrontendLike | None = None
        self._frontend_model: CameraModel | None = None
        self._epoch = 0
        self._threads = [
            threading.Thread(target=self._decode_loop, name=f"decode-{camera}", daemon=True),
            threading.Thread(target=self._work_loop, name=f"frontend-{camera}", daemon=True),
        ]
        for t in self._threads:
            t.start()

    # ------------------------------------------------------------------ inputs
    def submit(self, sample: RawSample, count_arrival: bool = True) -> None:
        """Called from the transport's thread; never blocks. Sequence numbers are looked
        at here, before any frame can be superseded, so that ``sequence_gaps`` counts only
        frames that never reached the service. ``count_arrival=False``: the sample was
        already counted (received, sequence gaps) where it arrived (a worker process's
        parent, :mod:`monoslam.service.workers`)."""
        if count_arrival:
            self._arrival.count(sample)
        self._raw.put(sample)

    def set_calibration(self, camera_model: CameraModel) -> None:
        """Use this calibration from the next frame on (a worker process receives it from
        its parent, which queried the publisher)."""
        self._calibration.model = camera_model

    def request_reset(self) -> None:
        """Reset the filter (and the recorded trajectory) before the next frame."""
        self._reset_requested.set()
        self._forget_stream.set()  # the next frame may start a new timeline

    def drop(self, reason: DropReason, detail: str) -> None:
        """Count a rejected sample and log it without flooding."""
        self.stats.dropped(reason)
        self._warn.warning(reason.value, f"camera {self.camera}: dropped a frame: {detail}")

    def _on_busy(self, _item: object) -> None:
        self.stats.dropped(DropReason.BUSY)

    # ------------------------------------------------------------------ decoding
    def decode(self, sample: RawSample) -> DecodedFrame:
        """Validate and decode one sample (raises InputError with the drop reason)."""
        if not sample.payload:
            raise InputError(DropReason.EMPTY_PAYLOAD, "empty payload")
        if sample.kind == SAMPLE_MONOSLAM:
            header = unpack_header(sample.attachment)
            gray = decode_gray(sample.payload, header.encoding, header.width, header.height,
                               self._limits)
            seq, stamp_ns, sent_ns = header.seq, header.stamp_ns, header.sent_ns
        else:
            msgtype = COMPRESSED_IMAGE if sample.kind == SAMPLE_ROS2_COMPRESSED else IMAGE
            frame = self._ros2.decode_image(sample.payload, msgtype, self._limits)
            gray, stamp_ns = frame.gray, frame.stamp_ns
            rmw = unpack_rmw_attachment(sample.attachment)
            seq = rmw[0] if rmw is not None else self._local_seq
            sent_ns = 0
        self._local_seq += 1
        model = self._calibration.get()
        if model is None:
            raise InputError(DropReason.NO_CALIBRATION, "no calibration for this camera yet")
        if gray.shape != (model.height, model.width):
            raise InputError(
                DropReason.CALIBRATION_MISMATCH,
                f"image {gray.shape[1]}x{gray.shape[0]} but the calibration is "
                f"{model.width}x{model.height}",
            )
        if self._forget_stream.is_set():
            self._forget_stream.clear()
            self._gate.reset()
        admission = self._gate.admit(stamp_ns)
        if admission.restart:
            self.stats.restarted()
            log.info("camera %s: stream restarted (a new timeline); resetting", self.camera)
        if admission.resumed:
            self.stats.resumed()
            log.info("camera %s: publisher is back after a silence", self.camera)
        return DecodedFrame(self.camera, gray, seq, stamp_ns, sent_ns, sample.received_ns,
                            model, admission.epoch)

    def _decode_loop(self) -> None:
        while not self._raw.closed:
            sample = self._raw.take(0.25)
            if sample is not None:
                self.decode_and_offer(sample)

    def decode_and_offer(self, sample: RawSample) -> None:
        """Decode a sample on the caller's thread and hand it to the front end (a worker
        process does this on the thread that receives its frames: one thread hop less
        than :meth:`submit`; its sender hands over one frame at a time)."""
        try:
            frame = self.decode(sample)
        except InputError as exc:
            self.drop(exc.reason, exc.detail)
            return
        except Exception as exc:  # a codec bug must not stop the camera
            self.drop(DropReason.DECODE_FAILED, f"unexpected {type(exc).__name__}: {exc}")
            return
        self._decoded.put(frame)

    # ------------------------------------------------------------------ front end
    def _work_loop(self) -> None:
        while not self._decoded.closed:
            frame = self._decoded.take(0.25)
            if frame is None:
                continue
            self.process(frame)

    def _rearm_startup(self) -> None:
        """A new filter: both slots keep its first frames in order again (the start-up
        backlog, ingest.py). A worker process's own slot in the service process
        (workers.py) is armed only when the camera's worker starts."""
        self._raw.rearm()
        self._decoded.rearm()

    def process(self, frame: DecodedFrame) -> ProcessedFrame | None:
        """Run the front end on ``frame`` (worker thread), publish and record the result."""
        if self._frontend is None or self._frontend_model != frame.camera_model:
            if self._frontend is not None:  # a new calibration: a new front end and map
                close_frontend(self._frontend, _REPLACE_TIMEOUT_S)
                self._rearm_startup()
            self._frontend = self._factory(frame.camera_model)
            self._frontend_model = frame.camera_model
            self._epoch = frame.epoch
            self._run += 1
        elif self._reset_requested.is_set() or frame.epoch != self._epoch:
            # re-armed first: frames that arrive while the filter resets are kept in order
            self._rearm_startup()  # a new filter: its first frames in order again
            self._frontend.reset()
            self._epoch = frame.epoch
            self._clear_trajectory()
            self._run += 1
        self._reset_requested.clear()
        start_ns = time.monotonic_ns()
        try:
            estimate = self._frontend.process(frame.gray, frame.stamp_ns * 1e-9, frame.seq)
        except Exception as exc:
            self.drop(DropReason.FRONTEND_ERROR, f"front end failed: {type(exc).__name__}: {exc}")
            self._rearm_startup()  # a new filter from the next frame
            self._frontend.reset()
            self._run += 1
            return None
        end_ns = time.monotonic_ns()
        optimised = self._optimised_pose(estimate)
        latency = {
            "receive_to_start": (start_ns - frame.received_ns) * 1e-6,
            "frontend": (end_ns - start_ns) * 1e-6,
            "total": (end_ns - frame.received_ns) * 1e-6,
        }
        if optimised is not None:
            latency["optimised"] = (time.monotonic_ns() - end_ns) * 1e-6
        result = ProcessedFrame(self.camera, frame.seq, frame.sent_ns, estimate, frame.gray,
                                latency, self._calibration.model, self._run, optimised)
        T = np.asarray(estimate.T_w_c, dtype=np.float64)
        with self._lock:
            if has_pose(estimate):  # not the placeholder of a front end without a filter
                self._track.append(frame.stamp_ns * 1e-9, T[:3, 3],
                                   rotmat_to_quat(T[:3, :3]))
            self._latest = result
        for handler in self._handlers:
            try:
                handler(result)
            except Exception as exc:
                self._warn.warning("handler", f"camera {self.camera}: publishing failed: {exc}")
        self.stats.processed(frame.seq, latency["total"], latency["frontend"],
                             str(estimate.state), estimate.n_features_in_state)
        for sink in self.sinks:
            sink.offer(result)
        return result

    def _optimised_pose(self, estimate: Any) -> Any:
        """The frame's optimised pose from a front end with a keyframe map
        (``MappedFrontend.optimised_pose``: what its map worker had sent back by now),
        None for other front ends or when it fails (logged, never fatal)."""
        optimised_pose = getattr(self._frontend, "optimised_pose", None)
        if optimised_pose is None:
            return None
        try:
            return optimised_pose(estimate)
        except Exception as exc:  # the optimised pose is an extra: never stop the camera
            self._warn.warning("optimised", f"camera {self.camera}: optimised pose: {exc}")
            return None

    # ------------------------------------------------------------------ outputs
    def _clear_trajectory(self) -> None:
        with self._lock:
            self._track.clear()
            self._latest = None

    def trajectory(self) -> Trajectory:
        """The poses processed since the start or the last reset."""
        with self._lock:
            return self._track.trajectory()

    def latest(self) -> ProcessedFrame | None:
        with self._lock:
            return self._latest

    def map_message(self) -> dict[str, object]:
        """The current map (the reply of a ``.../map`` query)."""
        latest = self.latest()
        if latest is None:
            return {"camera": self.camera, "features": []}
        return map_message(self.camera, latest.estimate, latest.seq)

    def status(self) -> dict[str, object]:
        """The status message of this camera (rates since the previous call)."""
        message = self.stats.snapshot()
        with self._lock:
            message["trajectory_poses"] = len(self._track)
            message["trajectory_dropped"] = self._track.dropped
        fields = getattr(self._frontend, "status_fields", None)
        if fields is not None:  # a front end with a keyframe map (MappedFrontend)
            message.update(fields())
        else:
            relocalisations = getattr(self._frontend, "n_relocalisations", None)
            if relocalisations is not None:  # front ends that can relocalise
                message["relocalisations"] = int(relocalisations)
        if self.sinks:
            message["sinks"] = {s.sink.name: s.counts() for s in self.sinks}
        return message

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the threads (the current front-end step finishes) and the sinks; a
        keyframe map's worker begins its last save first, meanwhile
        (``MappedFrontend.begin_close``)."""
        begin_close = getattr(self._frontend, "begin_close", None)
        if begin_close is not None:
            try:
                begin_close()
            except Exception as exc:  # the stop goes on; close() saves or logs
                log.error("camera %s: keyframe map: %s: %s", self.camera,
                          type(exc).__name__, exc)
        self._raw.close()
        self._decoded.close()
        for t in self._threads:
            t.join(timeout_s)
        for sink in self.sinks:
            sink.close(timeout_s)
        if self._frontend is not None:  # its keyframe map: saved, its worker stopped
            close_frontend(self._frontend, timeout_s)
