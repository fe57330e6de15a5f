"""The compiled ray caster: every pixel's ray against a world's primitives, in one pass per
camera, with the surface's texture and the projector's dots."""

from __future__ import annotations

import math

import numba
import numpy as np
import numpy.typing as npt

from capture_service.sources.mock.render import (
    emitter_falloff,
    projected_dot,
)
from capture_service.sources.mock.worlds.table import (
    ALBEDO,
    CENTRE,
    CYLINDER,
    HALF,
    KIND,
    ROOM,
    ROTATION,
    SPHERE,
    TEXTURE_SCALE,
    TEXTURE_SEED,
)

__all__ = [
    "cast_world",
]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U16 = npt.NDArray[np.uint16]
U8 = npt.NDArray[np.uint8]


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


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _to_local(table: F64, p: int, x: float, y: float, z: float) -> tuple[float, float, float]:  # fmt: skip  # pragma: no cover - compiled
    """R^T v: a rig-frame vector in primitive p's frame."""
    r = ROTATION
    return (
        table[p, r] * x + table[p, r + 3] * y + table[p, r + 6] * z,
        table[p, r + 1] * x + table[p, r + 4] * y + table[p, r + 7] * z,
        table[p, r + 2] * x + table[p, r + 5] * y + table[p, r + 8] * z,
    )


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _to_rig(table: F64, p: int, x: float, y: float, z: float) -> tuple[float, float, float]:  # fmt: skip  # pragma: no cover - compiled
    """R v: a vector of primitive p's frame in the rig frame."""
    r = ROTATION
    return (
        table[p, r] * x + table[p, r + 1] * y + table[p, r + 2] * z,
        table[p, r + 3] * x + table[p, r + 4] * y + table[p, r + 5] * z,
        table[p, r + 6] * x + table[p, r + 7] * y + table[p, r + 8] * z,
    )


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _hit_box(
    o0: float,
    o1: float,
    o2: float,
    d0: float,
    d1: float,
    d2: float,
    hx: float,
    hy: float,
    hz: float,
    inside: bool,
) -> tuple[float, float, float, float]:  # pragma: no cover - compiled
    """A box of half extents (hx, hy, hz) about the origin (slabs); `inside`: the room, seen
    from within, so the far face."""  # fmt: skip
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
    if inside:
        if t_far > 0 and t_near <= t_far:
            return t_far, _axis(0, ax_far), _axis(1, ax_far), _axis(2, ax_far)
    elif t_near <= t_far and t_near > 1e-4:
        return t_near, _axis(0, ax_near), _axis(1, ax_near), _axis(2, ax_near)
    return np.inf, 0.0, 0.0, 0.0


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _hit_sphere(
    o0: float, o1: float, o2: float, d0: float, d1: float, d2: float, r: float
) -> tuple[float, float, float, float]:  # pragma: no cover - compiled
    """A sphere of radius r about the origin."""
    b = o0 * d0 + o1 * d1 + o2 * d2
    disc = b * b - (o0 * o0 + o1 * o1 + o2 * o2 - r * r)
    if disc > 0:
        t0 = -b - np.sqrt(disc)
        if t0 > 1e-4:
            return t0, o0 + t0 * d0, o1 + t0 * d1, o2 + t0 * d2
    return np.inf, 0.0, 0.0, 0.0


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _hit_cylinder(
    o0: float, o1: float, o2: float, d0: float, d1: float, d2: float, r: float, hz: float
) -> tuple[float, float, float, float]:  # pragma: no cover - compiled
    """A capped cylinder about the local z axis: radius r, half height hz."""
    t, n0, n1, n2 = np.inf, 0.0, 0.0, 0.0
    a2 = d0 * d0 + d1 * d1
    if a2 > 1e-12:
        b = o0 * d0 + o1 * d1
        disc = b * b - a2 * (o0 * o0 + o1 * o1 - r * r)
        if disc > 0:
            ts = (-b - np.sqrt(disc)) / a2
            if ts > 1e-4 and abs(o2 + ts * d2) <= hz:
                t, n0, n1, n2 = ts, o0 + ts * d0, o1 + ts * d1, 0.0
    if abs(d2) > 1e-12:
        for cap in (-hz, hz):
            tc = (cap - o2) / d2
            if tc > 1e-4 and tc < t:
                px, py = o0 + tc * d0, o1 + tc * d1
                if px * px + py * py <= r * r:
                    t, n0, n1, n2 = tc, 0.0, 0.0, 1.0
    return t, n0, n1, n2


