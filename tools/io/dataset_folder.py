"""A plain folder of images: frames in natural name order (``2.png`` before ``10.png``),
timestamps ``index / fps``, the camera from ``camera.yaml`` in the folder or its parent.
A dataset folder holding a ``frames/`` (or ``images/``) subfolder and a ``camera.yaml``
is read the same way (the layout of ``../shared/data/handheld_desk``)."""

from __future__ import annotations

import logging
import re
from pathlib import Path

from monoslam.tools.io.dataset_base import (
    DatasetError,
    ImageListDataset,
    ReadOptions,
    find_camera,
    no_camera_error,
)

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = frozenset(
    {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp"}
)
FRAME_SUBFOLDERS = ("frames", "images")
DEFAULT_FPS = 30.0


def natural_key(name: str) -> tuple[tuple[int, int | str], ...]:
    """Sort key comparing runs of digits as numbers: ``img2`` < ``img10``."""
    return tuple((0, int(tok)) if tok.isdigit() else (1, tok)
                 for tok in re.split(r"(\d+)", name) if tok)


def list_images(folder: Path) -> list[Path]:
    """Image files directly in ``folder`` (by suffix), in natural name order."""
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(files, key=lambda p: natural_key(p.name))


def image_folder_of(path: Path) -> Path | None:
    """``path`` if it holds images, else its ``frames/`` or ``images/`` subfolder if that
    does, else None."""
    if list_images(path):
        return path
    for sub in FRAME_SUBFOLDERS:
        if (path / sub).is_dir() and list_images(path / sub):
            return path / sub
    return None


def open_image_folder(folder: Path, camera_path: str | Path | None,
                      options: ReadOptions) -> ImageListDataset:
    """Open a folder of images (see the module docstring). ``folder`` is the folder that
    holds the images; the dataset is named after the folder holding the camera file
    when that is the parent (``handheld_desk``, not ``frames``)."""
    files = list_images(folder)
    if not files:
        raise DatasetError(f"{folder}: no image files ({', '.join(sorted(IMAGE_SUFFIXES))})")
    fps = options.fps
    if fps is None:
        fps = DEFAULT_FPS
        log.warning("%s: no frame rate given (--fps); assuming %g Hz", folder, fps)
    search = [folder, folder.parent]
    camera = find_camera(camera_path, search)
    if camera is None:
        raise no_camera_error(str(folder), search)
    in_subfolder = folder.name in FRAME_SUBFOLDERS and not (folder / "camera.yaml").is_file()
    root = folder.parent if in_subfolder else folder
    return ImageListDataset(
        format_name="images", name=root.name, root=root, camera=camera, groundtruth=None,
        options=options, stamps_s=[i / fps for i in range(len(files))], files=files,
    )
