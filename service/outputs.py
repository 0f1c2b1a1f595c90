"""What the service sends per processed frame: pose (every frame, from the worker), map and
annotated image (rate-limited sinks on their own threads). Transport-free: each takes a
``put(payload: bytes)`` callable, so tests run them without zenoh."""

from __future__ import annotations

import time
from collections.abc import Callable

import cv2
import numpy as np

from .annotate import draw_image_annotations
from .codecs import encode_image
from .frames import ProcessedFrame
from .messages import map_message, optimised_pose_message, pose_message, safe_json
from .ros2 import Ros2Codec, new_gid, pack_rmw_attachment

Put = Callable[[bytes], None]
PutWithAttachment = Callable[[bytes, bytes], None]


class PoseOutput:
    """Publishes the JSON pose of every processed frame (a result handler: it runs on the
    worker thread right after the front end, so the pose leaves without queueing), and,
    with ``put_optimised``, the frame's optimised pose when it has one (a front end with a
    keyframe map; ``messages.optimised_pose_message``); each as a ROS 2 PoseStamped too
    when given the ROS 2 put for it."""

    def __init__(self, put: Put, ros2_put: PutWithAttachment | None = None,
                 ros2_codec: Ros2Codec | None = None, frame_id: str = "world",
                 gid: bytes | None = None, put_optimised: Put | None = None,
                 ros2_put_optimised: PutWithAttachment | None = None) -> None:
        self._put = put
        self._put_optimised = put_optimised
        self._ros2 = ros2_codec or Ros2Codec()
        self._frame_id = frame_id
        self._ros2_pose = (_Ros2Poses(ros2_put, self._ros2, frame_id,
                                      gid if gid is not None else new_gid())
                           if ros2_put is not None else None)
        self._ros2_optimised = (_Ros2Poses(ros2_put_optimised, self._ros2, frame_id,
                                           new_gid())
                                if ros2_put_optimised is not None else None)

    def __call__(self, frame: ProcessedFrame) -> None:
        message = pose_message(frame.camera, frame.estimate, frame.seq, frame.latency_ms,
                               frame.sent_ns)
        self._put(safe_json(message))
        if self._ros2_pose is not None:
            self._ros2_pose.put(frame, message)
        if self._put_optimised is None or frame.optimised is None:
            return
        optimised = optimised_pose_message(message, frame.optimised)
        self._put_optimised(safe_json(optimised))
        if self._ros2_optimised is not None:
            self._ros2_optimised.put(frame, optimised)


class _Ros2Poses:
    """One ROS 2 PoseStamped publisher's sequence and gid (rmw_zenoh attachment)."""

    def __init__(self, put: PutWithAttachment, codec: Ros2Codec, frame_id: str,
                 gid: bytes) -> None:
        self._put = put
        self._codec = codec
        self._frame_id = frame_id
        self._gid = gid  # this publisher's own
        self._seq = 0

    def put(self, frame: ProcessedFrame, message: dict[str, object]) -> None:
        if not message["valid"]:
            return
        stamp_ns = round(frame.estimate.timestamp * 1e9)
        cdr = self._codec.encode_pose_stamped(
            stamp_ns, self._frame_id, np.asarray(message["position_w"]),
            np.asarray(message["q_wc_wxyz"]))
        self._put(cdr, pack_rmw_attachment(self._seq, time.time_ns(), self._gid))
        self._seq += 1


def _map_signature(frame: ProcessedFrame) -> tuple[tuple[int, bool, tuple[float, ...]], ...]:
    """What counts as a map change: ids, match flags, positions to 0.1 mm."""
    return tuple(
        (f.feature_id, f.matched, tuple(np.round(np.asarray(f.p_w, dtype=float), 4).tolist()))
        for f in frame.estimate.features
    )


class MapOutput:
    """An estimate sink: the JSON map at most ``rate_hz`` times a second, and only when
    it changed."""

    name = "map"

    def __init__(self, put: Put, rate_hz: float,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._put = put
        self._period_s = 1.0 / rate_hz if rate_hz > 0 else float("inf")
        self._clock = clock
        self._next_s = 0.0
        self._last_signature: object = None
        self.published = 0

    def handle(self, frame: ProcessedFrame) -> None:
        now = self._clock()
        if now < self._next_s:
            return
        signature = _map_signature(frame)
        if signature == self._last_signature:
            return
        self._last_signature = signature
        self._next_s = now + self._period_s
        self._put(safe_json(map_message(frame.camera, frame.estimate, frame.seq)))
        self.published += 1

    def close(self) -> None:
        return None


def annotate(frame: ProcessedFrame) -> np.ndarray:
    """(H, W, 3) BGR drawing of a frame: the look of ``monoslam run --video``
    (:func:`monoslam.service.annotate.draw_image_annotations`, 3-sigma ellipses)."""
    image = cv2.cvtColor(frame.gray, cv2.COLOR_GRAY2BGR)
    draw_image_annotations(image, frame.estimate)
    return np.asarray(image)


class AnnotatedOutput:
    """An estimate sink: the annotated frame as JPEG, at most ``rate_hz`` times a second."""

    name = "annotated"

    def __init__(self, put: Put, rate_hz: float, jpeg_quality: int = 80,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._put = put
        self._period_s = 1.0 / rate_hz if rate_hz > 0 else float("inf")
        self._quality = jpeg_quality
        self._clock = clock
        self._next_s = 0.0

    def handle(self, frame: ProcessedFrame) -> None:
        now = self._clock()
        if now < self._next_s:
            return
        self._next_s = now + self._period_s
        self._put(encode_image(annotate(frame), "jpeg", self._quality))

    def close(self) -> None:
        return None
