"""The camera publisher of ``monoslam publish``: reads a :class:`FrameSource`, paces it,
encodes each frame and puts it on ``<prefix>/<camera>/image`` with the frame header in the
attachment (:mod:`monoslam.service.wire`), or as a ROS 2 ``sensor_msgs/msg/Image`` /
``CompressedImage`` CDR sample on an rmw_zenoh key. It also answers
``<prefix>/<camera>/calibration`` queries with its camera model when it knows one.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh
from monoslam.filters.camera import CameraModel

from .calibration import calibration_to_json
from .codecs import encode_image
from .config import ZenohSettings
from .keys import ROS2_COMPRESSED_TYPE, ROS2_IMAGE_TYPE, camera_key, ros2_key
from .ros2 import COMPRESSED_IMAGE, IMAGE, Ros2Codec, pack_rmw_attachment
from .session import link_summary, open_session
from .sources import FrameSource, SourceFrame, open_source
from .wire import FrameHeader, pack_header

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PublishOptions:
    """How frames are sent.

    Attributes:
        camera: camera name (the key chunk and the header field).
        key: image key; default ``<prefix>/<camera>/image``.
        encoding: mono8, bgr8, rgb8, jpeg or png.
        jpeg_quality: 1-100.
        rate_hz: fixed publishing rate; None publishes at the source's own rate (its
            timestamps), unless ``max_rate``.
        max_rate: publish as fast as possible.
        loop: start again at the end (timestamps keep increasing across passes).
        max_frames: stop after this many frames (None: the whole source / forever).
        ros2_topic: publish ROS 2 CDR on this topic instead of the monoslam key.
        ros2_domain: ROS_DOMAIN_ID of the rmw_zenoh key.
        key_prefix: first chunk(s) of the monoslam keys.
    """

    camera: str = "cam0"
    key: str | None = None
    encoding: str = "mono8"
    jpeg_quality: int = 90
    rate_hz: float | None = None
    max_rate: bool = False
    loop: bool = False
    max_frames: int | None = None
    ros2_topic: str | None = None
    ros2_domain: int = 0
    key_prefix: str = "monoslam"

    def __post_init__(self) -> None:
        if self.encoding not in ("mono8", "bgr8", "rgb8", "jpeg", "png"):
            raise ValueError(f"--encoding {self.encoding!r}: choose mono8, bgr8, rgb8, jpeg "
                             "or png")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"--jpeg-quality {self.jpeg_quality}: must be 1..100")
        if self.rate_hz is not None and not self.rate_hz > 0:
            raise ValueError(f"--rate {self.rate_hz}: must be > 0")
        if self.max_frames is not None and self.max_frames < 0:
            raise ValueError(f"--max-frames {self.max_frames}: must be >= 0")


class NoSubscriber(RuntimeError):
    """Nobody subscribed to the image key: within ``--wait-subscriber``, or while every
    frame was published (nothing was delivered)."""


@dataclass
class PublishStats:
    """What was sent: frames, bytes, wall time (s), and the frames put while a
    subscriber matched the key (the others went nowhere)."""

    frames: int = 0
    bytes: int = 0
    elapsed_s: float = 0.0
    frames_matched: int = 0

    @property
    def fps(self) -> float:
        return self.frames / self.elapsed_s if self.elapsed_s > 0 else 0.0


def paced_frames(source: FrameSource, options: PublishOptions, stop: threading.Event,
                 clock: Callable[[], float] = time.monotonic) -> Iterator[SourceFrame]:
    """The source's frames released at their publishing time (source rate from the
    timestamps, fixed rate, or at once; live sources as they come). With ``loop`` every
    pass is shifted so that timestamps keep increasing: the next pass starts one frame
    period after the previous pass's last frame. Ends on ``stop`` or ``max_frames``."""
    start_s: float | None = None
    first_stamp: float | None = None  # published stamp of the very first frame
    offset_s = 0.0
    sent = 0
    while not stop.is_set():
        raw_first: float | None = None
        raw_last: float | None = None
        period_s = 0.0
        for frame in source.frames():
            if stop.is_set() or (options.max_frames is not None and sent >= options.max_frames):
                return
            if raw_first is None:
                raw_first = frame.stamp_s
            if raw_last is not None:
                period_s = frame.stamp_s - raw_last
            raw_last = frame.stamp_s
            stamp = frame.stamp_s + offset_s
            now = clock()
            if start_s is None or first_stamp is None:
                start_s, first_stamp = now, stamp
            if not (options.max_rate or source.live):
                due = start_s + (sent / options.rate_hz if options.rate_hz
                                 else stamp - first_stamp)
                if due > now and stop.wait(due - now):
                    return
            sent += 1
            yield SourceFrame(stamp, frame.image)
        if not options.loop or raw_first is None or raw_last is None or source.live:
            return
        offset_s += raw_last - raw_first + max(period_s, 1e-3)


