"""Synchronised multi-view sets as the denoiser's training and evaluation read them.

Both their sources build them: the procedural worlds of the mock rig (`sources/mock/worlds/`)
and recorded or exported sets on disk (`recording/dataset.py`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from capture_service.frames import Intrinsics

__all__ = ["View", "WorldSet"]

U8 = npt.NDArray[np.uint8]
U16 = npt.NDArray[np.uint16]
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class View:
    """One camera's frame of a world: what the sensor reports and what is really there."""

    camera: str
    depth: U16  # (H, W) z16 millimetres, 0 = invalid
    ir: U8  # (H, W) left infrared, pixel-aligned with depth
    truth: U16  # (H, W) clean depth where the sensor could measure at all, mm (0 = unknown)
    intrinsics: Intrinsics
    T_rig_camera: F64  # (4, 4) camera-to-rig


@dataclass(frozen=True)
class WorldSet:
    """Every camera's view of one world at one instant: a synchronised multi-view set."""

    family: str  # the procedural family, or where a recorded set came from
    noise: str
    seed: int
    views: list[View]
