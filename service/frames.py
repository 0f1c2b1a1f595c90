"""The records that travel through a camera pipeline, and the front-end interface it drives.

    RawSample  --decode/validate-->  DecodedFrame  --front end-->  ProcessedFrame
    (zenoh callback thread)          (decoder thread)              (worker thread -> sinks)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.filters.estimate import Estimate

SAMPLE_MONOSLAM = "monoslam"
SAMPLE_ROS2_IMAGE = "ros2_image"
SAMPLE_ROS2_COMPRESSED = "ros2_compressed"


class FrontendLike(Protocol):
    """What the service needs from a front end (``monoslam.filters.frontend.Frontend``)."""

    def process(self, gray: np.ndarray, timestamp_s: float, frame_index: int) -> Estimate:
        """Run one frame: ``gray`` (H, W) uint8, capture time in seconds."""
        ...

    def reset(self) -> None:
        """Forget the map and the trajectory; start again from the next frame."""
        ...


FrontendFactory = Callable[[CameraModel], FrontendLike]
"""Builds one front end for a camera's calibration (one per camera name). A factory may
also have ``for_camera(camera, service_config) -> FrontendFactory`` for settings that
differ per camera (``EkfFrontendSpec``: the camera's keyframe map file); optional
front-end methods the pipeline uses when present: ``close()`` (when the front end is
replaced or the camera stops) and ``status_fields() -> dict`` (merged into the status)."""


def bind_camera(factory: FrontendFactory, camera: str, service: Any) -> FrontendFactory:
    """``factory.for_camera(camera, service)`` when the factory has per-camera settings,
    else ``factory`` (``service``: the ``ServiceConfig``)."""
    bind = getattr(factory, "for_camera", None)
    return bind(camera, service) if bind is not None else factory


@dataclass(frozen=True)
class RawSample:
    """A sample as received: bytes only, nothing decoded yet.

    Attributes:
        camera: camera name (from the key, or the ROS 2 input's configuration).
        kind: ``monoslam``, ``ros2_image`` or ``ros2_compressed``.
        payload: the sample payload.
        attachment: the zenoh attachment (monoslam header / rmw_zenoh attachment) or None.
        received_ns: ``time.monotonic_ns()`` when the callback saw it.
    """

    camera: str
    kind: str
    payload: bytes
    attachment: bytes | None
    received_ns: int


@dataclass(frozen=True)
class DecodedFrame:
    """A validated grey frame ready for the front end.

    Attributes:
        gray: (H, W) uint8, the calibration's size.
        seq: sequence number (header or rmw_zenoh attachment; else a local count).
        stamp_ns: capture timestamp, ns.
        sent_ns: publisher's wall clock at publish, ns since the epoch (0 if unknown).
        received_ns: monotonic ns at receipt.
        camera_model: the calibration it is processed with.
        epoch: stream epoch (changes when the stream restarted; the front end is reset).
    """

    camera: str
    gray: np.ndarray
    seq: int
    stamp_ns: int
    sent_ns: int
    received_ns: int
    camera_model: CameraModel
    epoch: int


@dataclass(frozen=True)
class ProcessedFrame:
    """The front end's result for one frame, handed to the publishers and sinks.

    Attributes:
        latency_ms: ``receive_to_start`` (sample received to front end start),
            ``frontend`` (its ``process`` call), ``total`` (received to result), ms.
        camera_model: the calibration the frame was processed with.
        optimised: the frame's optimised pose (a front end with a keyframe map), or None.
        run: which front-end run it belongs to: the number changes when the front end
            starts over (created, reset, restarted stream, after an error), i.e. when the
            map and the world frame are new.
    """

    camera: str
    seq: int
    sent_ns: int
    estimate: Estimate
    gray: np.ndarray
    latency_ms: dict[str, float] = field(default_factory=dict)
    camera_model: CameraModel | None = None
    run: int = 0
    optimised: Any = None  # backends/mapping/optimised.OptimisedPose, with a keyframe map
