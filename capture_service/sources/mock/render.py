"""Per-camera rendering of the mock scene: clean depth, the infrared image, and colour."""

from __future__ import annotations

import functools
import itertools
from typing import TYPE_CHECKING

import cv2
import numba
import numpy as np
import numpy.typing as npt

from capture_service.frames import Intrinsics
from capture_service.sources.mock.scene import (
    DOT_TEXTURE_SIZE,
    DOT_TEXTURE_SPAN,
    PROJECTOR_POS,
    Primitive,
    Scene,
    Sphere,
    dot_pattern,
    dot_texture,
)

__all__ = [
    "AMBIENT_IR",
    "COLOR_GAIN",
    "COLOR_GAMMA",
    "COLOR_NOISE_DN",
    "EMITTER_RANGE_M",
    "IR_GAIN",
    "NO_DOTS",
    "NO_SURFACE",
    "RGB_BANDS",
    "RGB_READOUT_S",
    "CameraRenderer",
    "ColorRenderer",
    "add_read_noise",
    "emitter_falloff",
    "ir_light",
    "projected_dot",
    "shape_table",
    "to_millimetres",
]

F32 = npt.NDArray[np.float32]
U16 = npt.NDArray[np.uint16]
U8 = npt.NDArray[np.uint8]

if TYPE_CHECKING:  # board.py takes this module's shading: imported here only for types
    from capture_service.sources.mock.board import MockBoard

AMBIENT_IR = 0.18  # share of IR light not from the emitters
EMITTER_RANGE_M = 2.2  # distance at which the projected dots have fallen to half brightness
IR_GAIN = 2.6  # exposure: maps scene radiance to the 8-bit range
NO_SURFACE = 0  # depth value where a ray hits nothing measurable
# the dot texture of a projector that is off: every lookup (`projected_dot`) gives 0, and the
# compiled kernels take it as they take the real one
NO_DOTS = np.zeros((1, 1), np.float32)


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def emitter_falloff(dist):  # type: ignore[no-untyped-def]
    """How much of the projector's light reaches a surface `dist` metres from it (1 at the
    projector, 1/2 at `EMITTER_RANGE_M`); arrays or single values alike."""
    return 1.0 / (1.0 + (dist / EMITTER_RANGE_M) ** 2)


@numba.njit(cache=True, fastmath=True, error_model="numpy")
def ir_light(cos, dots, dist):  # type: ignore[no-untyped-def]
    """The light an IR pixel sees from a surface point of albedo 1: the room's ambient IR and
    the projector's dots (`dots` in [0, 1], `dist` metres away), both Lambertian in `cos`, the
    cosine of the incidence angle; arrays or single values alike, so the static room (numpy),
    the moving shapes and the board (compiled kernels) are lit by one formula."""
    return IR_GAIN * (
        AMBIENT_IR * (0.4 + 0.6 * cos) + 1.6 * dots * emitter_falloff(dist) * (0.3 + 0.7 * cos)
    )


class CameraRenderer:
    """Casts one camera's rays at the scene. The static room is cast once, at construction.

    Depth is kept in millimetres (uint16) from the start: it is what the sensor reports, what the
    truth topic publishes, and half the memory traffic of float metres.
    """

    def __init__(
        self,
        scene: Scene,
        intrinsics: Intrinsics,
        T_rig_camera: npt.NDArray[np.float64],
        board: MockBoard | None = None,
        emitter: bool = True,
    ) -> None:
        self.scene = scene
        self.board = board  # a calibration board in front of the scene (mock.board)
        self.emitter = emitter  # False: the dot projector is off, ambient light alone
        self.intrinsics = intrinsics
        self.T = T_rig_camera
        self.origin = T_rig_camera[:3, 3].copy()
        self.R = T_rig_camera[:3, :3].copy()
        h, w = intrinsics.height, intrinsics.width
        xs = (np.arange(w, dtype=np.float32) - intrinsics.cx) / intrinsics.fx
        ys = (np.arange(h, dtype=np.float32) - intrinsics.cy) / intrinsics.fy
        rays_cam = np.stack(
            np.broadcast_arrays(xs[None, :], ys[:, None], np.ones((1, 1), np.float32)), -1
        )
        # ray length per unit of depth along the optical axis: depth = distance / norm
        ray_norm = np.linalg.norm(rays_cam, axis=-1).astype(np.float32)  # (H, W)
        dirs = (rays_cam / ray_norm[..., None]) @ self.R.T.astype(np.float32)  # (H, W, 3) rig frame
        dist, albedo, cos = scene.cast_static(self.origin, dirs)
        self.static_depth = to_millimetres(dist / ray_norm)  # (H, W) uint16
        self.static_ir = cv2.convertScaleAbs(
            self._shade(dist, albedo, cos, dirs), alpha=255.0
        )  # (H, W)

    def _shade(self, dist: F32, albedo: F32, cos: F32, dirs: F32) -> F32:
        points = self.origin.astype(np.float32) + dirs * dist[..., None]
        dots = dot_pattern(points) if self.emitter else np.zeros_like(dist)
        return np.clip(albedo * ir_light(cos, dots, dist), 0.0, 1.0).astype(np.float32)

    def render(self, t: float) -> tuple[U16, U8]:
        """Clean depth `(H, W)` in millimetres (0 where nothing) and IR `(H, W)` at time t."""
        depth: U16 = self.static_depth.copy()
        ir = np.array(self.static_ir, dtype=np.uint8)  # a copy
        k = self.intrinsics
        dots = dot_texture() if self.emitter else NO_DOTS
        if self.board is not None:  # before the moving shapes, which may pass in front of it
            self.board.draw(t, k, self.R, self.origin, depth, ir, dots)
        _draw_shapes(
            self.R, self.origin, k.fx, k.fy, k.cx, k.cy, shape_table(self.scene.primitives(t)),
            depth, ir[None], dots, PROJECTOR_POS, DOT_TEXTURE_SIZE / DOT_TEXTURE_SPAN, 0, k.height,
        )  # fmt: skip
        return depth, ir


