"""Named noise settings: the D415 model's parameters and the light, drawn per sample; which
settings train, which choose designs (validation) and which are held out for the test."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from capture_service.sources.mock.d415 import PRESETS, Preset

__all__ = [
    "HELD_OUT_NOISE",
    "NOISE",
    "TRAIN_NOISE",
    "VALIDATION_NOISE",
    "Lighting",
]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U16 = npt.NDArray[np.uint16]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class Lighting:
    """IR exposure: ambient share and emitter power (dots fade sooner with less)."""

    ambient: float = 0.18
    emitter: float = 1.6


def _train_noise(rng: np.random.Generator) -> tuple[Preset, Lighting]:
    """The D415 model with every parameter drawn per sample: a range of noise, not one level."""
    # the datasheet's 0.08 px sub-pixel RMS is the middle of the range, not its edge; how much
    # of the error is correlated over matching windows varies as widely between scenes
    preset = Preset(
        subpixel=rng.uniform(0.03, 0.13),
        contrast_threshold=rng.uniform(5.0, 14.0),
        edge_invalid=rng.uniform(0.3, 0.95),
        confidence_noise=rng.uniform(1.5, 3.5),
        correlated_share=rng.uniform(0.1, 0.8),
        edge_span=rng.uniform(0.03, 0.06),
        # a real D415 keeps many pixels on an edge line on their own surface: a network that
        # only ever saw flying ones learns to move every edge pixel
        edge_fly=rng.uniform(0.1, 1.0),
    )
    return preset, Lighting(rng.uniform(0.1, 0.3), rng.uniform(1.0, 2.2))


def _fixed(preset: Preset, lighting: Lighting = Lighting()) -> Callable[..., tuple[Preset, Lighting]]:  # fmt: skip
    return lambda rng: (preset, lighting)


NOISE: dict[str, Callable[[np.random.Generator], tuple[Preset, Lighting]]] = {
    "d415_random": _train_noise,
    # the mock rig's default preset: inside the training ranges
    "d415_high_accuracy": _fixed(PRESETS["high_accuracy"]),
    # rougher matching than training ever drew, and most edge pixels fly rather than vanish
    "d415_rough": _fixed(
        Preset(
            subpixel=0.16,
            contrast_threshold=4.0,
            edge_invalid=0.15,
            confidence_noise=3.0,
            correlated_share=0.5,
        ),
        Lighting(0.25, 1.8),
    ),
    # another structured-light sensor: 75 mm baseline, 1/8-pixel disparity steps
    "wide_baseline_coarse": _fixed(
        Preset(
            subpixel=0.09,
            contrast_threshold=7.0,
            edge_invalid=0.5,
            confidence_noise=2.0,
            baseline_m=0.075,
            subpixel_steps=8,
            correlated_share=0.3,
            edge_span=0.05,
        ),
        Lighting(0.2, 1.6),
    ),
    # for choosing designs (with the validation family), never for training or the test:
    # rough matching past the training ranges, where neighbours on one surface differ by
    # more than 2 % of their depth at 3 m, and smooth matching with most edge pixels dropped
    "validation_rough": _fixed(
        Preset(
            subpixel=0.2,
            contrast_threshold=5.0,
            edge_invalid=0.2,
            confidence_noise=3.0,
            correlated_share=0.4,
            edge_fly=0.8,
        ),
        Lighting(0.22, 1.7),
    ),
    "validation_smooth": _fixed(
        Preset(
            subpixel=0.05,
            contrast_threshold=9.0,
            edge_invalid=0.8,
            confidence_noise=2.0,
            correlated_share=0.3,
            edge_fly=0.3,
        ),
        Lighting(0.15, 2.0),
    ),
}
TRAIN_NOISE = ("d415_random",)
VALIDATION_NOISE = ("validation_rough", "validation_smooth")
HELD_OUT_NOISE = ("d415_high_accuracy", "d415_rough", "wide_baseline_coarse")
