"""A ChArUco calibration board carried through the mock rig's capture volume (`mock.board`).

The board is a flat printed plate: the pattern (OpenCV's layout, `calibration.board`) with a
white margin of half a square. It sways through the capture volume, 2.35 m in front of the
frame where the cameras' optical axes meet (just in front of the person), on slow seeded
sinusoids of position (±0.35 m across, ±0.2 m in depth and height) and of tilt (yaw ±32°,
pitch ±26°, roll ±20°), so that half a minute of frames sees it at many distinct poses, as
someone walking a board through the volume would; the tilts stay within what all four cameras
see face-on enough to detect. The balloons still drift in front of it now and then.

It is drawn into each camera's IR and depth by intersecting every pixel's rays with the
plate's plane: 4 x 4 rays per pixel (supersampling) average the printed pattern over the
pixel's footprint, so the edges are anti-aliased as a lens would image them and sub-pixel
corner detection finds the corners where the geometry puts them (within 0.003 px on average).
Pixels whose footprint covers no change of the pattern, most of the board, take one ray. The
IR shading is the room's (ambient light, and the projector's dots when they are on, falling off
with distance and incidence). The rig turns the emitters off while a board is there, as one does for a real
calibration: the dots are brighter than the white squares, and with them the detected corners
were 1.8 px (RMS) off their true place, against 0.1 px without.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
import numpy.typing as npt

from capture_service.calibration.board import BoardSpec
from capture_service.frames import Intrinsics
from capture_service.sources.mock.render import (
    NO_SURFACE,
    ir_light,
    projected_dot,
)
from capture_service.sources.mock.scene import DOT_TEXTURE_SIZE, DOT_TEXTURE_SPAN, PROJECTOR_POS

__all__ = [
    "BACK",
    "BLACK",
    "CENTRE",
    "SUPERSAMPLE",
    "SWAY_HZ",
    "SWAY_M",
    "TEXELS_PER_SQUARE",
    "TILT_DEG",
    "TILT_HZ",
    "WHITE",
    "MockBoard",
]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

WHITE = 0.85  # albedo of the paper
BLACK = 0.05  # albedo of the print
BACK = 0.35  # albedo of the plate's back
SUPERSAMPLE = 4  # rays per pixel along each axis
# resolution of the pattern texture the rays look up: finer than the rays' spacing on a square
# at 1280x720, and a texture of at most 4096 texels across
TEXELS_PER_SQUARE = 192

# where the cameras' optical axes meet (rig frame, metres), a little in front of the person
CENTRE = np.array([0.0, 2.35, 1.05])
SWAY_M = np.array([0.35, 0.2, 0.2])  # amplitude of the centre's motion along x, y, z
SWAY_HZ = np.array([0.043, 0.031, 0.057])
TILT_DEG = np.array([32.0, 26.0, 20.0])  # amplitude of yaw (about z), pitch (about x), roll
TILT_HZ = np.array([0.071, 0.089, 0.053])


class MockBoard:
    """The board's motion and its rendering. The motion's phases come from the rig's seed."""

    def __init__(self, spec: BoardSpec, seed: int) -> None:
        self.spec = spec
        rng = np.random.default_rng([seed, 0xB0A3D])  # apart from the scene's own draws
        self._sway_phase = rng.uniform(0, 2 * math.pi, size=3)
        self._tilt_phase = rng.uniform(0, 2 * math.pi, size=3)
        self.margin_m = 0.5 * spec.square_m

    def pose(self, t: float) -> F64:
        """T_rig_board `(4, 4)` at scene time t (seconds): maps the board frame (OpenCV's:
        origin at the pattern's top-left corner, x right, y down, z into the board) to the rig.
        """
        sway = SWAY_M * np.sin(2 * math.pi * SWAY_HZ * t + self._sway_phase)
        yaw, pitch, roll = np.radians(TILT_DEG) * np.sin(
            2 * math.pi * TILT_HZ * t + self._tilt_phase
        )
        # facing the rig: board x along rig x, board y down (rig -z), board z away from the rig
        facing = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
        R = _rot_z(yaw) @ _rot_x(pitch) @ facing @ _rot_z(roll)
        centre = CENTRE + sway
        T = np.eye(4)
        T[:3, :3] = R
        # the pattern's centre sits at `centre`
        T[:3, 3] = centre - R @ np.array([self.spec.width_m / 2, self.spec.height_m / 2, 0.0])
        return T

    def draw(
        self,
        t: float,
        intrinsics: Intrinsics,
        R_rig_camera: F64,
        origin: F64,
        depth: npt.NDArray[np.uint16],
        ir: npt.NDArray[np.uint8],
        dots: F32,
    ) -> None:
        """Draw the board at time t into one camera's clean `depth` (mm) and `ir`, in place,
        where it is nearer than what is there; `dots` is the projector's dot texture
        (`render.NO_DOTS` when it is off)."""
        T = self.pose(t)
        Rb, cb = T[:3, :3], T[:3, 3]
        k = intrinsics
        h, w = depth.shape
        box = self._screen_box(Rb, cb, k, R_rig_camera, origin, w, h)
        if box is None:
            return
        spec = self.spec
        _draw_board(
            np.ascontiguousarray(Rb.T @ R_rig_camera), Rb.T @ (origin - cb), Rb.copy(), cb.copy(),
            k.fx, k.fy, k.cx, k.cy, *box, SUPERSAMPLE, spec.width_m, spec.height_m,
            self.margin_m, *_texture(spec), _texels_per_square(spec) / spec.square_m, BACK,
            dots, PROJECTOR_POS - cb, DOT_TEXTURE_SIZE / DOT_TEXTURE_SPAN, depth, ir,
        )  # fmt: skip

    def _screen_box(
        self,
        Rb: F64,
        cb: F64,
        k: Intrinsics,
        R_rig_camera: F64,
        origin: F64,
        w: int,
        h: int,
    ) -> tuple[int, int, int, int] | None:
        """The pixel box that holds the plate's image; None when it is off screen."""
        spec, mg = self.spec, self.margin_m
        corners_b = np.array(
            [
                [-mg, -mg, 0.0],
                [spec.width_m + mg, -mg, 0.0],
                [spec.width_m + mg, spec.height_m + mg, 0.0],
                [-mg, spec.height_m + mg, 0.0],
            ]
        )
        cam = (corners_b @ Rb.T + cb - origin) @ R_rig_camera  # rows: corners, camera frame
        if (cam[:, 2] <= 0.05).all():
            return None
        if (cam[:, 2] <= 0.05).any():  # straddles the camera plane: the whole image
            return 0, 0, w, h
        u = k.fx * cam[:, 0] / cam[:, 2] + k.cx
        v = k.fy * cam[:, 1] / cam[:, 2] + k.cy
        x0, x1 = max(0, math.floor(u.min()) - 1), min(w, math.ceil(u.max()) + 2)
        y0, y1 = max(0, math.floor(v.min()) - 1), min(h, math.ceil(v.max()) + 2)
        if x0 >= x1 or y0 >= y1:
            return None
        return x0, y0, x1, y1


