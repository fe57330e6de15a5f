"""Quality metrics for depth denoisers, with and without ground truth (torch-free).

Two kinds of frames are measured:

* frames with a clean depth (the mock rig, other synthetic data): `ErrorAccumulator` sums, frame
  by frame, the error against the truth overall, near true depth edges and elsewhere, the angle
  between surface normals, the share of "flying" pixels and whether holes stay holes. Results
  are pixel-weighted over every frame added, and accumulators of several runs can be merged.
* real frames without truth: `real_frame_checks` says whether holes stay holes and how much a
  local plane explains the depth on flat patches, for the raw frame and the estimate alike.

Depth is uint16 millimetres throughout (0 = no measurement; for the truth, 0 = unknown).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from capture_service.frames import Intrinsics, check_z16
from capture_service.recording.device_repository import parse_repository, repository_intrinsics
from capture_service.shapes import check_shape

__all__ = [
    "EDGE_BAND_PX",
    "EDGE_SPAN",
    "FLYING_MM",
    "NORMAL_LIMITS_DEG",
    "PLANE_WINDOW_PX",
    "SELECTION_RELATIVE_RMS",
    "SELECTION_SIGMA_PX",
    "ErrorAccumulator",
    "EvalFrame",
    "IntrinsicsLike",
    "Reference",
    "check_float_depth",
    "d415_intrinsics",
    "deproject",
    "depth_edges",
    "edge_band",
    "focal_centre",
    "normal_angles_deg",
    "normals_from_depth",
    "prepare_reference",
    "real_frame_checks",
]

log = logging.getLogger(__name__)

U16 = npt.NDArray[np.uint16]
F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]
IntrinsicsLike = Intrinsics | tuple[float, float, float, float]

EDGE_SPAN = 0.04  # a 3x3 truth neighbourhood spanning more than this share of its depth: an edge
EDGE_BAND_PX = 2  # the edge band: within this many pixels (Chebyshev) of a true edge
FLYING_MM = 100.0  # farther than this from the true depth (along z): a flying pixel
NORMAL_LIMITS_DEG = (10.0, 20.0, 30.0)
_HIST_BINS_PER_DEG = 10  # the normal-angle histogram (for the median): 0.1 degree bins


def focal_centre(k: IntrinsicsLike) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels, from Intrinsics or such a tuple."""
    if isinstance(k, Intrinsics):
        return k.fx, k.fy, k.cx, k.cy
    fx, fy, cx, cy = k
    return float(fx), float(fy), float(cx), float(cy)


@dataclass(frozen=True)
class EvalFrame:
    """One frame of an evaluation or tuning split: what a denoiser gets, and the truth.

    Temporal filters keep state per `sequence` and need a sequence's frames in `index` order,
    so frames carry both; `family` and `noise` name the report's table the frame belongs to.
    """

    raw: U16  # (H, W) millimetres, 0 = no measurement
    truth: U16  # (H, W) millimetres, 0 = unknown
    intrinsics: Intrinsics
    family: str  # kind of data, e.g. "mock-rig"
    noise: str  # noise setting, e.g. "high_accuracy"
    sequence: str  # frames of one sequence are consecutive captures of one camera
    index: int  # position in the sequence


def depth_edges(truth: U16, span: float = EDGE_SPAN) -> Mask:
    """(H, W) True where the truth has a depth edge.

    A truth-valid pixel is an edge when its 3x3 neighbourhood (valid neighbours only) spans more
    than `span` of the nearest depth in it, or when a neighbour's truth is unknown: next to an
    unknown truth we cannot tell a smooth surface from a discontinuity (rendered truth is unknown
    where nothing was hit, i.e. beyond a silhouette), so such pixels are kept out of "elsewhere"
    rather than counted as flat. The image border is not an edge. The 4 % default matches the
    mock D415's own edge rule; a surface has to be tilted past about 84 degrees from the view
    direction before its 3x3 span exceeds it at D415 focal lengths.
    """
    check_z16(truth)
    z = truth.astype(np.float32)
    valid = truth > 0
    kernel = np.ones((3, 3), np.uint8)
    # erode/dilate pad with the neutral value, so the border never makes an edge
    z_max = cv2.dilate(z, kernel)
    z_min = cv2.erode(np.where(valid, z, np.float32(np.inf)), kernel)
    unknown_near = cv2.erode(valid.astype(np.uint8), kernel) == 0
    return valid & ((z_max - z_min > span * z_min) | unknown_near)


