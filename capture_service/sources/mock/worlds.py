"""Procedural worlds for the denoiser's training and evaluation data.

One furnished room teaches a network that room. These generators build a new world per seed,
from families of scenes (rooms with clutter; stairs, shelves, slanted boards and thin poles;
table tops at arm's length; long corridors; and the mock rig's own room), and render it
through the rig's cameras with the D415 model, whose parameters are drawn per sample from
named noise settings. Training uses some families and settings; evaluation keeps others that
training never sees (`TRAIN_FAMILIES`, `HELD_OUT_FAMILIES`, `TRAIN_NOISE`, `HELD_OUT_NOISE`).

A world is a table of primitives (oriented boxes, capped cylinders, spheres, and the room: a
box seen from inside), ray-cast in one compiled pass per camera. Texture is a function of the
surface point in the primitive's own frame and the emitters' dots are those of one projector
(as in the mock scene), so a point looks the same from every camera: what the self-supervised
photometric loss relies on.

Coordinates are the rig frame: metres, z up, floor at z = 0, y into the scene.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
import numpy.typing as npt

from capture_service.calibration import RigCalibration, load_rig_calibration
from capture_service.frames import Intrinsics
from capture_service.multiview import View, WorldSet
from capture_service.sources.mock.d415 import PRESETS, D415DepthModel, Preset
from capture_service.sources.mock.render import (
    IR_GAIN,
    CameraRenderer,
    emitter_falloff,
    projected_dot,
)
from capture_service.sources.mock.scene import (
    DOT_TEXTURE_SIZE,
    DOT_TEXTURE_SPAN,
    PROJECTOR_POS,
    Scene,
    dot_texture,
)

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U16 = npt.NDArray[np.uint16]
U8 = npt.NDArray[np.uint8]

BOX, CYLINDER, SPHERE, ROOM = 0, 1, 2, 3
# a primitive's row: kind, centre (3), rotation (9, row-major, local -> rig), half extents (3;
# a cylinder's radius is hx and its half height hz, a sphere's radius hx), albedo, texture
# scale (cycles per metre), texture seed
ROW = 19


# --- building worlds ---------------------------------------------------------------------------


def _rotation(yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> F64:
    """Rotation about z (yaw), then the rotated x (pitch), then the rotated y (roll)."""
    cz, sz = math.cos(yaw), math.sin(yaw)
    cx, sx = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(roll), math.sin(roll)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return rz @ rx @ ry


class WorldBuilder:
    """Collects primitives with random surface appearance."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.rows: list[F64] = []

    def add(
        self,
        kind: int,
        centre: tuple[float, float, float] | F64,
        half: tuple[float, float, float],
        rotation: F64 | None = None,
        albedo: float | None = None,
    ) -> None:
        rng = self.rng
        row = np.empty(ROW)
        row[0] = kind
        row[1:4] = centre
        row[4:13] = (np.eye(3) if rotation is None else rotation).ravel()
        row[13:16] = half
        row[16] = rng.uniform(0.15, 0.9) if albedo is None else albedo
        row[17] = math.exp(rng.uniform(math.log(1.5), math.log(40.0)))
        row[18] = rng.integers(1, 1 << 20)
        self.rows.append(row)

    def room(self, width: float, depth: float, height: float, behind: float) -> None:
        """The enclosing room: x in ±width/2, y from -behind to depth, z from 0 to height."""
        self.add(
            ROOM,
            (0.0, (depth - behind) / 2, height / 2),
            (width / 2, (depth + behind) / 2, height / 2),
            albedo=self.rng.uniform(0.3, 0.8),
        )

    def box(self, centre: tuple[float, float, float], half: tuple[float, float, float], yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0, albedo: float | None = None) -> None:  # fmt: skip
        self.add(BOX, centre, half, _rotation(yaw, pitch, roll), albedo)

    def cylinder(self, centre: tuple[float, float, float], radius: float, half_height: float, yaw: float = 0.0, pitch: float = 0.0) -> None:  # fmt: skip
        self.add(CYLINDER, centre, (radius, radius, half_height), _rotation(yaw, pitch))

    def sphere(self, centre: tuple[float, float, float], radius: float) -> None:
        self.add(SPHERE, centre, (radius, radius, radius))

    def table(self) -> F64:
        return np.stack(self.rows) if self.rows else np.empty((0, ROW))


