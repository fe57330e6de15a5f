"""`WorldRenderer`: worlds through the rig's cameras, clean, then with one draw of a noise
setting (a synchronised multi-view set)."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from capture_service.calibration import RigCalibration, load_rig_calibration
from capture_service.frames import Intrinsics
from capture_service.multiview import View, WorldSet
from capture_service.sources.mock.d415 import D415DepthModel
from capture_service.sources.mock.render import (
    IR_GAIN,
    CameraRenderer,
)
from capture_service.sources.mock.scene import (
    DOT_TEXTURE_SIZE,
    DOT_TEXTURE_SPAN,
    PROJECTOR_POS,
    Scene,
    dot_texture,
)
from capture_service.sources.mock.worlds.families import FAMILIES
from capture_service.sources.mock.worlds.kernel import cast_world
from capture_service.sources.mock.worlds.noise import NOISE

__all__ = ["CleanView", "WorldRenderer", "warm_up"]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U16 = npt.NDArray[np.uint16]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class CleanView:
    camera: str
    depth: U16  # (H, W) clean millimetres
    radiance: F32  # (H, W) ambient IR before exposure: albedo x shading, without light level
    dots: F32  # (H, W) projected-dot intensity x albedo x falloff and incidence
    intrinsics: Intrinsics
    T_rig_camera: F64


class WorldRenderer:
    """Renders worlds through the rig's cameras at one resolution (640x360 by default)."""

    def __init__(
        self, width: int = 640, height: int = 360, calibration: RigCalibration | None = None
    ) -> None:
        self.calibration = calibration or load_rig_calibration()
        self.cameras = [
            (name, c.intrinsics.scaled(width, height), c.T_rig_camera)
            for name, c in self.calibration.cameras.items()
        ]
        self.width, self.height = width, height
        self._mock_scenes: dict[int, list[CameraRenderer]] = {}

    def clean(self, family: str, seed: int) -> list[CleanView]:
        """Clean depth and the IR's light terms of world `seed` of `family`, every camera."""
        try:
            build = FAMILIES[family]
        except KeyError:
            raise ValueError(f"unknown scene family {family!r} (known: {', '.join(FAMILIES)})") from None  # fmt: skip
        rng = np.random.default_rng([seed, 0x5CE4E])
        if build is None:
            return self._mock_room(seed, rng)
        return self.clean_table(build(rng))

    def clean_table(self, table: F64) -> list[CleanView]:
        """Clean depth and the IR's light terms of the primitives `table` (rows of `ROW`)."""
        views = []
        for name, k, T in self.cameras:
            depth = np.empty((k.height, k.width), np.uint16)
            radiance = np.empty((k.height, k.width), np.float32)
            dots = np.empty((k.height, k.width), np.float32)
            cast_world(
                np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), k.fx, k.fy,
                k.cx, k.cy, table, dot_texture(), PROJECTOR_POS, DOT_TEXTURE_SIZE / DOT_TEXTURE_SPAN, depth,
                radiance, dots,
            )  # fmt: skip
            views.append(CleanView(name, depth, radiance, dots, k, T))
        return views

    def clean_sequence(self, family: str, seed: int, frames: int, fps: float = 30.0) -> list[list[CleanView]]:  # fmt: skip
        """`frames` consecutive instants of world `seed`: the mock room moves, procedural
        worlds stand still (a still rig watching a still scene)."""
        if family != "mock_room":
            return [self.clean(family, seed)] * frames
        t0 = float(np.random.default_rng([seed, 0x5CE4E]).uniform(0, 600))
        return [self._mock_room(seed, None, t0 + i / fps) for i in range(frames)]

    def _mock_room(self, seed: int, rng: np.random.Generator | None, t: float | None = None) -> list[CleanView]:  # fmt: skip
        key = seed % 8  # a few mock worlds, cast once each: the static room is the slow part
        renderers = self._mock_scenes.get(key)
        if renderers is None:
            scene = Scene(1000 + key)
            renderers = [CameraRenderer(scene, k, T) for _, k, T in self.cameras]
            self._mock_scenes[key] = renderers
        if t is None:
            assert rng is not None
            t = float(rng.uniform(0, 600))
        views = []
        for (name, k, T), r in zip(self.cameras, renderers, strict=True):
            depth, ir = r.render(t)
            # the mock scene's IR comes shaded: keep it as radiance at the nominal light level
            radiance = ir.astype(np.float32) / 255.0
            views.append(CleanView(name, depth, radiance, np.zeros_like(radiance), k, T))
        return views

    def noisy(self, clean: list[CleanView], noise: str, rng: np.random.Generator,
              family: str = "", seed: int = 0) -> WorldSet:  # fmt: skip
        """Shade the IR and apply the D415 model with one draw of `noise`'s parameters (the
        same sensor settings for every camera of the set, fresh noise per camera)."""
        try:
            draw = NOISE[noise]
        except KeyError:
            raise ValueError(f"unknown noise setting {noise!r} (known: {', '.join(NOISE)})") from None  # fmt: skip
        preset, light = draw(rng)
        views = []
        for c in clean:
            if c.dots.any():
                ir_f = IR_GAIN * (light.ambient * c.radiance + light.emitter * c.dots)
            else:  # the mock room: already shaded at the nominal light
                ir_f = c.radiance * (light.ambient / 0.18 + light.emitter / 1.6) / 2
            ir = np.clip(ir_f * 255.0 + 0.5, 0, 255).astype(np.uint8)
            model = D415DepthModel(c.intrinsics.fx, c.intrinsics.width, c.intrinsics.height, preset)
            depth, truth = model.apply(c.depth, ir, rng)
            views.append(View(c.camera, depth, ir, truth, c.intrinsics, c.T_rig_camera))
        return WorldSet(family, noise, seed, views)

    def sample(self, family: str, noise: str, seed: int) -> WorldSet:
        """World `seed` of `family` with noise `noise`: reproducible from the three alone."""
        clean = self.clean(family, seed)
        return self.noisy(clean, noise, np.random.default_rng([seed, 0x4015E]), family, seed)


@functools.cache
def warm_up() -> None:
    """Compile the ray caster (cached on disk after the first run)."""
    WorldRenderer(64, 36).clean("clutter_room", 0)
