"""Classical depth denoisers behind the same interface as the network, for comparison and as
CPU fallbacks."""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from capture_service.frames import check_z16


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