def _clutter(b: WorldBuilder, x_span: float, y_range: tuple[float, float], count: int) -> None:
    """Boxes, cylinders and spheres on the floor or in the air, at any angle."""
    rng = b.rng
    for _ in range(count):
        x = rng.uniform(-x_span, x_span)
        y = rng.uniform(*y_range)
        kind = rng.choice(3, p=[0.5, 0.3, 0.2])
        floating = rng.random() < 0.35
        if kind == 0:
            hx, hy, hz = (float(v) for v in rng.uniform(0.05, 0.6, size=3))
            half = (hx, hy, hz)
            tilted = rng.random() < 0.3
            z = rng.uniform(0.4, 2.2) if floating else half[2]
            b.box(
                (x, y, z), half, yaw=rng.uniform(0, math.pi),
                pitch=rng.uniform(-1.2, 1.2) if tilted else 0.0,
                roll=rng.uniform(-1.2, 1.2) if tilted else 0.0,
            )  # fmt: skip
        elif kind == 1:
            r, hh = rng.uniform(0.03, 0.35), rng.uniform(0.1, 1.0)
            lying = rng.random() < 0.3
            z = rng.uniform(0.4, 2.2) if floating else (r if lying else hh)
            b.cylinder((x, y, z), r, hh, yaw=rng.uniform(0, math.pi), pitch=math.pi / 2 if lying else 0.0)  # fmt: skip
        else:
            r = rng.uniform(0.08, 0.4)
            b.sphere((x, y, rng.uniform(0.4, 2.2) if floating else r), r)


def clutter_room(rng: np.random.Generator) -> F64:
    """A room of random size with 6-18 random objects."""
    b = WorldBuilder(rng)
    width, depth, height = rng.uniform(3, 7), rng.uniform(3.5, 8), rng.uniform(2.4, 3.5)
    b.room(width, depth, height, rng.uniform(0.3, 1.0))
    _clutter(b, width / 2 - 0.3, (0.6, depth - 0.3), int(rng.integers(6, 19)))
    return b.table()


def structures(rng: np.random.Generator) -> F64:
    """Stairs, shelves, slanted boards and thin poles, with a little clutter."""
    b = WorldBuilder(rng)
    width, depth, height = rng.uniform(3.5, 7), rng.uniform(4, 8), rng.uniform(2.4, 3.5)
    b.room(width, depth, height, rng.uniform(0.3, 1.0))
    x_span = width / 2 - 0.5
    # a staircase
    steps, rise, run = int(rng.integers(3, 9)), rng.uniform(0.12, 0.25), rng.uniform(0.2, 0.35)
    sx, sy, yaw = rng.uniform(-x_span, x_span), rng.uniform(1.8, depth - 1), rng.uniform(-0.6, 0.6)
    step_w = rng.uniform(0.6, 1.8)
    for k in range(steps):
        dy = k * run
        b.box((sx - math.sin(yaw) * dy, sy + math.cos(yaw) * dy, (k + 1) * rise / 2),
              (step_w / 2, run / 2, (k + 1) * rise / 2), yaw=yaw)  # fmt: skip
    # a shelf: two sides and thin boards
    hx, hy, hz = rng.uniform(0.3, 0.9), rng.uniform(0.12, 0.3), rng.uniform(0.5, 1.0)
    cx, cy, yaw = (
        rng.uniform(-x_span, x_span),
        rng.uniform(1.5, depth - 0.5),
        rng.uniform(-0.8, 0.8),
    )
    t = rng.uniform(0.01, 0.03)
    albedo = rng.uniform(0.2, 0.85)
    c, s = math.cos(yaw), math.sin(yaw)
    for side in (-1, 1):
        b.box((cx + side * hx * c, cy + side * hx * s, hz), (t, hy, hz), yaw=yaw, albedo=albedo)
    for z in np.linspace(0.05, 2 * hz - 0.05, int(rng.integers(3, 6))):
        b.box((cx, cy, float(z)), (hx, hy, t), yaw=yaw, albedo=albedo)
    # slanted boards
    for _ in range(int(rng.integers(1, 4))):
        b.box(
            (rng.uniform(-x_span, x_span), rng.uniform(1.0, depth - 0.5), rng.uniform(0.4, 1.6)),
            (rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), rng.uniform(0.005, 0.03)),
            yaw=rng.uniform(0, math.pi), pitch=rng.uniform(0.25, 1.3),
        )  # fmt: skip
    # thin poles
    for _ in range(int(rng.integers(2, 7))):
        r, hh = rng.uniform(0.005, 0.03), rng.uniform(0.5, 1.4)
        b.cylinder((rng.uniform(-x_span, x_span), rng.uniform(0.8, depth - 0.3), hh), r, hh)
    _clutter(b, x_span, (0.8, depth - 0.3), int(rng.integers(2, 7)))
    return b.table()