def edge_band(truth: U16, width_px: int = EDGE_BAND_PX, span: float = EDGE_SPAN) -> Mask:
    """(H, W) True within `width_px` pixels (a square neighbourhood) of a true depth edge."""
    edges = depth_edges(truth, span).astype(np.uint8)
    size = 2 * width_px + 1
    return cv2.dilate(edges, np.ones((size, size), np.uint8)) > 0


def deproject(depth_mm: U16 | F32, k: IntrinsicsLike) -> F32:
    """(H, W, 3) camera-frame points in millimetres (pinhole; the D415's depth has no distortion)."""
    fx, fy, cx, cy = focal_centre(k)
    h, w = depth_mm.shape
    z = depth_mm.astype(np.float32)
    xn = ((np.arange(w, dtype=np.float32) - np.float32(cx)) / np.float32(fx))[None, :]
    yn = ((np.arange(h, dtype=np.float32) - np.float32(cy)) / np.float32(fy))[:, None]
    return np.stack([xn * z, yn * z, z], axis=-1)


def normals_from_depth(depth_mm: U16, k: IntrinsicsLike) -> tuple[F32, Mask]:
    """Unit surface normals (H, W, 3) and where they are defined (H, W).

    The normal is the cross product of the central differences of the deprojected points
    (right minus left, below minus above); it needs the four neighbours valid, so it is
    undefined on the border and next to holes. Its direction is consistent (away from the camera
    for a surface facing it), so two maps' normals can be compared by their plain angle.
    """
    check_z16(depth_mm)
    points = deproject(depth_mm, k)
    valid = depth_mm > 0
    h, w = depth_mm.shape
    normals = np.zeros((h, w, 3), np.float32)
    ok = np.zeros((h, w), bool)
    du = points[1:-1, 2:] - points[1:-1, :-2]  # (H-2, W-2, 3)
    dv = points[2:, 1:-1] - points[:-2, 1:-1]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1)
    inner = valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1] & (norm > 0)
    normals[1:-1, 1:-1] = n / np.maximum(norm, np.float32(1e-12))[..., None]
    ok[1:-1, 1:-1] = inner
    return normals, ok


def normal_angles_deg(a: F32, b: F32) -> F32:
    """Angles (degrees) between unit normals of the same shape (..., 3)."""
    cos = np.clip(np.einsum("...k,...k->...", a, b), -1.0, 1.0)
    return np.degrees(np.arccos(cos)).astype(np.float32)


@dataclass(frozen=True)
class Reference:
    """What the metrics need of one frame's raw depth and truth, computed once per frame so that
    a grid search over many denoisers does not redo it."""

    raw: U16  # (H, W) mm
    truth: U16  # (H, W) mm
    intrinsics: tuple[float, float, float, float]  # fx, fy, cx, cy
    scored: Mask  # (H, W) valid in raw and truth: where errors are measured
    band: Mask  # (H, W) the edge band (see `edge_band`)
    edges: Mask  # (H, W) true edge pixels, where the truth's normal is undefined
    truth_normals: F32  # (H, W, 3)
    truth_normal_ok: Mask  # (H, W)


def prepare_reference(raw_mm: U16, truth_mm: U16, k: IntrinsicsLike) -> Reference:
    """The per-frame part of the metrics (masks, edge band, the truth's normals) of `raw_mm`
    and `truth_mm`, both `(H, W)` z16 millimetres (0 = invalid / unknown)."""
    sizes = check_shape("raw", raw_mm, "H W", dtype=np.uint16)
    check_shape("truth", truth_mm, "H W", sizes, dtype=np.uint16)
    edges = depth_edges(truth_mm)
    size = 2 * EDGE_BAND_PX + 1
    band = cv2.dilate(edges.astype(np.uint8), np.ones((size, size), np.uint8)) > 0
    normals, ok = normals_from_depth(truth_mm, k)
    return Reference(
        raw=raw_mm,
        truth=truth_mm,
        intrinsics=focal_centre(k),
        scored=(raw_mm > 0) & (truth_mm > 0),
        band=band,
        edges=edges,
        truth_normals=normals,
        truth_normal_ok=ok & ~edges,
    )


