"""Builds the denoiser a config asks for: the network, or a classical filter."""

from __future__ import annotations

import logging

from capture_service.config import DenoiserConfig
from capture_service.denoise import SHIPPED_MODEL
from capture_service.denoise.baselines import BilateralDenoiser
from capture_service.denoise.runtime import Denoiser
from capture_service.denoise.stage import WORKER_NICE, DepthDenoiser

__all__ = ["build_denoiser"]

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
        if not SHIPPED_MODEL.is_file():
            # denoising is on by default: an install that lost its model still captures
            log.warning(
                "no denoising: the shipped model %s is missing (an incomplete install: "
                "reinstall capture-service); name a model in denoiser.model, or pass "
                "--no-denoise",
                SHIPPED_MODEL,
            )
            return None
        model = SHIPPED_MODEL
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
