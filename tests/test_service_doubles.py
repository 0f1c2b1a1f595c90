"""Test doubles for the service tests (no tests here): a deterministic front end, frame makers."""

from __future__ import annotations

import threading
import time

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.filters.estimate import Estimate, FeatureReport, TrackingState
from monoslam.service.codecs import encode_image
from monoslam.service.frames import SAMPLE_MONOSLAM, RawSample
from monoslam.service.wire import FrameHeader, pack_header

CAMERA = CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5)


class FakeFrontend:
    """Moves 1 cm along x per second of timestamp; takes ``delay_s`` per frame; raises on
    frames whose first pixel is 255 (to exercise front-end errors)."""

    def __init__(self, camera: CameraModel, delay_s: float = 0.0) -> None:
        self.camera = camera
        self.delay_s = delay_s
        self.resets = 0
        self.n_relocalisations = 0  # as monoslam's Frontend counts them
        self.frames: list[int] = []
        self.lock = threading.Lock()

    def process(self, gray: np.ndarray, timestamp_s: float, frame_index: int) -> Estimate:
        assert gray.shape == (self.camera.height, self.camera.width)
        if gray[0, 0] == 255:
            raise ValueError("poisoned frame")
        if self.delay_s:
            time.sleep(self.delay_s)
        with self.lock:
            self.frames.append(frame_index)
        T = np.eye(4)
        T[0, 3] = 0.01 * timestamp_s
        feature = FeatureReport(feature_id=1, p_w=np.array([0.0, 0.0, 2.0]),
                                cov_p_w=np.eye(3) * 1e-4, parametrisation="xyz",
                                uv_predicted=np.array([30.0, 20.0]), S=np.eye(2),
                                uv_measured=np.array([30.5, 20.0]), matched=True)
        return Estimate(timestamp=timestamp_s, frame_index=frame_index, T_w_c=T,
                        pose_cov_w=np.eye(6) * 1e-6, v_w=np.array([0.01, 0, 0]),
                        omega_c=np.zeros(3), state=TrackingState.TRACKING,
                        features=(feature,))

    def reset(self) -> None:
        self.resets += 1


def frame_image(i: int, camera: CameraModel = CAMERA) -> np.ndarray:
    rng = np.random.default_rng(i)
    img = rng.integers(0, 200, (camera.height, camera.width), dtype=np.uint8)
    return img


def raw_sample(seq: int, stamp_s: float, *, camera: str = "cam0", encoding: str = "mono8",
               image: np.ndarray | None = None, payload: bytes | None = None,
               attachment: bytes | None = None, width: int | None = None,
               height: int | None = None) -> RawSample:
    img = frame_image(seq) if image is None else image
    data = encode_image(img, encoding) if payload is None else payload
    header = attachment if attachment is not None else pack_header(FrameHeader(
        seq=seq, stamp_ns=round(stamp_s * 1e9), width=width or img.shape[1],
        height=height or img.shape[0], encoding=encoding, camera=camera,
        sent_ns=time.time_ns()))
    return RawSample(camera, SAMPLE_MONOSLAM, data, header, time.monotonic_ns())


def wait_until(predicate, timeout_s: float = 5.0, step_s: float = 0.01) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step_s)
    return bool(predicate())
