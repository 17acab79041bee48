"""Values out of decoded ROS messages, whichever library decoded them.

Messages come from rosbags (dataclasses, numpy arrays, `stamp.sec/nanosec`), mcap-ros2-support
(slotted objects, lists, bytes) or mcap-ros1-support (genpy objects, tuples, bytes,
`stamp.secs/nsecs`); everything here reads fields by name and works with all three.
Failures raise `MessageFieldError` naming the field, for the caller to add file and topic.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
JOINT_STATE = "sensor_msgs/msg/JointState"
CAMERA_TYPES = (IMAGE, COMPRESSED_IMAGE)

# encoding -> (channels, conversion of the (H, W, C) pixels to RGB)
RAW_ENCODINGS = {
    "rgb8": (3, None),
    "bgr8": (3, cv2.COLOR_BGR2RGB),
    "rgba8": (4, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, cv2.COLOR_BGRA2RGB),
    "mono8": (1, cv2.COLOR_GRAY2RGB),
}


class MessageFieldError(ValueError):
    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"field {field!r}: {message}")


def normalize_msgtype(name: str) -> str:
    """'sensor_msgs/Image' (ROS1, MCAP ros1 schemas) -> 'sensor_msgs/msg/Image'."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def header_stamp_ns(msg: Any) -> int:
    header = getattr(msg, "header", None)
    if header is None:
        raise MessageFieldError("header.stamp", "the message has no header (use time: log for this topic)")
    stamp = header.stamp
    if hasattr(stamp, "nanosec"):
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return int(stamp.secs) * 1_000_000_000 + int(stamp.nsecs)  # genpy


def _field_names(msg: Any) -> list[str]:
    if dataclasses.is_dataclass(msg):
        names = [f.name for f in dataclasses.fields(msg)]
    else:
        names = list(getattr(msg, "__slots__", ()))
    return [n for n in names if not n.startswith("_")]  # rosbags' __msgtype__, genpy's _type


def get_field(msg: Any, path: str) -> Any:
    value = msg
    for part in path.split("."):
        if not hasattr(value, part) or part.startswith("_"):
            have = ", ".join(_field_names(value)) or "none"
            raise MessageFieldError(path, f"no field {part!r} (fields: {have})")
        value = getattr(value, part)
    return value


def numeric_vector(value: Any, path: str) -> tuple[np.ndarray, list[str]]:
    """A field as a float vector with a name per element: numbers and numeric arrays as they
    are, nested messages (Pose, Twist, Point, ...) flattened in definition order, headers skipped."""
    if isinstance(value, bool | int | float | np.number):
        return np.asarray([value], np.float64), [path]
    if isinstance(value, np.ndarray | list | tuple | bytes):
        array = np.frombuffer(value, np.uint8) if isinstance(value, bytes) else np.asarray(value)
        if array.dtype.kind not in "biuf":
            raise MessageFieldError(path, f"is not numeric (got {array.dtype})")
        array = array.astype(np.float64).reshape(-1)
        return array, [f"{path}.{i}" for i in range(len(array))]
    names = [n for n in _field_names(value) if n != "header"]
    if not names:
        raise MessageFieldError(path, f"is not numeric ({type(value).__name__})")
    parts = [numeric_vector(getattr(value, n), f"{path}.{n}" if path else n) for n in names]
    return np.concatenate([p[0] for p in parts]), [name for p in parts for name in p[1]]


class JointPicker:
    """Positions of named joints out of `sensor_msgs/JointState` messages, whatever order each
    message lists its joints in."""

    def __init__(self, joints: Sequence[str], field: str = "position"):
        self.joints = list(joints)
        self.field = field
        self._names: tuple[str, ...] | None = None
        self._index: np.ndarray | None = None

    def __call__(self, msg: Any) -> np.ndarray:
        names = tuple(msg.name)
        if names != self._names:
            missing = [j for j in self.joints if j not in names]
            if missing:
                raise MessageFieldError("name", f"joint {', '.join(missing)} not in the message (it has {', '.join(names) or 'no joints'})")
            self._names, self._index = names, np.asarray([names.index(j) for j in self.joints])
        values = np.asarray(getattr(msg, self.field), np.float64)
        if len(values) != len(names):
            raise MessageFieldError(self.field, f"has {len(values)} values for {len(names)} joint names")
        return values[self._index]


