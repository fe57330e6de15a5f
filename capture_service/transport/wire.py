"""Wire format v1: image pixels as the payload, a JSON attachment describing them."""

from __future__ import annotations

import json
import logging
import math
import re
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "CHECKED_COLOR",
    "FORMATS",
    "MAX_DEPTH_SCALE",
    "MAX_SIDE",
    "REQUIRED",
    "REQUIRED_DENOISED",
    "REQUIRED_Z16",
    "STAGES",
    "STREAMS",
    "WIRE_VERSION",
    "ImageMessage",
    "Rejections",
    "WireFormatError",
    "decode_attachment",
    "decode_image",
    "encode_image",
    "image_format",
]

WIRE_VERSION = 1

FORMATS: dict[str, tuple[np.dtype[Any], int]] = {
    "z16": (np.dtype("<u2"), 1),
    "y8": (np.dtype("u1"), 1),
    "rgb8": (np.dtype("u1"), 3),
}
# ir is rgb8 when the left imager runs in its colour mode (realsense-ros: infra_rgb)
STREAMS = {"depth": ("z16",), "ir": ("y8", "rgb8"), "color": ("rgb8",)}
STAGES = ("raw", "denoised", "truth")
MAX_SIDE = 16384  # pixels: anything larger is refused before a buffer is looked at
MAX_DEPTH_SCALE = 1.0  # metres per unit; the D415's is 0.001

_STR, _COUNT, _TIME = "a non-empty string", "an integer >= 0", "an integer time in ns >= 0"
# every key of the contract (docs/wire-format.md), with what it must be
REQUIRED: dict[str, str] = {
    "v": f"the wire version {WIRE_VERSION}",
    "rig": _STR,
    "camera": _STR,
    "serial": _STR,
    "stream": f"one of {', '.join(STREAMS)}",
    "stage": f"one of {', '.join(STAGES)}",
    "format": "a format its stream allows",
    "width": f"an integer in 1..{MAX_SIDE}",
    "height": f"an integer in 1..{MAX_SIDE}",
    "set": _COUNT,
    "frame": _COUNT,
    "t_device_ns": _TIME,
    "t_sync_ns": _TIME,
    "t_pub_ns": _TIME,
}
REQUIRED_Z16 = {"depth_scale": f"a number in (0, {MAX_DEPTH_SCALE:g}] (metres per unit)"}
REQUIRED_DENOISED = {"model": _STR, "t_denoise_ms": "a number >= 0"}
# the RGB camera's frames: the depth frame each was paired with, and how far from it (checked
# where present: they came after the stream was in the contract)
CHECKED_COLOR = {"depth_frame": _COUNT, "t_offset_ns": "an integer time in ns"}


class WireFormatError(ValueError):
    """A payload or attachment that does not follow wire format v1."""


@dataclass(frozen=True)
class ImageMessage:
    key: str
    image: npt.NDArray[Any]  # (H, W) or (H, W, 3)
    meta: dict[str, Any]  # the attachment
    t_recv_ns: int  # host wall clock at reception

    @property
    def latency_ms(self) -> float:
        """Publish-to-receive latency (host clocks must agree across machines)."""
        return (self.t_recv_ns - int(self.meta.get("t_pub_ns", self.t_recv_ns))) / 1e6

    @property
    def rgb(self) -> npt.NDArray[np.uint8]:
        """An rgb8 image `(H, W, 3)` (the RGB camera's, or the left imager's colour mode)."""
        if self.meta.get("format") != "rgb8":
            raise WireFormatError(f"{self.key}: not a colour image (format {self.meta.get('format')})")  # fmt: skip
        return self.image

    @property
    def depth_m(self) -> npt.NDArray[np.float32]:
        """A z16 image in metres (0 = invalid)."""
        if self.meta.get("format") != "z16":
            raise WireFormatError(
                f"{self.key}: not a depth image (format {self.meta.get('format')})"
            )
        return self.image.astype(np.float32) * np.float32(self.meta["depth_scale"])


def image_format(image: npt.NDArray[Any]) -> str:
    if image.dtype == np.uint16 and image.ndim == 2:
        return "z16"
    if image.dtype == np.uint8 and image.ndim == 2:
        return "y8"
    if image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3:
        return "rgb8"
    raise WireFormatError(
        f"no wire format for an image of dtype {image.dtype} and shape {image.shape}"
    )


def encode_image(image: npt.NDArray[Any], meta: dict[str, Any]) -> tuple[bytes, bytes]:
    """Pixels (row-major, little-endian, no padding) and the JSON attachment."""
    fmt = image_format(image)
    dtype, _ = FORMATS[fmt]
    head = {
        "v": WIRE_VERSION,
        "format": fmt,
        "width": int(image.shape[1]),
        "height": int(image.shape[0]),
    }
    head.update(meta)
    pixels = np.ascontiguousarray(image, dtype=dtype).tobytes()
    return pixels, json.dumps(head, separators=(",", ":")).encode()


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x: Any) -> bool:
    return (_is_int(x) or isinstance(x, float)) and math.isfinite(x)


