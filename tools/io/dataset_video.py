"""A video file read with OpenCV's VideoCapture: timestamps ``index / fps`` with the
container's frame rate (or ``fps`` when given; 30 Hz with a warning if neither), the camera
from ``camera.yaml`` beside the video (or ``camera_path``)."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import cv2
from monoslam.filters.camera import CameraModel
from monoslam.tools.io.dataset_base import (
    Dataset,
    DatasetError,
    RawFrame,
    ReadOptions,
    find_camera,
    no_camera_error,
)

log = logging.getLogger(__name__)

DEFAULT_FPS = 30.0


class VideoDataset(Dataset):
    """Frames of a video file; every pass re-opens the file."""

    format = "video"

    def __init__(self, path: Path, camera: CameraModel, options: ReadOptions) -> None:
        super().__init__(name=path.name, root=path, camera=camera, groundtruth=None,
                         options=options)
        capture = _open_capture(path)
        try:
            container_fps = float(capture.get(cv2.CAP_PROP_FPS))
            reported = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        finally:
            capture.release()
        self.reported_frames: int | None = reported if reported > 0 else None
        if options.fps is not None:
            self.fps = options.fps
        elif container_fps > 0:
            self.fps = container_fps
        else:
            self.fps = DEFAULT_FPS
            log.warning("%s: the container has no frame rate; assuming %g Hz", path, self.fps)

    def _listed_count(self) -> int | None:
        """The container's frame count (may be approximate for some codecs)."""
        return self.reported_frames

    def _raw_frames(self) -> Iterator[RawFrame]:
        capture = _open_capture(self.root)
        try:
            index = 0
            while True:
                ok, image = capture.read()
                if not ok:
                    break
                yield RawFrame(index, index / self.fps, f"{self.root}#{index}", image)
                index += 1
        finally:
            capture.release()
        if self.reported_frames is not None and index < self.reported_frames:
            log.warning("%s: decoded %d of the %d frames the container reports",
                        self.root, index, self.reported_frames)


def _open_capture(path: Path) -> cv2.VideoCapture:
    if not path.is_file():
        raise DatasetError(f"{path}: no such video file")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        capture.release()
        raise DatasetError(f"{path}: OpenCV cannot open it as a video")
    return capture


def open_video(path: Path, camera_path: str | Path | None, options: ReadOptions) -> VideoDataset:
    """Open a video file (see the module docstring)."""
    camera = find_camera(camera_path, [path.parent])
    if camera is None:
        raise no_camera_error(str(path), [path.parent])
    return VideoDataset(path, camera, options)