def _texels_per_square(spec: BoardSpec) -> int:
    """Even, so that the margin of half a square is whole texels."""
    return min(TEXELS_PER_SQUARE, 4096 // (max(spec.squares_x, spec.squares_y) + 1)) // 2 * 2


@functools.cache
def _texture(spec: BoardSpec) -> tuple[F32, npt.NDArray[np.int32]]:
    """The printed plate as albedo (the pattern plus a white margin of half a square), and the
    summed-area table of where a texel differs from its right or lower neighbour: a box of
    texels is all alike where the table sums to 0 over it."""
    square = _texels_per_square(spec)
    margin = square // 2
    size = (spec.squares_x * square + 2 * margin, spec.squares_y * square + 2 * margin)
    img = np.asarray(spec.cv_board().generateImage(size, marginSize=margin, borderBits=1))
    albedo = (BLACK + (WHITE - BLACK) * (img.astype(np.float32) / 255.0)).astype(np.float32)
    change = np.zeros(img.shape, np.int32)
    change[:, :-1] |= img[:, :-1] != img[:, 1:]
    change[:-1, :] |= img[:-1, :] != img[1:, :]
    table = np.zeros((img.shape[0] + 1, img.shape[1] + 1), np.int32)
    table[1:, 1:] = change.cumsum(axis=0).cumsum(axis=1)
    return albedo, table


def _rot_x(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _radiance(
    albedo: float,
    z: float,
    d0: float,
    d1: float,
    d2: float,
    bx: float,
    by: float,
    Rb: F64,
    dots: F32,
    projector_b: F64,
    dot_scale: float,
) -> float:  # pragma: no cover - compiled
    """IR radiance of the plate at board point (bx, by), reached at depth z along the ray
    (d0, d1, d2) (board coordinates, camera z = 1): the shading of `render.CameraRenderer`, one point."""
    ray_len = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    dist = z * ray_len
    cos = abs(d2) / ray_len
    # the surface point relative to the projector, in rig coordinates
    px = Rb[0, 0] * bx + Rb[0, 1] * by - projector_b[0]
    py = Rb[1, 0] * bx + Rb[1, 1] * by - projector_b[1]
    pz = Rb[2, 0] * bx + Rb[2, 1] * by - projector_b[2]
    dot = projected_dot(dots, dot_scale, px, py, pz)
    return min(1.0, albedo * ir_light(cos, dot, dist))


@numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _draw_board(
    M: F64,
    o_b: F64,
    Rb: F64,
    cb: F64,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    x0: int,
    y0: int,
    x1: int,
    y1: int,
    s: int,
    width: float,
    height: float,
    margin: float,
    tex: F32,
    edges: npt.NDArray[np.int32],
    tex_scale: float,
    back_albedo: float,
    dots: F32,
    projector_b: F64,
    dot_scale: float,
    depth: npt.NDArray[np.uint16],
    ir: npt.NDArray[np.uint8],
) -> None:  # pragma: no cover - compiled
    """Draw the plate into the box (x0, y0, x1, y1) of `depth` (mm) and `ir`. `M` turns a
    camera ray (xn, yn, 1) into board coordinates, in which the camera sits at `o_b` and the
    plate is z = 0, x in [-margin, width + margin], y likewise; `Rb` and `cb` place the board
    in the rig (for the projector's dots, `projector_b` = the projector minus `cb`). The
    plate's albedo is `tex`, `tex_scale` texels per metre with the margin at texel 0, and
    `edges` the summed-area table of where a texel differs from its right or lower neighbour.

    A pixel whose footprint lies wholly on the plate, in front of what is there, over texels
    that are all alike, takes one ray (without the projector's dots, which vary within a
    pixel): most of the board. The others take `s` x `s` rays."""
    th, tw = tex.shape
    inv_s = 1.0 / s
    x_max, y_max = width + margin, height + margin
    one_ray = dots.shape[0] == 1  # the projector is off
    for y in range(y0, y1):
        for x in range(x0, x1):
            current = depth[y, x]
            behind = np.inf if current == NO_SURFACE else current * 0.001
            if one_ray:
                # the footprint's corners: all on one face, in front, on the plate? (or all
                # off it beyond one of its edges: then the pixel misses the plate)
                flat = True
                front = 0
                outside = 15  # bits: left of, right of, above, below the plate, for all four
                u_lo, u_hi, v_lo, v_hi = np.inf, -np.inf, np.inf, -np.inf
                for corner in range(4):
                    xn = (x + (corner & 1) - 0.5 - cx) / fx
                    yn = (y + (corner >> 1) - 0.5 - cy) / fy
                    d2 = M[2, 0] * xn + M[2, 1] * yn + M[2, 2]
                    z = -o_b[2] / d2 if d2 != 0.0 else -1.0
                    if z <= 0.0:
                        flat = False
                        outside = 0
                        break
                    bx = o_b[0] + z * (M[0, 0] * xn + M[0, 1] * yn + M[0, 2])
                    by = o_b[1] + z * (M[1, 0] * xn + M[1, 1] * yn + M[1, 2])
                    code = (
                        (bx <= -margin) | ((bx >= x_max) << 1)
                        | ((by <= -margin) << 2) | ((by >= y_max) << 3)
                    )  # fmt: skip
                    outside &= code
                    flat = flat and code == 0 and z < behind
                    front += d2 > 0.0
                    u = (bx + margin) * tex_scale - 0.5
                    v = (by + margin) * tex_scale - 0.5
                    u_lo, u_hi = min(u_lo, u), max(u_hi, u)
                    v_lo, v_hi = min(v_lo, v), max(v_hi, v)
                if outside != 0:
                    continue
                if flat and front == 4:
                    # the texels the footprint's bilinear lookups touch, all alike?
                    iu0 = min(max(int(np.floor(u_lo)), 0), tw - 1)
                    iv0 = min(max(int(np.floor(v_lo)), 0), th - 1)
                    iu1 = min(max(int(np.floor(u_hi)) + 1, 0), tw - 1)
                    iv1 = min(max(int(np.floor(v_hi)) + 1, 0), th - 1)
                    changes = (
                        edges[iv1 + 1, iu1 + 1] - edges[iv0, iu1 + 1]
                        - edges[iv1 + 1, iu0] + edges[iv0, iu0]
                    )  # fmt: skip
                    flat = changes == 0
                    albedo = tex[iv0, iu0]
                elif flat and front == 0:
                    albedo = back_albedo
                else:
                    flat = False
                if flat:
                    xn = (x - cx) / fx
                    yn = (y - cy) / fy
                    d0 = M[0, 0] * xn + M[0, 1] * yn + M[0, 2]
                    d1 = M[1, 0] * xn + M[1, 1] * yn + M[1, 2]
                    d2 = M[2, 0] * xn + M[2, 1] * yn + M[2, 2]
                    z = -o_b[2] / d2
                    bx, by = o_b[0] + z * d0, o_b[1] + z * d1
                    value = _radiance(
                        albedo, z, d0, d1, d2, bx, by, Rb, dots, projector_b, dot_scale
                    )
                    ir[y, x] = np.uint8(min(255.0, 255.0 * value + 0.5))
                    mm = z * 1000.0 + 0.5
                    if mm < 65535.0:
                        depth[y, x] = np.uint16(mm)
                    continue
            radiance = 0.0
            hits = 0
            for sy in range(s):
                yn = (y + (sy + 0.5) * inv_s - 0.5 - cy) / fy
                for sx in range(s):
                    xn = (x + (sx + 0.5) * inv_s - 0.5 - cx) / fx
                    d0 = M[0, 0] * xn + M[0, 1] * yn + M[0, 2]
                    d1 = M[1, 0] * xn + M[1, 1] * yn + M[1, 2]
                    d2 = M[2, 0] * xn + M[2, 1] * yn + M[2, 2]
                    if d2 == 0.0:
                        continue
                    z = -o_b[2] / d2  # the ray has camera z = 1: this is the depth
                    if z <= 0.0 or z >= behind:
                        continue
                    bx = o_b[0] + z * d0
                    by = o_b[1] + z * d1
                    if bx < -margin or bx > x_max or by < -margin or by > y_max:
                        continue
                    if d2 > 0.0:  # the ray runs into the board's +z: the printed face
                        # bilinear lookup; texel i's centre is at (i + 0.5) / tex_scale
                        u = (bx + margin) * tex_scale - 0.5
                        v = (by + margin) * tex_scale - 0.5
                        iu = min(max(int(np.floor(u)), 0), tw - 2)
                        iv = min(max(int(np.floor(v)), 0), th - 2)
                        fu = min(max(u - iu, 0.0), 1.0)
                        fv = min(max(v - iv, 0.0), 1.0)
                        albedo = (tex[iv, iu] * (1 - fu) + tex[iv, iu + 1] * fu) * (1 - fv) + (
                            tex[iv + 1, iu] * (1 - fu) + tex[iv + 1, iu + 1] * fu
                        ) * fv
                    else:
                        albedo = back_albedo
                    radiance += _radiance(
                        albedo, z, d0, d1, d2, bx, by, Rb, dots, projector_b, dot_scale
                    )
                    hits += 1
            if hits == 0:
                continue
            cover = hits * inv_s * inv_s
            value = radiance * inv_s * inv_s + (1.0 - cover) * (ir[y, x] / 255.0)
            ir[y, x] = np.uint8(min(255.0, 255.0 * value + 0.5))
            if cover >= 0.5:  # the plate fills most of the pixel: its depth at the centre
                xn = (x - cx) / fx
                yn = (y - cy) / fy
                d2 = M[2, 0] * xn + M[2, 1] * yn + M[2, 2]
                z = -o_b[2] / d2 if d2 != 0.0 else -1.0
                mm = z * 1000.0 + 0.5
                if z > 0.0 and mm < 65535.0 and z < behind:
                    depth[y, x] = np.uint16(mm)
