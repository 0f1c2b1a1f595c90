"""The live service node: zenoh subscriptions, publishers and queryables around one
:class:`~monoslam.service.pipeline.CameraPipeline` per camera name.

Keys are listed in :mod:`monoslam.service.keys` and README.md. The node is
``with ServiceNode(session, config, factory) as node: ...``; closing undeclares the
subscriptions first, then stops every pipeline after its current frame.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import zenoh
from monoslam.filters.camera import CameraModel
from monoslam.tools.io.trajectory import format_tum

from .calibration import calibration_from_json, load_calibration
from .codecs import DecodeLimits
from .config import ServiceConfig
from .frames import (
    SAMPLE_MONOSLAM,
    SAMPLE_ROS2_COMPRESSED,
    SAMPLE_ROS2_IMAGE,
    FrontendFactory,
    RawSample,
)
from .keys import (
    ROS2_COMPRESSED_TYPE,
    ROS2_IMAGE_TYPE,
    ROS2_POSE_TYPE,
    camera_from_key,
    camera_key,
    ros2_key,
)
from .messages import map_message, safe_json, to_json
from .outputs import AnnotatedPublisher, MapPublisher, PosePublisher
from .pipeline import CameraPipeline
from .ros2 import POSE_STAMPED, Ros2Codec
from .sinks import EstimateSink, QueuedSink
from .status import ThrottledLog

log = logging.getLogger(__name__)

SinkFactory = Callable[[str], EstimateSink]
"""camera name -> an estimate sink for that camera (e.g. the backend's keyframe consumer)."""


def _attachment_bytes(sample: zenoh.Sample) -> bytes | None:
    attachment = sample.attachment
    return attachment.to_bytes() if attachment is not None else None


def _matching_of(publisher: zenoh.Publisher) -> Callable[[], bool]:
    def matching() -> bool:
        return bool(publisher.matching_status)

    return matching


class ServiceNode:
    """Serves every configured camera (or any camera seen on ``<prefix>/*/image``).

    Args:
        session: an open zenoh session (the caller owns and closes it).
        config: the ``service:`` section.
        frontend_factory: builds one front end per camera calibration.
        effective_config: the text replied on ``<prefix>/<camera>/config``.
        sink_factories: extra estimate sinks per camera (the backend's place).
        calibrations: camera models by name; they take precedence over the config's
            calibration files and the publishers' calibration replies.
        calibration_timeout_s: how long to wait for a publisher's calibration reply.
    """

    def __init__(
        self,
        session: zenoh.Session,
        config: ServiceConfig,
        frontend_factory: FrontendFactory,
        *,
        effective_config: str = "",
        sink_factories: Sequence[SinkFactory] = (),
        calibrations: Mapping[str, CameraModel] | None = None,
        calibration_timeout_s: float = 1.0,
    ) -> None:
        self._session = session
        self._config = config
        self._factory = frontend_factory
        self._effective_config = effective_config
        self._sink_factories = list(sink_factories)
        self._calibration_timeout_s = calibration_timeout_s
        self._limits = DecodeLimits(config.max_payload_bytes, config.max_image_pixels)
        self._ros2 = Ros2Codec()
        self._warn = ThrottledLog(log, config.log_every_s)
        self._lock = threading.Lock()
        self._pipelines: dict[str, CameraPipeline] = {}
        self._publishers: list[zenoh.Publisher] = []
        self._declared: list[Any] = []
        self._stop = threading.Event()
        self._status_thread: threading.Thread | None = None
        self._calibrations: dict[str, CameraModel] = {}
        for entry in config.cameras:
            if entry.calibration:
                self._calibrations[entry.name] = load_calibration(entry.calibration)
        self._calibrations.update(calibrations or {})
        self._status_publishers: dict[str, zenoh.Publisher] = {}
        self.unknown_camera_samples = 0

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> ServiceNode:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Declare subscriptions and queryables; start the status timer."""
        prefix = self._config.key_prefix
        s = self._session
        for entry in self._config.cameras:
            self._pipeline(entry.name)
        image_keys = ([camera_key(prefix, c.name, "image") for c in self._config.cameras]
                      or [camera_key(prefix, "*", "image")])
        for key in image_keys:
            self._declared.append(s.declare_subscriber(key, self._on_image))
        for ros_input in self._config.ros2_inputs:
            for type_name, kind in ((ROS2_IMAGE_TYPE, SAMPLE_ROS2_IMAGE),
                                    (ROS2_COMPRESSED_TYPE, SAMPLE_ROS2_COMPRESSED)):
                key = ros2_key(self._config.ros2_domain, ros_input.topic, type_name, "*")
                self._declared.append(s.declare_subscriber(
                    key, self._ros2_callback(ros_input.camera, kind)))
        self._declared.append(s.declare_subscriber(camera_key(prefix, "*", "reset"),
                                                   self._on_reset_put))
        for topic in ("trajectory", "map", "config", "reset"):
            self._declared.append(s.declare_queryable(camera_key(prefix, "*", topic),
                                                      self._on_query))
        self._status_thread = threading.Thread(target=self._status_loop, name="status",
                                               daemon=True)
        self._status_thread.start()
        log.info("serving %s on %s/*/... (ROS 2 inputs: %s)",
                 [c.name for c in self._config.cameras] or "any camera", prefix,
                 [r.topic for r in self._config.ros2_inputs] or "none")

    def close(self) -> None:
        """Undeclare everything, then stop the pipelines and the status timer."""
        self._stop.set()
        for entity in self._declared:
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        self._declared.clear()
        with self._lock:
            pipelines = list(self._pipelines.values())
        for p in pipelines:
            p.close()
        if self._status_thread is not None:
            self._status_thread.join(5.0)
        for pub in self._publishers:
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()
        self._publishers.clear()

    # ------------------------------------------------------------------ pipelines
    @property
    def cameras(self) -> list[str]:
        with self._lock:
            return sorted(self._pipelines)

    def pipeline(self, camera: str) -> CameraPipeline | None:
        with self._lock:
            return self._pipelines.get(camera)

    def _declare(self, camera: str, topic: str, encoding: str,
                 express: bool = False) -> zenoh.Publisher:
        pub = self._session.declare_publisher(
            camera_key(self._config.key_prefix, camera, topic), encoding=encoding,
            congestion_control=zenoh.CongestionControl.DROP, express=express,
        )
        self._publishers.append(pub)
        return pub

    def _pipeline(self, camera: str) -> CameraPipeline | None:
        """The pipeline of ``camera``, created on first use (None when not served)."""
        with self._lock:
            existing = self._pipelines.get(camera)
            if existing is not None or self._stop.is_set():
                return existing  # a callback in flight during close() starts nothing new
            configured = {c.name for c in self._config.cameras}
            if configured and camera not in configured:
                return None
            if len(self._pipelines) >= self._config.max_cameras:
                return None
            cfg = self._config
            pose_pub = self._declare(camera, "pose", "application/json", express=True)
            ros2_put = None
            if cfg.publish_ros2_pose:
                ros_pub = self._session.declare_publisher(
                    ros2_key(cfg.ros2_domain, f"{cfg.key_prefix}/{camera}/pose",
                             ROS2_POSE_TYPE, self._ros2.type_hash(POSE_STAMPED)),
                    encoding="application/cdr", express=True)
                self._publishers.append(ros_pub)

                def ros2_put(cdr: bytes, attachment: bytes, pub: Any = ros_pub) -> None:
                    pub.put(cdr, attachment=attachment)

            sinks: list[EstimateSink] = []
            if cfg.map_rate_hz > 0:
                map_pub = self._declare(camera, "map", "application/json")
                sinks.append(MapPublisher(map_pub.put, cfg.map_rate_hz))
            if cfg.annotated_rate_hz > 0:
                ann_pub = self._declare(camera, "annotated", "image/jpeg")
                sinks.append(AnnotatedPublisher(ann_pub.put, cfg.annotated_rate_hz))
            all_sinks: list[EstimateSink] = [*sinks, *(f(camera) for f in self._sink_factories)]
            pipeline = CameraPipeline(
                camera, self._factory, limits=self._limits,
                calibration=self._calibrations.get(camera),
                calibration_provider=self._query_calibration,
                result_handlers=[PosePublisher(pose_pub.put, ros2_put, self._ros2,
                                               matching=_matching_of(pose_pub))],
                sinks=[QueuedSink(s, cfg.sink_queue_frames) for s in all_sinks],
                latency_window=cfg.latency_window,
                publisher_timeout_s=cfg.publisher_timeout_s,
                restart_backjump_s=cfg.restart_backjump_s,
                log_every_s=cfg.log_every_s,
                ros2_codec=self._ros2,
            )
            self._status_publishers[camera] = self._declare(camera, "status", "application/json")
            self._pipelines[camera] = pipeline
            log.info("camera %s: pipeline started", camera)
            return pipeline

    def _query_calibration(self, camera: str) -> CameraModel | None:
        key = camera_key(self._config.key_prefix, camera, "calibration")
        try:
            replies = self._session.get(key, timeout=self._calibration_timeout_s)
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    return calibration_from_json(reply.ok.payload.to_bytes())
                except ValueError as exc:
                    self._warn.warning("calibration", f"camera {camera}: bad calibration "
                                       f"reply: {exc}")
        except zenoh.ZError as exc:
            self._warn.warning("calibration", f"camera {camera}: calibration query: {exc}")
        self._warn.warning("no-calibration", f"camera {camera}: no calibration configured "
                           f"and none replied on {key}")
        return None

    # ------------------------------------------------------------------ callbacks
    def _unknown(self, camera: str) -> None:
        self.unknown_camera_samples += 1
        self._warn.warning("unknown-camera", f"ignoring frames of camera {camera!r} (not "
                           "configured or more than max_cameras)")

    def _on_image(self, sample: zenoh.Sample) -> None:
        received_ns = time.monotonic_ns()
        camera = camera_from_key(self._config.key_prefix, str(sample.key_expr), "image")
        if camera is None:
            return
        pipeline = self._pipeline(camera)
        if pipeline is None:
            self._unknown(camera)
            return
        pipeline.submit(RawSample(camera, SAMPLE_MONOSLAM, sample.payload.to_bytes(),
                                  _attachment_bytes(sample), received_ns))

    def _ros2_callback(self, camera: str, kind: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            received_ns = time.monotonic_ns()
            pipeline = self._pipeline(camera)
            if pipeline is None:
                self._unknown(camera)
                return
            pipeline.submit(RawSample(camera, kind, sample.payload.to_bytes(),
                                      _attachment_bytes(sample), received_ns))

        return on_sample

    def _on_reset_put(self, sample: zenoh.Sample) -> None:
        camera = camera_from_key(self._config.key_prefix, str(sample.key_expr), "reset")
        pipeline = self.pipeline(camera) if camera else None
        if pipeline is not None:
            log.info("camera %s: reset requested", camera)
            pipeline.request_reset()

    def _on_query(self, query: zenoh.Query) -> None:
        topic = str(query.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            pipelines = dict(self._pipelines)
        for camera, pipeline in pipelines.items():
            key = camera_key(self._config.key_prefix, camera, topic)
            if not query.key_expr.intersects(zenoh.KeyExpr(key)):
                continue
            if topic == "trajectory":
                query.reply(key, format_tum(pipeline.trajectory()), encoding="text/plain")
            elif topic == "config":
                query.reply(key, self._effective_config, encoding="text/yaml")
            elif topic == "map":
                latest = pipeline.latest()
                message = (map_message(camera, latest.estimate, latest.seq)
                           if latest is not None else {"camera": camera, "features": []})
                query.reply(key, safe_json(message), encoding="application/json")
            elif topic == "reset":
                pipeline.request_reset()
                log.info("camera %s: reset requested (query)", camera)
                query.reply(key, to_json({"camera": camera, "reset": True}),
                            encoding="application/json")

    # ------------------------------------------------------------------ status
    def _status_loop(self) -> None:
        while not self._stop.wait(self._config.status_period_s):
            self.publish_status()

    def publish_status(self) -> None:
        """Publish one status message per camera now."""
        with self._lock:
            items = [(c, p, self._status_publishers.get(c)) for c, p in self._pipelines.items()]
        for _camera, pipeline, pub in items:
            if pub is None:
                continue
            try:
                pub.put(safe_json(pipeline.status()))
            except zenoh.ZError as exc:
                self._warn.warning("status", f"status publish failed: {exc}")
