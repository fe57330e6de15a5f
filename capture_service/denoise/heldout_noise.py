"""A second family of depth noise, written apart from the mock D415 (`sources/mock/d415.py`),
for held-out testing only: never for training, tuning or design choices.

A model that beats the filters only on the simulator it was trained with has learned that
simulator. This module draws every effect its own way, from the clean depth alone (no IR, no
projector): what carries over from one simulator to the other is what may carry over to a
real camera. Settings (`SETTINGS`):

* `stereo_plain`: a plain disparity-domain stereo model. Gaussian sub-pixel error (white,
  plus a share smoothed by a Gaussian kernel rather than the mock's upsampled grid), 1/16
  pixel quantisation, blob-shaped holes (a thresholded smooth random field), the occlusion
  shadow left of every foreground edge, range limits, isolated dropouts, and at depth edges
  some pixels invalid and the others flying, their disparity (not their depth) drawn between
  the two sides from a U-shaped Beta distribution.
* `edge_jitter`: Kinect-like: the same sensor with less sub-pixel error, but the depth edges
  are displaced (each pixel near an edge takes the depth of a random pixel up to 2 px away),
  no flying pixels, and wider edge dropouts.

`apply(clean_mm, fx, setting, rng)` -> (noisy z16, truth z16).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

__all__ = [
    "SETTINGS",
    "SHADOW_MAX_PX",
    "StereoSetting",
    "apply",
]

U16 = npt.NDArray[np.uint16]
F32 = npt.NDArray[np.float32]


@dataclass(frozen=True)
class StereoSetting:
    """One setting of the held-out sensor; ranges are drawn per frame."""

    baseline_m: tuple[float, float]  # stereo baseline
    subpixel_px: tuple[float, float]  # RMS disparity error
    smooth_share: tuple[float, float]  # share of that error smoothed over `smooth_sigma_px`
    smooth_sigma_px: float
    quantum_px: float  # disparity quantisation step
    hole_share: tuple[float, float]  # share of the frame in blob holes
    hole_sigma_px: tuple[float, float]  # blob size (the random field's smoothing)
    dropout: float  # isolated invalid pixels
    edge_span_px: float  # a 3x3 disparity range above this: a depth edge
    edge_invalid: tuple[float, float]  # share of edge pixels that come out invalid
    flying: bool  # edge pixels left valid fly (True) or keep their own depth (False)
    jitter_px: int  # depth edges displaced by up to this many pixels (0: none)
    min_z_m: float = 0.25
    max_z_m: float = 8.0


SETTINGS: dict[str, StereoSetting] = {
    "stereo_plain": StereoSetting(
        baseline_m=(0.045, 0.065),
        subpixel_px=(0.05, 0.12),
        smooth_share=(0.2, 0.5),
        smooth_sigma_px=3.0,
        quantum_px=1 / 16,
        hole_share=(0.1, 0.4),
        hole_sigma_px=(6.0, 16.0),
        dropout=0.01,
        edge_span_px=1.0,
        edge_invalid=(0.4, 0.8),
        flying=True,
        jitter_px=0,
    ),
    "edge_jitter": StereoSetting(
        baseline_m=(0.05, 0.075),
        subpixel_px=(0.03, 0.07),
        smooth_share=(0.3, 0.6),
        smooth_sigma_px=4.0,
        quantum_px=1 / 8,
        hole_share=(0.02, 0.12),
        hole_sigma_px=(4.0, 10.0),
        dropout=0.003,
        edge_span_px=1.0,
        edge_invalid=(0.5, 0.9),
        flying=False,
        jitter_px=2,
    ),
}
SHADOW_MAX_PX = 64  # the widest occlusion shadow looked for


def apply(clean_mm: U16, fx: float, setting: str, rng: np.random.Generator) -> tuple[U16, U16]:
    """Clean depth `(H, W)` (z16 mm, 0 = nothing there) seen by the held-out sensor `setting`
    at focal length `fx` (pixels): the noisy z16 depth `(H, W)` and the truth (the clean depth
    where it is in range, 0 elsewhere), both millimetres."""
    try:
        p = SETTINGS[setting]
    except KeyError:
        raise ValueError(f"unknown held-out noise {setting!r} (known: {', '.join(SETTINGS)})") from None  # fmt: skip
    h, w = clean_mm.shape
    z = clean_mm.astype(np.float32) / 1000.0
    in_range = (z > p.min_z_m) & (z < p.max_z_m)
    truth = np.where(in_range, clean_mm, 0).astype(np.uint16)
    fb = float(fx) * float(rng.uniform(*p.baseline_m))
    disp = np.where(in_range, fb / np.maximum(z, 1e-3), 0.0).astype(np.float32)  # (H, W) px

    valid = in_range & ~_shadow(disp, in_range)
    edges = _edges(disp, in_range, p.edge_span_px)
    if p.jitter_px > 0:
        disp = _jitter(disp, edges, p.jitter_px, rng)
        edges = cv2.dilate(edges.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    roll = rng.random((h, w), dtype=np.float32)
    edge_invalid = edges & (roll < rng.uniform(*p.edge_invalid))
    if p.flying:
        disp = _fly(disp, edges & ~edge_invalid, rng)
    valid &= ~edge_invalid
    valid &= ~_blobs((h, w), rng.uniform(*p.hole_share), rng.uniform(*p.hole_sigma_px), rng)
    valid &= rng.random((h, w), dtype=np.float32) >= p.dropout

    sigma = float(rng.uniform(*p.subpixel_px))
    share = float(rng.uniform(*p.smooth_share))
    white = rng.standard_normal((h, w), dtype=np.float32)
    smooth = np.asarray(cv2.GaussianBlur(rng.standard_normal((h, w), dtype=np.float32), (0, 0), p.smooth_sigma_px), np.float32)  # fmt: skip
    smooth = smooth / np.float32(max(float(smooth.std()), 1e-6))
    noisy = disp + sigma * (np.sqrt(1.0 - share * share) * white + share * smooth)
    noisy = np.round(noisy / p.quantum_px) * p.quantum_px
    valid &= noisy > 0
    mm = np.clip(np.rint(1000.0 * fb / np.maximum(noisy, 1e-3)), 0, 65535)
    return np.where(valid, mm, 0).astype(np.uint16), truth


def _shadow(disp: F32, known: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """`(H, W)` True where the other imager (to the right) cannot see the point: a nearer
    surface s pixels to the right has a disparity over s larger."""
    h, w = disp.shape
    d = np.where(known, disp, 0.0)
    hidden = np.zeros((h, w), bool)
    for s in range(1, SHADOW_MAX_PX + 1):
        hidden[:, : w - s] |= d[:, s:] - d[:, : w - s] > s
    return hidden & known


def _edges(disp: F32, known: npt.NDArray[np.bool_], span_px: float) -> npt.NDArray[np.bool_]:
    """`(H, W)` True where the 3x3 disparity range exceeds `span_px` or meets the unknown."""
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(np.where(known, disp, 0).astype(np.float32), kernel)
    lo = cv2.erode(np.where(known, disp, np.float32(1e6)).astype(np.float32), kernel)
    return known & ((hi - lo > span_px) | (lo > 1e5))


def _jitter(disp: F32, edges: npt.NDArray[np.bool_], radius: int, rng: np.random.Generator) -> F32:  # fmt: skip
    """Each pixel within `radius` of an edge takes the disparity of a random pixel up to
    `radius` away: the edges wander, as a structured-light camera's do."""
    h, w = disp.shape
    near = cv2.dilate(edges.astype(np.uint8), np.ones((2 * radius + 1,) * 2, np.uint8)) > 0
    ys, xs = np.nonzero(near)
    dy = rng.integers(-radius, radius + 1, ys.size)
    dx = rng.integers(-radius, radius + 1, xs.size)
    out = disp.copy()
    out[ys, xs] = disp[np.clip(ys + dy, 0, h - 1), np.clip(xs + dx, 0, w - 1)]
    return out


def _fly(disp: F32, where: npt.NDArray[np.bool_], rng: np.random.Generator) -> F32:
    """Pixels `where` get a disparity between their 3x3 window's extremes, the mixing weight
    Beta(0.5, 0.5): mostly near one side, sometimes in between."""
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(disp, kernel)
    lo = cv2.erode(np.where(disp > 0, disp, np.float32(1e6)).astype(np.float32), kernel)
    lo = np.minimum(lo, hi)
    t = rng.beta(0.5, 0.5, disp.shape).astype(np.float32)
    return np.where(where, lo + t * (hi - lo), disp).astype(np.float32)


def _blobs(shape: tuple[int, int], share: float, sigma_px: float, rng: np.random.Generator) -> npt.NDArray[np.bool_]:  # fmt: skip
    """`(H, W)` True in blob-shaped holes covering about `share` of the frame."""
    field = cv2.GaussianBlur(rng.standard_normal(shape, dtype=np.float32), (0, 0), sigma_px)
    return field > np.quantile(field, 1.0 - share)
