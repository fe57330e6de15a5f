"""Classical depth denoisers behind the same interface as the network, for comparison and as
CPU fallbacks."""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from capture_service.frames import check_z16

__all__ = ["BilateralDenoiser", "MedianDenoiser", "masked_median"]


class BilateralDenoiser:
    """OpenCV's bilateral filter on depth in metres, with holes kept out of it.

    A plain bilateral filter would smear the zeros of invalid pixels into their neighbours, so
    holes are first filled with the mean of the valid pixels around them (a normalised box
    filter), filtered, and emptied again: output is zero exactly where input is zero.
    """

    def __init__(self, diameter: int = 5, sigma_depth_m: float = 0.05, sigma_space_px: float = 3.0) -> None:  # fmt: skip
        self.diameter = diameter
        self.sigma_depth_m = sigma_depth_m
        self.sigma_space_px = sigma_space_px
        self.model_id = f"bilateral-d{diameter}-{sigma_depth_m:g}m-{sigma_space_px:g}px"
        self.providers = ["opencv"]

    def denoise(
        self, depth: npt.NDArray[np.uint16], depth_scale: float, camera: str = ""
    ) -> npt.NDArray[np.uint16]:
        check_z16(depth)
        metres = depth.astype(np.float32) * np.float32(depth_scale)
        valid = (depth > 0).astype(np.float32)
        k = (self.diameter, self.diameter)
        local_sum = cv2.blur(metres, k)
        local_count = cv2.blur(valid, k)
        filled = np.where(valid > 0, metres, local_sum / np.maximum(local_count, 1e-6))
        out = cv2.bilateralFilter(filled, self.diameter, self.sigma_depth_m, self.sigma_space_px)
        units = np.clip(np.rint(out / np.float32(depth_scale)), 1, 65535).astype(np.uint16)
        units[depth == 0] = 0
        return units


def masked_median(depth: npt.NDArray[np.uint16], size: int) -> npt.NDArray[np.uint16]:
    """The median of each valid pixel's valid neighbours in a `size` x `size` window (the
    mean of the middle two of an even count), zero where `depth` is: holes neither spread
    nor take part, unlike `cv2.medianBlur`. `(H, W)` -> `(H, W)`, any z16 units."""
    check_z16(depth)
    if size not in (3, 5, 7):
        raise ValueError(f"median window {size} not supported; use 3, 5 or 7")
    r = size // 2
    h, w = depth.shape
    z = np.where(depth > 0, depth.astype(np.float32), np.float32(np.inf))
    padded = np.pad(z, r, constant_values=np.inf)
    stack = np.stack([padded[dy : dy + h, dx : dx + w] for dy in range(size) for dx in range(size)])  # fmt: skip
    stack.sort(axis=0)  # (size^2, H, W), holes last
    count = np.isfinite(stack).sum(0)
    low = np.take_along_axis(stack, np.maximum(count - 1, 0)[None] // 2, 0)[0]
    high = np.take_along_axis(stack, (count // 2)[None].clip(max=size * size - 1), 0)[0]
    middle = np.where(count > 1, 0.5 * (low + high), low)
    out = np.where(depth > 0, np.rint(middle), 0)
    return out.astype(np.uint16)


class MedianDenoiser:
    """`masked_median` alone: the outlier-rejecting baseline (flying pixels land on a side)."""

    temporal = False

    def __init__(self, size: int = 3) -> None:
        self.size = size
        self.model_id = f"median{size}"
        self.providers = ["numpy"]

    def denoise(
        self, depth: npt.NDArray[np.uint16], depth_scale: float, camera: str = ""
    ) -> npt.NDArray[np.uint16]:
        return masked_median(depth, self.size)
