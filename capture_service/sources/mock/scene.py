"""The mock rig's synthetic world: a furnished room, floating balloons and a walking person.

Coordinates are the rig frame (metres, z up, floor at z = 0, y into the scene). Everything is
rendered by ray casting against analytic shapes. The static room is cast once per camera; each
frame only the moving shapes are cast, inside their screen bounding boxes.

Surface texture and the emitters' dot pattern are functions of the 3D surface point, so a point
looks the same from every camera: the property the self-supervised photometric loss relies on.
Every surface also has a colour (`tint`, an RGB factor of luminance 1 on its grey albedo) for
the RGB camera and the left imager's colour mode; the infrared image is the grey albedo alone.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

__all__ = [
    "BALLOON_TINTS",
    "BOXES",
    "BOX_TINTS",
    "DOT_TEXTURE_SIZE",
    "DOT_TEXTURE_SPAN",
    "FLOOR_TINT",
    "GREY",
    "PROJECTOR_POS",
    "ROOM_MAX",
    "ROOM_MIN",
    "SHIRT_TINT",
    "SKIN_TINT",
    "TROUSERS_TINT",
    "WALL_TINT",
    "Capsule",
    "Primitive",
    "Scene",
    "Sphere",
    "Tint",
    "dot_pattern",
    "dot_texture",
    "tint",
]

F32 = npt.NDArray[np.float32]

ROOM_MIN = np.array([-2.6, -0.6, 0.0])  # the room's inner walls, floor and ceiling
ROOM_MAX = np.array([2.6, 4.6, 2.9])

# Static furniture: axis-aligned boxes (min corner, max corner, albedo).
BOXES: tuple[tuple[tuple[float, float, float], tuple[float, float, float], float], ...] = (
    ((-1.7, 3.0, 0.0), (-0.8, 3.7, 0.75), 0.55),  # table
    ((1.1, 1.8, 0.0), (1.6, 2.3, 0.5), 0.7),  # crate
    ((1.7, 3.9, 0.0), (2.5, 4.5, 1.9), 0.45),  # cabinet
    ((-2.5, 1.2, 0.0), (-2.1, 2.4, 0.45), 0.6),  # bench
)

Tint = tuple[float, float, float]


def tint(r: float, g: float, b: float) -> Tint:
    """An RGB colour scaled to luminance 1 (Rec. 709 weights): it colours a grey albedo
    without making it brighter or darker."""
    y = 0.2126 * r + 0.7152 * g + 0.0722 * b
    return (r / y, g / y, b / y)


GREY: Tint = (1.0, 1.0, 1.0)
BOX_TINTS: tuple[Tint, ...] = (
    tint(0.62, 0.42, 0.25),  # table: oak
    tint(0.35, 0.55, 0.30),  # crate: green
    tint(0.40, 0.48, 0.62),  # cabinet: blue-grey
    tint(0.70, 0.25, 0.20),  # bench: red
)
FLOOR_TINT = tint(0.72, 0.58, 0.42)  # wooden tiles
WALL_TINT = tint(0.95, 0.92, 0.85)  # warm white plaster
BALLOON_TINTS: tuple[Tint, ...] = (tint(0.9, 0.2, 0.2), tint(0.95, 0.8, 0.2), tint(0.2, 0.6, 0.9))
SKIN_TINT = tint(0.85, 0.62, 0.5)
SHIRT_TINT = tint(0.25, 0.4, 0.75)
TROUSERS_TINT = tint(0.3, 0.3, 0.38)


@dataclass(frozen=True)
class Sphere:
    center: npt.NDArray[np.float64]  # (3,)
    radius: float
    albedo: float
    tint: Tint = GREY


@dataclass(frozen=True)
class Capsule:
    a: npt.NDArray[np.float64]  # (3,) segment end
    b: npt.NDArray[np.float64]  # (3,) segment end
    radius: float
    albedo: float
    tint: Tint = GREY


Primitive = Sphere | Capsule


@dataclass(frozen=True)
class _Balloon:
    """A sphere floating on a Lissajous path: centre + amp * sin(2 pi freq t + phase)."""

    radius: float
    albedo: float
    amp: npt.NDArray[np.float64]  # (3,)
    freq: npt.NDArray[np.float64]  # (3,)
    phase: npt.NDArray[np.float64]  # (3,)
    centre: npt.NDArray[np.float64]  # (3,)


def _hash3(
    ix: npt.NDArray[np.int64], iy: npt.NDArray[np.int64], iz: npt.NDArray[np.int64]
) -> npt.NDArray[np.uint32]:
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return (h ^ (h >> 16)).astype(np.uint32)


# The emitters' dot pattern, modelled as one virtual projector at the frame's centre: a dot is a
# projector ray, so where it lands depends only on the surface, not on who looks at it.
PROJECTOR_POS = np.array([0.0, 0.0, 1.3])
DOT_TEXTURE_SIZE = 4096  # pattern texels across the projector's field of view
DOT_TEXTURE_SPAN = 3.6  # tangent-plane extent covered (about ±60 degrees)
_DOT_SPACING = 10  # texels between neighbouring dots (about 2.2 cm at 2.6 m)


@functools.cache
def dot_texture() -> npt.NDArray[np.float32]:
    """A (TEX, TEX) image of random Gaussian dots in [0, 1], one per grid cell, half present."""
    rng = np.random.default_rng(0x0D07)
    n = DOT_TEXTURE_SIZE // _DOT_SPACING
    grid = np.arange(n) * _DOT_SPACING
    ys, xs = np.meshgrid(grid, grid, indexing="ij")
    jitter = rng.integers(2, _DOT_SPACING - 2, size=(2, n, n))
    keep = rng.random((n, n)) < 0.5
    impulses = np.zeros((DOT_TEXTURE_SIZE, DOT_TEXTURE_SIZE), np.float32)
    impulses[(ys + jitter[0])[keep], (xs + jitter[1])[keep]] = 1.0
    dots = cv2.GaussianBlur(impulses, (0, 0), sigmaX=1.4)
    return (dots / dots.max()).astype(np.float32)


def dot_pattern(points: F32) -> F32:
    """Projected-dot intensity in [0, 1] at world points `(..., 3)`."""
    tex = dot_texture()
    d = points - PROJECTOR_POS.astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_y = np.float32(DOT_TEXTURE_SIZE / DOT_TEXTURE_SPAN) / d[..., 1]
    u = d[..., 0] * inv_y + np.float32(DOT_TEXTURE_SIZE / 2)
    v = d[..., 2] * inv_y + np.float32(DOT_TEXTURE_SIZE / 2)
    inside = (d[..., 1] > 0) & (u >= 0) & (u < DOT_TEXTURE_SIZE) & (v >= 0) & (v < DOT_TEXTURE_SIZE)
    iu = np.where(inside, u, 0).astype(np.int32)
    iv = np.where(inside, v, 0).astype(np.int32)
    return np.where(inside, tex[iv, iu], 0.0).astype(np.float32)


def _value_noise(u: F32, v: F32, seed: int) -> F32:
    """Smooth 2D lattice noise in [0, 1] (texture detail for walls and floor)."""
    iu, iv = np.floor(u), np.floor(v)
    fu, fv = u - iu, v - iv
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    iu64, iv64 = iu.astype(np.int64), iv.astype(np.int64)
    z = np.full_like(iu64, seed)

    def corner(du: int, dv: int) -> F32:
        return (_hash3(iu64 + du, iv64 + dv, z) & 0xFFFF).astype(np.float32) / 65535.0

    top = corner(0, 0) * (1 - fu) + corner(1, 0) * fu
    bottom = corner(0, 1) * (1 - fu) + corner(1, 1) * fu
    return (top * (1 - fv) + bottom * fv).astype(np.float32)


class Scene:
    """The animated world. `primitives(t)` gives the moving shapes at time t (seconds)."""

    def __init__(self, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.seed = seed
        # balloons: Lissajous paths through the capture volume around (0, 2.6, 1.2)
        self._balloons = [
            _Balloon(
                radius=float(rng.uniform(0.14, 0.22)),
                albedo=float(rng.uniform(0.6, 0.85)),
                amp=rng.uniform([0.5, 0.3, 0.25], [0.9, 0.6, 0.45]),
                freq=rng.uniform(0.15, 0.4, size=3),
                phase=rng.uniform(0, 2 * math.pi, size=3),
                centre=np.array(
                    [rng.uniform(-0.6, 0.6), rng.uniform(2.2, 3.0), rng.uniform(1.0, 1.6)]
                ),
            )
            for _ in range(3)
        ]
        self._person_phase = float(rng.uniform(0, 2 * math.pi))

    # --- static part -------------------------------------------------------------------------

    @staticmethod
    def cast_static(origin: npt.NDArray[np.float64], dirs: F32) -> tuple[F32, F32, F32]:
        """Cast unit rays `(H, W, 3)` from `origin` at the room and its furniture.

        Returns the ray distance `(H, W)`, the albedo `(H, W)` and the cosine of incidence `(H, W)`.
        """
        dist, albedo, cos, _ = Scene._cast_static(origin, dirs)
        return dist, albedo, cos

    @staticmethod
    def cast_static_colour(origin: npt.NDArray[np.float64], dirs: F32) -> tuple[F32, F32, F32]:
        """As `cast_static`, with the albedo in colour: `(H, W, 3)` RGB, the grey albedo times
        each surface's tint (a poster's print has its own colours)."""
        dist, albedo, cos, (box, normal_axis, points) = Scene._cast_static(origin, dirs)
        tints = np.empty((*dist.shape, 3), np.float32)
        tints[:] = np.where((normal_axis == 2)[..., None], FLOOR_TINT, WALL_TINT)
        for i, box_tint in enumerate(BOX_TINTS):
            tints[box == i] = box_tint
        x, z = points[..., 0], points[..., 2]
        poster = (box < 0) & (normal_axis == 1) & (np.abs(x - 0.3) < 0.6) & (np.abs(z - 1.5) < 0.45)
        if poster.any():
            u, v = x[poster] * 8, z[poster] * 8
            hue = np.stack(
                [_value_noise(u, v, 4), _value_noise(u, v, 5), _value_noise(u, v, 6)], -1
            )
            hue = 0.15 + hue
            y = hue @ np.array([0.2126, 0.7152, 0.0722], np.float32)
            tints[poster] = hue / y[:, None]
        return dist, (albedo[..., None] * tints).astype(np.float32), cos

    @staticmethod
    def _cast_static(
        origin: npt.NDArray[np.float64], dirs: F32
    ) -> tuple[F32, F32, F32, tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], F32]]:
        """dist, grey albedo, cos, and per ray (the box hit or -1, the normal axis, the point)."""
        o = origin.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dirs
            # inside the room: the exit distance through each pair of walls
            far = np.where(
                dirs > 0,
                (ROOM_MAX.astype(np.float32) - o) * inv,
                (ROOM_MIN.astype(np.float32) - o) * inv,
            )
        far = np.where(np.isfinite(far), far, np.inf).astype(np.float32)
        axis = np.argmin(far, axis=-1)
        dist = np.take_along_axis(far, axis[..., None], axis=-1)[..., 0]
        normal_axis = axis
        box_albedo = np.zeros(dist.shape, np.float32)
        hit_box = np.zeros(dist.shape, bool)
        box_index = np.full(dist.shape, -1, np.int64)
        for index, (lo, hi, box_value) in enumerate(BOXES):
            lo_a, hi_a = np.array(lo, np.float32), np.array(hi, np.float32)
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (lo_a - o) * inv, (hi_a - o) * inv
            t_near_axes = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
            t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
            near_axis = np.argmax(t_near_axes, axis=-1)
            t_near = np.take_along_axis(t_near_axes, near_axis[..., None], axis=-1)[..., 0]
            hit = (t_near <= t_far) & (t_near > 0) & (t_near < dist)
            dist = np.where(hit, t_near, dist)
            normal_axis = np.where(hit, near_axis, normal_axis)
            box_albedo = np.where(hit, box_value, box_albedo)
            box_index = np.where(hit, index, box_index)
            hit_box |= hit
        points = o + dirs * dist[..., None]
        cos = np.abs(np.take_along_axis(dirs, normal_axis[..., None], axis=-1)[..., 0])
        stripes = 0.85 + 0.15 * np.sign(np.sin(points[..., 2] * 40.0))
        albedo = np.where(hit_box, box_albedo * stripes, Scene._room_albedo(points, normal_axis))
        return (
            dist.astype(np.float32),
            albedo.astype(np.float32),
            cos.astype(np.float32),
            (box_index, normal_axis, points),
        )

    @staticmethod
    def _room_albedo(points: F32, normal_axis: npt.NDArray[np.int64]) -> F32:
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        # floor: 40 cm tiles with grain; walls: plaster with faint blotches and a poster
        tiles = ((np.floor(x / 0.4) + np.floor(y / 0.4)) % 2).astype(np.float32)
        floor = 0.35 + 0.2 * tiles + 0.15 * _value_noise(x * 12, y * 12, 1)
        wall_u = np.where(normal_axis == 0, y, x)
        wall = 0.55 + 0.1 * _value_noise(wall_u * 3, z * 3, 2)
        poster = (normal_axis == 1) & (np.abs(x - 0.3) < 0.6) & (np.abs(z - 1.5) < 0.45)
        wall = np.where(poster, 0.3 + 0.6 * _value_noise(wall_u * 25, z * 25, 3), wall)
        return np.where(normal_axis == 2, floor, wall).astype(np.float32)

    # --- moving part ---------------------------------------------------------------------------

    def primitives(self, t: float) -> list[Primitive]:
        prims: list[Primitive] = []
        for i, b in enumerate(self._balloons):
            c = b.centre + b.amp * np.sin(2 * math.pi * b.freq * t + b.phase)
            prims.append(Sphere(c, b.radius, b.albedo, BALLOON_TINTS[i % len(BALLOON_TINTS)]))
        prims.extend(self._person(t))
        return prims

    def _person(self, t: float) -> list[Primitive]:
        """A 1.75 m person facing the rig, pacing left and right, swinging arms and legs."""
        w = 2 * math.pi * 0.1
        base = np.array([0.35 + 0.5 * math.sin(w * t + self._person_phase), 3.0, 0.0])
        swing = 0.45 * math.sin(2 * math.pi * 0.8 * t)  # radians-ish: forward/back along y
        hip, shoulder = base + [0, 0, 0.92], base + [0, 0, 1.42]
        parts: list[Primitive] = [
            Sphere(base + [0, 0, 1.64], 0.11, 0.6, SKIN_TINT),  # head
            Capsule(base + [0, 0, 0.95], base + [0, 0, 1.38], 0.17, 0.4, SHIRT_TINT),  # torso
        ]
        for sgn in (-1.0, 1.0):
            h = hip + [sgn * 0.1, 0, 0]
            leg_end = h + [0, 0.35 * sgn * swing, -0.84]
            parts.append(Capsule(h, leg_end, 0.075, 0.35, TROUSERS_TINT))  # leg
            s = shoulder + [sgn * 0.24, 0, 0]
            parts.append(
                Capsule(s, s + [0, -0.4 * sgn * swing, -0.62], 0.05, 0.55, SKIN_TINT)
            )  # arm
        return parts
