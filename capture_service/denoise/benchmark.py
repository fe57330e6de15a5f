"""The held-out evaluation of denoisers: what `capture-service evaluate` runs (torch-free).

Every figure comes from data that training never sees: the scene families and noise settings
in `worlds.HELD_OUT_FAMILIES` and `worlds.HELD_OUT_NOISE`, with world seeds of their own. The
classical filters are tuned by grid search on a separate tuning split (other seeds of the same
held-out families and settings: more than fair to them), and then scored beside raw depth and
each model on the test split. Real D415 frames, which have no truth, get the checks that need
none (`quality.real_frame_checks`).

`verdict` states the acceptance criteria of the shipped model against these numbers.
"""

from __future__ import annotations

import json
import logging
import math
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from capture_service.denoise import DEFAULT_ENGINE
from capture_service.denoise.quality import EvalFrame
from capture_service.denoise.report import (
    RAW,
    FigureFrame,
    Method,
    evaluate_real,
    evaluate_synthetic,
    tuned_method,
    write_report,
)
from capture_service.denoise.runtime import Denoiser
from capture_service.denoise.stage import DepthDenoiser, close_denoiser
from capture_service.denoise.tuning import DEFAULT_GRIDS, tune_defaults
from capture_service.errors import UserError
from capture_service.fileio import write_atomic
from capture_service.frames import Intrinsics
from capture_service.recording.device_repository import FILENAME as REPOSITORY
from capture_service.recording.device_repository import read_repository, repository_intrinsics
from capture_service.sources.mock.worlds import HELD_OUT_FAMILIES, HELD_OUT_NOISE, WorldRenderer

__all__ = [
    "SEQUENCE_FRAMES",
    "TEST_SEED_BASE",
    "TUNING_SEED_BASE",
    "ModelSpec",
    "card_metrics",
    "combined_metrics",
    "held_out_frames",
    "read_real_frame",
    "run",
    "update_card",
    "verdict",
]

log = logging.getLogger(__name__)

TUNING_SEED_BASE = 2_500_000_000
TEST_SEED_BASE = 3_000_000_000
SEQUENCE_FRAMES = 3  # frames per camera and world: the temporal filter's history


@dataclass(frozen=True)
class ModelSpec:
    """A model to evaluate, run as the service would run it."""

    path: Path
    engine: str = DEFAULT_ENGINE
    precision: str = "fp32"

    def load(self) -> Denoiser:
        return Denoiser(self.path, engine=self.engine, precision=self.precision, threads=2)

    @property
    def name(self) -> str:
        suffix = "" if self.precision == "fp32" else f"+{self.precision}"
        # the engine is named where it is not the one the service runs by default
        engine = "" if self.engine == DEFAULT_ENGINE else f" ({self.engine})"
        return f"{self.path.stem}{suffix}{engine}"


def held_out_frames(
    split: str,
    worlds: int,
    cameras: int = 4,
    families: Sequence[str] = HELD_OUT_FAMILIES,
    noise: Sequence[str] = HELD_OUT_NOISE,
    frames: int = SEQUENCE_FRAMES,
) -> list[EvalFrame]:
    """The `split` ("tuning" or "test") frames: `worlds` worlds of every family and noise
    setting, `cameras` cameras each, `frames` consecutive frames per camera."""
    base = {"tuning": TUNING_SEED_BASE, "test": TEST_SEED_BASE}[split]
    renderer = WorldRenderer()
    out: list[EvalFrame] = []
    for fi, family in enumerate(families):
        for ni, setting in enumerate(noise):
            for w in range(worlds):
                seed = base + 10_000 * fi + 100 * ni + w
                rng = np.random.default_rng([seed, 0xE7A1])
                for index, clean in enumerate(renderer.clean_sequence(family, seed, frames)):
                    world = renderer.noisy(clean[:cameras], setting, rng, family, seed)
                    out.extend(
                        EvalFrame(
                            v.depth,
                            v.truth,
                            v.intrinsics,
                            family,
                            setting,
                            f"{family}/{setting}/{seed}/{v.camera}",
                            index,
                        )
                        for v in world.views
                    )
    return out


def read_real_frame(path: Path) -> tuple[np.ndarray, Intrinsics]:
    """A real D415 depth PNG (uint16 mm) and its intrinsics, from the `device_repository.json`
    beside it (the device is the file name's second part: `<id>_<device>_depth_<n>.png`), as
    the paper's loader computes them."""
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.dtype != np.uint16 or depth.ndim != 2:
        raise UserError(f"{path}: not a 16-bit single-channel depth PNG")
    repo = path.parent / REPOSITORY
    match = re.match(r"[^_]+_([^_]+)_", path.name)
    if not repo.is_file() or match is None:
        raise UserError(f"{path}: needs {REPOSITORY} beside it and a name <id>_<device>_...")
    height, width = depth.shape
    if width * 9 != height * 16:
        # the repository's matrices are of the 1280x720 mode; a 4:3 mode crops the view
        raise UserError(f"{path}: {width}x{height}, where a D415 frame of a 16:9 mode is needed")
    device = match.group(1)
    repository = read_repository(repo)
    if device not in repository:
        raise UserError(f"{path}: device {device!r} is not in {repo}; add it, or rename the file")
    return depth, repository_intrinsics(repository, device, width, height)