class CameraPublisher:
    """Publishes frames of one camera on a zenoh session (the caller owns the session)."""

    def __init__(self, session: zenoh.Session, options: PublishOptions,
                 camera_model: CameraModel | None = None) -> None:
        self._session = session
        self.options = options
        self._seq = 0
        self._ros2 = Ros2Codec()
        self._gid = os.urandom(16)
        self._declared: list[zenoh.Publisher | zenoh.Queryable[None]] = []
        if options.ros2_topic:
            compressed = options.encoding in ("jpeg", "png")
            type_name = ROS2_COMPRESSED_TYPE if compressed else ROS2_IMAGE_TYPE
            msgtype = COMPRESSED_IMAGE if compressed else IMAGE
            self.key = ros2_key(options.ros2_domain, options.ros2_topic, type_name,
                                self._ros2.type_hash(msgtype))
        else:
            self.key = options.key or camera_key(options.key_prefix, options.camera, "image")
        self._publisher = session.declare_publisher(
            self.key, congestion_control=zenoh.CongestionControl.DROP, express=True)
        self._declared.append(self._publisher)
        if camera_model is not None:
            reply = calibration_to_json(camera_model)
            calib_key = camera_key(options.key_prefix, options.camera, "calibration")

            def on_query(query: zenoh.Query) -> None:
                query.reply(calib_key, reply, encoding="application/json")

            self._declared.append(session.declare_queryable(calib_key, on_query))

    def publish(self, image: np.ndarray, stamp_s: float) -> int:
        """Encode and put one frame; returns the payload size in bytes."""
        o = self.options
        stamp_ns = round(stamp_s * 1e9)
        height, width = image.shape[:2]
        sent_ns = time.time_ns()
        if o.ros2_topic:
            if o.encoding in ("jpeg", "png"):
                data = encode_image(image, o.encoding, o.jpeg_quality)
                payload = self._ros2.encode_compressed(data, stamp_ns, o.camera, o.encoding)
            else:
                payload = self._ros2.encode_image(image, stamp_ns, o.camera, o.encoding)
            attachment = pack_rmw_attachment(self._seq, sent_ns, self._gid)
        else:
            payload = encode_image(image, o.encoding, o.jpeg_quality)
            attachment = pack_header(FrameHeader(
                seq=self._seq, stamp_ns=stamp_ns, width=width, height=height,
                encoding=o.encoding, camera=o.camera, sent_ns=sent_ns))
        self._publisher.put(payload, attachment=attachment)
        self._seq += 1
        return len(payload)

    def run(self, source: FrameSource, stop: threading.Event | None = None,
            on_frame: Callable[[int, SourceFrame], None] | None = None,
            warn_after_s: float = 5.0) -> PublishStats:
        """Publish the source until it ends, ``max_frames``, or ``stop``. While no
        subscriber matches, a warning is logged once after ``warn_after_s``."""
        stop = stop or threading.Event()
        stats = PublishStats()
        t0 = time.monotonic()
        warned = False
        for frame in paced_frames(source, self.options, stop):
            if self.has_subscriber():
                stats.frames_matched += 1
            elif not warned and not stats.frames_matched and (
                    time.monotonic() - t0 > warn_after_s):
                warned = True
                log.warning("no subscriber on %s after %.0f s (%s); still publishing",
                            self.key, warn_after_s, link_summary(self._session))
            stats.bytes += self.publish(frame.image, frame.stamp_s)
            stats.frames += 1
            if on_frame is not None:
                on_frame(stats.frames, frame)
        stats.elapsed_s = time.monotonic() - t0
        return stats

    def has_subscriber(self) -> bool:
        """True when a subscriber matches the image key. (``Publisher.matching_status``
        is a ``MatchingStatus`` object, always truthy: its ``matching`` field is the
        answer. Testing the object itself made the old wait return at once, and the
        frames sent before the service had subscribed were lost: the "first 0.5 s".)"""
        status: Any = self._publisher.matching_status  # the stubs say bool; it is not
        return bool(status.matching)

    def wait_for_subscriber(self, timeout_s: float, stop: threading.Event) -> bool:
        """Wait until some subscriber matches the image key (True) or the timeout.

        zenoh reports the match once the subscriber's declaration has reached this
        session, i.e. once its samples are routed to that subscriber: no pause after it
        is needed (``tests/test_service_publisher.py`` checks that frame 0 arrives)."""
        deadline = time.monotonic() + timeout_s
        while not stop.is_set() and time.monotonic() < deadline:
            if self.has_subscriber():
                return True
            stop.wait(0.005)
        return self.has_subscriber()

    def close(self) -> None:
        for entity in self._declared:
            entity.undeclare()
        self._declared.clear()


def publish(
    source_spec: str,
    options: PublishOptions,
    settings: ZenohSettings,
    stop: threading.Event,
    *,
    calibration: str | None = None,
    width: int | None = None,
    height: int | None = None,
    fps: float | None = None,
    wait_subscriber_s: float = 0.0,
) -> PublishStats:
    """``monoslam publish`` as a function: open the source and a session, publish.

    Raises:
        NoSubscriber: ``wait_subscriber_s`` > 0 and no subscriber matched within it
            (nothing is published), or frames were published but no subscriber matched
            while any of them was put (nothing was delivered).
    """
    color = options.encoding in ("bgr8", "rgb8")
    source = open_source(source_spec, camera_path=calibration, fps=fps, width=width,
                         height=height, color=color)
    render = getattr(source, "render", None)
    if callable(render):
        render()
    with open_session(settings) as session:
        publisher = CameraPublisher(session, options, source.camera)
        try:
            log.info("publishing %s on %s (%s)", source.name, publisher.key, options.encoding)
            if wait_subscriber_s > 0 and not publisher.wait_for_subscriber(
                    wait_subscriber_s, stop) and not stop.is_set():
                raise NoSubscriber(f"no subscriber on {publisher.key} within "
                                   f"{wait_subscriber_s:g} s ({link_summary(session)}); "
                                   "nothing published")
            stats = publisher.run(source, stop)
            if stats.frames and not stats.frames_matched:
                raise NoSubscriber(f"published {stats.frames} frames on {publisher.key} but "
                                   f"no subscriber ever matched it ({link_summary(session)})"
                                   ": nothing was delivered")
            return stats
        finally:
            publisher.close()
