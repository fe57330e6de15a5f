"""A model of the D415's depth errors, applied to clean rendered depth.

The D415 measures disparity between two IR imagers 55 mm apart, so its errors live in the
disparity domain: a roughly constant sub-pixel matching error, quantised to 1/32 pixel, becomes a
depth error that grows as z^2 * subpixel / (f * baseline). Matching fails (depth 0) where the
right imager cannot see the point (occlusion shadows), across depth edges, and where the IR image
lacks contrast: far away the projected dots fade, and the "high accuracy" preset rejects more
low-confidence matches. Of the edge pixels that survive, some "fly" between foreground and
background and the rest keep their own surface's depth.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numba
import numpy as np
import numpy.typing as npt

from capture_service.shapes import check_shape

__all__ = [
    "BASELINE_M",
    "IR_NOISE_DN",
    "MAX_Z_M",
    "MIN_Z_M",
    "POOL_SIZE",
    "PRESETS",
    "SUBPIXEL_STEPS",
    "D415DepthModel",
    "Preset",
]

F32 = npt.NDArray[np.float32]

BASELINE_M = 0.055
SUBPIXEL_STEPS = 32  # disparity quantisation: 1/32 pixel
MIN_Z_M = 0.3
MAX_Z_M = 10.0
IR_NOISE_DN = 1.5  # imager read noise (8-bit units, one sigma)
POOL_SIZE = 1 << 23  # noise samples drawn once; 8 MiB, about 18 frames of 1280x720


@dataclass(frozen=True)
class Preset:
    """The sensor model's parameters: a D415 preset, or a randomised one for training data."""

    subpixel: float  # RMS disparity error, pixels
    contrast_threshold: float  # minimum local IR standard deviation (8-bit units) for a match
    edge_invalid: float  # share of depth-edge pixels that come out invalid
    confidence_noise: float  # spatially correlated jitter of the confidence test
    baseline_m: float = BASELINE_M  # stereo baseline
    subpixel_steps: int = SUBPIXEL_STEPS  # disparity quantisation: 1/steps pixel
    correlated_share: float = 0.6  # share of the disparity error that is spatially correlated
    edge_span: float = 0.04  # a 3x3 depth span above this share of the depth is an edge
    edge_fly: float = 1.0  # share of the surviving edge pixels that fly (the rest stay put)


PRESETS: dict[str, Preset] = {
    "high_accuracy": Preset(
        subpixel=0.06, contrast_threshold=12.5, edge_invalid=0.9, confidence_noise=3.0
    ),
    "default": Preset(
        subpixel=0.08, contrast_threshold=9.0, edge_invalid=0.6, confidence_noise=2.5
    ),
    "high_density": Preset(
        subpixel=0.1, contrast_threshold=6.0, edge_invalid=0.3, confidence_noise=2.0
    ),
}


