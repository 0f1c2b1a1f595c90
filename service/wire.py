"""The frame header of ``<prefix>/<camera>/image`` samples (carried in the zenoh attachment).

Binary, little-endian, 40 bytes followed by the UTF-8 camera name::

    offset size type   field
    0      4    bytes  magic b"MSLF"
    4      1    u8     version (1)
    5      1    u8     encoding code (see ENCODING_CODES)
    6      2    u16    length of the camera name in bytes
    8      8    u64    sequence number (per publisher, starts at 0)
    16     8    i64    capture timestamp, ns (dataset or device clock)
    24     8    i64    publish wall-clock time, ns since the Unix epoch
    32     4    u32    width, pixels
    36     4    u32    height, pixels
    40     n    utf-8  camera name

The payload is the image: raw rows without padding for ``mono8`` (H*W bytes), ``bgr8`` /
``rgb8`` (H*W*3 bytes), or a complete JPEG / PNG file for ``jpeg`` / ``png``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from .errors import DropReason, InputError

MAGIC = b"MSLF"
VERSION = 1
ENCODING_CODES = {"mono8": 1, "bgr8": 2, "rgb8": 3, "jpeg": 4, "png": 5}
ENCODING_NAMES = {code: name for name, code in ENCODING_CODES.items()}
_FIXED = struct.Struct("<4sBBHQqqII")
HEADER_FIXED_BYTES = _FIXED.size
MAX_CAMERA_NAME_BYTES = 255


@dataclass(frozen=True)
class FrameHeader:
    """Metadata of one published frame (see the module docstring for the byte layout)."""

    seq: int
    stamp_ns: int
    width: int
    height: int
    encoding: str
    camera: str
    sent_ns: int = 0

    @property
    def stamp_s(self) -> float:
        return self.stamp_ns * 1e-9


def pack_header(header: FrameHeader) -> bytes:
    """The attachment bytes of ``header``; ValueError for values that do not fit."""
    if header.encoding not in ENCODING_CODES:
        raise ValueError(f"unknown encoding {header.encoding!r}; known {list(ENCODING_CODES)}")
    name = header.camera.encode("utf-8")
    if len(name) > MAX_CAMERA_NAME_BYTES:
        raise ValueError(f"camera name longer than {MAX_CAMERA_NAME_BYTES} bytes")
    try:
        fixed = _FIXED.pack(
            MAGIC, VERSION, ENCODING_CODES[header.encoding], len(name), header.seq,
            header.stamp_ns, header.sent_ns, header.width, header.height,
        )
    except struct.error as exc:
        raise ValueError(f"header field out of range: {exc}") from exc
    return fixed + name


def unpack_header(data: bytes | None) -> FrameHeader:
    """Parse an attachment; :class:`InputError` (``bad_header`` or ``unknown_encoding``)
    for anything that is not a version-1 header."""
    if not data:
        raise InputError(DropReason.BAD_HEADER, "no header attachment")
    if len(data) < HEADER_FIXED_BYTES:
        raise InputError(DropReason.BAD_HEADER, f"header of {len(data)} bytes is too short")
    magic, version, code, name_len, seq, stamp_ns, sent_ns, width, height = _FIXED.unpack_from(
        data
    )
    if magic != MAGIC:
        raise InputError(DropReason.BAD_HEADER, "bad magic")
    if version != VERSION:
        raise InputError(DropReason.BAD_HEADER, f"unsupported header version {version}")
    if len(data) != HEADER_FIXED_BYTES + name_len:
        raise InputError(
            DropReason.BAD_HEADER,
            f"header is {len(data)} bytes, camera name length says {HEADER_FIXED_BYTES + name_len}",
        )
    if code not in ENCODING_NAMES:
        raise InputError(DropReason.UNKNOWN_ENCODING, f"encoding code {code}")
    try:
        camera = data[HEADER_FIXED_BYTES:].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(DropReason.BAD_HEADER, "camera name is not UTF-8") from exc
    if width == 0 or height == 0:
        raise InputError(DropReason.BAD_HEADER, f"image size {width}x{height}")
    return FrameHeader(seq=seq, stamp_ns=stamp_ns, width=width, height=height,
                       encoding=ENCODING_NAMES[code], camera=camera, sent_ns=sent_ns)