def _shared(denoiser: DepthDenoiser) -> Callable[[], DepthDenoiser]:
    """A maker that hands out one loaded model (stateless) instead of building a new one."""
    return lambda: denoiser


def combined_metrics(groups: list[dict[str, Any]], name: str) -> dict[str, float]:
    """One method's pixel-weighted MAE, RMSE, mean normal angle and flying share over all
    groups."""
    pixels = abs_sum = sq_sum = n_pixels = n_sum = fly = 0.0
    for g in groups:
        m = next(r["metrics"] for r in g["methods"] if r["name"] == name)
        p = m["pixels"]
        pixels += p
        abs_sum += m["mae_mm"] * p
        sq_sum += m["rmse_mm"] ** 2 * p
        fly += m["flying_share"] * p
        normals = m["normals"]
        if normals["mean_deg"] is not None:
            n_pixels += normals["pixels"]
            n_sum += normals["mean_deg"] * normals["pixels"]
    return {
        "mae_mm": round(abs_sum / pixels, 3),
        "rmse_mm": round(math.sqrt(sq_sum / pixels), 3),
        "normal_mean_deg": round(n_sum / max(n_pixels, 1), 3),
        "flying_share": round(fly / pixels, 6),
    }


def verdict(results: dict[str, Any], model: str) -> dict[str, Any]:
    """The shipped model's acceptance criteria on the held-out test split: RMSE at most 0.8x
    the best tuned filter's, MAE and mean normal angle below the best tuned filter's, never
    worse than raw (MAE and RMSE) in any family and setting, no flying pixels added, and
    invalid pixels stay invalid."""
    groups = results["synthetic"]
    overall = results["overall"]
    filters = [n for n, m in overall.items() if results["kinds"][n] == "filter"]
    if not filters:
        return {"model": model, "all_hold": None, "checks": {}, "note": "no tuned filter compared"}
    best_rmse = min(filters, key=lambda n: overall[n]["rmse_mm"])
    best_mae = min(filters, key=lambda n: overall[n]["mae_mm"])
    best_normal = min(filters, key=lambda n: overall[n]["normal_mean_deg"])
    me = overall[model]
    worse_than_raw, flying_added, invalid_filled = [], [], 0
    for g in groups:
        rows = {r["name"]: r["metrics"] for r in g["methods"]}
        mine, raw = rows[model], rows["raw"]
        where = f"{g['family']}/{g['noise']}"
        if mine["mae_mm"] > raw["mae_mm"] or mine["rmse_mm"] > raw["rmse_mm"]:
            worse_than_raw.append(where)
        if mine["flying_share"] > raw["flying_share"]:
            flying_added.append(where)
        invalid_filled += mine["invalid_stays_invalid"]["violations"]
    checks = {
        "rmse_at_most_0.8x_best_filter": me["rmse_mm"] <= 0.8 * overall[best_rmse]["rmse_mm"],
        "mae_below_best_filter": me["mae_mm"] < overall[best_mae]["mae_mm"],
        "normal_angle_below_best_filter": me["normal_mean_deg"]
        < overall[best_normal]["normal_mean_deg"],
        "never_worse_than_raw": not worse_than_raw,
        "no_flying_pixels_added": not flying_added,
        "invalid_stays_invalid": invalid_filled == 0,
    }
    return {
        "model": model,
        "rmse_ratio_to_best_filter": round(me["rmse_mm"] / overall[best_rmse]["rmse_mm"], 3),
        "best_filter": {"rmse": best_rmse, "mae": best_mae, "normal": best_normal},
        "worse_than_raw_in": worse_than_raw,
        "flying_added_in": flying_added,
        "checks": checks,
        "all_hold": all(checks.values()),
    }