def _valid(key: str, value: Any, meta: dict[str, Any]) -> bool:
    if key == "v":
        return _is_int(value) and value == WIRE_VERSION
    if key in ("rig", "camera", "serial", "model"):
        return isinstance(value, str) and bool(value)
    if key == "stream":
        return isinstance(value, str) and value in STREAMS
    if key == "stage":
        return isinstance(value, str) and value in STAGES
    if key == "format":
        return isinstance(value, str) and value in STREAMS.get(str(meta.get("stream")), ())
    if key in ("width", "height"):
        return _is_int(value) and 1 <= value <= MAX_SIDE
    if key in ("set", "frame", "t_device_ns", "t_sync_ns", "t_pub_ns", "depth_frame"):
        return _is_int(value) and value >= 0
    if key == "t_offset_ns":
        return _is_int(value)
    if key == "depth_scale":
        return _is_number(value) and 0 < value <= MAX_DEPTH_SCALE
    if key == "t_denoise_ms":
        return _is_number(value) and value >= 0
    return True


def decode_attachment(attachment: bytes | None) -> dict[str, Any]:
    """The attachment of a v1 image message, every key of the contract checked (presence,
    type, range, and that the format fits the stream); `WireFormatError` names what is wrong."""
    if attachment is None:
        raise WireFormatError("message has no attachment")
    try:
        meta = json.loads(attachment)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise WireFormatError(f"attachment is not JSON: {exc}") from None
    if not isinstance(meta, dict):
        raise WireFormatError("attachment is not a JSON object")
    if "v" in meta and meta["v"] != WIRE_VERSION:
        raise WireFormatError(f"wire format v{meta['v']!r} (this reader knows v{WIRE_VERSION})")
    required = dict(REQUIRED)
    if meta.get("format") == "z16":
        required |= REQUIRED_Z16
    if meta.get("stage") == "denoised":
        required |= REQUIRED_DENOISED
    if meta.get("stream") == "color":
        required |= {k: v for k, v in CHECKED_COLOR.items() if k in meta}
    missing = [k for k in required if k not in meta]
    if missing:
        raise WireFormatError(f"attachment lacks {', '.join(missing)}")
    for key, what in required.items():
        if not _valid(key, meta[key], meta):
            shown = repr(meta[key])
            shown = shown if len(shown) <= 40 else shown[:37] + "..."
            raise WireFormatError(f"attachment key {key!r} is {shown}; it must be {what}")
    return meta


def decode_image(payload: bytes, meta: dict[str, Any]) -> npt.NDArray[Any]:
    """The pixels of a v1 payload as a read-only array `(H, W)` or `(H, W, 3)`."""
    fmt = meta.get("format")
    if fmt not in FORMATS:
        raise WireFormatError(f"unknown pixel format {fmt!r}")
    dtype, channels = FORMATS[fmt]
    h, w = int(meta["height"]), int(meta["width"])
    if not (1 <= h <= MAX_SIDE and 1 <= w <= MAX_SIDE):
        raise WireFormatError(f"image size {w}x{h} is outside 1..{MAX_SIDE}")
    expected = h * w * channels * dtype.itemsize
    if len(payload) != expected:
        raise WireFormatError(f"payload is {len(payload)} bytes; {w}x{h} {fmt} needs {expected}")
    shape = (h, w) if channels == 1 else (h, w, channels)
    return np.frombuffer(payload, dtype=dtype).reshape(shape)


class Rejections:
    """What a consumer skipped: counts by key and in all, and one log line for the first
    message of each kind of fault (whatever its key), so a flood of garbage costs a few lines.

    Thread-safe; the tables are bounded (a flood on ever new keys cannot grow them).
    """

    MAX_KEYS = 256

    def __init__(self, logger: logging.Logger, consumer: str) -> None:
        self._log = logger
        self._consumer = consumer
        self._lock = threading.Lock()
        self.total = 0
        self.by_key: dict[str, int] = {}
        self._seen: set[str] = set()

    def add(self, key: str, reason: BaseException | str) -> None:
        text = str(reason)
        # the kind: the reason without its numbers and quoted values
        kind = re.sub(r"'[^']*'|\d+", "#", text)[:80]
        with self._lock:
            self.total += 1
            counted = (
                key if key in self.by_key or len(self.by_key) < self.MAX_KEYS else "(other keys)"
            )
            self.by_key[counted] = self.by_key.get(counted, 0) + 1
            first = kind not in self._seen and len(self._seen) < self.MAX_KEYS
            if first:
                self._seen.add(kind)
        if first:
            self._log.warning(
                "%s skipped a message on %s: %s (more like it are only counted)",
                self._consumer, key, text[:300],
            )  # fmt: skip

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.by_key)