def _hist_bins() -> int:
    return 180 * _HIST_BINS_PER_DEG + 1


@dataclass
class ErrorAccumulator:
    """Sums of the error against the truth over frames; `result()` turns them into metrics.

    Pixels measured ("scored"): valid in raw, truth and estimate. A denoiser must keep every
    valid pixel (the DepthDenoiser contract), so the estimate-valid condition only matters for a
    broken one, and then `dropped` and `valid_kept` say so: its errors are over fewer pixels.
    All sums are pixel counts or pixel sums, so frames of different sizes and accumulators of
    separate runs combine exactly (`merge`).

    Definitions: the edge band is `edge_band` of the truth (2 px around `depth_edges`), and
    "elsewhere" is the rest of the scored pixels. Normals (`normals_from_depth`) are compared
    where both maps define one and the pixel is not itself a true edge (there the truth's
    central differences straddle the discontinuity and its normal means nothing). Flying:
    |estimate - truth| > FLYING_MM as a depth (z) difference, not a Euclidean distance to the
    true surface: along the viewing ray the distance is larger by sqrt(1 + x_n^2 + y_n^2)
    (up to about 1.26 at the corners of a D415 frame), and normal to a tilted surface smaller.
    """

    frames: int = 0
    pixels: int = 0  # scored pixels
    abs_sum: float = 0.0  # mm
    sq_sum: float = 0.0  # mm^2
    band_pixels: int = 0
    band_abs_sum: float = 0.0
    band_sq_sum: float = 0.0
    flying: int = 0  # scored pixels with |estimate - truth| > FLYING_MM
    normal_pixels: int = 0
    normal_deg_sum: float = 0.0
    normal_under: list[int] = field(default_factory=lambda: [0] * len(NORMAL_LIMITS_DEG))
    normal_hist: npt.NDArray[np.int64] = field(
        default_factory=lambda: np.zeros(_hist_bins(), np.int64)
    )
    raw_invalid: int = 0  # pixels where raw is 0
    filled: int = 0  # ... and the estimate is not: a hole the denoiser filled (must stay 0)
    raw_valid: int = 0
    kept: int = 0  # raw-valid pixels that stay valid
    dropped: int = 0  # raw- and truth-valid pixels the estimate invalidated

    def add(self, estimate_mm: U16, raw_mm: U16, truth_mm: U16, k: IntrinsicsLike) -> None:
        """Add one frame: the denoiser's output for `raw_mm`, against `truth_mm` (all three
        `(H, W)` z16 millimetres)."""
        self.add_reference(estimate_mm, prepare_reference(raw_mm, truth_mm, k))

    def add_reference(self, estimate_mm: U16, ref: Reference) -> None:
        """`add` with the frame's reference prepared beforehand (`prepare_reference`)."""
        h, w = ref.raw.shape
        check_shape("estimate", estimate_mm, "H W", {"H": h, "W": w}, dtype=np.uint16)
        est_valid = estimate_mm > 0
        raw_valid = ref.raw > 0
        scored = ref.scored & est_valid
        self.frames += 1
        self.raw_valid += int(raw_valid.sum())
        self.kept += int((raw_valid & est_valid).sum())
        self.raw_invalid += int((~raw_valid).sum())
        self.filled += int((~raw_valid & est_valid).sum())
        self.dropped += int((ref.scored & ~est_valid).sum())

        diff = estimate_mm[scored].astype(np.float64) - ref.truth[scored].astype(np.float64)
        in_band = ref.band[scored]
        absd = np.abs(diff)
        sq = np.square(diff)
        self.pixels += int(diff.size)
        self.abs_sum += float(absd.sum())
        self.sq_sum += float(sq.sum())
        self.band_pixels += int(in_band.sum())
        self.band_abs_sum += float(absd[in_band].sum())
        self.band_sq_sum += float(sq[in_band].sum())
        self.flying += int((absd > FLYING_MM).sum())

        normals, ok = normals_from_depth(estimate_mm, ref.intrinsics)
        use = scored & ok & ref.truth_normal_ok
        angles = normal_angles_deg(normals[use], ref.truth_normals[use])
        self.normal_pixels += int(angles.size)
        self.normal_deg_sum += float(angles.astype(np.float64).sum())
        for i, limit in enumerate(NORMAL_LIMITS_DEG):
            self.normal_under[i] += int((angles < limit).sum())
        bins = np.minimum((angles * _HIST_BINS_PER_DEG).astype(np.int64), _hist_bins() - 1)
        self.normal_hist += np.bincount(bins, minlength=_hist_bins())

    def merge(self, other: ErrorAccumulator) -> None:
        """Add another accumulator's frames to this one."""
        for f in fields(self):
            mine, theirs = getattr(self, f.name), getattr(other, f.name)
            if isinstance(mine, list):
                setattr(self, f.name, [a + b for a, b in zip(mine, theirs, strict=True)])
            else:
                setattr(self, f.name, mine + theirs)

    def result(self) -> dict[str, Any]:
        """The metrics, pixel-weighted over all frames added (None where nothing was measured).

        Keys: frames, pixels, mae_mm, rmse_mm, edge_band {mae_mm, rmse_mm, share},
        elsewhere {mae_mm, rmse_mm}, normals {mean_deg, median_deg, under_10, under_20,
        under_30, pixels}, flying_share, invalid_stays_invalid {violations, share},
        valid_kept, dropped.
        """
        out_pixels = self.pixels - self.band_pixels
        hist_cum = np.cumsum(self.normal_hist)
        median = (
            float(np.searchsorted(hist_cum, (self.normal_pixels + 1) / 2) + 0.5)
            / _HIST_BINS_PER_DEG
            if self.normal_pixels
            else None
        )
        return {
            "frames": self.frames,
            "pixels": self.pixels,
            "mae_mm": _mean(self.abs_sum, self.pixels),
            "rmse_mm": _root_mean(self.sq_sum, self.pixels),
            "edge_band": {
                "mae_mm": _mean(self.band_abs_sum, self.band_pixels),
                "rmse_mm": _root_mean(self.band_sq_sum, self.band_pixels),
                "share": _share(self.band_pixels, self.pixels),
            },
            "elsewhere": {
                "mae_mm": _mean(self.abs_sum - self.band_abs_sum, out_pixels),
                "rmse_mm": _root_mean(self.sq_sum - self.band_sq_sum, out_pixels),
            },
            "normals": {
                "mean_deg": _mean(self.normal_deg_sum, self.normal_pixels, 3),
                "median_deg": None if median is None else round(median, 2),
                **{
                    f"under_{limit:g}": _share(n, self.normal_pixels)
                    for limit, n in zip(NORMAL_LIMITS_DEG, self.normal_under, strict=True)
                },
                "pixels": self.normal_pixels,
            },
            "flying_share": _share(self.flying, self.pixels),
            "invalid_stays_invalid": {
                "violations": self.filled,
                "share": _share(self.filled, self.raw_invalid),
            },
            "valid_kept": _share(self.kept, self.raw_valid),
            "dropped": self.dropped,
        }