def tabletop(rng: np.random.Generator) -> F64:
    """Small objects on a table 0.4-1.1 m in front of the rig, a wall close behind."""
    b = WorldBuilder(rng)
    width, depth, height = rng.uniform(2.5, 4), rng.uniform(1.6, 2.6), rng.uniform(2.4, 3.0)
    b.room(width, depth, height, rng.uniform(0.3, 0.8))
    top_z, near, far = rng.uniform(0.55, 0.85), rng.uniform(0.35, 0.6), rng.uniform(1.0, 1.4)
    half_w = rng.uniform(0.6, 1.1)
    b.box((0.0, (near + far) / 2, top_z - 0.02), (half_w, (far - near) / 2, 0.02))
    for leg_x in (-half_w + 0.04, half_w - 0.04):
        for leg_y in (near + 0.04, far - 0.04):
            b.box((leg_x, leg_y, (top_z - 0.04) / 2), (0.025, 0.025, (top_z - 0.04) / 2))
    for _ in range(int(rng.integers(5, 13))):
        x, y = rng.uniform(-half_w + 0.1, half_w - 0.1), rng.uniform(near + 0.05, far - 0.05)
        kind = rng.choice(3)
        if kind == 0:
            hx, hy, hz = (float(v) for v in rng.uniform(0.02, 0.12, size=3))
            half = (hx, hy, hz)
            b.box((x, y, top_z + half[2]), half, yaw=rng.uniform(0, math.pi))
        elif kind == 1:
            r, hh = rng.uniform(0.02, 0.06), rng.uniform(0.03, 0.12)
            b.cylinder((x, y, top_z + hh), r, hh)
        else:
            r = rng.uniform(0.025, 0.08)
            b.sphere((x, y, top_z + r), r)
    return b.table()


def corridor(rng: np.random.Generator) -> F64:
    """A long narrow corridor with pillars, door frames, a ramp and benches; depth to 10 m."""
    b = WorldBuilder(rng)
    width, depth, height = rng.uniform(1.6, 2.6), rng.uniform(8, 12), rng.uniform(2.3, 3.0)
    b.room(width, depth, height, rng.uniform(0.3, 0.8))
    for y in np.arange(rng.uniform(1.5, 3), depth - 0.5, rng.uniform(1.5, 3)):
        side = rng.choice([-1.0, 1.0])
        if rng.random() < 0.5:
            r = rng.uniform(0.08, 0.2)
            b.cylinder((side * (width / 2 - r), float(y), height / 2), r, height / 2)
        else:  # a door frame: two posts and a lintel
            half_open = rng.uniform(0.35, 0.6)
            x0 = side * (width / 2 - half_open - 0.05)
            for post in (-1, 1):
                b.box((x0 + post * half_open, float(y), 1.0), (0.04, 0.06, 1.0))
            b.box((x0, float(y), 2.04), (half_open + 0.04, 0.06, 0.04))
    # a ramp across the floor and a bench
    b.box((0.0, rng.uniform(2, depth - 2), 0.08), (width / 2 - 0.05, rng.uniform(0.5, 1.2), 0.015),
          pitch=rng.uniform(0.06, 0.2))  # fmt: skip
    b.box((rng.uniform(-0.4, 0.4) * width, rng.uniform(1.5, 5), 0.22),
          (0.2, rng.uniform(0.4, 0.8), 0.22))  # fmt: skip
    return b.table()


WorldFn = Callable[[np.random.Generator], F64]
FAMILIES: dict[str, WorldFn | None] = {
    "clutter_room": clutter_room,
    "structures": structures,
    "tabletop": tabletop,
    "corridor": corridor,
    "mock_room": None,  # the mock rig's own scene (sources/mock/scene.py) at a random time
}
TRAIN_FAMILIES = ("clutter_room", "structures")
# design choices (network form, loss, learning rate) are made on the validation family; the
# test families are for the final figures only
VALIDATION_FAMILIES = ("mock_room",)
TEST_FAMILIES = ("tabletop", "corridor")
HELD_OUT_FAMILIES = TEST_FAMILIES + VALIDATION_FAMILIES


# --- noise settings ------------------------------------------------------------------------------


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
}
TRAIN_NOISE = ("d415_random",)
HELD_OUT_NOISE = ("d415_high_accuracy", "d415_rough", "wide_baseline_coarse")


