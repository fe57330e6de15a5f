"""The scene families: one generator per family, a new world per seed; which families train,
validate and test."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from capture_service.sources.mock.worlds.table import WorldBuilder

__all__ = [
    "FAMILIES",
    "HELD_OUT_FAMILIES",
    "TEST_FAMILIES",
    "TRAIN_FAMILIES",
    "VALIDATION_FAMILIES",
    "WorldFn",
    "clutter_room",
    "corridor",
    "structures",
    "tabletop",
]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U16 = npt.NDArray[np.uint16]
U8 = npt.NDArray[np.uint8]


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
