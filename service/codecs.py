"""Image payload codecs: raw ``mono8`` / ``bgr8`` / ``rgb8`` rows, JPEG and PNG.

The front end consumes ``(H, W) uint8`` grey images; :func:`decode_gray` turns any accepted
payload into one and raises :class:`~monoslam.service.errors.InputError` with the reason
it was rejected. Compressed payloads are checked before OpenCV sees them: the declared
size is read from the JPEG SOF / PNG IHDR segment (so a small file declaring a huge image
is refused without allocating it) and a file without its end marker counts as truncated.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import DropReason, InputError

RAW_CHANNELS = {"mono8": 1, "bgr8": 3, "rgb8": 3}
COMPRESSED = ("jpeg", "png")
ENCODINGS = (*RAW_CHANNELS, *COMPRESSED)
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@dataclass(frozen=True)
class DecodeLimits:
    """Largest payload (bytes) and image (width*height pixels) accepted."""

    max_payload_bytes: int = 64 * 1024 * 1024
    max_image_pixels: int = 4096 * 4096


def encode_image(image: np.ndarray, encoding: str, jpeg_quality: int = 90) -> bytes:
    """Payload bytes of ``image`` ((H, W) grey or (H, W, 3) BGR uint8) in ``encoding``.
    Colour is converted to grey for ``mono8`` and grey replicated for ``bgr8``/``rgb8``."""
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"expected an (H, W) or (H, W, 3) uint8 image, got {image.shape} "
                         f"{image.dtype}")
    if encoding == "mono8":
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        return np.ascontiguousarray(gray).tobytes()
    if encoding in ("bgr8", "rgb8"):
        bgr = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        out = bgr if encoding == "bgr8" else bgr[:, :, ::-1]
        return np.ascontiguousarray(out).tobytes()
    if encoding == "jpeg":
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    elif encoding == "png":
        ok, buf = cv2.imencode(".png", image)
    else:
        raise ValueError(f"unknown encoding {encoding!r}; known {list(ENCODINGS)}")
    if not ok:
        raise ValueError(f"OpenCV could not encode a {image.shape} image as {encoding}")
    return bytes(buf.tobytes())


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) declared by the first SOF segment of a JPEG; InputError otherwise."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        raise InputError(DropReason.DECODE_FAILED, "not a JPEG (no SOI marker)")
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            raise InputError(DropReason.DECODE_FAILED, "JPEG marker expected")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            pos += 2
            continue
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if length < 2:
            raise InputError(DropReason.DECODE_FAILED, "JPEG segment length < 2")
        if marker in _JPEG_SOF:
            if pos + 9 > len(data):
                break
            height, width = struct.unpack_from(">HH", data, pos + 5)
            return int(width), int(height)
        pos += 2 + length
    raise InputError(DropReason.DECODE_FAILED, "JPEG without a frame header (truncated?)")


def png_size(data: bytes) -> tuple[int, int]:
    """(width, height) of a PNG's IHDR chunk; InputError otherwise."""
    if len(data) < 24 or data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR":
        raise InputError(DropReason.DECODE_FAILED, "not a PNG (no signature/IHDR)")
    width, height = struct.unpack_from(">II", data, 16)
    return int(width), int(height)


def _check_pixels(width: int, height: int, limits: DecodeLimits) -> None:
    if width * height > limits.max_image_pixels:
        raise InputError(
            DropReason.TOO_LARGE,
            f"declared image {width}x{height} above {limits.max_image_pixels} pixels",
        )


def decode_gray(
    payload: bytes, encoding: str, width: int, height: int, limits: DecodeLimits
) -> np.ndarray:
    """Decode a payload into an ``(height, width)`` uint8 grey image.

    Args:
        payload: the sample's bytes.
        encoding: one of :data:`ENCODINGS`.
        width, height: the size the header declares, pixels.
        limits: size limits.
    Raises:
        InputError: empty payload, unknown encoding, too large, size mismatch between the
            header and the payload, or a payload that does not decode (truncated, garbage).
    """
    if not payload:
        raise InputError(DropReason.EMPTY_PAYLOAD, "empty payload")
    if len(payload) > limits.max_payload_bytes:
        raise InputError(DropReason.TOO_LARGE,
                         f"payload of {len(payload)} bytes above {limits.max_payload_bytes}")
    if width <= 0 or height <= 0:
        raise InputError(DropReason.BAD_HEADER, f"declared size {width}x{height}")
    _check_pixels(width, height, limits)
    if encoding in RAW_CHANNELS:
        channels = RAW_CHANNELS[encoding]
        expected = width * height * channels
        if len(payload) != expected:
            raise InputError(
                DropReason.SIZE_MISMATCH,
                f"{encoding} {width}x{height} needs {expected} bytes, payload has {len(payload)}",
            )
        pixels = np.frombuffer(payload, dtype=np.uint8)
        if channels == 1:
            return pixels.reshape(height, width).copy()
        code = cv2.COLOR_BGR2GRAY if encoding == "bgr8" else cv2.COLOR_RGB2GRAY
        return np.asarray(cv2.cvtColor(pixels.reshape(height, width, 3), code))
    if encoding == "jpeg":
        declared = jpeg_size(payload)
        if not payload.rstrip(b"\x00").endswith(b"\xff\xd9"):
            raise InputError(DropReason.DECODE_FAILED, "JPEG without EOI marker (truncated)")
    elif encoding == "png":
        declared = png_size(payload)
        if payload[-8:-4] != b"IEND":
            raise InputError(DropReason.DECODE_FAILED, "PNG without IEND chunk (truncated)")
    else:
        raise InputError(DropReason.UNKNOWN_ENCODING, f"encoding {encoding!r}")
    _check_pixels(*declared, limits)
    if declared != (width, height):
        raise InputError(
            DropReason.SIZE_MISMATCH,
            f"header says {width}x{height}, {encoding} data is {declared[0]}x{declared[1]}",
        )
    gray = cv2.imdecode(np.frombuffer(payload, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
    if gray is None or gray.shape != (height, width):
        raise InputError(DropReason.DECODE_FAILED, f"{encoding} payload does not decode")
    return np.asarray(gray)