# --- rendering ---------------------------------------------------------------------------------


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
            _cast_world(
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


# --- the compiled ray caster ----------------------------------------------------------------------


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _hash(ix: int, iy: int, iz: int, seed: int) -> float:  # pragma: no cover - compiled
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFF) / 65535.0


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _value_noise(x: float, y: float, z: float, seed: int) -> float:  # pragma: no cover - compiled
    """Smooth 3D lattice noise in [0, 1]."""
    ix, iy, iz = math.floor(x), math.floor(y), math.floor(z)
    fx, fy, fz = x - ix, y - iy, z - iz
    fx, fy, fz = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy), fz * fz * (3 - 2 * fz)
    i, j, k = int(ix), int(iy), int(iz)
    acc = 0.0
    for dz in range(2):
        wz = fz if dz else 1.0 - fz
        for dy in range(2):
            wy = fy if dy else 1.0 - fy
            for dx in range(2):
                wx = fx if dx else 1.0 - fx
                acc += wx * wy * wz * _hash(i + dx, j + dy, k + dz, seed)
    return acc


@numba.njit(inline="always")
def _axis(a: int, b: int) -> float:  # pragma: no cover - compiled
    return 1.0 if a == b else 0.0


@numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _cast_world(
    R: F64,
    origin: F64,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    table: F64,
    tex: F32,
    projector: F64,
    tex_scale: float,
    depth: U16,
    radiance: F32,
    dots_out: F32,
) -> None:  # pragma: no cover - compiled
    """Cast every pixel's ray at the world's primitives (rows of `table`); write the nearest
    hit's depth (mm, 0 where none), its radiance under ambient light and its projected dots."""
    h, w = depth.shape
    n = table.shape[0]
    # per primitive: the camera origin in its frame, and a bounding sphere for a quick reject
    local_o = np.empty((n, 3))
    bound = np.empty(n)
    for p in range(n):
        d0 = origin[0] - table[p, 1]
        d1 = origin[1] - table[p, 2]
        d2 = origin[2] - table[p, 3]
        for a in range(3):  # R^T (origin - centre)
            local_o[p, a] = table[p, 4 + a] * d0 + table[p, 7 + a] * d1 + table[p, 10 + a] * d2
        hx, hy, hz = table[p, 13], table[p, 14], table[p, 15]
        bound[p] = np.sqrt(hx * hx + hy * hy + hz * hz)
    for y in range(h):
        yc = (y - cy) / fy
        for x in range(w):
            xc = (x - cx) / fx
            norm = np.sqrt(xc * xc + yc * yc + 1.0)
            dw0 = (R[0, 0] * xc + R[0, 1] * yc + R[0, 2]) / norm
            dw1 = (R[1, 0] * xc + R[1, 1] * yc + R[1, 2]) / norm
            dw2 = (R[2, 0] * xc + R[2, 1] * yc + R[2, 2]) / norm
            best_t = np.inf
            best_p = -1
            best_n0 = best_n1 = best_n2 = 0.0
            best_l0 = best_l1 = best_l2 = 0.0
            for p in range(n):
                kind = int(table[p, 0])
                # the ray in the primitive's frame
                d0 = table[p, 4] * dw0 + table[p, 7] * dw1 + table[p, 10] * dw2
                d1 = table[p, 5] * dw0 + table[p, 8] * dw1 + table[p, 11] * dw2
                d2 = table[p, 6] * dw0 + table[p, 9] * dw1 + table[p, 12] * dw2
                o0, o1, o2 = local_o[p, 0], local_o[p, 1], local_o[p, 2]
                hx, hy, hz = table[p, 13], table[p, 14], table[p, 15]
                if kind != ROOM:
                    proj = -(o0 * d0 + o1 * d1 + o2 * d2)
                    miss2 = o0 * o0 + o1 * o1 + o2 * o2 - proj * proj
                    if miss2 > bound[p] * bound[p] or proj + bound[p] < 0:
                        continue
                    if proj - bound[p] > best_t:
                        continue
                t = np.inf
                n0 = n1 = n2 = 0.0  # the surface normal at the hit, primitive frame
                if kind in (BOX, ROOM):
                    t_near, t_far = -np.inf, np.inf
                    ax_near, ax_far = 0, 0
                    for a in range(3):
                        da = d0 if a == 0 else (d1 if a == 1 else d2)
                        oa = o0 if a == 0 else (o1 if a == 1 else o2)
                        ha = hx if a == 0 else (hy if a == 1 else hz)
                        if abs(da) < 1e-12:
                            if abs(oa) > ha:
                                t_near, t_far = np.inf, -np.inf
                            continue
                        t1, t2 = (-ha - oa) / da, (ha - oa) / da
                        lo, hi = min(t1, t2), max(t1, t2)
                        if lo > t_near:
                            t_near, ax_near = lo, a
                        if hi < t_far:
                            t_far, ax_far = hi, a
                    if kind == ROOM:
                        if t_far > 0 and t_near <= t_far:
                            t = t_far
                            n0, n1, n2 = _axis(0, ax_far), _axis(1, ax_far), _axis(2, ax_far)
                    elif t_near <= t_far and t_near > 1e-4:
                        t = t_near
                        n0, n1, n2 = _axis(0, ax_near), _axis(1, ax_near), _axis(2, ax_near)
                elif kind == SPHERE:
                    b = o0 * d0 + o1 * d1 + o2 * d2
                    c = o0 * o0 + o1 * o1 + o2 * o2 - hx * hx
                    disc = b * b - c
                    if disc > 0:
                        root = np.sqrt(disc)
                        t0 = -b - root
                        if t0 > 1e-4:
                            t = t0
                            n0, n1, n2 = o0 + t0 * d0, o1 + t0 * d1, o2 + t0 * d2
                else:  # CYLINDER: axis along local z, radius hx, half height hz
                    a2 = d0 * d0 + d1 * d1
                    if a2 > 1e-12:
                        b = o0 * d0 + o1 * d1
                        c = o0 * o0 + o1 * o1 - hx * hx
                        disc = b * b - a2 * c
                        if disc > 0:
                            root = np.sqrt(disc)
                            ts = (-b - root) / a2
                            zs = o2 + ts * d2
                            if ts > 1e-4 and abs(zs) <= hz:
                                t = ts
                                n0, n1, n2 = o0 + ts * d0, o1 + ts * d1, 0.0
                    if abs(d2) > 1e-12:
                        for cap in (-hz, hz):
                            tc = (cap - o2) / d2
                            if tc > 1e-4 and tc < t:
                                px, py = o0 + tc * d0, o1 + tc * d1
                                if px * px + py * py <= hx * hx:
                                    t = tc
                                    n0, n1, n2 = 0.0, 0.0, 1.0
                if t < best_t:
                    best_t, best_p = t, p
                    best_l0, best_l1, best_l2 = o0 + t * d0, o1 + t * d1, o2 + t * d2
                    best_n0, best_n1, best_n2 = n0, n1, n2
            mm = best_t / norm * 1000.0 + 0.5
            if best_p < 0 or mm >= 65535.0:
                depth[y, x] = 0
                radiance[y, x] = 0.0
                dots_out[y, x] = 0.0
                continue
            depth[y, x] = np.uint16(mm)
            s = table[best_p, 17]
            grain = _value_noise(best_l0 * s, best_l1 * s, best_l2 * s, int(table[best_p, 18]))
            albedo = table[best_p, 16] * (0.65 + 0.35 * grain)
            # the projector's dot at this surface point
            px = origin[0] + best_t * dw0 - projector[0]
            py = origin[1] + best_t * dw1 - projector[1]
            pz = origin[2] + best_t * dw2 - projector[2]
            dots = projected_dot(tex, tex_scale, px, py, pz)
            # Lambertian: the light's angles and distances, never the viewer's, so every
            # camera sees a surface point alike. The normal to the rig frame, unit length:
            q = best_p
            w0 = table[q, 4] * best_n0 + table[q, 5] * best_n1 + table[q, 6] * best_n2
            w1 = table[q, 7] * best_n0 + table[q, 8] * best_n1 + table[q, 9] * best_n2
            w2 = table[q, 10] * best_n0 + table[q, 11] * best_n1 + table[q, 12] * best_n2
            inv_n = 1.0 / max(np.sqrt(w0 * w0 + w1 * w1 + w2 * w2), 1e-12)
            # ambient light from above and in front; the dots from the projector
            sky = abs(0.3 * w1 + 0.95 * w2) * inv_n
            to_proj = np.sqrt(px * px + py * py + pz * pz)
            cos_proj = abs(px * w0 + py * w1 + pz * w2) * inv_n / max(to_proj, 1e-9)
            falloff = emitter_falloff(to_proj)
            radiance[y, x] = albedo * (0.5 + 0.5 * sky)
            dots_out[y, x] = albedo * dots * falloff * (0.3 + 0.7 * cos_proj)
