"""The messages in CDR (XCDR1, little-endian) after their encapsulation header: images (a
header and the pixels in one copy), camera info and TF, written by hand and checked byte for
byte against rosbags by the tests."""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from capture_service.frames import Intrinsics

__all__ = [
    "CDR_LE",
    "CdrWriter",
    "Transform",
    "camera_info_cdr",
    "distortion",
    "image_cdr",
    "quaternion",
    "tf_message_cdr",
]

log = logging.getLogger(__name__)


CDR_LE = b"\x00\x01\x00\x00"  # encapsulation: CDR, little-endian, no options


class CdrWriter:
    """A little-endian XCDR1 writer: every primitive aligned to its size, counted from the
    end of the encapsulation header (what Fast-CDR and rosbags do)."""

    def __init__(self) -> None:
        self.buf = bytearray(CDR_LE)

    def _align(self, n: int) -> None:
        pad = -(len(self.buf) - 4) % n
        if pad:
            self.buf += b"\x00" * pad

    def u8(self, v: int) -> None:
        self.buf.append(v)

    def u32(self, v: int) -> None:
        self._align(4)
        self.buf += struct.pack("<I", v)

    def i32(self, v: int) -> None:
        self._align(4)
        self.buf += struct.pack("<i", v)

    def f64s(self, values: Iterable[float]) -> None:
        vals = [float(v) for v in values]
        if vals:
            self._align(8)
            self.buf += struct.pack(f"<{len(vals)}d", *vals)

    def string(self, s: str) -> None:
        raw = s.encode()
        self.u32(len(raw) + 1)
        self.buf += raw + b"\x00"

    def header(self, stamp_ns: int, frame_id: str) -> None:
        """std_msgs/Header: builtin_interfaces/Time (int32 sec, uint32 nanosec), frame_id."""
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        self.i32(sec)
        self.u32(nanosec)
        self.string(frame_id)


def image_cdr(stamp_ns: int, frame_id: str, image: npt.NDArray[Any], encoding: str) -> bytes:
    """sensor_msgs/msg/Image for a (H, W) uint16 (16UC1) or uint8 (mono8) image, or a
    (H, W, 3) uint8 one (rgb8), with its encapsulation header. The pixels are copied once, straight into the message."""
    pixels = np.ascontiguousarray(image, dtype=image.dtype.newbyteorder("<"))
    height, width = pixels.shape[:2]
    cdr = CdrWriter()
    cdr.header(stamp_ns, frame_id)
    cdr.u32(height)
    cdr.u32(width)
    cdr.string(encoding)
    cdr.u8(0)  # is_bigendian
    cdr.u32(pixels.nbytes // height if height else 0)  # step: a row, no padding
    cdr.u32(pixels.nbytes)  # data: uint8[], its length then the bytes
    return b"".join((cdr.buf, pixels.data))


def distortion(intrinsics: Intrinsics) -> tuple[str, list[float]]:
    """The ROS distortion model and D for librealsense's model, as realsense-ros maps them:
    Kannala-Brandt to `equidistant` (4 coefficients), every other model to `plumb_bob`
    (k1, k2, p1, p2, k3: librealsense's Brown-Conrady order)."""
    coeffs = [float(c) for c in intrinsics.coeffs]
    if intrinsics.model == "kannala_brandt4":
        return "equidistant", (coeffs + [0.0] * 4)[:4]
    return "plumb_bob", (coeffs + [0.0] * 5)[:5]


def camera_info_cdr(stamp_ns: int, frame_id: str, intrinsics: Intrinsics) -> bytes:
    """sensor_msgs/msg/CameraInfo of a rectified stream (depth and IR of a D415 are):
    K from fx, fy, cx, cy; R identity; P = [K | 0]; no binning, no ROI."""
    k = intrinsics
    model, d = distortion(k)
    cdr = CdrWriter()
    cdr.header(stamp_ns, frame_id)
    cdr.u32(k.height)
    cdr.u32(k.width)
    cdr.string(model)
    cdr.u32(len(d))
    cdr.f64s(d)
    cdr.f64s([k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0])  # K
    cdr.f64s([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])  # R
    cdr.f64s([k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0])  # P
    cdr.u32(0)  # binning_x
    cdr.u32(0)  # binning_y
    for _ in range(4):  # roi: x_offset, y_offset, height, width
        cdr.u32(0)
    cdr.u8(0)  # roi.do_rectify
    return bytes(cdr.buf)


@dataclass(frozen=True)
class Transform:
    """One geometry_msgs/TransformStamped: the pose of `child` in `parent`."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # x, y, z, w


def quaternion(rotation: npt.NDArray[np.float64]) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a 3x3 rotation matrix, w >= 0 (Shepperd's method: stable near 180°)."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    arr = np.array(q) / np.linalg.norm(q)
    if arr[3] < 0:
        arr = -arr
    return (float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3]))


def tf_message_cdr(stamp_ns: int, transforms: list[Transform]) -> bytes:
    """tf2_msgs/msg/TFMessage: every transform with the same stamp."""
    cdr = CdrWriter()
    cdr.u32(len(transforms))
    for t in transforms:
        cdr.header(stamp_ns, t.parent)
        cdr.string(t.child)
        cdr.f64s(t.translation)
        cdr.f64s(t.rotation)
    return bytes(cdr.buf)
