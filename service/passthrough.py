"""A front end that does nothing: the identity pose for every frame. It measures the
service alone (transport, decoding, publishing) in ``monoslam bench service`` and
``monoslam serve --frontend none``; it is not a SLAM method."""

from __future__ import annotations

import numpy as np
from monoslam.filters.camera import CameraModel
from monoslam.filters.estimate import Estimate, TrackingState


class PassThroughFrontend:
    """Returns the identity pose (state ``initialising``) for every frame."""

    def __init__(self, camera: CameraModel) -> None:
        self.camera = camera

    def process(self, gray: np.ndarray, timestamp_s: float, frame_index: int) -> Estimate:
        return Estimate(
            timestamp=float(timestamp_s), frame_index=int(frame_index), T_w_c=np.eye(4),
            pose_cov_w=np.zeros((6, 6)), v_w=np.zeros(3), omega_c=np.zeros(3),
            state=TrackingState.INITIALISING,
        )

    def reset(self) -> None:
        return None