def run(
    models: Sequence[ModelSpec],
    out_dir: Path,
    stem: str = "denoise_quality",
    test_worlds: int = 2,
    test_cameras: int = 4,
    tuning_worlds: int = 1,
    tuning_cameras: int = 2,
    real_frames: Sequence[Path] = (),
    filters: Sequence[str] = tuple(DEFAULT_GRIDS),
    grids: Mapping[str, Mapping[str, Sequence[Any]]] | None = None,
) -> dict[str, Any]:
    """Tune the filters, score everything on the held-out test split and the real frames,
    write `<stem>.json`, `.md` and `.png` into `out_dir`; return the results."""
    started = time.perf_counter()
    # each model loads (and compiles) once, before the long part, so a bad one fails early; a
    # network keeps no state from one frame to the next, so every group can share it
    loaded = {m.name: m.load() for m in models}
    run_by = {name: denoiser.providers for name, denoiser in loaded.items()}
    tuned: dict[str, Any] = {}
    tuning: list[EvalFrame] = []
    if filters:
        log.info("rendering the tuning split")
        tuning = held_out_frames("tuning", tuning_worlds, cameras=tuning_cameras)
        log.info("tuning %s on %d frames", ", ".join(filters), len(tuning))
        tuned = tune_defaults(tuning, names=filters, grids=grids)
    methods = [RAW, *(tuned_method(t) for t in tuned.values())]
    methods += [
        Method(
            m.name,
            "model",
            _shared(loaded[m.name]),
            {"model": m.path.name, "run_by": ", ".join(run_by[m.name])},
        )
        for m in models
    ]
    log.info("rendering the test split")
    test = held_out_frames("test", test_worlds, cameras=test_cameras)
    log.info("scoring %d methods on %d test frames", len(methods), len(test))
    synthetic = evaluate_synthetic(test, methods)
    kinds = {m.name: m.kind for m in methods}
    results: dict[str, Any] = {
        "meta": {
            "tuning_split": f"{len(tuning)} frames: {tuning_worlds} world(s) x {tuning_cameras} cameras x {SEQUENCE_FRAMES} frames per family and noise setting, seeds from {TUNING_SEED_BASE}",
            "test_split": f"{len(test)} frames: {test_worlds} worlds x {test_cameras} cameras x {SEQUENCE_FRAMES} frames per family and noise setting, seeds from {TEST_SEED_BASE}",
            "families": list(HELD_OUT_FAMILIES),
            "noise": list(HELD_OUT_NOISE),
            "date": time.strftime("%Y-%m-%d"),
        },
        "tuning": tuned,
        "synthetic": synthetic,
        "kinds": kinds,
    }
    results["overall"] = {m.name: combined_metrics(synthetic, m.name) for m in methods}
    results["verdicts"] = {m.name: verdict(results, m.name) for m in models}
    # one of each denoiser for the figure (models load in seconds); sequences keep their keys
    shown = {m.name: m.make() for m in methods if m.make is not None}
    try:
        figure = _figure_frames(test, shown)
        real = []
        for path in real_frames:
            depth, k = read_real_frame(path)
            real.append(evaluate_real(path.name, depth, k, methods))
            figure.append(FigureFrame(f"real D415: {path.name}", depth, None, _outputs(depth, shown, path.name)))  # fmt: skip
    finally:
        for d in shown.values():
            close_denoiser(d)
    results["real"] = real
    results["meta"]["seconds"] = round(time.perf_counter() - started, 1)
    write_report(results, out_dir, stem, figure)
    return results


def _outputs(depth: np.ndarray, denoisers: Mapping[str, DepthDenoiser], key: str) -> dict[str, np.ndarray]:  # fmt: skip
    return {name: d.denoise(depth, 0.001, key) for name, d in denoisers.items()}


def _figure_frames(frames: Sequence[EvalFrame], denoisers: Mapping[str, DepthDenoiser]) -> list[FigureFrame]:  # fmt: skip
    """The first camera's first frame of each family, under the first noise setting."""
    picked: dict[str, EvalFrame] = {}
    for f in frames:
        if f.noise == HELD_OUT_NOISE[0] and f.index == 0:
            picked.setdefault(f.family, f)
    return [
        FigureFrame(
            f"{f.family} / {f.noise}", f.raw, f.truth, _outputs(f.raw, denoisers, f.sequence)
        )
        for f in picked.values()
    ]


def card_metrics(results: dict[str, Any], model: str) -> dict[str, Any]:
    """What a model card records of an evaluation: the overall table and the verdict."""
    return {
        "held_out": results["meta"],
        "overall": results["overall"],
        "per_setting": {
            f"{g['family']}/{g['noise']}": {
                r["name"]: {k: r["metrics"][k] for k in ("mae_mm", "rmse_mm", "flying_share")}
                for r in g["methods"]
            }
            for g in results["synthetic"]
        },
        "tuned_filters": {n: t.params for n, t in results["tuning"].items()},
        "verdict": results["verdicts"][model],
    }


def update_card(model: Path, results: dict[str, Any], name: str) -> None:
    """Write the evaluation into the model card beside `model`. The card is covered by no
    checksum (the sha256 is of the .onnx), so this leaves the model loadable."""
    card_path = model.with_suffix(".json")
    card = json.loads(card_path.read_text())
    card["metrics"] = json.loads(json.dumps(card_metrics(results, name), default=_plain))
    write_atomic(card_path, (json.dumps(card, indent=2) + "\n").encode())


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if hasattr(obj, "__dataclass_fields__"):
        return {k: getattr(obj, k) for k in obj.__dataclass_fields__ if k != "table"}
    raise TypeError(f"not JSON: {type(obj).__name__}")
