"""Builds the denoiser a config asks for: the network, or a classical filter."""

from __future__ import annotations

import logging
from pathlib import Path

from capture_service.config import DenoiserConfig
from capture_service.denoise import FULL_MODEL, GPU_PROVIDERS, SHIPPED_MODEL
from capture_service.denoise.baselines import BilateralDenoiser
from capture_service.denoise.runtime import PROVIDERS, Denoiser, gpu_available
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
    if config.model is not None:
        return _load(config.model, config, frame_shape)
    wanted = default_model(config)
    # the full model only where it really runs on a GPU, else the fast one
    for model in dict.fromkeys((wanted, SHIPPED_MODEL)):
        if not model.is_file():
            continue
        denoiser = _load(model, config, frame_shape)
        on_gpu = set(denoiser.providers) & {PROVIDERS[p] for p in GPU_PROVIDERS}
        if model == FULL_MODEL and not on_gpu and SHIPPED_MODEL.is_file():
            log.info(
                "%s would run on %s, not a GPU: denoising with %s instead",
                model.name, ", ".join(denoiser.providers), SHIPPED_MODEL.name,
            )  # fmt: skip
            continue
        return denoiser
    # denoising is on by default: an install that lost its model still captures
    log.warning(
        "no denoising: the shipped model %s is missing (an incomplete install: reinstall "
        "capture-service); name a model in denoiser.model, or pass --no-denoise",
        SHIPPED_MODEL,
    )
    return None


def _load(model: Path, config: DenoiserConfig, frame_shape: tuple[int, int]) -> Denoiser:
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
    """The shipped model a config that names none asks for: the full one where onnxruntime
    has one of the GPU providers the config asks for (it keeps up there), else the fast one.
    (`build_denoiser` still takes the fast one if the full one then runs on the CPU.)"""
    wanted = [p for p in config.providers if p in GPU_PROVIDERS]
    if config.engine != "openvino" and wanted and gpu_available(wanted):
        return FULL_MODEL
    return SHIPPED_MODEL
