"""Start-up from a known planar target (Davison's MonoSLAM starts from four known features).

A chessboard of known geometry is detected in the first frames; its inner corners give the
camera pose by PnP in the target's (world) frame, so the map starts with metric scale, and
a few of those corners enter the filter as known XYZ features with a small covariance.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .camera import CameraModel
from .configuration import ConfigError
from .geometry import invert_pose


@dataclass(frozen=True)
class TargetSpec:
    """A chessboard target.

    Attributes:
        pattern_size: (cols, rows) of inner corners, as cv2.findChessboardCorners takes.
        inner_corners_w: (cols*rows, 3) inner corners in the world frame, metres, in the
            row-major order cv2.findChessboardCorners returns them.
    """

    pattern_size: tuple[int, int]
    inner_corners_w: np.ndarray
    first_square_black: bool = True

    def __post_init__(self) -> None:
        cols, rows = self.pattern_size
        if self.inner_corners_w.shape != (cols * rows, 3):
            raise ConfigError(
                f"target: {cols}x{rows} pattern needs {cols * rows} inner corners, got "
                f"{self.inner_corners_w.shape}"
            )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> TargetSpec:
        """Parse a ``target.yaml`` written by ``monoslam synth --target``."""
        try:
            size = tuple(int(v) for v in data["pattern_size"])
            corners = np.asarray(data["inner_corners_w"], dtype=np.float64).reshape(-1, 3)
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"target: cannot read pattern_size/inner_corners_w: {exc}") from exc
        if len(size) != 2:
            raise ConfigError("target.pattern_size: expected [cols, rows]")
        first = str(data.get("first_square", "black")).lower()
        if first not in ("black", "white"):
            raise ConfigError(f"target.first_square: {first!r} is not black or white")
        return cls((size[0], size[1]), corners, first == "black")

    def key_corner_indices(self) -> list[int]:
        """Indices of the four extreme inner corners (the known features)."""
        cols, rows = self.pattern_size
        return [0, cols - 1, (rows - 1) * cols, rows * cols - 1]


def detect_target(
    gray: np.ndarray, camera: CameraModel, target: TargetSpec
) -> tuple[np.ndarray, np.ndarray] | None:
    """Find the chessboard and the camera pose.

    Args:
        gray: (H, W) uint8 image.
    Returns:
        (T_w_c (4, 4), corners_px (cols*rows, 2)) or None when the target is not found.
    """
    found, corners = cv2.findChessboardCorners(
        gray, target.pattern_size,
        flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE,
    )
    if not found:
        return None
    corners = cv2.cornerSubPix(
        gray, corners, (5, 5), (-1, -1),
        (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.01),
    )
    corners_px = corners.reshape(-1, 2).astype(np.float64)
    if _first_square_is_black(gray, corners_px, target.pattern_size) != (
        target.first_square_black
    ):
        # OpenCV may return the grid rotated by 180 degrees: the square colours tell.
        corners_px = corners_px[::-1].copy()
    # Undistort to ideal pixels ourselves so that every distortion model works with PnP.
    # (Ideal pixels, not normalised coordinates: solvePnP's convergence tests are in
    # pixel-sized units and stop far too early on normalised ones.)
    rays, _ = camera.unproject(corners_px)
    ideal_px = rays @ camera.K.T
    ok, rvec, tvec = cv2.solvePnP(
        target.inner_corners_w.astype(np.float64), ideal_px[:, :2].astype(np.float64),
        camera.K, None, flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok:
        return None
    R_c_w, _ = cv2.Rodrigues(rvec)
    T_c_w = np.eye(4)
    T_c_w[:3, :3] = R_c_w
    T_c_w[:3, 3] = tvec.ravel()
    return invert_pose(T_c_w), corners_px


def _first_square_is_black(
    gray: np.ndarray, corners_px: np.ndarray, pattern_size: tuple[int, int]
) -> bool:
    """Is the board square diagonally outside inner corner 0 darker than its neighbour
    along the first row (the two always differ in colour)?"""
    cols = pattern_size[0]
    c0, c1, c_down = corners_px[0], corners_px[1], corners_px[cols]
    outside = c0 + 0.5 * (c0 - c1) + 0.5 * (c0 - c_down)  # diagonal square: the first one
    beside = c0 + 0.5 * (c1 - c0) + 0.5 * (c0 - c_down)  # next square in the outer row
    h, w = gray.shape

    def grey(p: np.ndarray) -> float:
        u = int(np.clip(round(p[0]), 0, w - 1))
        v = int(np.clip(round(p[1]), 0, h - 1))
        return float(gray[v, u])

    return grey(outside) < grey(beside)