def _mean(total: float, n: int, digits: int = 4) -> float | None:
    return round(total / n, digits) if n else None


def _root_mean(total: float, n: int, digits: int = 4) -> float | None:
    return round(float(np.sqrt(max(total, 0.0) / n)), digits) if n else None


def _share(part: int, whole: int) -> float | None:
    return round(part / whole, 6) if whole else None


def check_float_depth(depth_m: npt.NDArray[np.floating[Any]], max_m: float = 65.535) -> dict[str, Any]:  # fmt: skip
    """Counts of values a float depth map (a model's output, `(H, W)` metres) must not hold.

    uint16 maps cannot hold NaN or infinity, but a network's float output can, and casting it
    to z16 silently turns those into arbitrary depths. 0 is allowed (no measurement); negative
    depths and depths beyond what z16 millimetres can hold (`max_m`) are counted too.
    """
    arr = np.asarray(depth_m)
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"expected a float depth map, got {arr.dtype}")
    finite = np.isfinite(arr)
    nan = int(np.isnan(arr).sum())
    posinf = int(np.isposinf(arr).sum())
    neginf = int(np.isneginf(arr).sum())
    with np.errstate(invalid="ignore"):
        negative = int((finite & (arr < 0)).sum())
        over = int((finite & (arr > max_m)).sum())
    return {
        "pixels": int(arr.size),
        "nan": nan,
        "posinf": posinf,
        "neginf": neginf,
        "negative": negative,
        "over_range": over,
        "ok": nan + posinf + neginf + negative + over == 0,
    }


