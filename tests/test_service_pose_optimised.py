"""The optimised pose in the service: a front end with ``optimised_pose`` (a keyframe map)
gives every processed frame one, published on ``.../pose_optimised`` (JSON, and a ROS 2
PoseStamped beside the pose) with its source and keyframe age; a front end without one
publishes nothing there; a failing one never stops the camera."""

from __future__ import annotations

import json

import numpy as np
from monoslam.backends.mapping.optimised import (
    KeyframeUpdate,
    OptimisedPose,
    OptimisedPoseTracker,
)
from monoslam.filters.camera import CameraModel
from monoslam.filters.estimate import Estimate
from monoslam.filters.sim3 import Sim3
from monoslam.service.codecs import DecodeLimits
from monoslam.service.keys import camera_key
from monoslam.service.outputs import PoseOutput
from monoslam.service.pipeline import CameraPipeline
from test_service_doubles import CAMERA, FakeFrontend, raw_sample, wait_until

LIMITS = DecodeLimits(max_payload_bytes=1_000_000, max_image_pixels=1_000_000)
SHIFT = Sim3(1.0, np.eye(3), np.array([0.0, 0.5, 0.0]))  # the map: 0.5 m along y


class MappedFake(FakeFrontend):
    """The fake front end with a map whose keyframe (frame 2) is corrected by ``SHIFT``."""

    def __init__(self, camera: CameraModel, fail: bool = False) -> None:
        super().__init__(camera)
        self.tracker = OptimisedPoseTracker()
        self.fail = fail

    def optimised_pose(self, estimate: Estimate) -> OptimisedPose:
        if self.fail:
            raise RuntimeError("the map broke")
        if estimate.frame_index == 2:  # the map's answer about frame 2 comes with it
            self.tracker.give(KeyframeUpdate(2, 2, estimate.timestamp, SHIFT, 0, "local_ba"))
        return self.tracker.pose(estimate)


def _serve(fail: bool = False, with_map: bool = True) -> tuple[list[dict], list[bytes]]:
    poses: list[dict] = []
    ros2: list[bytes] = []
    output = PoseOutput(lambda _p: None, put_optimised=lambda p: poses.append(json.loads(p)),
                        ros2_put_optimised=lambda cdr, _a: ros2.append(cdr))
    factory = (lambda c: MappedFake(c, fail)) if with_map else FakeFrontend
    pipe = CameraPipeline("cam0", factory, limits=LIMITS, calibration=CAMERA,
                          result_handlers=[output])
    try:
        for i in range(5):
            pipe.submit(raw_sample(i, 1.0 + i))
            assert wait_until(lambda i=i: pipe.stats.snapshot()["frames_processed"] > i)
    finally:
        pipe.close()
    return poses, ros2


def test_every_frame_gets_its_optimised_pose_with_source_and_age() -> None:
    poses, ros2 = _serve()
    assert [p["seq"] for p in poses] == list(range(5))
    assert [p["source"] for p in poses] == ["ekf", "ekf", "local_ba", "local_ba", "local_ba"]
    assert poses[0]["keyframe_age_s"] is None
    assert [p["keyframe_age_s"] for p in poses[2:]] == [0.0, 1.0, 2.0]
    for p in poses:
        assert p["schema"] == "monoslam/pose_optimised/1" and p["valid"]
        # the fake EKF moves 1 cm per second along x; the map shifts it by 0.5 m along y
        x, y = 0.01 * p["stamp_s"], 0.5 if p["source"] == "local_ba" else 0.0
        assert np.allclose(p["position_w"], [x, y, 0.0])
    assert all(p["latency_ms"]["optimised"] >= 0.0 for p in poses)
    assert len(ros2) == 5


def test_no_map_no_stream_and_a_failing_map_is_only_logged() -> None:
    assert _serve(with_map=False) == ([], [])
    assert _serve(fail=True) == ([], [])  # the poses went on (the camera did not stop)


def test_the_key() -> None:
    assert camera_key("monoslam", "cam0", "pose_optimised") == "monoslam/cam0/pose_optimised"
