"""What one camera's pipeline publishes, assembled from the configuration, independent of
where the pipeline runs.

The result handlers (pose) and sinks (map, annotated image, backend, user sinks) all send
through one ``put(topic, payload, attachment)`` callable. In the service process that
callable is the camera's zenoh publishers (:class:`monoslam.service.node.TopicPublishers`);
in a camera worker process it forwards the bytes to the parent, which publishes them
(:mod:`monoslam.service.workers`). No zenoh here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from .config import ServiceConfig
from .frames import ProcessedFrame
from .ingest import StartupBacklog
from .outputs import AnnotatedOutput, MapOutput, PoseOutput
from .ros2 import Ros2Codec
from .sinks import EstimateSink, QueuedSink

TopicPut = Callable[[str, bytes, bytes | None], None]
"""(topic, payload, attachment or None) -> None; topics as in :mod:`monoslam.service.keys`,
plus :data:`ROS2_POSE_TOPIC`."""

SinkFactory = Callable[[str], EstimateSink]
"""camera name -> an estimate sink for that camera (e.g. the backend's keyframe consumer)."""

ROS2_POSE_TOPIC = "ros2/pose"
"""Pseudo-topic of the geometry_msgs/PoseStamped CDR pose (an rmw_zenoh key)."""
ROS2_POSE_OPTIMISED_TOPIC = "ros2/pose_optimised"
"""The same for the optimised pose (``.../pose_optimised``)."""

ResultHandler = Callable[[ProcessedFrame], None]


@dataclass(frozen=True)
class OutputPlan:
    """Which outputs a camera has, from the configuration (what the service process must
    declare publishers for)."""

    map: bool
    annotated: bool
    ros2_pose: bool
    backend: bool

    @classmethod
    def of(cls, config: ServiceConfig, backend: Any = None) -> OutputPlan:
        return cls(map=config.map_rate_hz > 0, annotated=config.annotated_rate_hz > 0,
                   ros2_pose=config.publish_ros2_pose,
                   backend=backend is not None and getattr(backend, "kind", "none") != "none")


def camera_outputs(camera: str, config: ServiceConfig, put: TopicPut, *,
                   backend: Any = None, sink_factories: Sequence[SinkFactory] = (),
                   ros2_codec: Ros2Codec | None = None,
                   ) -> tuple[list[ResultHandler], list[QueuedSink]]:
    """The pose handler and the queued sinks of ``camera``.

    Args:
        backend: a ``monoslam.backends.smoother.config.BackendConfig`` or None.
        sink_factories: extra sinks (each called with the camera name).
    """
    plan = OutputPlan.of(config, backend)

    def topic_put(topic: str) -> Callable[[bytes], None]:
        def send(payload: bytes) -> None:
            put(topic, payload, None)

        return send

    def ros2_put(cdr: bytes, attachment: bytes) -> None:
        put(ROS2_POSE_TOPIC, cdr, attachment)

    def ros2_put_optimised(cdr: bytes, attachment: bytes) -> None:
        put(ROS2_POSE_OPTIMISED_TOPIC, cdr, attachment)

    handlers: list[ResultHandler] = [PoseOutput(
        topic_put("pose"), ros2_put if plan.ros2_pose else None,
        ros2_codec or Ros2Codec(config.ros2_distro), put_optimised=topic_put("pose_optimised"),
        ros2_put_optimised=ros2_put_optimised if plan.ros2_pose else None)]
    sinks: list[EstimateSink] = []
    if plan.map:
        sinks.append(MapOutput(topic_put("map"), config.map_rate_hz))
    if plan.annotated:
        sinks.append(AnnotatedOutput(topic_put("annotated"), config.annotated_rate_hz))
    if plan.backend:
        from .backend_link import BackendLink  # loads the backend only when asked for

        sinks.append(BackendLink(camera, backend, topic_put("backend/trajectory")))
    sinks.extend(f(camera) for f in sink_factories)
    return handlers, [QueuedSink(s, config.sink_queue_frames) for s in sinks]


def pipeline_settings(config: ServiceConfig) -> dict[str, Any]:
    """The :class:`~monoslam.service.pipeline.CameraPipeline` keyword arguments that come
    from the configuration."""
    return {"latency_window": config.latency_window,
            "publisher_timeout_s": config.publisher_timeout_s,
            "restart_backjump_s": config.restart_backjump_s,
            "max_timestamp_jump_s": config.max_timestamp_jump_s,
            "restart_confirm_frames": config.restart_confirm_frames,
            "log_every_s": config.log_every_s,
            "trajectory_max_poses": config.trajectory_max_poses,
            "frontend_queue_frames": config.frontend_queue_frames,
            "startup": startup_backlog(config)}


def startup_backlog(config: ServiceConfig) -> StartupBacklog:
    """The start-up backlog of a camera's frame slots (``service.startup_backlog_*``)."""
    return StartupBacklog(config.startup_backlog_frames, config.startup_backlog_s)