# --- real frames, no truth --------------------------------------------------------------------

PLANE_WINDOW_PX = 11
SELECTION_SIGMA_PX = 2.5  # the Gaussian that makes the copy of raw that windows are chosen on
SELECTION_RELATIVE_RMS = 0.0015  # flat: that copy's plane-fit RMS residual under this * depth


def _plane_projector(window: int) -> F64:
    """(n, n) the matrix that maps a window's depths (n = window^2, row-major) to their
    residuals from the least-squares plane z = a u + b v + c."""
    v, u = np.mgrid[0:window, 0:window].astype(np.float64)
    a = np.stack([u.ravel(), v.ravel(), np.ones(window * window)], axis=1)  # (n, 3)
    hat = a @ np.linalg.pinv(a)
    return np.eye(window * window) - hat


def _tiles(arr: npt.NDArray[Any], window: int) -> npt.NDArray[Any]:
    """(rows, cols, window * window): non-overlapping window x window tiles, row-major."""
    h, w = arr.shape
    rows, cols = h // window, w // window
    cut = arr[: rows * window, : cols * window]
    return cut.reshape(rows, window, cols, window).swapaxes(1, 2).reshape(rows, cols, -1)


def _masked_gaussian(depth_mm: U16, sigma_px: float) -> F32:
    """Gaussian blur of the valid pixels only (normalised by the blurred validity)."""
    valid = (depth_mm > 0).astype(np.float32)
    z = depth_mm.astype(np.float32)
    num = cv2.GaussianBlur(z, (0, 0), sigma_px)
    den = cv2.GaussianBlur(valid, (0, 0), sigma_px)
    return np.where(den > 1e-3, num / np.maximum(den, 1e-3), 0).astype(np.float32)


