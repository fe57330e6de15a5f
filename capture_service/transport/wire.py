"""Wire format v1: image pixels as the payload, a JSON attachment describing them."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

WIRE_VERSION = 1

FORMATS: dict[str, tuple[np.dtype[Any], int]] = {
    "z16": (np.dtype("<u2"), 1),
    "y8": (np.dtype("u1"), 1),
    "rgb8": (np.dtype("u1"), 3),
}
REQUIRED = ("v", "rig", "camera", "stream", "stage", "format", "width", "height", "set", "frame")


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


def decode_attachment(attachment: bytes | None) -> dict[str, Any]:
    if attachment is None:
        raise WireFormatError("message has no attachment")
    try:
        meta = json.loads(attachment)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireFormatError(f"attachment is not JSON: {exc}") from None
    if not isinstance(meta, dict):
        raise WireFormatError("attachment is not a JSON object")
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise WireFormatError(f"attachment lacks {', '.join(missing)}")
    if meta["v"] != WIRE_VERSION:
        raise WireFormatError(f"wire format v{meta['v']} (this reader knows v{WIRE_VERSION})")
    return meta


def decode_image(payload: bytes, meta: dict[str, Any]) -> npt.NDArray[Any]:
    """The pixels of a v1 payload as a read-only array `(H, W)` or `(H, W, 3)`."""
    fmt = meta.get("format")
    if fmt not in FORMATS:
        raise WireFormatError(f"unknown pixel format {fmt!r}")
    dtype, channels = FORMATS[fmt]
    h, w = int(meta["height"]), int(meta["width"])
    expected = h * w * channels * dtype.itemsize
    if len(payload) != expected:
        raise WireFormatError(f"payload is {len(payload)} bytes; {w}x{h} {fmt} needs {expected}")
    shape = (h, w) if channels == 1 else (h, w, channels)
    return np.frombuffer(payload, dtype=dtype).reshape(shape)