def image_rgb(msg: Any, msgtype: str) -> np.ndarray:
    """A camera message as an (H, W, 3) uint8 RGB array."""
    if msgtype == COMPRESSED_IMAGE:
        return _compressed_rgb(msg)
    return _raw_rgb(msg)


def _raw_rgb(msg: Any) -> np.ndarray:
    encoding = str(msg.encoding).lower()
    if encoding not in RAW_ENCODINGS:
        raise MessageFieldError("encoding", f"unsupported image encoding {msg.encoding!r} (supported: {', '.join(RAW_ENCODINGS)})")
    channels, conversion = RAW_ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if step < width * channels:
        raise MessageFieldError("step", f"{step} bytes per row is less than width {width} x {channels} channels")
    data = np.frombuffer(memoryview(msg.data), np.uint8) if not isinstance(msg.data, np.ndarray) else msg.data
    if data.size < height * step:
        raise MessageFieldError("data", f"{data.size} bytes, expected height {height} x step {step} = {height * step}")
    # Rows may be padded beyond width * channels: take each row's pixels, not the padding.
    pixels = data[: height * step].reshape(height, step)[:, : width * channels].reshape(height, width, channels)
    if conversion is None:
        return np.ascontiguousarray(pixels)
    return cv2.cvtColor(pixels if channels > 1 else pixels[..., 0], conversion)


def _compressed_rgb(msg: Any) -> np.ndarray:
    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt:
        raise MessageFieldError("format", f"depth images ({msg.format!r}) are not camera images")
    data = msg.data if isinstance(msg.data, np.ndarray) else np.frombuffer(memoryview(msg.data), np.uint8)
    # Decoded to BGR whatever the source (compressed_image_transport encodes bgr8 JPEG/PNG).
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if bgr is None:
        raise MessageFieldError("data", f"cannot decode the {msg.format!r} image ({data.size} bytes)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def resize_rgb(image: np.ndarray, height: int, width: int, mode: str = "stretch") -> np.ndarray:
    """Resize to (height, width): `stretch` ignores the aspect ratio, `crop` keeps it by cutting
    the longer side's centre, `pad` keeps it by adding black borders."""
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    if mode == "crop":
        scale = max(height / h, width / w)
        ch, cw = round(height / scale), round(width / scale)
        top, left = (h - ch) // 2, (w - cw) // 2
        return _resize(image[top : top + ch, left : left + cw], height, width)
    if mode == "pad":
        scale = min(height / h, width / w)
        nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
        out = np.zeros((height, width, 3), np.uint8)
        top, left = (height - nh) // 2, (width - nw) // 2
        out[top : top + nh, left : left + nw] = _resize(image, nh, nw)
        return out
    return _resize(image, height, width)


def _resize(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Antialiased downscaling: OpenCV's area average where the factors are whole numbers (its
    fast path); otherwise a box filter about one output pixel wide, then bilinear sampling,
    which is close to the area average at a fraction of INTER_AREA's cost at such factors."""
    h, w = image.shape[:2]
    fy, fx = h / height, w / width
    if fy < 1 or fx < 1:
        return cv2.resize(image, (width, height), interpolation=cv2.INTER_LINEAR)
    if fy.is_integer() and fx.is_integer():
        return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    kernel = (2 * int(fx / 2) + 1, 2 * int(fy / 2) + 1)  # odd: centred, no half-pixel shift
    smoothed = cv2.blur(image, kernel) if kernel != (1, 1) else image
    return cv2.resize(smoothed, (width, height), interpolation=cv2.INTER_LINEAR)
