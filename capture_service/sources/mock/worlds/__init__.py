"""Procedural worlds for the denoiser's training and evaluation data.

One furnished room teaches a network that room. These generators build a new world per seed,
from families of scenes (rooms with clutter; stairs, shelves, slanted boards and thin poles;
table tops at arm's length; long corridors; and the mock rig's own room), and render it
through the rig's cameras with the D415 model, whose parameters are drawn per sample from
named noise settings. Training uses some families and settings; evaluation keeps others that
training never sees (`TRAIN_FAMILIES`, `HELD_OUT_FAMILIES`, `TRAIN_NOISE`, `HELD_OUT_NOISE`;
designs are chosen on `VALIDATION_FAMILIES` under `VALIDATION_NOISE` and the training noise).

A world is a table of primitives (oriented boxes, capped cylinders, spheres, and the room: a
box seen from inside), ray-cast in one compiled pass per camera. Texture is a function of the
surface point in the primitive's own frame and the emitters' dots are those of one projector
(as in the mock scene), so a point looks the same from every camera: what the self-supervised
photometric loss relies on.

Coordinates are the rig frame: metres, z up, floor at z = 0, y into the scene.
"""

from __future__ import annotations

from capture_service.sources.mock.worlds.families import (
    FAMILIES,
    HELD_OUT_FAMILIES,
    TEST_FAMILIES,
    TRAIN_FAMILIES,
    VALIDATION_FAMILIES,
    WorldFn,
    clutter_room,
    corridor,
    structures,
    tabletop,
)
from capture_service.sources.mock.worlds.noise import (
    HELD_OUT_NOISE,
    NOISE,
    TRAIN_NOISE,
    VALIDATION_NOISE,
    Lighting,
)
from capture_service.sources.mock.worlds.renderer import CleanView, WorldRenderer, warm_up
from capture_service.sources.mock.worlds.table import BOX, CYLINDER, ROOM, ROW, SPHERE, WorldBuilder

__all__ = [
    "BOX", "CYLINDER", "FAMILIES", "HELD_OUT_FAMILIES", "HELD_OUT_NOISE", "NOISE", "ROOM", "ROW",
    "SPHERE", "TEST_FAMILIES", "TRAIN_FAMILIES", "TRAIN_NOISE", "VALIDATION_FAMILIES",
    "VALIDATION_NOISE",
    "CleanView", "Lighting", "WorldBuilder", "WorldFn", "WorldRenderer", "clutter_room",
    "corridor", "structures", "tabletop", "warm_up",
]  # fmt: skip
