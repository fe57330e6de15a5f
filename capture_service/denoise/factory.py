"""Builds the denoiser a config asks for: the network, or a classical filter."""

from __future__ import annotations

import logging
from pathlib import Path

from capture_service.config import DenoiserConfig
from capture_service.denoise import FULL_MODEL, GPU_PROVIDERS, SHIPPED_MODEL
from capture_service.denoise.baselines import BilateralDenoiser
from capture_service.denoise.runtime import Denoiser, gpu_available
from capture_service.denoise.stage import WORKER_NICE, DepthDenoiser

__all__ = ["build_denoiser", "default_model"]

log = logging.getLogger(__name__)


def build_denoiser(config: DenoiserConfig, frame_shape: tuple[int, int]) -> DepthDenoiser | None:
    """The denoiser of `config`, warmed up for frames of `frame_shape` (H, W); None when
    denoising is off."""
    if not config.enabled:
        return None
    if config.kind == "bilateral":
        return BilateralDenoiser()
    if config.kind == "realsense":
        from capture_service.denoise.realsense_filters import RealSenseFilterDenoiser

        return RealSenseFilterDenoiser()
    model = config.model
    if model is None:
        model = default_model(config)
        if not model.is_file():
            # denoising is on by default: an install that lost its model still captures
            log.warning(
                "no denoising: the shipped model %s is missing (an incomplete install: "
                "reinstall capture-service); name a model in denoiser.model, or pass "
                "--no-denoise",
                model,
            )
            return None
    return Denoiser(
        model,
        engine=config.engine,
        precision=config.precision,
        providers=config.providers,
        # one thread per worker by default, and the engine's threads run niced like the
        # workers: capture keeps its rate, denoising takes what CPU is left
        threads=config.threads or 1,
        streams=config.workers,
        nice=WORKER_NICE,
        warmup_shape=frame_shape,
    )


def default_model(config: DenoiserConfig) -> Path:
    """The shipped model a config that names none gets: the full one where onnxruntime has
    one of the GPU providers the config asks for (it keeps up there), else the fast one."""
    wanted = [p for p in config.providers if p in GPU_PROVIDERS]
    if config.engine != "openvino" and wanted and gpu_available(wanted):
        return FULL_MODEL
    return SHIPPED_MODEL
