"""Errors by region, with bootstrap intervals over worlds, and temporal flicker (torch-free).

A denoiser's worst failures hide in pooled figures: a fraction of a percent of flying pixels
can hold most of the squared error, and harm beside holes or at depth edges is outweighed by
gains on flat surfaces. So each scored pixel (valid in raw and truth) goes to one region:

* `flying`: the raw depth is more than `FLYING_MM` off the truth. Scored apart: which surface a
  pixel on an edge line belongs to is close to a coin toss.
* of the others, `edge_band`: within 2 px of a true depth discontinuity (`quality.edge_band`);
* `hole_rim`: within 1 px (3x3) of an invalid input pixel, and not in the edge band;
* `interior`: more than `INTERIOR_PX` from any invalid input pixel and off the edge band;
* the rest (2-6 px from a hole) counts only in `all`, which is every non-flying scored pixel.

`RegionScores` keeps the sums per world, so `summary` can give 95 % bootstrap intervals over
worlds (resampled with replacement), the unit that varies. `Flicker` measures the per-pixel
standard deviation over the frames of a static view on interior pixels.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from capture_service.denoise.quality import FLYING_MM, edge_band
from capture_service.shapes import check_shape

__all__ = [
    "BOOTSTRAP",
    "INTERIOR_PX",
    "REGIONS",
    "Flicker",
    "RegionScores",
    "paired_ratio_ci",
    "region_masks",
]

U16 = npt.NDArray[np.uint16]
Mask = npt.NDArray[np.bool_]

REGIONS = ("all", "edge_band", "hole_rim", "interior", "flying")
INTERIOR_PX = 6
BOOTSTRAP = 1000


def region_masks(raw: U16, truth: U16) -> dict[str, Mask]:
    """`(H, W)` masks of every region in `REGIONS` for one frame (see the module docstring)."""
    sizes = check_shape("raw", raw, "H W", dtype=np.uint16)
    check_shape("truth", truth, "H W", sizes, dtype=np.uint16)
    scored = (raw > 0) & (truth > 0)
    flying = scored & (np.abs(raw.astype(np.float32) - truth.astype(np.float32)) > FLYING_MM)
    rest = scored & ~flying
    band = edge_band(truth)
    invalid = (raw == 0).astype(np.uint8)
    near_hole = cv2.dilate(invalid, np.ones((3, 3), np.uint8)) > 0
    size = 2 * INTERIOR_PX + 1
    far_from_hole = cv2.dilate(invalid, np.ones((size, size), np.uint8)) == 0
    return {
        "all": rest,
        "edge_band": rest & band,
        "hole_rim": rest & near_hole & ~band,
        "interior": rest & far_from_hole & ~band,
        "flying": flying,
    }


@dataclass
class RegionScores:
    """Per world and region: pixel count, sum of |error| and of error^2 (mm)."""

    sums: dict[str, dict[str, npt.NDArray[np.float64]]] = field(default_factory=dict)

    def add(self, world: str, estimate: U16, truth: U16, masks: Mapping[str, Mask]) -> None:
        """One frame's `estimate` against `truth` (`(H, W)` z16 millimetres), in the regions
        `masks` (`region_masks`, `(H, W)` each)."""
        sizes = check_shape("estimate", estimate, "H W", dtype=np.uint16)
        check_shape("truth", truth, "H W", sizes, dtype=np.uint16)
        err = estimate.astype(np.float64) - truth.astype(np.float64)
        per_world = self.sums.setdefault(world, {r: np.zeros(3) for r in REGIONS})
        for region in REGIONS:
            m = masks[region] & (estimate > 0)
            e = err[m]
            per_world[region] += (e.size, float(np.abs(e).sum()), float(np.square(e).sum()))

    def merge(self, other: RegionScores) -> None:
        for world, regions in other.sums.items():
            mine = self.sums.setdefault(world, {r: np.zeros(3) for r in REGIONS})
            for region, s in regions.items():
                mine[region] += s

    def summary(self, bootstrap: int = BOOTSTRAP, seed: int = 0) -> dict[str, Any]:
        """Per region: pixels, share of all scored pixels, MAE and RMSE (mm), each with its
        95 % bootstrap interval over worlds; None where a region holds no pixel."""
        worlds = sorted(self.sums)
        if not worlds:
            raise ValueError("no frame was added")
        stack = {r: np.stack([self.sums[w][r] for w in worlds]) for r in REGIONS}  # (W, 3)
        rng = np.random.default_rng(seed)
        picks = rng.integers(0, len(worlds), size=(bootstrap, len(worlds)))
        total = sum(float(stack[r][:, 0].sum()) for r in ("all", "flying"))
        out: dict[str, Any] = {"worlds": len(worlds)}
        for region in REGIONS:
            s = stack[region]
            n, a, q = s.sum(0)
            if n == 0:
                out[region] = None
                continue
            boot = s[picks].sum(1)  # (B, 3)
            ok = boot[:, 0] > 0
            mae_b = boot[ok, 1] / boot[ok, 0]
            rmse_b = np.sqrt(boot[ok, 2] / boot[ok, 0])
            out[region] = {
                "pixels": int(n),
                "share": round(n / total, 5) if total else None,
                "mae_mm": round(a / n, 3),
                "mae_ci": [round(float(v), 3) for v in np.percentile(mae_b, [2.5, 97.5])],
                "rmse_mm": round(float(np.sqrt(q / n)), 3),
                "rmse_ci": [round(float(v), 3) for v in np.percentile(rmse_b, [2.5, 97.5])],
            }
        return out


def paired_ratio_ci(
    a: RegionScores, b: RegionScores, region: str, bootstrap: int = BOOTSTRAP, seed: int = 0
) -> dict[str, Any] | None:
    """RMSE of `a` over RMSE of `b` in `region` with a paired 95 % bootstrap interval over
    the worlds both scored (the same resampled worlds for both)."""
    worlds = sorted(set(a.sums) & set(b.sums))
    if not worlds:
        return None
    sa = np.stack([a.sums[w][region] for w in worlds])
    sb = np.stack([b.sums[w][region] for w in worlds])
    if sa[:, 0].sum() == 0 or sb[:, 0].sum() == 0:
        return None
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(worlds), size=(bootstrap, len(worlds)))
    ba, bb = sa[picks].sum(1), sb[picks].sum(1)
    ok = (ba[:, 0] > 0) & (bb[:, 0] > 0)
    ratio = np.sqrt(ba[ok, 2] / ba[ok, 0]) / np.sqrt(bb[ok, 2] / bb[ok, 0])
    point = np.sqrt(sa[:, 2].sum() / sa[:, 0].sum()) / np.sqrt(sb[:, 2].sum() / sb[:, 0].sum())
    lo, hi = np.percentile(ratio, [2.5, 97.5])
    return {"ratio": round(float(point), 4), "ci": [round(float(lo), 4), round(float(hi), 4)]}


@dataclass
class Flicker:
    """Temporal flicker on static views: per pixel, the standard deviation over a view's
    frames of a denoiser's output, averaged over pixels valid in every frame of the view and
    interior in its first (`region_masks`), pooled over views."""

    count: int = 0
    std_sum: float = 0.0

    def add(self, frames: list[U16], interior: Mask) -> None:
        """The outputs for one static view's consecutive frames, `(H, W)` each."""
        if len(frames) < 2:
            raise ValueError("flicker needs two or more frames of a view")
        stack = np.stack(frames).astype(np.float64)  # (T, H, W)
        use = interior & (stack > 0).all(0)
        std = stack[:, use].std(0)
        self.count += int(std.size)
        self.std_sum += float(std.sum())

    def mean_mm(self) -> float | None:
        return round(self.std_sum / self.count, 4) if self.count else None
