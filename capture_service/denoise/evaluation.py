"""Denoising quality on held-out mock-rig frames, against the mock's clean depth (torch-free)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from capture_service.config import default_mock_config
from capture_service.denoise.baselines import BilateralDenoiser
from capture_service.denoise.runtime import Denoiser
from capture_service.denoise.stage import DepthDenoiser
from capture_service.sources.mock.rig import MockRig
from capture_service.sources.realsense.sdk import RealSenseUnavailable

log = logging.getLogger(__name__)

HELD_OUT_SEED = 7  # another world: balloons, person and noise no training run has seen


def mock_rig(seed: int) -> MockRig:
    config = default_mock_config()
    config.mock.seed = seed
    return MockRig(config)


def evaluate(
    model_path: Path,
    frames_per_camera: int = 10,
    engine: str = "onnxruntime",
    precision: str = "fp32",
) -> dict[str, Any]:
    """MAE / RMSE (mm) of raw, bilateral, librealsense's filters (where pyrealsense2 loads)
    and the model (run by `engine` in `precision`) against the clean depth, over pixels valid
    in the raw frame and the truth, on held-out mock frames (another seed)."""
    denoisers: dict[str, DepthDenoiser] = {"bilateral": BilateralDenoiser()}
    try:
        from capture_service.denoise.realsense_filters import RealSenseFilterDenoiser

        denoisers["realsense"] = RealSenseFilterDenoiser()
    except RealSenseUnavailable as exc:
        log.warning("leaving out librealsense's filters: %s", exc)
    model = Denoiser(model_path, engine=engine, precision=precision)
    denoisers["model"] = model
    rig = mock_rig(HELD_OUT_SEED)
    sums = {k: [0.0, 0.0] for k in ("raw", *denoisers)}
    pixels = 0
    for cam in rig.cameras:
        for j in range(0, 30 * frames_per_camera, 30):
            for d in denoisers.values():
                if getattr(d, "temporal", False):  # give it the two frames before, as live
                    for prev in (j - 2, j - 1):
                        if prev >= 0:
                            d.denoise(cam.capture(prev).depth, 0.001, cam.name)
            shot = cam.capture(j)
            valid = (shot.depth > 0) & (shot.truth > 0)
            truth = shot.truth[valid].astype(np.float64)
            estimates = {"raw": shot.depth}
            estimates.update(
                {k: d.denoise(shot.depth, 0.001, cam.name) for k, d in denoisers.items()}
            )
            for k, est in estimates.items():
                diff = est[valid].astype(np.float64) - truth
                sums[k][0] += float(np.abs(diff).sum())
                sums[k][1] += float(np.square(diff).sum())
            pixels += int(valid.sum())
    return {
        "held_out": f"mock rig seed {HELD_OUT_SEED}, 4 cameras x {frames_per_camera} frames, 640x360",
        "pixels": pixels,
        "model_run_by": model.providers,
        **{
            k: {"mae_mm": round(a / pixels, 2), "rmse_mm": round(float(np.sqrt(b / pixels)), 2)}
            for k, (a, b) in sums.items()
        },
    }