COLOR_GAIN = 1.9  # the RGB camera's exposure against the IR image's (auto exposure, room light)
COLOR_GAMMA = 1 / 2.2  # the RGB camera's output is gamma-encoded; the IR image is linear
COLOR_NOISE_DN = 1.2  # read noise of the colour images (8-bit units, one sigma)
RGB_READOUT_S = 0.016  # rolling shutter: first to last row of the RGB camera (a model value)
RGB_BANDS = 4  # rows are rendered in this many bands, each at its own time (4 ms apart)


class ColorRenderer:
    """One camera's view of the scene in colour (the RGB albedo under the room's light).

    Two sensors of a D415 see colour: the RGB camera (`emitter=False`: its IR-cut filter keeps
    the projector's dots out; rolling shutter, `readout_s` from the first row to the last, so
    a moving shape is sheared) and the left imager in its RGB8 mode (`emitter=True`, its own
    lens and pose, so pixel-aligned with depth; the dots show, as they do in its IR image).
    The moving shapes are drawn with the infrared image's compiled kernels, once per colour
    channel (and per band of rows for the rolling shutter).
    """

    def __init__(
        self,
        scene: Scene,
        intrinsics: Intrinsics,
        T_rig_camera: npt.NDArray[np.float64],
        board: MockBoard | None = None,
        emitter: bool = False,
        readout_s: float = 0.0,
        gain: float = COLOR_GAIN,
        gamma: float = COLOR_GAMMA,
    ) -> None:
        self.scene = scene
        self.board = board
        self.emitter = emitter
        self.readout_s = readout_s
        self.gain = gain
        self.intrinsics = intrinsics
        self.origin = T_rig_camera[:3, 3].copy()
        self.R = T_rig_camera[:3, :3].copy()
        h, w = intrinsics.height, intrinsics.width
        bands = RGB_BANDS if readout_s > 0 else 1
        edges = np.linspace(0, h, bands + 1).round().astype(int)
        self.bands = [(int(a), int(b)) for a, b in itertools.pairwise(edges) if b > a]
        xs = (np.arange(w, dtype=np.float32) - intrinsics.cx) / intrinsics.fx
        ys = (np.arange(h, dtype=np.float32) - intrinsics.cy) / intrinsics.fy
        rays_cam = np.stack(
            np.broadcast_arrays(xs[None, :], ys[:, None], np.ones((1, 1), np.float32)), -1
        )
        ray_norm = np.linalg.norm(rays_cam, axis=-1).astype(np.float32)  # (H, W)
        dirs = (rays_cam / ray_norm[..., None]) @ self.R.T.astype(np.float32)  # (H, W, 3)
        dist, albedo, cos = scene.cast_static_colour(self.origin, dirs)  # albedo (H, W, 3)
        self.static_depth = to_millimetres(dist / ray_norm)  # (H, W) uint16
        points = self.origin.astype(np.float32) + dirs * dist[..., None]
        dots = dot_pattern(points) if emitter else np.zeros_like(dist)
        light = ir_light(cos, dots, dist)  # (H, W), the exposure in the albedo
        linear = np.clip(albedo * (gain * light)[..., None], 0.0, 1.0)  # (H, W, 3)
        self.static_rgb = cv2.convertScaleAbs(linear, alpha=255.0)  # (H, W, 3) uint8
        self._lut = (255.0 * (np.arange(256) / 255.0) ** gamma + 0.5).astype(np.uint8)

    def render(self, t: float, rng: np.random.Generator | None = None) -> U8:
        """The colour image `(H, W, 3)` RGB whose first row was exposed at time t (and row y
        at t + readout_s * y / H); with `rng`, the sensor's read noise is added."""
        image: U8 = self.static_rgb.copy()  # (H, W, 3)
        planes = image.transpose(2, 0, 1)  # (3, H, W), a view: the kernels write the image
        k = self.intrinsics
        dots = dot_texture() if self.emitter else NO_DOTS
        h = k.height
        base = self.static_depth  # what the moving shapes must be nearer than
        if self.board is not None:  # drawn at the frame's start time, in every channel
            for c in range(3):
                base = self.static_depth.copy()
                self.board.draw(t, k, self.R, self.origin, base, planes[c], dots)
        depth = base.copy()
        for y0, y1 in self.bands:
            t_band = t + self.readout_s * (y0 + y1) / (2 * h)
            prims = self.scene.primitives(t_band)
            grey = shape_table(prims)
            tints = np.array([p.tint for p in prims], np.float64).reshape(-1, 3)
            # one albedo column per channel: the grey albedo, tinted, times the exposure
            table = np.concatenate([grey[:, :7], grey[:, 7:8] * self.gain * tints], axis=1)
            _draw_shapes(
                self.R, self.origin, k.fx, k.fy, k.cx, k.cy, table, depth, planes, dots,
                PROJECTOR_POS, DOT_TEXTURE_SIZE / DOT_TEXTURE_SPAN, y0, y1,
            )  # fmt: skip
        if rng is not None:
            add_read_noise(image, rng)
        return np.asarray(cv2.LUT(image, self._lut), dtype=np.uint8)