@numba.njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def cast_world(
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
    hit's depth (mm, 0 where none), its radiance under ambient light and its projected dots.

    `R` `(3, 3)` and `origin` `(3,)` (metres): the camera's pose in the rig frame; `fx`..`cy`
    its pinhole intrinsics (pixels); `table` `(N, ROW)` the world; `tex` the projector's dot
    texture and `tex_scale` its texels per unit of projected angle; `projector` `(3,)` metres.
    Out: `depth` `(H, W)` uint16 millimetres, `radiance` and `dots_out` `(H, W)` float32.
    """
    h, w = depth.shape
    n = table.shape[0]
    # per primitive: the camera origin in its frame, and a bounding sphere for a quick reject
    local_o = np.empty((n, 3))
    bound = np.empty(n)
    for p in range(n):
        d0 = origin[0] - table[p, CENTRE]
        d1 = origin[1] - table[p, CENTRE + 1]
        d2 = origin[2] - table[p, CENTRE + 2]
        local_o[p, 0], local_o[p, 1], local_o[p, 2] = _to_local(table, p, d0, d1, d2)
        hx, hy, hz = table[p, HALF], table[p, HALF + 1], table[p, HALF + 2]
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
                kind = int(table[p, KIND])
                d0, d1, d2 = _to_local(table, p, dw0, dw1, dw2)  # the ray, primitive frame
                o0, o1, o2 = local_o[p, 0], local_o[p, 1], local_o[p, 2]
                hx, hy, hz = table[p, HALF], table[p, HALF + 1], table[p, HALF + 2]
                if kind != ROOM:
                    proj = -(o0 * d0 + o1 * d1 + o2 * d2)
                    miss2 = o0 * o0 + o1 * o1 + o2 * o2 - proj * proj
                    if miss2 > bound[p] * bound[p] or proj + bound[p] < 0:
                        continue
                    if proj - bound[p] > best_t:
                        continue
                # the nearest hit in front of the camera and the surface normal there, in
                # the primitive's frame (t = inf: none)
                if kind == SPHERE:
                    t, n0, n1, n2 = _hit_sphere(o0, o1, o2, d0, d1, d2, hx)
                elif kind == CYLINDER:
                    t, n0, n1, n2 = _hit_cylinder(o0, o1, o2, d0, d1, d2, hx, hz)
                else:
                    t, n0, n1, n2 = _hit_box(o0, o1, o2, d0, d1, d2, hx, hy, hz, kind == ROOM)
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
            s = table[best_p, TEXTURE_SCALE]
            grain = _value_noise(
                best_l0 * s, best_l1 * s, best_l2 * s, int(table[best_p, TEXTURE_SEED])
            )
            albedo = table[best_p, ALBEDO] * (0.65 + 0.35 * grain)
            # the projector's dot at this surface point
            px = origin[0] + best_t * dw0 - projector[0]
            py = origin[1] + best_t * dw1 - projector[1]
            pz = origin[2] + best_t * dw2 - projector[2]
            dots = projected_dot(tex, tex_scale, px, py, pz)
            # Lambertian: the light's angles and distances, never the viewer's, so every
            # camera sees a surface point alike. The normal to the rig frame, unit length:
            w0, w1, w2 = _to_rig(table, best_p, best_n0, best_n1, best_n2)
            inv_n = 1.0 / max(np.sqrt(w0 * w0 + w1 * w1 + w2 * w2), 1e-12)
            # ambient light from above and in front; the dots from the projector
            sky = abs(0.3 * w1 + 0.95 * w2) * inv_n
            to_proj = np.sqrt(px * px + py * py + pz * pz)
            cos_proj = abs(px * w0 + py * w1 + pz * w2) * inv_n / max(to_proj, 1e-9)
            falloff = emitter_falloff(to_proj)
            radiance[y, x] = albedo * (0.5 + 0.5 * sky)
            dots_out[y, x] = albedo * dots * falloff * (0.3 + 0.7 * cos_proj)
