"""A world as a table of primitives (oriented boxes, capped cylinders, spheres, and the room:
a box seen from inside), its named columns, and `WorldBuilder`, which fills one."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

__all__ = [
    "ALBEDO",
    "BOX",
    "CENTRE",
    "CYLINDER",
    "HALF",
    "KIND",
    "ROOM",
    "ROTATION",
    "ROW",
    "SPHERE",
    "TEXTURE_SCALE",
    "TEXTURE_SEED",
    "WorldBuilder",
]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U16 = npt.NDArray[np.uint16]
U8 = npt.NDArray[np.uint8]

BOX, CYLINDER, SPHERE, ROOM = 0, 1, 2, 3  # a primitive's kind

# A world is a float64 table, one row per primitive; its columns:
KIND = 0  # BOX, CYLINDER, SPHERE or ROOM
CENTRE = 1  # 3 columns: the centre in the rig frame, metres
ROTATION = 4  # 9 columns: the rotation local -> rig, row-major
HALF = 13  # 3 columns: half extents (a cylinder's radius is the first, its half height the
# third; a sphere's radius the first), metres
ALBEDO = 16
TEXTURE_SCALE = 17  # cycles per metre
TEXTURE_SEED = 18
ROW = 19  # columns per row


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
        row[KIND] = kind
        row[CENTRE : CENTRE + 3] = centre
        row[ROTATION : ROTATION + 9] = (np.eye(3) if rotation is None else rotation).ravel()
        row[HALF : HALF + 3] = half
        row[ALBEDO] = rng.uniform(0.15, 0.9) if albedo is None else albedo
        row[TEXTURE_SCALE] = math.exp(rng.uniform(math.log(1.5), math.log(40.0)))
        row[TEXTURE_SEED] = rng.integers(1, 1 << 20)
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