@functools.cache
def _noise_pool() -> tuple[U8, U8]:
    """Read noise drawn once (the positive and the negative part, for saturating adds)."""
    noise = np.random.default_rng(0xC010).normal(0, COLOR_NOISE_DN, 1 << 22).round()
    return np.clip(noise, 0, 255).astype(np.uint8), np.clip(-noise, 0, 255).astype(np.uint8)


def add_read_noise(image: U8, rng: np.random.Generator) -> None:
    """Add the imager's read noise to an 8-bit image in place (saturating)."""
    up, down = _noise_pool()
    n = image.size
    start = int(rng.integers(0, up.size - n)) if n < up.size else 0
    flat = image.reshape(-1)
    m = min(n, up.size - start)
    cv2.add(flat[:m], up[start : start + m], dst=flat[:m])
    cv2.subtract(flat[:m], down[start : start + m], dst=flat[:m])


def shape_table(prims: list[Primitive]) -> npt.NDArray[np.float64]:
    """The moving shapes as rows (ax, ay, az, bx, by, bz, radius, albedo); a sphere has a == b.
    One array for one compiled call per frame: each call from Python costs microseconds."""
    table = np.empty((len(prims), 8))
    for row, prim in zip(table, prims, strict=True):
        a, b = (prim.center, prim.center) if isinstance(prim, Sphere) else (prim.a, prim.b)
        row[0:3], row[3:6], row[6], row[7] = a, b, prim.radius, prim.albedo
    return table


def to_millimetres(depth_m: F32) -> U16:
    """Metres (inf = nothing) to z16 millimetres, 0 where beyond the 16-bit range."""
    mm = depth_m * np.float32(1000.0) + np.float32(0.5)
    return np.where(mm < 65535.0, mm, NO_SURFACE).astype(np.uint16)


# error_model="numpy" on the kernels: Python's error model guards every division the compiler
# cannot prove safe with a ZeroDivisionError branch, which keeps loops from vectorising.


@numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _draw_shapes(
    R: npt.NDArray[np.float64],
    origin: npt.NDArray[np.float64],
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    shapes: npt.NDArray[np.float64],
    depth: U16,
    planes: npt.NDArray[np.uint8],
    tex: F32,
    projector: npt.NDArray[np.float64],
    tex_scale: float,
    row0: int,
    row1: int,
) -> None:  # pragma: no cover - compiled
    """Draw the moving shapes (rows of `shape_table`, one albedo column per plane) into
    `depth` (mm) and `planes` `(C, H, W)` (the IR image, or the three colour channels), where
    they are nearer than what is there, in image rows row0 to row1 only."""
    h, w = depth.shape
    for s in range(shapes.shape[0]):
        a, b = shapes[s, 0:3], shapes[s, 3:6]
        radius, albedo = shapes[s, 6], shapes[s, 7:]
        x0, y0, x1, y1 = _sphere_box(R, origin, fx, fy, cx, cy, w, h, a, radius)
        if (a != b).any():  # a capsule: the box around both end spheres
            bx0, by0, bx1, by1 = _sphere_box(R, origin, fx, fy, cx, cy, w, h, b, radius)
            if x0 >= x1 or bx0 >= bx1:  # one end off screen: cast the whole image
                if x0 >= x1 and bx0 >= bx1:
                    continue
                x0, y0, x1, y1 = 0, 0, w, h
            else:
                x0, y0, x1, y1 = min(x0, bx0), min(y0, by0), max(x1, bx1), max(y1, by1)
        y0, y1 = max(y0, row0), min(y1, row1)
        if x0 >= x1 or y0 >= y1:
            continue
        _cast(
            R, origin, fx, fy, cx, cy, a, b, radius, albedo, x0, y0, x1, y1, depth, planes,
            tex, projector, tex_scale,
        )  # fmt: skip


@numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _sphere_box(
    R: npt.NDArray[np.float64],
    origin: npt.NDArray[np.float64],
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    w: int,
    h: int,
    centre: npt.NDArray[np.float64],
    radius: float,
) -> tuple[int, int, int, int]:  # pragma: no cover - compiled
    """Pixel box (x0, y0, x1, y1) that contains a sphere's image; empty (x0 >= x1) when it is
    off screen, the whole image when it straddles the camera plane."""
    d = centre - origin
    c0 = R[0, 0] * d[0] + R[1, 0] * d[1] + R[2, 0] * d[2]  # the centre in camera coordinates
    c1 = R[0, 1] * d[0] + R[1, 1] * d[1] + R[2, 1] * d[2]
    c2 = R[0, 2] * d[0] + R[1, 2] * d[1] + R[2, 2] * d[2]
    if c2 <= radius + 0.05:  # straddles or is behind the camera: cast the whole image
        return (0, 0, w, h) if c2 > -radius else (0, 0, 0, 0)
    spread = radius / np.sqrt(c2 * c2 - radius * radius)
    u, v = fx * c0 / c2 + cx, fy * c1 / c2 + cy
    # a sphere's image is an ellipse stretched off-axis: widen the box by the off-axis angle
    stretch = 1.0 + np.sqrt(c0 * c0 + c1 * c1) / c2
    ru, rv = fx * spread * stretch + 2, fy * spread * stretch + 2
    x0, x1 = max(0, int(u - ru)), min(w, int(u + ru) + 1)
    y0, y1 = max(0, int(v - rv)), min(h, int(v + rv) + 1)
    if x0 >= x1 or y0 >= y1:
        return 0, 0, 0, 0
    return x0, y0, x1, y1


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _ray(
    rot: tuple[float, ...], xc: float, yc: float, norm: float
) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """The unit ray in the rig frame of the pixel at normalised image coordinates (xc, yc);
    `rot` is the camera's rotation, row by row, and norm = |(xc, yc, 1)|."""
    return (
        (rot[0] * xc + rot[1] * yc + rot[2]) / norm,
        (rot[3] * xc + rot[4] * yc + rot[5]) / norm,
        (rot[6] * xc + rot[7] * yc + rot[8]) / norm,
    )


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def projected_dot(
    tex: F32, tex_scale: float, px: float, py: float, pz: float
) -> float:  # pragma: no cover - compiled
    """The projector's dot intensity at a surface point (px, py, pz) relative to the projector
    (`scene.dot_pattern`, one point at a time): 0 outside its field of view."""
    n_tex = tex.shape[0]
    if py > 0:
        u = px * tex_scale / py + n_tex / 2
        v = pz * tex_scale / py + n_tex / 2
        if 0 <= u < n_tex and 0 <= v < n_tex:
            return float(tex[int(v), int(u)])
    return 0.0


@numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _cast(
    R: npt.NDArray[np.float64],
    origin: npt.NDArray[np.float64],
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    a: npt.NDArray[np.float64],
    b: npt.NDArray[np.float64],
    radius: float,
    albedo: npt.NDArray[np.float64],
    x0: int,
    y0: int,
    x1: int,
    y1: int,
    depth: U16,
    planes: npt.NDArray[np.uint8],
    tex: F32,
    projector: npt.NDArray[np.float64],
    tex_scale: float,
) -> None:  # pragma: no cover - compiled
    """Cast the rays of the box at a capsule from a to b (a sphere when a == b) and draw what is
    nearer than the current depth into `depth` (mm) and each of `planes` with its albedo
    (same shading as `_shade`).

    Two passes per row: a branch-free one that vectorises finds where each ray first hits the
    shape; a second one shades only the pixels that are hit and nearer."""
    ba = b - a
    oa = origin - a
    ob = origin - b
    baba = ba[0] * ba[0] + ba[1] * ba[1] + ba[2] * ba[2]
    baoa = ba[0] * oa[0] + ba[1] * oa[1] + ba[2] * oa[2]
    oaoa = oa[0] * oa[0] + oa[1] * oa[1] + oa[2] * oa[2]
    obob = ob[0] * ob[0] + ob[1] * ob[1] + ob[2] * ob[2]
    r2 = radius * radius
    inv_r = 1.0 / radius
    # a tuple of scalars rather than array reads in the loops, so that nothing aliases the
    # outputs
    rot = (R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2])
    ba0, ba1, ba2 = ba[0], ba[1], ba[2]
    oa0, oa1, oa2 = oa[0], oa[1], oa[2]
    ob0, ob1, ob2 = ob[0], ob[1], ob[2]
    capsule = baba > 0
    n = x1 - x0
    t_row = np.empty(n, np.float64)  # distance along the unit ray to the hit, inf for none
    cos_row = np.empty(n, np.float64)  # cosine of the incidence angle there
    norm_row = np.empty(n, np.float64)  # ray length per unit of depth: depth = distance / norm
    for y in range(y0, y1):
        yc = (y - cy) / fy
        for i in range(n):
            xc = (x0 + i - cx) / fx
            norm = np.sqrt(xc * xc + yc * yc + 1.0)
            dx, dy, dz = _ray(rot, xc, yc, norm)
            rdoa = dx * oa0 + dy * oa1 + dz * oa2
            if capsule:  # the same every pixel: the compiler moves it out of the loop
                bard = dx * ba0 + dy * ba1 + dz * ba2
                qa = baba - bard * bard
                qb = baba * rdoa - baoa * bard
                qc = baba * oaoa - baoa * baoa - r2 * baba
                disc = qb * qb - qa * qc
                root = np.sqrt(max(disc, 0.0))
                tb = (-qb - root) / qa
                yb = baoa + tb * bard
                hits = (disc >= 0) & (qa > 1e-12)
                body = hits & (yb > 0) & (yb < baba) & (tb > 0)
                # else an end cap: the sphere at a (beyond a) or at b (beyond b)
                beyond_a = yb <= 0
                oc_d = rdoa if beyond_a else dx * ob0 + dy * ob1 + dz * ob2
                oc_sq = oaoa if beyond_a else obob
                disc_c = oc_d * oc_d - (oc_sq - r2)
                root_c = np.sqrt(max(disc_c, 0.0))
                t_cap = -oc_d - root_c
                cap = hits & (not body) & (disc_c > 0) & (t_cap > 0)
                t = tb if body else (t_cap if cap else np.inf)
                # on the body, sqrt(disc) = |ba|^2 * r * cos(incidence)
                cos = root / (baba * radius) if body else root_c * inv_r
            else:
                disc_c = rdoa * rdoa - (oaoa - r2)
                root_c = np.sqrt(max(disc_c, 0.0))
                t_cap = -rdoa - root_c
                t = t_cap if (disc_c > 0) & (t_cap > 0) else np.inf
                cos = root_c * inv_r
            t_row[i] = t
            cos_row[i] = cos
            norm_row[i] = norm
        for i in range(n):
            t = t_row[i]
            if t == np.inf:
                continue
            norm = norm_row[i]
            mm = t / norm * 1000.0 + 0.5
            x = x0 + i
            current = depth[y, x]
            if mm >= 65535.0 or (current != NO_SURFACE and mm >= current):
                continue
            depth[y, x] = np.uint16(mm)
            # the surface point lit by the projector: which dot (if any) lands there
            dx, dy, dz = _ray(rot, (x - cx) / fx, yc, norm)
            px = origin[0] + t * dx - projector[0]
            py = origin[1] + t * dy - projector[1]
            pz = origin[2] + t * dz - projector[2]
            dots = projected_dot(tex, tex_scale, px, py, pz)
            cos = min(1.0, cos_row[i])
            light = ir_light(cos, dots, t)
            for c in range(planes.shape[0]):
                planes[c, y, x] = np.uint8(min(255.0, 255.0 * albedo[c] * light + 0.5))
