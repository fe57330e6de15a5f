"""Per-camera rendering of the mock scene: clean depth and the infrared image."""

from __future__ import annotations

import cv2
import numba
import numpy as np
import numpy.typing as npt

from capture_service.frames import Intrinsics
from capture_service.sources.mock.scene import (
    _TEX,
    _TEX_SPAN,
    PROJECTOR_POS,
    Scene,
    Sphere,
    _dot_texture,
    dot_pattern,
    screen_bbox,
)

F32 = npt.NDArray[np.float32]
U16 = npt.NDArray[np.uint16]
U8 = npt.NDArray[np.uint8]

AMBIENT_IR = 0.18  # share of IR light not from the emitters
EMITTER_RANGE_M = 2.2  # distance at which the projected dots have fallen to half brightness
IR_GAIN = 2.6  # exposure: maps scene radiance to the 8-bit range
NO_SURFACE = 0  # depth value where a ray hits nothing measurable


class CameraRenderer:
    """Casts one camera's rays at the scene. The static room is cast once, at construction.

    Depth is kept in millimetres (uint16) from the start: it is what the sensor reports, what the
    truth topic publishes, and half the memory traffic of float metres.
    """

    def __init__(
        self, scene: Scene, intrinsics: Intrinsics, T_rig_camera: npt.NDArray[np.float64]
    ) -> None:
        self.scene = scene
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
        dots = dot_pattern(points)
        falloff = 1.0 / (1.0 + np.square(dist / EMITTER_RANGE_M))
        light = IR_GAIN * (
            AMBIENT_IR * (0.4 + 0.6 * cos) + 1.6 * dots * falloff * (0.3 + 0.7 * cos)
        )
        return np.clip(albedo * light, 0.0, 1.0).astype(np.float32)

    def render(self, t: float) -> tuple[U16, U8]:
        """Clean depth `(H, W)` in millimetres (0 where nothing) and IR `(H, W)` at time t."""
        depth: U16 = self.static_depth.copy()
        ir = np.array(self.static_ir, dtype=np.uint8)  # a copy
        tex = _dot_texture()
        k = self.intrinsics
        for prim in self.scene.primitives(t):
            box = screen_bbox(prim, self.T, k)
            if box is None:
                continue
            a, b = (prim.center, prim.center) if isinstance(prim, Sphere) else (prim.a, prim.b)
            _cast(
                self.R, self.origin, k.fx, k.fy, k.cx, k.cy, a, b, prim.radius, prim.albedo,
                box, depth, ir, tex, PROJECTOR_POS, _TEX / _TEX_SPAN,
            )  # fmt: skip
        return depth, ir


def to_millimetres(depth_m: F32) -> U16:
    """Metres (inf = nothing) to z16 millimetres, 0 where beyond the 16-bit range."""
    mm = depth_m * np.float32(1000.0) + np.float32(0.5)
    return np.where(mm < 65535.0, mm, NO_SURFACE).astype(np.uint16)


@numba.njit(cache=True, nogil=True, fastmath=True)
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
    albedo: float,
    box: tuple[int, int, int, int],
    depth: U16,
    ir: U8,
    tex: F32,
    projector: npt.NDArray[np.float64],
    tex_scale: float,
) -> None:  # pragma: no cover - compiled
    """Cast the rays in `box` at a capsule from a to b (a sphere when a == b) and draw what is
    nearer than the current depth into `depth` (mm) and `ir` (same shading as `_shade`)."""
    x0, y0, x1, y1 = box
    ba = b - a
    oa = origin - a
    ob = origin - b
    baba = ba[0] * ba[0] + ba[1] * ba[1] + ba[2] * ba[2]
    baoa = ba[0] * oa[0] + ba[1] * oa[1] + ba[2] * oa[2]
    oaoa = oa[0] * oa[0] + oa[1] * oa[1] + oa[2] * oa[2]
    obob = ob[0] * ob[0] + ob[1] * ob[1] + ob[2] * ob[2]
    r2 = radius * radius
    n_tex = tex.shape[0]
    for y in range(y0, y1):
        yc = (y - cy) / fy
        for x in range(x0, x1):
            # the pixel's ray in the rig frame, unit length; depth = distance / norm
            xc = (x - cx) / fx
            norm = np.sqrt(xc * xc + yc * yc + 1.0)
            dx = (R[0, 0] * xc + R[0, 1] * yc + R[0, 2]) / norm
            dy = (R[1, 0] * xc + R[1, 1] * yc + R[1, 2]) / norm
            dz = (R[2, 0] * xc + R[2, 1] * yc + R[2, 2]) / norm
            bard = dx * ba[0] + dy * ba[1] + dz * ba[2]
            rdoa = dx * oa[0] + dy * oa[1] + dz * oa[2]
            t = np.inf
            cos = 0.0
            if baba > 0:
                qa = baba - bard * bard
                qb = baba * rdoa - baoa * bard
                qc = baba * oaoa - baoa * baoa - r2 * baba
                h = qb * qb - qa * qc
                if h >= 0 and qa > 1e-12:
                    tb = (-qb - np.sqrt(h)) / qa
                    yb = baoa + tb * bard
                    if 0 < yb < baba and tb > 0:
                        t = tb
                        # on the body, sqrt(h) = |ba|^2 * r * cos(incidence)
                        cos = np.sqrt(h) / (baba * radius)
                    else:
                        # end caps: the sphere at a (beyond a) or at b (beyond b)
                        if yb <= 0:
                            oc_d, oc_sq = rdoa, oaoa
                        else:
                            oc_d = dx * ob[0] + dy * ob[1] + dz * ob[2]
                            oc_sq = obob
                        hc = oc_d * oc_d - (oc_sq - r2)
                        if hc > 0 and -oc_d - np.sqrt(hc) > 0:
                            t = -oc_d - np.sqrt(hc)
                            cos = np.sqrt(hc) / radius
            else:
                hc = rdoa * rdoa - (oaoa - r2)
                if hc > 0 and -rdoa - np.sqrt(hc) > 0:
                    t = -rdoa - np.sqrt(hc)
                    cos = np.sqrt(hc) / radius
            if t == np.inf:
                continue
            mm = t / norm * 1000.0 + 0.5
            current = depth[y, x]
            if mm >= 65535.0 or (current != NO_SURFACE and mm >= current):
                continue
            depth[y, x] = np.uint16(mm)
            # the surface point lit by the projector: which dot (if any) lands there
            px = origin[0] + t * dx - projector[0]
            py = origin[1] + t * dy - projector[1]
            pz = origin[2] + t * dz - projector[2]
            dots = 0.0
            if py > 0:
                u = px * tex_scale / py + n_tex / 2
                v = pz * tex_scale / py + n_tex / 2
                if 0 <= u < n_tex and 0 <= v < n_tex:
                    dots = tex[int(v), int(u)]
            cos = min(1.0, cos)
            falloff = 1.0 / (1.0 + (t / EMITTER_RANGE_M) ** 2)
            light = IR_GAIN * (
                AMBIENT_IR * (0.4 + 0.6 * cos) + 1.6 * dots * falloff * (0.3 + 0.7 * cos)
            )
            ir[y, x] = np.uint8(min(255.0, 255.0 * albedo * light + 0.5))
