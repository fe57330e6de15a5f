"""Grid-search tuning of classical depth denoisers on a validation split (torch-free).

A fair comparison of a learned denoiser needs its classical rivals at their best settings on
the same data, not at library defaults. `tune` tries every point of a parameter grid, scores
each by RMSE against the truth (ties by MAE) with `ErrorAccumulator`, and returns the best with
the full table. The baselines tuned by default (`tune_defaults`):

* `bilateral`: OpenCV's bilateral filter (`BilateralDenoiser`);
* `rs-spatial`: librealsense's spatial edge-preserving filter alone (`RealSenseSpatialDenoiser`);
* `rs-spatial-temporal`: that filter followed by librealsense's temporal filter
  (`RealSenseSpatialTemporalDenoiser`), tuned on top of the best spatial settings;
* `edge-aware-mean`: a relative-range weighted mean over 5x5 (`EdgeAwareMeanDenoiser`).
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from capture_service.denoise.baselines import BilateralDenoiser, masked_median
from capture_service.denoise.quality import (
    ErrorAccumulator,
    EvalFrame,
    Reference,
    prepare_reference,
)
from capture_service.denoise.realsense_filters import RealSenseFilterDenoiser, SdkChain
from capture_service.denoise.stage import DepthDenoiser, close_denoiser
from capture_service.frames import check_z16

__all__ = [
    "D415_BASELINE_M",
    "DEFAULT_GRIDS",
    "DEPTH_SCALE_MM",
    "MAKERS",
    "EdgeAwareMeanDenoiser",
    "Grid",
    "Params",
    "RealSenseDisparityChain",
    "RealSenseSpatialDenoiser",
    "RealSenseSpatialTemporalDenoiser",
    "TunedFilter",
    "grid_points",
    "make_bilateral",
    "make_edge_aware_mean",
    "make_rs_spatial",
    "make_rs_spatial_temporal",
    "run_denoiser",
    "sequences",
    "tune",
    "tune_defaults",
]

log = logging.getLogger(__name__)

DEPTH_SCALE_MM = 0.001  # EvalFrame depth is millimetres
D415_BASELINE_M = 0.055
Params = dict[str, Any]
Grid = Mapping[str, Sequence[Any]]


# --- the edge-aware weighted mean -----------------------------------------------------------


class EdgeAwareMeanDenoiser:
    """A weighted mean over a (2 radius + 1)^2 window of valid pixels, with range weights
    relative to the depth, applied `passes` times.

    out_i = sum_j w_ij d_j / sum_j w_ij,  w_ij = exp(-((d_j - d_i) / (r d_i))^2),

    over the valid pixels j of the window around pixel i (itself included, with weight 1). The
    range scale is relative (r = `relative_range`, 2 % by default) because stereo depth noise
    grows with depth: a fixed millimetre scale would either leave far surfaces noisy or blur
    near edges. A step of several r d_i gets a weight of e^-(step / (r d))^2, practically 0, so
    edges stay sharp while noise well under r d is averaged. Holes stay holes and take no part:
    the output is zero exactly where the input is, and invalid neighbours (and the outside of
    the image) get weight e^-80, i.e. none. Vectorised with OpenCV element-wise ops: one shifted
    view per window offset (24 besides the centre for radius 2) of a padded copy, row strip by
    row strip; about 17 ms for two passes over 640x360 on one core.
    """

    temporal = False

    def __init__(self, radius: int = 2, relative_range: float = 0.02, passes: int = 2) -> None:
        if radius < 0 or passes < 0 or relative_range <= 0:
            raise ValueError("radius and passes must be >= 0 and relative_range > 0")
        self.radius = radius
        self.relative_range = relative_range
        self.passes = passes
        self.model_id = f"edge-aware-mean-r{radius}-{relative_range:g}-x{passes}"
        self.providers = ["numpy"]

    def denoise(
        self, depth: npt.NDArray[np.uint16], depth_scale: float, camera: str = ""
    ) -> npt.NDArray[np.uint16]:
        check_z16(depth)
        valid = depth > 0
        # the weights are scale-free, so depth stays in its own units; holes hold a far-off
        # sentinel, whose weight is the smallest exp() gives (e^-80: nothing to the sums)
        z = np.where(valid, depth.astype(np.float32), _HOLE).astype(np.float32)
        for _ in range(self.passes):
            z = self._pass(z, valid)
        units = np.clip(np.rint(z), 1, 65535).astype(np.uint16)
        units[~valid] = 0
        return units

    def _pass(self, z: npt.NDArray[np.float32], valid: npt.NDArray[np.bool_]) -> npt.NDArray[np.float32]:  # fmt: skip
        """One pass over (H, W) depth `z` whose holes hold _HOLE.

        Row strips keep the working set in cache (about twice as fast as whole-frame ops). The
        exponent is clamped at _MIN_EXPONENT: below it exp() gives denormals, which are slow
        and far below float32 resolution of the sums anyway (e^-80 ~ 2e-35)."""
        r = self.radius
        h, w = z.shape
        padded = cv2.copyMakeBorder(z, r, r, r, r, cv2.BORDER_CONSTANT, value=float(_HOLE))
        # -1 / (r d_i)^2; 0 at holes, whose output is discarded
        scale = np.float32(self.relative_range) * z
        neg_inv_sq = np.where(valid, -1.0 / np.square(scale), 0).astype(np.float32)
        num = z.copy()  # the centre: weight 1
        den = np.ones((h, w), np.float32)
        buffer = np.empty((_STRIP_ROWS, w), np.float32)
        for y0 in range(0, h, _STRIP_ROWS):
            y1 = min(h, y0 + _STRIP_ROWS)
            t = buffer[: y1 - y0]
            zi, k, den_s, num_s = z[y0:y1], neg_inv_sq[y0:y1], den[y0:y1], num[y0:y1]
            for dy in range(2 * r + 1):
                for dx in range(2 * r + 1):
                    if dy == r and dx == r:
                        continue
                    zj = padded[y0 + dy : y1 + dy, dx : dx + w]
                    cv2.subtract(zj, zi, t)
                    cv2.multiply(t, t, t)
                    cv2.multiply(t, k, t)  # -((d_j - d_i) / (r d_i))^2
                    cv2.max(t, _MIN_EXPONENT, t)
                    cv2.exp(t, t)
                    cv2.accumulate(t, den_s)
                    cv2.accumulateProduct(t, zj, num_s)
        out = num / den
        out[~valid] = _HOLE
        return out


_HOLE = np.float32(1e7)  # what a hole holds inside EdgeAwareMeanDenoiser (mm or any unit)
_MIN_EXPONENT = -80.0
_STRIP_ROWS = 64


# --- librealsense's filters with every option exposed -----------------------------------------


class _PassThrough:
    """Stands in for the temporal filter of a chain that has none."""

    def process(self, frame: Any) -> Any:
        return frame


class RealSenseSpatialTemporalDenoiser(RealSenseFilterDenoiser):
    """`RealSenseFilterDenoiser` with the spatial filter's magnitude (iterations) and the
    temporal filter's persistence settable, and its hole filling off.

    The spatial filter's `holes_fill` is forced to 0: holes must stay holes. (The parent zeroes
    the output where the input is zero anyway, but a hole filled inside the SDK could still
    shape what the filters make of the valid pixels around it, and the temporal history.) For
    the same reason `persistence` defaults to 0 ("disabled": the temporal filter does not fill
    a pixel from earlier frames); the SDK's own default, which `RealSenseFilterDenoiser` keeps,
    is 3. On the mock rig both give the same output.
    """

    temporal = True

    def __init__(
        self,
        magnitude: int = 2,
        spatial_alpha: float = 0.5,
        spatial_delta: float = 20.0,
        temporal_alpha: float = 0.4,
        temporal_delta: float = 20.0,
        persistence: int = 0,
    ) -> None:
        super().__init__(spatial_alpha, spatial_delta, temporal_alpha, temporal_delta)
        self.magnitude = magnitude
        self.persistence = persistence
        self.model_id = (
            f"realsense-spatial{magnitude}x{spatial_alpha:g}/{spatial_delta:g}"
            f"-temporal{temporal_alpha:g}/{temporal_delta:g}/p{persistence}"
        )

    def _make_chain(self, shape: tuple[int, int], depth_scale: float) -> SdkChain:
        chain = super()._make_chain(shape, depth_scale)
        option = self._rs.option
        chain.spatial.set_option(option.filter_magnitude, float(self.magnitude))
        chain.spatial.set_option(option.holes_fill, 0.0)
        chain.temporal.set_option(option.holes_fill, float(self.persistence))
        return chain


class RealSenseSpatialDenoiser(RealSenseFilterDenoiser):
    """librealsense's spatial edge-preserving filter alone (no temporal filter, no state).

    Reuses the parent's software device and frame plumbing; the chain's temporal filter is
    replaced by a pass-through, so `denoise` runs the spatial filter only. Hole filling is off.
    """

    temporal = False

    def __init__(self, magnitude: int = 2, alpha: float = 0.5, delta: float = 20.0) -> None:
        super().__init__(spatial_alpha=alpha, spatial_delta=delta)
        self.magnitude = magnitude
        self.model_id = f"realsense-spatial{magnitude}x{alpha:g}/{delta:g}"

    def _make_chain(self, shape: tuple[int, int], depth_scale: float) -> SdkChain:
        chain = super()._make_chain(shape, depth_scale)
        option = self._rs.option
        chain.spatial.set_option(option.filter_magnitude, float(self.magnitude))
        chain.spatial.set_option(option.holes_fill, 0.0)
        chain.temporal = _PassThrough()
        return chain


class _Steps:
    """Several SDK processing blocks run one after the other, as one block."""

    def __init__(self, *blocks: Any) -> None:
        self.blocks = blocks

    def process(self, frame: Any) -> Any:
        for block in self.blocks:
            frame = block.process(frame)
        return frame


class RealSenseDisparityChain(RealSenseFilterDenoiser):
    """librealsense's post-processing as its documentation orders it, hole filling off:
    depth to disparity, spatial filter, temporal filter (optional), disparity to depth; and
    optionally a `masked_median` of `median` px before it all (0: none).

    In the disparity domain a stereo camera's error is the same at every depth, so one
    `delta` fits near and far surfaces; the SDK recommends it for that reason. The software
    device declares a D415's 55 mm baseline and f = 0.785 W (its 65 degree field of view),
    which the transform needs. The temporal filter needs a camera's frames in order; with
    `temporal_alpha` 1 it passes frames through unchanged.
    """

    temporal = True

    def __init__(
        self,
        magnitude: int = 2,
        spatial_alpha: float = 0.5,
        spatial_delta: float = 20.0,
        temporal_alpha: float = 1.0,
        temporal_delta: float = 20.0,
        median: int = 0,
    ) -> None:
        super().__init__(spatial_alpha, spatial_delta, temporal_alpha, temporal_delta)
        self.magnitude, self.median = magnitude, median
        self.temporal = temporal_alpha < 1.0
        prefix = f"median{median}+" if median else ""
        self.model_id = (
            f"{prefix}realsense-disparity-spatial{magnitude}x{spatial_alpha:g}/{spatial_delta:g}"
            f"-temporal{temporal_alpha:g}/{temporal_delta:g}"
        )

    def _make_chain(self, shape: tuple[int, int], depth_scale: float) -> SdkChain:
        chain = super()._make_chain(shape, depth_scale)
        rs, option = self._rs, self._rs.option
        chain.sensor.add_read_only_option(option.stereo_baseline, 1000 * D415_BASELINE_M)
        chain.spatial.set_option(option.filter_magnitude, float(self.magnitude))
        chain.spatial.set_option(option.holes_fill, 0.0)
        chain.temporal.set_option(option.holes_fill, 0.0)  # persistence off: holes stay
        chain.spatial = _Steps(rs.disparity_transform(True), chain.spatial)
        steps = (chain.temporal,) if self.temporal else ()
        chain.temporal = _Steps(*steps, rs.disparity_transform(False))
        return chain

    def denoise(
        self, depth: npt.NDArray[np.uint16], depth_scale: float, camera: str = ""
    ) -> npt.NDArray[np.uint16]:
        source = masked_median(depth, self.median) if self.median else depth
        out = super().denoise(source, depth_scale, camera)
        out[depth == 0] = 0
        return out


# --- grid search ------------------------------------------------------------------------------


@dataclass(frozen=True)
class TunedFilter:
    """The best grid point of one denoiser, and the score of every point tried.

    `table` rows: {"params", "rmse_mm", "mae_mm", "ms_per_frame"}, best first.
    """

    name: str
    params: Params
    score: float  # RMSE (mm) of the best point on the validation split
    table: list[dict[str, Any]]


def grid_points(grid: Grid) -> list[Params]:
    """Every combination of the grid's values, in the grid's key order."""
    keys = list(grid)
    return [dict(zip(keys, values, strict=True)) for values in itertools.product(*grid.values())]


def sequences(frames: Iterable[EvalFrame]) -> dict[str, list[EvalFrame]]:
    """Frames grouped by sequence, each in index order (what a temporal filter must be fed)."""
    out: dict[str, list[EvalFrame]] = {}
    for f in frames:
        out.setdefault(f.sequence, []).append(f)
    return {k: sorted(v, key=lambda f: f.index) for k, v in out.items()}


def run_denoiser(
    denoiser: DepthDenoiser,
    frames: Sequence[EvalFrame],
    references: Mapping[int, Reference] | None = None,
) -> tuple[ErrorAccumulator, float]:
    """Denoise every frame (each sequence in order, its name as the camera key, so temporal
    state never crosses sequences) and accumulate the errors. Returns the accumulator and the
    mean milliseconds per `denoise` call. `references` maps id(frame) to its prepared
    reference, to share that work across calls."""
    acc = ErrorAccumulator()
    spent = 0.0
    calls = 0
    for name, seq in sequences(frames).items():
        for f in seq:
            t0 = time.perf_counter()
            out = denoiser.denoise(f.raw, DEPTH_SCALE_MM, name)
            spent += time.perf_counter() - t0
            calls += 1
            ref = references.get(id(f)) if references is not None else None
            if ref is None:
                ref = prepare_reference(f.raw, f.truth, f.intrinsics)
            acc.add_reference(out, ref)
    return acc, 1000 * spent / max(calls, 1)


def tune(
    name: str,
    make: Callable[[Params], DepthDenoiser],
    grid: Grid,
    frames: Sequence[EvalFrame],
) -> TunedFilter:
    """Grid search: a fresh denoiser per grid point (so temporal state starts empty), fed each
    sequence in order; scored by RMSE over all frames (pixel-weighted), ties by MAE.

    RMSE is compared rounded to 0.01 mm, so points that differ by less than that are ranked by
    MAE instead (noise in the last digits should not pick the winner).
    """
    if not frames:
        raise ValueError("tune() needs validation frames")
    refs = {id(f): prepare_reference(f.raw, f.truth, f.intrinsics) for f in frames}
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for params in grid_points(grid):
        denoiser = make(params)
        try:
            acc, ms = run_denoiser(denoiser, frames, refs)
        finally:
            close_denoiser(denoiser)
        res = acc.result()
        if res["rmse_mm"] is None:
            raise ValueError("no pixel is valid in both raw and truth")
        rows.append(
            {
                "params": params,
                "rmse_mm": res["rmse_mm"],
                "mae_mm": res["mae_mm"],
                "ms_per_frame": round(ms, 2),
            }
        )
    rows.sort(key=lambda r: (round(r["rmse_mm"], 2), r["mae_mm"]))
    best = rows[0]
    log.info(
        "%s: %d grid points on %d frames in %.1f s; best %s (RMSE %.3f mm, MAE %.3f mm)",
        name,
        len(rows),
        len(frames),
        time.perf_counter() - t0,
        best["params"],
        best["rmse_mm"],
        best["mae_mm"],
    )
    return TunedFilter(name, dict(best["params"]), float(best["rmse_mm"]), rows)


# --- the default baselines --------------------------------------------------------------------


def make_bilateral(p: Params) -> DepthDenoiser:
    return BilateralDenoiser(**p)


def make_rs_spatial(p: Params) -> DepthDenoiser:
    return RealSenseSpatialDenoiser(**p)


def make_rs_spatial_temporal(p: Params) -> DepthDenoiser:
    return RealSenseSpatialTemporalDenoiser(**p)


def make_edge_aware_mean(p: Params) -> DepthDenoiser:
    return EdgeAwareMeanDenoiser(**p)


MAKERS: dict[str, Callable[[Params], DepthDenoiser]] = {
    "bilateral": make_bilateral,
    "rs-spatial": make_rs_spatial,
    "rs-spatial-temporal": make_rs_spatial_temporal,
    "edge-aware-mean": make_edge_aware_mean,
}

DEFAULT_GRIDS: dict[str, dict[str, list[Any]]] = {
    "bilateral": {  # 27 points
        "diameter": [5, 7, 9],
        "sigma_depth_m": [0.01, 0.03, 0.1],
        "sigma_space_px": [2.0, 4.0, 6.0],
    },
    "rs-spatial": {  # 27 points
        "magnitude": [1, 2, 4],
        "alpha": [0.25, 0.5, 1.0],
        "delta": [8.0, 20.0, 50.0],
    },
    # the spatial options come from the best rs-spatial point (see tune_defaults); 12 points
    "rs-spatial-temporal": {
        "temporal_alpha": [0.1, 0.25, 0.4, 0.7],
        "temporal_delta": [10.0, 20.0, 50.0],
    },
    "edge-aware-mean": {  # 20 points
        "relative_range": [0.01, 0.02, 0.05, 0.1, 0.2],
        "passes": [1, 2, 3, 4],
    },
}


def tune_defaults(
    frames: Sequence[EvalFrame],
    names: Sequence[str] = tuple(DEFAULT_GRIDS),
    grids: Mapping[str, Grid] | None = None,
) -> dict[str, TunedFilter]:
    """Tune the default baselines on `frames`. The spatial + temporal chain is tuned on top of
    the best spatial-only point (tuning all five options jointly would cost the product of
    both grids); `rs-spatial` is tuned first when both are asked for. The librealsense filters
    are left out, with a warning, where pyrealsense2 cannot be loaded."""
    from capture_service.sources.realsense.sdk import RealSenseUnavailable

    grids = {**DEFAULT_GRIDS, **(grids or {})}
    order = sorted(names, key=lambda n: n == "rs-spatial-temporal")
    tuned: dict[str, TunedFilter] = {}
    for name in order:
        grid: dict[str, Sequence[Any]] = dict(grids[name])
        make = MAKERS[name]
        if name == "rs-spatial-temporal" and "rs-spatial" in tuned:
            spatial = tuned["rs-spatial"].params
            grid = {
                "magnitude": [spatial["magnitude"]],
                "spatial_alpha": [spatial["alpha"]],
                "spatial_delta": [spatial["delta"]],
                **grid,
            }
        try:
            tuned[name] = tune(name, make, grid, frames)
        except RealSenseUnavailable as exc:
            log.warning("leaving out %s: %s", name, exc)
    return tuned
