"""Camera calibrations for the service: from a YAML file, or the publisher's JSON reply."""

from __future__ import annotations

import json
from pathlib import Path

import yaml
from monoslam.filters.camera import CameraModel
from monoslam.filters.configuration import ConfigError


def load_calibration(path: str | Path) -> CameraModel:
    """A ``camera.yaml`` (monoslam or OpenCV form) as a CameraModel; ConfigError names the
    file on any problem."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such calibration file")
    try:
        text = path.read_text()
        if text.startswith("%YAML"):  # OpenCV FileStorage header
            text = text.split("\n", 1)[1]
        data = yaml.safe_load(text.replace("!!opencv-matrix", ""))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of calibration keys")
    try:
        return CameraModel.from_mapping(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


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