def real_frame_checks(
    estimate_mm: U16,
    raw_mm: U16,
    k: IntrinsicsLike,
    window: int = PLANE_WINDOW_PX,
    selection_sigma_px: float = SELECTION_SIGMA_PX,
    selection_relative_rms: float = SELECTION_RELATIVE_RMS,
) -> dict[str, Any]:
    """Checks of a denoiser on a real frame, which has no truth: `estimate_mm` and `raw_mm`
    `(H, W)` z16 millimetres, `k` the frame's intrinsics.

    Holes: `invalid_stays_invalid` (raw 0, estimate not: must be 0) and `valid_kept`.

    Flatness: residual of local planes, the same windows for raw and estimate. The image is cut
    into non-overlapping `window` x `window` tiles; a tile is used when it is fully valid in
    raw and estimate and "flat". Flat is decided on raw only, never on an estimate: on a copy
    of raw blurred by a Gaussian of `selection_sigma_px` (valid pixels only), the tile's
    plane-fit RMS residual must be below `selection_relative_rms` of its mean depth. The blur
    takes out the pixel-scale noise, so the choice leans on the surface's shape more than on
    how noisy raw happened to be there (choosing on raw's own residual would keep exactly the
    tiles where raw was lucky, and flatter it); a step edge inside a tile stays far from planar
    when blurred, so it is rejected. The threshold (0.15 % of depth, 3.75 mm at 2.5 m) sits
    above a D415's typical tile residual, so it mostly rejects shape, not noise. It is not
    neutral, though: much of a D415's noise is correlated over several pixels and survives the
    blur (on the real M11 frame the selection copy keeps about half of raw's residual), so
    tiles where that noise was low are somewhat favoured, which flatters raw and every
    estimator alike; and an estimator that behaves like that Gaussian blur has residuals near
    the selection copy's, which the threshold caps, so `selection_rms_mm` (that copy's own
    residual on the same tiles) is reported for reference. A filter that blurs edges away also
    looks good here: read this next to the edge metrics measured against truth.

    The plane is z = a u + b v + c fitted by least squares in depth over the tile's pixels
    (u, v in pixels; the perspective curvature of a 3D plane over 11 px is far below the
    noise). `raw_rms_mm` / `estimate_rms_mm` pool the squared residuals of all tiles with
    the fit's degrees of freedom taken out (n - 3 per tile), so for white noise they estimate
    its sigma; `*_relative` is the same with each residual divided by its tile's mean depth,
    which weighs near and far tiles alike (D415 noise grows with depth squared).
    `k` is accepted for symmetry with the truth metrics and recorded; the depth-space fit does
    not need it.
    """
    check_z16(estimate_mm)
    check_z16(raw_mm)
    if estimate_mm.shape != raw_mm.shape:
        raise ValueError(f"estimate {estimate_mm.shape} and raw {raw_mm.shape} differ in shape")
    raw_valid = raw_mm > 0
    est_valid = estimate_mm > 0
    filled = int((~raw_valid & est_valid).sum())

    projector = _plane_projector(window)
    raw_t = _tiles(raw_mm, window).astype(np.float64)  # (rows, cols, n)
    est_t = _tiles(estimate_mm, window).astype(np.float64)
    sel_t = _tiles(_masked_gaussian(raw_mm, selection_sigma_px), window).astype(np.float64)
    full = (raw_t > 0).all(axis=-1) & (est_t > 0).all(axis=-1)
    mean_z = np.where(full, raw_t.mean(axis=-1), 1.0)
    n = window * window
    dof = n - 3
    sel_res = sel_t @ projector  # residuals (the projector is symmetric)
    sel_rms = np.sqrt(np.square(sel_res).sum(axis=-1) / dof)
    flat = full & (sel_rms < selection_relative_rms * mean_z)
    count = int(flat.sum())

    def pooled(tiles: F64) -> tuple[float | None, float | None, list[float]]:
        res = tiles[flat] @ projector  # (count, n)
        if not count:
            return None, None, []
        per_tile = np.sqrt(np.square(res).sum(axis=-1) / dof)
        rms = float(np.sqrt(np.square(res).sum() / (count * dof)))
        rel = float(np.sqrt(np.square(res / mean_z[flat][:, None]).sum() / (count * dof)))
        return round(rms, 4), round(rel, 7), per_tile.tolist()

    raw_rms, raw_rel, raw_tiles = pooled(raw_t)
    est_rms, est_rel, est_tiles = pooled(est_t)
    sel_rms_pooled, _, _ = pooled(sel_t)
    fx, fy, cx, cy = focal_centre(k)
    return {
        "invalid_stays_invalid": {
            "violations": filled,
            "share": _share(filled, int((~raw_valid).sum())),
        },
        "valid_kept": _share(int((raw_valid & est_valid).sum()), int(raw_valid.sum())),
        "plane_fit": {
            "windows": count,
            "window_px": window,
            "candidates": int(full.sum()),  # tiles fully valid in raw and estimate
            "raw_rms_mm": raw_rms,
            "estimate_rms_mm": est_rms,
            "raw_relative": raw_rel,
            "estimate_relative": est_rel,
            "raw_median_window_rms_mm": _median(raw_tiles),
            "estimate_median_window_rms_mm": _median(est_tiles),
            "selection_rms_mm": sel_rms_pooled,
            "criterion": (
                f"{window}x{window} tiles fully valid; Gaussian({selection_sigma_px:g} px) copy of"
                f" raw has plane-fit RMS < {selection_relative_rms:g} x depth"
            ),
        },
        "intrinsics": {"fx": fx, "fy": fy, "cx": cx, "cy": cy},
    }


def _median(values: list[float]) -> float | None:
    return round(float(np.median(values)), 4) if values else None


def d415_intrinsics(
    repository_json: str | list[dict[str, Any]], device: str, width: int, height: int
) -> Intrinsics:
    """A D415's factory depth intrinsics from a device-repository JSON (its text, or the list it
    holds) at `width` x `height`, as the paper's loader computes them: its 1280x720 matrix
    divided plainly (`recording/device_repository.py`). KeyError for an unknown device."""
    return repository_intrinsics(parse_repository(repository_json), device, width, height)
