"""Wire header, image codecs and ROS 2 CDR: round trips and every kind of bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from monoslam.service.codecs import DecodeLimits, decode_gray, encode_image, jpeg_size
from monoslam.service.errors import DropReason, InputError
from monoslam.service.ros2 import (
    COMPRESSED_IMAGE,
    IMAGE,
    Ros2Codec,
    pack_rmw_attachment,
    unpack_rmw_attachment,
)
from monoslam.service.wire import HEADER_FIXED_BYTES, FrameHeader, pack_header, unpack_header

LIMITS = DecodeLimits(max_payload_bytes=4 * 1024 * 1024, max_image_pixels=2000 * 2000)


@pytest.fixture
def gray(rng: np.random.Generator) -> np.ndarray:
    # smooth texture so that JPEG round trips stay close
    small = rng.integers(0, 255, (12, 16), dtype=np.uint8)
    return np.asarray(cv2.resize(small, (64, 48), interpolation=cv2.INTER_CUBIC))


def reason_of(fn, *args) -> DropReason:  # type: ignore[no-untyped-def]
    with pytest.raises(InputError) as info:
        fn(*args)
    return info.value.reason


# ---------------------------------------------------------------------------- header
def test_header_round_trip() -> None:
    h = FrameHeader(seq=7, stamp_ns=1_234_567_890_123, width=640, height=480,
                    encoding="jpeg", camera="cäm-0", sent_ns=42)
    data = pack_header(h)
    assert len(data) == HEADER_FIXED_BYTES + len("cäm-0".encode())
    assert unpack_header(data) == h
    assert unpack_header(data).stamp_s == pytest.approx(1234.567890123)


@pytest.mark.parametrize("data", [None, b"", b"MSLF", b"XXXX" + bytes(36)])
def test_header_garbage_is_bad_header(data: bytes | None) -> None:
    assert reason_of(unpack_header, data) == DropReason.BAD_HEADER


def test_header_name_length_mismatch_and_version() -> None:
    data = bytearray(pack_header(FrameHeader(1, 2, 3, 4, "mono8", "cam")))
    assert reason_of(unpack_header, bytes(data[:-1])) == DropReason.BAD_HEADER
    data[4] = 9
    assert reason_of(unpack_header, bytes(data)) == DropReason.BAD_HEADER


def test_header_unknown_encoding_code() -> None:
    data = bytearray(pack_header(FrameHeader(1, 2, 3, 4, "mono8", "cam")))
    data[5] = 200
    assert reason_of(unpack_header, bytes(data)) == DropReason.UNKNOWN_ENCODING


def test_pack_rejects_unknown_encoding_and_overflow() -> None:
    with pytest.raises(ValueError):
        pack_header(FrameHeader(1, 2, 3, 4, "yuv422", "cam"))
    with pytest.raises(ValueError):
        pack_header(FrameHeader(-1, 2, 3, 4, "mono8", "cam"))


# ---------------------------------------------------------------------------- codecs
@pytest.mark.parametrize("encoding", ["mono8", "bgr8", "rgb8", "png"])
def test_lossless_round_trip(gray: np.ndarray, encoding: str) -> None:
    payload = encode_image(gray, encoding)
    out = decode_gray(payload, encoding, gray.shape[1], gray.shape[0], LIMITS)
    assert out.shape == gray.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - gray.astype(int)).max() <= 1


def test_jpeg_round_trip_and_colour_to_grey(gray: np.ndarray) -> None:
    payload = encode_image(gray, "jpeg", 95)
    assert jpeg_size(payload) == (64, 48)
    out = decode_gray(payload, "jpeg", 64, 48, LIMITS)
    assert np.abs(out.astype(int) - gray.astype(int)).mean() < 3.0
    bgr = np.dstack([gray, gray, gray])
    assert np.array_equal(decode_gray(encode_image(bgr, "bgr8"), "bgr8", 64, 48, LIMITS), gray)


def test_empty_payload(gray: np.ndarray) -> None:
    assert reason_of(decode_gray, b"", "mono8", 64, 48, LIMITS) == DropReason.EMPTY_PAYLOAD


def test_random_bytes_as_jpeg_and_png(rng: np.random.Generator) -> None:
    junk = rng.integers(0, 256, 5000, dtype=np.uint8).tobytes()
    assert reason_of(decode_gray, junk, "jpeg", 64, 48, LIMITS) == DropReason.DECODE_FAILED
    assert reason_of(decode_gray, junk, "png", 64, 48, LIMITS) == DropReason.DECODE_FAILED


def test_truncated_jpeg_and_png(gray: np.ndarray) -> None:
    jpeg = encode_image(gray, "jpeg")
    for cut in (len(jpeg) // 2, len(jpeg) - 2, 10, 3):
        assert reason_of(decode_gray, jpeg[:cut], "jpeg", 64, 48, LIMITS) == \
            DropReason.DECODE_FAILED
    png = encode_image(gray, "png")
    assert reason_of(decode_gray, png[:-20], "png", 64, 48, LIMITS) == DropReason.DECODE_FAILED


def test_header_size_disagrees_with_payload(gray: np.ndarray) -> None:
    raw = encode_image(gray, "mono8")
    assert reason_of(decode_gray, raw, "mono8", 64, 47, LIMITS) == DropReason.SIZE_MISMATCH
    assert reason_of(decode_gray, raw[:-1], "mono8", 64, 48, LIMITS) == DropReason.SIZE_MISMATCH
    assert reason_of(decode_gray, raw, "bgr8", 64, 48, LIMITS) == DropReason.SIZE_MISMATCH
    jpeg = encode_image(gray, "jpeg")
    assert reason_of(decode_gray, jpeg, "jpeg", 32, 48, LIMITS) == DropReason.SIZE_MISMATCH


def test_unknown_encoding(gray: np.ndarray) -> None:
    assert reason_of(decode_gray, b"abc", "yuyv", 64, 48, LIMITS) == DropReason.UNKNOWN_ENCODING
    with pytest.raises(ValueError):
        encode_image(gray, "yuyv")


def test_declared_size_above_limit(gray: np.ndarray) -> None:
    tight = DecodeLimits(max_payload_bytes=1000, max_image_pixels=100)
    raw = encode_image(gray, "mono8")
    assert reason_of(decode_gray, raw, "mono8", 64, 48, tight) == DropReason.TOO_LARGE
    assert reason_of(decode_gray, b"x", "mono8", 100_000, 100_000, LIMITS) == \
        DropReason.TOO_LARGE
    # a small JPEG whose frame header claims 60000 x 60000 is refused before decoding
    jpeg = bytearray(encode_image(gray, "jpeg"))
    sof = next(i for i in range(len(jpeg) - 1) if jpeg[i] == 0xFF and jpeg[i + 1] == 0xC0)
    jpeg[sof + 5: sof + 9] = (60000).to_bytes(2, "big") * 2
    assert reason_of(decode_gray, bytes(jpeg), "jpeg", 64, 48, LIMITS) == DropReason.TOO_LARGE


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(max_size=4096),
       encoding=st.sampled_from(["mono8", "bgr8", "rgb8", "jpeg", "png", "nv12"]),
       width=st.integers(-5, 5000), height=st.integers(-5, 5000))
def test_decoder_never_raises_anything_but_input_error(
    payload: bytes, encoding: str, width: int, height: int
) -> None:
    try:
        out = decode_gray(payload, encoding, width, height, LIMITS)
    except InputError as exc:
        assert isinstance(exc.reason, DropReason)
    else:
        assert out.shape == (height, width) and out.dtype == np.uint8


@settings(max_examples=200, deadline=None)
@given(attachment=st.one_of(st.none(), st.binary(max_size=80)))
def test_header_parser_never_raises_anything_but_input_error(attachment: bytes | None) -> None:
    try:
        h = unpack_header(attachment)
    except InputError as exc:
        assert exc.reason in (DropReason.BAD_HEADER, DropReason.UNKNOWN_ENCODING)
    else:
        assert h.width > 0 and h.height > 0


@settings(max_examples=150, deadline=None)
@given(payload=st.binary(max_size=2048), compressed=st.booleans())
def test_ros2_decoder_never_raises_anything_but_input_error(payload: bytes,
                                                           compressed: bool) -> None:
    codec = _CODEC
    try:
        codec.decode_image(payload, COMPRESSED_IMAGE if compressed else IMAGE, LIMITS)
    except InputError as exc:
        assert isinstance(exc.reason, DropReason)


_CODEC = Ros2Codec()


# ---------------------------------------------------------------------------- ROS 2
@pytest.mark.parametrize("encoding", ["mono8", "rgb8", "bgr8"])
def test_ros2_image_round_trip(gray: np.ndarray, encoding: str) -> None:
    cdr = _CODEC.encode_image(gray, 1_700_000_000_123_456_789, "cam0", encoding)
    frame = _CODEC.decode_image(cdr, IMAGE, LIMITS)
    assert frame.stamp_ns == 1_700_000_000_123_456_789
    assert frame.frame_id == "cam0" and frame.encoding == encoding
    assert np.abs(frame.gray.astype(int) - gray.astype(int)).max() <= 1


def test_ros2_compressed_round_trip(gray: np.ndarray) -> None:
    for fmt in ("jpeg", "png"):
        cdr = _CODEC.encode_compressed(encode_image(gray, fmt), 5, "cam0", fmt)
        frame = _CODEC.decode_image(cdr, COMPRESSED_IMAGE, LIMITS)
        assert frame.encoding == fmt and frame.gray.shape == gray.shape


def test_ros2_bad_inputs(gray: np.ndarray) -> None:
    cdr = _CODEC.encode_image(gray, 5, "cam0", "mono8")
    assert reason_of(_CODEC.decode_image, cdr[: len(cdr) // 2], IMAGE, LIMITS) == \
        DropReason.DECODE_FAILED
    assert reason_of(_CODEC.decode_image, b"", IMAGE, LIMITS) == DropReason.EMPTY_PAYLOAD
    odd = _CODEC.encode_image(np.zeros((4, 4, 3), np.uint8), 5, "c", "bgr8").replace(
        b"bgr8", b"yuv4")
    assert reason_of(_CODEC.decode_image, odd, IMAGE, LIMITS) == DropReason.UNKNOWN_ENCODING
    text = _CODEC.encode_compressed(b"not an image", 5, "cam0", "jpeg")
    assert reason_of(_CODEC.decode_image, text, COMPRESSED_IMAGE, LIMITS) == \
        DropReason.UNKNOWN_ENCODING


def test_ros2_padded_rows(gray: np.ndarray) -> None:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    padded = np.zeros((48, 70), np.uint8)
    padded[:, :64] = gray
    msg = T[IMAGE](header=T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="c"),
        height=48, width=64, encoding="mono8", is_bigendian=0, step=70,
        data=padded.ravel())
    frame = _CODEC.decode_image(bytes(store.serialize_cdr(msg, IMAGE)), IMAGE, LIMITS)
    assert np.array_equal(frame.gray, gray)
    assert frame.stamp_ns == 1_000_000_002


def test_rmw_attachment_layout() -> None:
    data = pack_rmw_attachment(3, 99, bytes(range(16)))
    assert len(data) == 33 and data[16] == 16
    assert unpack_rmw_attachment(data) == (3, 99)
    assert unpack_rmw_attachment(b"junk") is None
    assert unpack_rmw_attachment(None) is None


def test_pose_stamped_quaternion_order() -> None:
    q_wxyz = np.array([0.9, 0.1, -0.3, 0.3])
    q_wxyz /= np.linalg.norm(q_wxyz)
    cdr = _CODEC.encode_pose_stamped(10, "world", np.array([1.0, 2.0, 3.0]), q_wxyz)
    msg = _CODEC.decode_pose_stamped(cdr)
    o = msg.pose.orientation
    assert [o.w, o.x, o.y, o.z] == pytest.approx(q_wxyz.tolist())
    assert msg.pose.position.z == 3.0
