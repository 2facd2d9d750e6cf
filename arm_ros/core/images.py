"""The one image decoder: sensor_msgs Image / CompressedImage -> RGB uint8 array.

Works on both rosbags-deserialised messages and rclpy messages (same field names), so the live
node and the annotator decode identically.
"""
from __future__ import annotations

import cv2
import numpy as np

from arm_ros.core.errors import ImageError

# encoding -> (channels, cv2 conversion to RGB or None when already RGB)
RAW_ENCODINGS: dict[str, tuple[int, int | None]] = {
    "rgb8": (3, None),
    "bgr8": (3, cv2.COLOR_BGR2RGB),
    "mono8": (1, cv2.COLOR_GRAY2RGB),
    "rgba8": (4, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, cv2.COLOR_BGRA2RGB),
}
COMPRESSED_FORMATS = ("jpeg", "png")


JPEG_START, JPEG_END = b"\xff\xd8", b"\xff\xd9"
PNG_START, PNG_END = b"\x89PNG\r\n\x1a\n", b"\x00\x00\x00\x00IEND\xaeB`\x82"  # signature, empty IEND chunk
TAIL_BYTES = 64  # how much of a frame's end is looked at for its end marker (past any zero padding)


def raw_problem(msg: object) -> tuple[str, str] | None:
    """(kind, text) of what makes a sensor_msgs/Image undecodable, or None: an encoding the decoder does
    not know ("image_encoding"), or a `step`, `height * step` and `data` that disagree ("image_geometry").
    Reads no pixel, so the live node's intake can afford it on every frame."""
    encoding = str(msg.encoding).lower()
    if encoding not in RAW_ENCODINGS:
        return "image_encoding", (f"unsupported Image encoding {msg.encoding!r} "
                                  f"(supported: {', '.join(RAW_ENCODINGS)})")
    channels = RAW_ENCODINGS[encoding][0]
    height, width, step, size = int(msg.height), int(msg.width), int(msg.step), len(memoryview(msg.data))
    if height == 0 or width == 0 or step < width * channels or size < height * step:
        return "image_geometry", f"Image {width}x{height} {encoding} step {step} does not match its {size} data bytes"
    return None


def compressed_problem(msg: object) -> tuple[str, str] | None:
    """(kind, text) of a sensor_msgs/CompressedImage that cannot be a whole JPEG or PNG, or None: a format
    other than jpeg/png or data without either signature ("compressed_format"), or data cut before its end
    marker, JPEG's EOI or PNG's IEND chunk ("compressed_truncated"). Looks at the first and last bytes only,
    without decoding; a frame that passes may still fail to decode (`decode_compressed` says so)."""
    fmt = str(msg.format).lower()
    if not any(f in fmt for f in COMPRESSED_FORMATS):
        return "compressed_format", f"unsupported CompressedImage format {msg.format!r} (supported: jpeg, png)"
    data = memoryview(msg.data).cast("B")
    head, tail = bytes(data[:8]), bytes(data[-TAIL_BYTES:]).rstrip(b"\x00")
    for start, end in ((JPEG_START, JPEG_END), (PNG_START, PNG_END)):
        if head.startswith(start):
            return None if tail.endswith(end) else (
                "compressed_truncated", f"CompressedImage ({msg.format}) of {len(data)} bytes is cut: no "
                f"{'JPEG end marker' if start == JPEG_START else 'PNG IEND chunk'} at its end")
        if start.startswith(head):
            return "compressed_truncated", f"CompressedImage ({msg.format}) of {len(data)} bytes is cut short"
    return "compressed_format", (f"CompressedImage ({msg.format}) data of {len(data)} bytes is neither JPEG "
                                 f"nor PNG (starts {head[:4].hex()})")


def decode_raw(msg: object) -> np.ndarray:
    """Decode a sensor_msgs/Image (rgb8, bgr8, mono8, rgba8, bgra8) honouring `step` padding."""
    problem = raw_problem(msg)
    if problem is not None:
        raise ImageError(problem[1])
    encoding = str(msg.encoding).lower()
    channels, conversion = RAW_ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    buf = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    img = buf[: height * step].reshape(height, step)[:, : width * channels].reshape(height, width, channels)
    if conversion is None:
        return np.ascontiguousarray(img)
    return cv2.cvtColor(img, conversion)


def decode_compressed(msg: object, size: tuple[int, int] | None = None) -> np.ndarray:
    """Decode a sensor_msgs/CompressedImage whose format names jpeg or png.

    With `size` (width, height), a JPEG is decoded at the largest 1/2, 1/4 or 1/8 scale that is
    still at least `size` (libjpeg's DCT scaling), which costs a fraction of a full decode: a
    640x480 frame for a 96x72 or 224x224 model decodes 3-6x faster, and the resize that follows
    averages the same pixels either way."""
    fmt = str(msg.format).lower()
    if not any(f in fmt for f in COMPRESSED_FORMATS):
        raise ImageError(f"unsupported CompressedImage format {msg.format!r} (supported: jpeg, png)")
    buf = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    flag = cv2.IMREAD_COLOR
    if size is not None and buf.size:
        flag = _reduced_flag(jpeg_size(buf), size)
    img = cv2.imdecode(buf, flag) if buf.size else None
    if img is None:
        raise ImageError(f"CompressedImage ({msg.format}) data of {buf.size} bytes does not decode")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


_REDUCED = {8: cv2.IMREAD_REDUCED_COLOR_8, 4: cv2.IMREAD_REDUCED_COLOR_4, 2: cv2.IMREAD_REDUCED_COLOR_2}
# JPEG start-of-frame markers (baseline, progressive, ...; not DHT C4, JPG C8, DAC CC)
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_size(buf: np.ndarray) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame header, without decoding; None if not a JPEG
    (a PNG) or the header is not where it should be (the full decoder then judges the data)."""
    data = buf[:65536].tobytes()  # the header is near the start; a frame can be megabytes
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _SOF:
            return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    return None


def _reduced_flag(source: tuple[int, int] | None, size: tuple[int, int]) -> int:
    """The imdecode flag of the largest DCT scale-down that keeps the frame at least `size`."""
    if source is None:
        return cv2.IMREAD_COLOR
    for factor, flag in _REDUCED.items():
        if source[0] // factor >= size[0] and source[1] // factor >= size[1]:
            return flag
    return cv2.IMREAD_COLOR


def decode_image(msg: object, size: tuple[int, int] | None = None) -> np.ndarray:
    """Decode either image message type to HxWx3 RGB; resize to `size` (width, height) if given."""
    img = decode_compressed(msg, size) if hasattr(msg, "format") else decode_raw(msg)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        img = cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)
    return img


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ImageError("JPEG encoding failed")
    return buf.tobytes()


def encode_png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ImageError("PNG encoding failed")
    return buf.tobytes()


def to_raw(rgb: np.ndarray, encoding: str) -> tuple[bytes, int]:
    """RGB array -> (data, step) in one of RAW_ENCODINGS, the inverse of decode_raw."""
    conversions = {
        "rgb8": None,
        "bgr8": cv2.COLOR_RGB2BGR,
        "mono8": cv2.COLOR_RGB2GRAY,
        "rgba8": cv2.COLOR_RGB2RGBA,
        "bgra8": cv2.COLOR_RGB2BGRA,
    }
    if encoding not in conversions:
        raise ImageError(f"unsupported Image encoding {encoding!r}")
    out = rgb if conversions[encoding] is None else cv2.cvtColor(rgb, conversions[encoding])
    out = np.ascontiguousarray(out)
    return out.tobytes(), out.shape[1] * (out.shape[2] if out.ndim == 3 else 1)
