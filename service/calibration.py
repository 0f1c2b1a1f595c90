"""Camera calibrations for the service: from a YAML file, or the publisher's JSON reply."""

from __future__ import annotations

import json
from pathlib import Path

from monoslam.filters.camera import CameraModel
from monoslam.filters.configuration import ConfigError
from monoslam.tools.io.camera_io import load_camera


def load_calibration(path: str | Path) -> CameraModel:
    """A calibration file in any format :func:`monoslam.tools.io.camera_io.load_camera` reads
    (ConfigError naming the file on any problem)."""
    return load_camera(path)


def calibration_to_json(camera: CameraModel) -> bytes:
    """The ``<prefix>/<camera>/calibration`` reply: ``CameraModel.to_mapping()`` as JSON."""
    return json.dumps(camera.to_mapping()).encode("utf-8")


def calibration_from_json(data: bytes) -> CameraModel:
    """Parse a calibration reply; ConfigError (a ValueError) when malformed."""
    try:
        mapping = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"calibration reply is not JSON: {exc}") from exc
    if not isinstance(mapping, dict):
        raise ConfigError("calibration reply is not a JSON object")
    return CameraModel.from_mapping(mapping)