class D415DepthModel:
    """Turns clean depth + IR of one camera into what a D415 would report."""

    def __init__(self, fx: float, width: int, height: int, preset: str | Preset) -> None:
        self.preset = PRESETS[preset] if isinstance(preset, str) else preset
        self.fb = float(fx * self.preset.baseline_m)  # disparity (px) x depth (m)
        self.width, self.height = width, height
        self._low = (max(2, width // 8), max(2, height // 8))  # correlated noise grid (w, h)
        self._frame = width * height

    def apply(
        self, depth: npt.NDArray[np.uint16], ir: npt.NDArray[np.uint8], rng: np.random.Generator
    ) -> tuple[npt.NDArray[np.uint16], npt.NDArray[np.uint16]]:
        """Clean depth `(H, W)` (z16 mm, 0 = nothing) and clean IR `(H, W)` -> the sensor's z16
        depth `(H, W)` and the truth: the clean depth where the sensor could measure at all
        (0 elsewhere), both millimetres. Adds the imager's read noise to `ir` in place."""
        p = self.preset
        h, w = self.height, self.width
        check_shape("depth", depth, "H W", {"H": h, "W": w}, dtype=np.uint16)
        check_shape("ir", ir, "H W", {"H": h, "W": w}, dtype=np.uint8)
        # matching confidence: local IR contrast (12x12 window), at half resolution
        confident = np.empty((h, w), np.uint8)
        _confidence(
            ir, self._upsampled_grid(rng, (w // 2, h // 2)), p.confidence_noise,
            p.contrast_threshold, confident,
        )  # fmt: skip
        corr = self._upsampled_grid(rng, (w, h))
        # per-pixel randomness: contiguous cuts at fresh offsets from a pool drawn once
        fine_pool, uniform_pool = _noise_pools()
        a, b = (int(v) for v in rng.integers(0, POOL_SIZE - 2 * self._frame, size=2))
        fine = fine_pool[a : a + 2 * self._frame].reshape(2, h, w)
        uniform = uniform_pool[b : b + self._frame].reshape(h, w)
        noisy = np.empty((h, w), np.uint16)
        truth = np.empty((h, w), np.uint16)
        _sensor(
            depth, ir, confident, corr, fine, uniform, self.fb, p.subpixel,
            p.edge_invalid, IR_NOISE_DN, p.subpixel_steps, p.correlated_share, p.edge_span,
            p.edge_fly, noisy, truth,
        )  # fmt: skip
        return noisy, truth

    def _upsampled_grid(self, rng: np.random.Generator, size: tuple[int, int]) -> F32:
        """Unit noise on a coarse grid, resized to `size` (w, h): matching windows make the
        errors spatially correlated."""
        grid = rng.standard_normal((self._low[1], self._low[0]), dtype=np.float32)
        return np.asarray(cv2.resize(grid, size), dtype=np.float32)


@numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _confidence(
    ir: npt.NDArray[np.uint8],
    noise: F32,
    noise_scale: float,
    threshold: float,
    out: npt.NDArray[np.uint8],
) -> None:  # pragma: no cover - compiled
    """Where the IR `(H, W)` has enough local contrast for stereo matching: `out` `(H, W)` is 1
    where the standard deviation of the IR over a 12x12 window, plus `noise_scale` times the
    correlated unit noise `noise` `(H/2, W/2)`, exceeds `threshold`. Computed at half
    resolution (2x2 means, 6x6 windows, borders mirrored) in one pass with row buffers: the
    same as OpenCV's resize + two blurs + sqrt, at a fraction of the memory traffic."""
    big_h, big_w = ir.shape
    h, w = big_h // 2, big_w // 2
    f32 = np.float32
    half = np.empty((h, w), np.float32)
    pair = np.empty(2 * w, np.float32)
    for i in range(h):
        for x in range(2 * w):
            pair[x] = f32(ir[2 * i, x]) + f32(ir[2 * i + 1, x])
        for j in range(w):
            half[i, j] = (pair[2 * j] + pair[2 * j + 1]) * f32(0.25)
    col = np.empty(w + 5, np.float32)  # column sums of 6 rows, 3 mirrored columns left, 2 right
    col_sq = np.empty(w + 5, np.float32)
    flag = np.empty(w, np.uint8)
    inv_n = f32(1.0 / 36.0)
    thr, scale = f32(threshold), f32(noise_scale)
    for i in range(h):
        col[3 : w + 3] = 0.0
        col_sq[3 : w + 3] = 0.0
        for k in range(i - 3, i + 3):  # the window of rows i-3 .. i+2, as OpenCV anchors it
            r = -k if k < 0 else (2 * h - 2 - k if k >= h else k)
            for j in range(w):
                v = half[r, j]
                col[j + 3] += v
                col_sq[j + 3] += v * v
        for m in range(3):
            col[2 - m], col_sq[2 - m] = col[4 + m], col_sq[4 + m]
        col[w + 3], col_sq[w + 3] = col[w + 1], col_sq[w + 1]
        col[w + 4], col_sq[w + 4] = col[w], col_sq[w]
        for j in range(w):
            s = col[j] + col[j + 1] + col[j + 2] + col[j + 3] + col[j + 4] + col[j + 5]
            s2 = (
                col_sq[j] + col_sq[j + 1] + col_sq[j + 2]
                + col_sq[j + 3] + col_sq[j + 4] + col_sq[j + 5]
            )  # fmt: skip
            mean = s * inv_n
            contrast = np.sqrt(max(s2 * inv_n - mean * mean, f32(0.0))) + scale * noise[i, j]
            flag[j] = np.uint8(contrast > thr)
        for y in range(2 * i, 2 * i + 2):
            for x in range(2 * w):
                out[y, x] = flag[x >> 1]
    for y in range(2 * h, big_h):  # odd sizes: the last row and column copy their neighbour
        out[y, :] = out[y - 1, :]
    for x in range(2 * w, big_w):
        out[:, x] = out[:, x - 1]


@functools.cache
def _noise_pools() -> tuple[npt.NDArray[np.int8], npt.NDArray[np.uint8]]:
    """Standard-normal noise in 1/32 sigma steps, and uniform bytes, shared by all cameras."""
    rng = np.random.default_rng(0x0415)
    fine = np.clip(np.rint(rng.standard_normal(POOL_SIZE, dtype=np.float32) * 32), -127, 127)
    return fine.astype(np.int8), rng.integers(0, 256, POOL_SIZE, dtype=np.uint8)


@numba.njit(inline="always")
def _metres(mm: np.uint16, far_cap: np.float32) -> np.float32:  # pragma: no cover - compiled
    """z16 millimetres to metres; "no surface" (0) becomes far away."""
    z = np.float32(mm) * np.float32(0.001)
    return far_cap if z == np.float32(0.0) else z


# error_model="numpy": Python's error model guards every division whose divisor the compiler
# cannot prove non-zero with a ZeroDivisionError branch, and that branch alone kept the edge loop
# from vectorising (8 times slower). No divisor here can be zero (depths are > 0).
@numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _sensor(
    depth_mm: npt.NDArray[np.uint16],
    ir: npt.NDArray[np.uint8],
    confident: npt.NDArray[np.uint8],
    corr: F32,
    fine: npt.NDArray[np.int8],
    uniform: npt.NDArray[np.uint8],
    fb: float,
    subpixel: float,
    edge_invalid: float,
    ir_noise: float,
    subpixel_steps: int,
    correlated_share: float,
    edge_span: float,
    edge_fly: float,
    out: npt.NDArray[np.uint16],
    truth: npt.NDArray[np.uint16],
) -> None:  # pragma: no cover - compiled
    """The per-pixel D415 model, three passes per row (see the module docstring).

    `confident` `(H, W)` says where the IR has enough contrast to match; `corr` `(H, W)` is
    correlated unit noise; `fine` `(2, H, W)` is per-pixel noise in 1/32 sigma steps
    (disparity, IR); `uniform` `(H, W)` is uniform bytes for the edge decision. Inputs are
    full-resolution and contiguous and the loops branch-free, so that they compile to vector
    code (indexing half-resolution maps from here made the kernel three times slower)."""
    h, w = depth_mm.shape
    f32 = np.float32
    fb32 = f32(fb)
    far_cap, z_min, z_max = f32(2.0 * MAX_Z_M), f32(MIN_Z_M), f32(MAX_Z_M)
    steps, inv_steps, mm_fb = f32(subpixel_steps), f32(1.0 / subpixel_steps), f32(fb * 1000.0)
    # the correlated and per-pixel parts add up (in variance) to `subpixel` RMS
    sub_corr = f32(correlated_share * subpixel)
    sub_fine = f32(np.sqrt(1.0 - correlated_share * correlated_share) * subpixel / 32.0)
    span_edge = f32(edge_span)
    sigma_ir = f32(ir_noise / 32.0)
    invalid_byte = f32(int(edge_invalid * 256.0))
    # a byte below invalid_byte: the edge pixel vanishes; below fly_byte: it flies; else it
    # keeps its own disparity
    fly_byte = invalid_byte + f32(int(edge_fly * (256.0 - invalid_byte)))
    inv_fly_range = f32(1.0) / max(f32(1.0), fly_byte - invalid_byte)
    z_row = np.empty(w, np.float32)
    disp = np.empty(w, np.float32)
    valid = np.empty(w, np.bool_)
    col_min = np.empty(w + 2, np.float32)
    col_max = np.empty(w + 2, np.float32)
    d_row = np.empty(w, np.float32)
    keep = np.empty(w, np.uint8)
    for y in range(h):
        up, down = max(0, y - 1), min(h - 1, y + 1)
        for x in range(w):
            z = _metres(depth_mm[y, x], far_cap)
            zu = _metres(depth_mm[up, x], far_cap)
            zd = _metres(depth_mm[down, x], far_cap)
            z_row[x] = z
            in_range = (z > z_min) & (z < z_max)
            truth[y, x] = depth_mm[y, x] if in_range else np.uint16(0)
            col_min[x + 1] = min(z, min(zu, zd))
            col_max[x + 1] = max(z, max(zu, zd))
            disp[x] = fb32 / z
            valid[x] = in_range & (confident[y, x] != 0)
            val = f32(ir[y, x]) + sigma_ir * f32(fine[1, y, x]) + f32(0.5)
            ir[y, x] = np.uint8(min(f32(255.0), max(f32(0.0), val)))
        col_min[0], col_max[0] = col_min[1], col_max[1]
        col_min[w + 1], col_max[w + 1] = col_min[w], col_max[w]
        # right to left, so the running minimum of u = x - d covers every pixel to the right: a
        # pixel is in an occlusion shadow when a nearer surface there maps to its right-image
        # column
        run_min = f32(np.inf)
        for x in range(w - 1, -1, -1):
            u = f32(x) - disp[x]
            valid[x] = valid[x] & (run_min >= u - f32(0.5))
            run_min = min(run_min, u)
        # two simple loops rather than one: LLVM vectorises these, not the fused loop
        for x in range(w):
            near = min(col_min[x], min(col_min[x + 1], col_min[x + 2]))
            far = max(col_max[x], max(col_max[x + 1], col_max[x + 2]))
            # depth edges (the 3x3 neighbourhood spans more than 4 % of the depth) vanish, fly
            # (land between the nearest and farthest surface around them) or stay put
            span = far - near
            edge = span > span_edge * z_row[x]
            roll = f32(uniform[y, x])
            flying = edge & (roll >= invalid_byte) & (roll < fly_byte)
            d_fly = fb32 / (near + span * ((roll - invalid_byte) * inv_fly_range))
            d = d_fly if flying else disp[x]
            d_row[x] = d + sub_corr * corr[y, x] + sub_fine * f32(fine[0, y, x])
            keep[x] = np.uint8(valid[x]) & np.uint8((not edge) | (roll >= invalid_byte))
        for x in range(w):
            d = np.floor(d_row[x] * steps + f32(0.5)) * inv_steps  # sub-pixel quantisation
            mm = min(f32(65535.0), mm_fb / max(d, f32(1e-3)) + f32(0.5))
            out[y, x] = np.uint16(mm) * np.uint16(keep[x] & np.uint8(d > f32(0.0)))
