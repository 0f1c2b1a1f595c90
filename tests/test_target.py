"""Start-up target: detection, orientation, pose by PnP against the rendered ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from monoslam.filters.configuration import ConfigError
from monoslam.filters.target import TargetSpec, detect_target
from monoslam.tools.io.synth import SynthOptions, generate


@pytest.fixture(scope="module")
def first_frame() -> tuple[np.ndarray, object, TargetSpec, np.ndarray]:
    seq = generate(SynthOptions(width=320, height=240, frames=2, seed=5, target=True))
    assert seq.target is not None
    return seq.render(0), seq.camera, TargetSpec.from_mapping(seq.target.to_mapping()), \
        seq.pose(0)


def test_pose_from_target_matches_ground_truth(first_frame) -> None:
    gray, camera, target, T_w_c_true = first_frame
    found = detect_target(gray, camera, target)
    assert found is not None
    T_w_c, _ = found
    assert np.linalg.norm(T_w_c[:3, 3] - T_w_c_true[:3, 3]) < 0.03
    R_err = T_w_c[:3, :3].T @ T_w_c_true[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.5


def test_grid_returned_reversed_is_put_back_in_order(first_frame, monkeypatch) -> None:
    """OpenCV may hand the grid back rotated by 180 degrees; the square colours fix it."""
    import cv2

    gray, camera, target, T_w_c_true = first_frame
    real = cv2.findChessboardCorners

    def reversed_grid(*args, **kwargs):
        ok, corners = real(*args, **kwargs)
        return ok, corners[::-1].copy()

    monkeypatch.setattr(cv2, "findChessboardCorners", reversed_grid)
    found = detect_target(gray, camera, target)
    assert found is not None
    assert np.linalg.norm(found[0][:3, 3] - T_w_c_true[:3, 3]) < 0.03


def test_no_target_in_a_blank_image(first_frame) -> None:
    _, camera, target, _ = first_frame
    assert detect_target(np.full((240, 320), 128, np.uint8), camera, target) is None


def test_bad_target_file_is_a_clear_error() -> None:
    with pytest.raises(ConfigError, match="inner corners"):
        TargetSpec.from_mapping({"pattern_size": [3, 2], "inner_corners_w": [[0, 0, 0]]})
    with pytest.raises(ConfigError, match="first_square"):
        TargetSpec.from_mapping({"pattern_size": [1, 1], "inner_corners_w": [[0, 0, 0]],
                                 "first_square": "grey"})
