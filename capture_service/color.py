"""Colour beside depth: registering the RGB camera's image to depth, and pairing its frames.

A D415's RGB camera has its own lens and sits about 15 mm beside the left imager (the depth
camera), so its pixels do not line up with depth; it is rolling shutter and is not triggered by
the rig's sync cable, so its frames do not line up in time either. `DepthToColor` registers a
colour image to a depth map with the camera's own intrinsics and depth-to-colour extrinsics
(what librealsense's `align` to depth does, without the lens distortion, which the mock does
not have and the D415's RGB camera keeps under a pixel or two). `ColorPairing` decides which
colour image goes with which depth frame: the one nearest in time, each colour image at most
once, never one further than a tolerance; what it paired and skipped is counted.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from capture_service.frames import Intrinsics
from capture_service.stats import percentile

__all__ = [
    "ColorPairing",
    "DepthToColor",
    "PairingStats",
]

U8 = npt.NDArray[np.uint8]


class DepthToColor:
    """Registers colour images to depth maps of one camera (fixed intrinsics and pose)."""

    def __init__(
        self,
        depth_intrinsics: Intrinsics,
        color_intrinsics: Intrinsics,
        T_color_depth: npt.NDArray[np.float64],
    ) -> None:
        d, self.color_intrinsics = depth_intrinsics, color_intrinsics
        self.shape = (d.height, d.width)
        u = (np.arange(d.width, dtype=np.float32) - d.cx) / d.fx
        v = (np.arange(d.height, dtype=np.float32) - d.cy) / d.fy
        R = T_color_depth[:3, :3].astype(np.float32)
        self.t = T_color_depth[:3, 3].astype(np.float32)
        # a depth pixel's ray in the colour camera's frame, per unit of depth: p_c = z * ray + t
        ray = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((1, 1), np.float32)), -1)
        self.rays = np.ascontiguousarray((ray @ R.T).transpose(2, 0, 1))  # (3, H, W)

    def align(self, depth: npt.NDArray[np.uint16], depth_scale: float, color: U8) -> U8:
        """The colour image `(h, w, 3)` registered to `depth` `(H, W)`: `(H, W, 3)`, pixel
        (u, v) the colour of the point behind depth pixel (u, v), bilinear; 0 where depth is
        invalid or the colour camera does not see the point."""
        if depth.shape != self.shape:
            raise ValueError(f"depth is {depth.shape}, the camera's depth mode {self.shape}")
        k = self.color_intrinsics
        if color.shape[:2] != (k.height, k.width):
            raise ValueError(
                f"colour is {color.shape[:2]}, the RGB camera's mode {(k.height, k.width)}"
            )
        z = depth.astype(np.float32) * np.float32(depth_scale)  # (H, W) metres
        x = z * self.rays[0] + self.t[0]
        y = z * self.rays[1] + self.t[1]
        zc = z * self.rays[2] + self.t[2]
        valid = (depth > 0) & (zc > 1e-6)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(valid, 1.0 / zc, 0.0).astype(np.float32)
        map_x = np.where(valid, x * inv * np.float32(k.fx) + np.float32(k.cx), -1.0)
        map_y = np.where(valid, y * inv * np.float32(k.fy) + np.float32(k.cy), -1.0)
        aligned = cv2.remap(
            color, map_x.astype(np.float32), map_y.astype(np.float32), cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0),
        )  # fmt: skip
        return np.asarray(aligned, dtype=np.uint8)


@dataclass
class PairingStats:
    paired: int = 0  # depth frames that got a colour image
    unpaired: int = 0  # depth frames that got none (none near enough, or it was used already)
    unused: int = 0  # colour images no depth frame was near enough to take


class ColorPairing:
    """Pairs one camera's colour images with its depth frames by time (host-aligned ns).

    Colour images are offered as they arrive (`offer`); each depth frame then takes the
    nearest within `max_offset_ns` (`take`), and each colour image goes to one depth frame at
    most. The offsets of the pairs (colour minus depth) are kept for the status: on a D415 the
    RGB camera is not triggered by the sync cable, so the offset is that camera's phase
    against the rig, drifting as its clock does.
    """

    def __init__(self, max_offset_ns: int, keep: int = 4, window: int = 300) -> None:
        self.max_offset_ns = max_offset_ns
        self._lock = threading.Lock()
        self._waiting: deque[tuple[int, object]] = deque(maxlen=keep)  # (t_global_ns, image)
        self.stats = PairingStats()
        self._offsets_ms: deque[float] = deque(maxlen=window)

    def offer(self, t_global_ns: int, item: object) -> None:
        with self._lock:
            if len(self._waiting) == self._waiting.maxlen:
                self.stats.unused += 1
            self._waiting.append((t_global_ns, item))

    def take(self, t_depth_ns: int) -> tuple[object, int] | None:
        """The colour image nearest to a depth frame's time and its offset (colour - depth,
        ns), or None when none is within `max_offset_ns`. Older images are let go."""
        with self._lock:
            best = None
            for i, (t, _) in enumerate(self._waiting):
                if best is None or abs(t - t_depth_ns) < abs(self._waiting[best][0] - t_depth_ns):
                    best = i
            if best is None or abs(self._waiting[best][0] - t_depth_ns) > self.max_offset_ns:
                self.stats.unpaired += 1
                # images well before this depth frame will never be nearer to a later one
                while self._waiting and self._waiting[0][0] < t_depth_ns - self.max_offset_ns:
                    self._waiting.popleft()
                    self.stats.unused += 1
                return None
            for _ in range(best):
                self._waiting.popleft()
                self.stats.unused += 1
            t, item = self._waiting.popleft()
            self.stats.paired += 1
            self._offsets_ms.append((t - t_depth_ns) / 1e6)
            return item, t - t_depth_ns

    def report(self) -> dict[str, float | int | None]:
        with self._lock:
            offsets = list(self._offsets_ms)
            s = self.stats
            return {
                "paired": s.paired,
                "unpaired": s.unpaired,
                "unused": s.unused,
                "offset_ms_p50": _round(percentile(offsets, 50)),
                "offset_ms_min": _round(min(offsets)) if offsets else None,
                "offset_ms_max": _round(max(offsets)) if offsets else None,
            }


def _round(x: float | None) -> float | None:
    return None if x is None else round(x, 3)
