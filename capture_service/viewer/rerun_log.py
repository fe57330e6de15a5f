"""RigLogger: logs a rig's frames, calibration and health to Rerun without slowing capture.

Callers (the service's dispatch thread, the denoise workers, the `view` command) only put
items into a bounded queue and return; one daemon thread, niced like the denoise workers, does
the logging. A full queue drops its oldest item (counted in `dropped` for a set,
`denoised_dropped` for a denoised map); an error while logging
is counted in `errors` and logged, and the thread carries on.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from capture_service.config import ViewerConfig
from capture_service.frames import Frame, FrameSet
from capture_service.health import ServiceStatus
from capture_service.priority import lower_this_thread
from capture_service.queues import DropOldest
from capture_service.stats import percentile
from capture_service.viewer import paths
from capture_service.viewer.blueprint import rig_blueprint
from capture_service.viewer.sink import OpenedSink, SinkSpec, disable_analytics, open_sink

__all__ = [
    "APPLICATION_ID",
    "GRPC_FLUSH_TIMEOUT_S",
    "LOGGER_NICE",
    "CameraFrame",
    "LoggerCounters",
    "RigLogger",
    "backproject",
]

log = logging.getLogger(__name__)

APPLICATION_ID = "capture-service"
LOGGER_NICE = 10  # as the denoise workers: capture and publishing come first
GRPC_FLUSH_TIMEOUT_S = 2.0  # close(): how long a viewer (connect, spawn, serve) may take


@dataclass
class CameraFrame:
    """One camera's images of one set, as the logger needs them (from a Frame or from Zenoh)."""

    camera: str
    depth: npt.NDArray[np.uint16] | None  # (H, W) z16
    depth_scale: float
    ir: npt.NDArray[np.uint8] | None  # (H, W) or (H, W, 3) RGB, pixel-aligned with depth
    offset_ms: float | None = None  # the frame's aligned time minus the set's time
    color: npt.NDArray[np.uint8] | None = None  # (h, w, 3) the RGB camera's image
    color_aligned: bool = False  # registered to depth


@dataclass
class _SetItem:
    set_id: int
    t_sync_ns: int
    frames: list[CameraFrame]
    skew_ms: float | None


@dataclass
class _DenoisedItem:
    set_id: int
    t_sync_ns: int
    frame: CameraFrame
    t_denoise_ms: float | None


@dataclass
class _Rays:
    """Per-pixel ray directions (x/z, y/z) of one camera on the subsampled pixel grid."""

    key: tuple[Any, ...]
    x: npt.NDArray[np.float32]  # (h, w)
    y: npt.NDArray[np.float32]  # (h, w)


@dataclass
class LoggerCounters:
    submitted: int = 0  # sets offered after decimation
    skipped: int = 0  # sets left out by every_nth
    logged: int = 0  # sets logged
    denoised_logged: int = 0
    dropped: int = 0  # sets pushed out of the full queue
    denoised_dropped: int = 0  # denoised maps pushed out of it
    errors: int = 0
    log_ms: deque[float] = field(default_factory=lambda: deque(maxlen=300))


def backproject(
    depth: npt.NDArray[np.uint16],  # (H, W) z16
    depth_scale: float,
    rays: _Rays,
    step: int,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
    """Points (N, 3) in the camera frame (x right, y down, z forward, metres) of the valid
    subsampled pixels, and the (h, w) mask of which pixels they are."""
    z = depth[::step, ::step].astype(np.float32) * np.float32(depth_scale)  # (h, w)
    valid = z > 0
    zv = z[valid]  # (N,)
    points = np.stack([rays.x[valid] * zv, rays.y[valid] * zv, zv], axis=-1)  # (N, 3)
    return points, valid


class RigLogger:
    """One rig's Rerun recording (its own `rr.RecordingStream`, not the global one)."""

    def __init__(
        self,
        rig: str,
        spec: SinkSpec,
        config: ViewerConfig | None = None,
        cameras: Sequence[str] = (),
        denoised: bool = True,
    ) -> None:
        import rerun as rr

        disable_analytics()
        self.rig = rig
        self.spec = spec
        self.config = config or ViewerConfig()
        self.every_nth = self.config.every_nth
        self.step = self.config.cloud_step
        self.counters = LoggerCounters()
        self._cameras = list(cameras)
        self._denoised = denoised
        self._rr = rr
        # the RGB cameras: T_color_depth, intrinsics, size; and those the blueprint shows
        self._color: dict[str, tuple[npt.NDArray[np.float64], dict[str, Any], int, int]] = {}
        self._blueprint_color: set[str] = set()
        self.recording = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
        self.sink: OpenedSink = open_sink(
            self.recording, spec, self.config, blueprint=self._blueprint()
        )
        self._cond = threading.Condition()
        self._items: DropOldest[_SetItem | _DenoisedItem] = DropOldest(self.config.queue_sets)
        self._infos_pending: dict[str, dict[str, Any]] = {}
        self._stats_pending: ServiceStatus | None = None
        self._infos: dict[str, dict[str, Any]] = {}  # as logged
        self._rays: dict[str, _Rays] = {}
        self._last_denoised: dict[str, int] = {}
        self._last_set = 0
        self._closing = False
        self._error_logged_at = 0
        self._log_static_rig()
        self._thread = threading.Thread(target=self._run, name="rerun-log", daemon=True)
        self._thread.start()
        log.info("Rerun viewer: %s, one set in %d", self.sink.description, self.every_nth)

    # --- producers (never block) -----------------------------------------------------------

    def wants(self, set_id: int) -> bool:
        """Whether the set with this id is logged (one in every_nth, by id)."""
        return set_id % self.every_nth == 0

    def submit_set(self, fs: FrameSet) -> bool:
        """Offer a published set. Returns whether it was queued."""
        if not self.wants(fs.set_id):
            self.counters.skipped += 1
            return False
        frames = [
            CameraFrame(
                name,
                f.depth,
                f.depth_scale,
                f.ir,
                offset_ms=(f.t_global_ns - fs.t_sync_ns) / 1e6,
                color=f.color.image if f.color is not None else None,
                color_aligned=f.color is not None and f.color.aligned,
            )
            for name, f in fs.frames.items()
        ]
        return self.submit_frames(fs.set_id, fs.t_sync_ns, frames, skew_ms=fs.skew_ns / 1e6)

    def submit_frames(
        self,
        set_id: int,
        t_sync_ns: int,
        frames: list[CameraFrame],
        skew_ms: float | None = None,
    ) -> bool:
        if not self.wants(set_id):
            self.counters.skipped += 1
            return False
        self.counters.submitted += 1
        return self._offer(_SetItem(set_id, t_sync_ns, frames, skew_ms))

    def submit_denoised(
        self,
        frame: Frame | CameraFrame,
        depth: npt.NDArray[np.uint16],
        set_id: int,
        t_sync_ns: int,
        t_denoise_ms: float | None = None,
    ) -> bool:
        """Offer a denoised map. Logged for the sets that are logged raw, and for others only
        when the denoiser skipped those (at most one in 2 x every_nth): a fast denoiser must not
        double the logging load."""
        camera = frame.camera
        last = self._last_denoised.get(camera)
        if not self.wants(set_id) and last is not None and set_id - last < 2 * self.every_nth:
            return False
        self._last_denoised[camera] = set_id
        if isinstance(frame, CameraFrame):
            color, aligned = frame.color, frame.color_aligned
        else:
            c = frame.color
            color, aligned = (c.image, c.aligned) if c is not None else (None, False)
        item = CameraFrame(
            camera, depth, frame.depth_scale, frame.ir, color=color, color_aligned=aligned
        )
        return self._offer(_DenoisedItem(set_id, t_sync_ns, item, t_denoise_ms))

    def submit_info(self, info: Mapping[str, Any]) -> None:
        """A camera's info JSON (intrinsics, T_rig_camera); logged as static when it changes."""
        with self._cond:
            self._infos_pending[str(info["name"])] = dict(info)
            self._cond.notify()

    def submit_stats(self, status: ServiceStatus) -> None:
        """The service's status; only the newest waiting one is logged."""
        with self._cond:
            self._stats_pending = status
            self._cond.notify()

    def _offer(self, item: _SetItem | _DenoisedItem) -> bool:
        with self._cond:
            if self._closing:
                return False
            # sets and denoised maps share the queue; `dropped` counts sets, so that logged +
            # dropped is what was submitted
            evicted = self._items.push_evicting(item)
            if isinstance(evicted, _SetItem):
                self.counters.dropped += 1
            elif evicted is not None:
                self.counters.denoised_dropped += 1
            self._cond.notify()
        return True

    def status(self) -> dict[str, Any]:
        c = self.counters
        p50 = percentile(c.log_ms, 50)
        return {
            "mode": self.spec.mode,
            "target": self.spec.target,
            "every_nth": self.every_nth,
            "submitted": c.submitted,
            "logged": c.logged,
            "denoised_logged": c.denoised_logged,
            "dropped": c.dropped,
            "denoised_dropped": c.denoised_dropped,
            "errors": c.errors,
            "log_ms_p50": None if p50 is None else round(p50, 3),
        }

    def close(self, timeout_s: float = 10.0) -> None:
        """Log what is queued, flush the sink and close it. The viewer (if spawned) stays open.

        A viewer that cannot be reached costs a warning, not an exception: the flush gives up
        after GRPC_FLUSH_TIMEOUT_S and the sink is closed regardless (the SDK itself then waits
        up to 5 s for a last connection attempt before it drops what it holds)."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join(timeout_s)
        # a file may take its time; a viewer that answers takes well under a second
        flush_s = timeout_s if self.spec.mode == "save" else min(timeout_s, GRPC_FLUSH_TIMEOUT_S)
        try:
            self.recording.flush(timeout_sec=flush_s)
        except Exception as exc:  # the bindings raise RuntimeError (unreachable, timed out)
            log.warning(
                "Rerun viewer: the last flush failed while %s (%s); what was not sent is dropped",
                self.sink.description,
                exc,
            )
        finally:
            try:
                self.recording.disconnect()
            except Exception as exc:
                log.warning("Rerun viewer: closing the recording failed (%s)", exc)
        c = self.counters
        log.info(
            "Rerun viewer: %d sets logged (%d denoised frames), %d dropped, %d errors",
            c.logged,
            c.denoised_logged,
            c.dropped,
            c.errors,
        )

    # --- the logging thread ----------------------------------------------------------------

    def _run(self) -> None:
        lower_this_thread(LOGGER_NICE, "the logging thread")
        while True:
            with self._cond:
                while (
                    not self._items
                    and not self._infos_pending
                    and self._stats_pending is None
                    and not self._closing
                ):
                    self._cond.wait()
                infos, self._infos_pending = self._infos_pending, {}
                stats, self._stats_pending = self._stats_pending, None
                item = self._items.pop()
                if item is None and not infos and stats is None and self._closing:
                    return
            for info in infos.values():
                self._guard(self._log_info, info)
            if stats is not None:
                self._guard(self._log_stats, stats)
            if item is not None:
                t0 = time.perf_counter()
                if self._guard(self._log_item, item):
                    self.counters.log_ms.append(1000 * (time.perf_counter() - t0))

    def _guard(self, fn: Any, arg: Any) -> bool:
        try:
            fn(arg)
            return True
        except Exception:  # logging must never stop: count, tell, carry on
            self.counters.errors += 1
            if self.counters.errors == 1 or self.counters.errors - self._error_logged_at >= 100:
                self._error_logged_at = self.counters.errors
                log.exception("Rerun logging failed (%d errors so far)", self.counters.errors)
            return False

    def _blueprint(self) -> Any:
        if not self._cameras:
            return None
        return rig_blueprint(self.rig, self._cameras, self._denoised, color=set(self._color))

    def _log_static_rig(self) -> None:
        rr = self._rr
        # rig frame: x right, y forward (into the scene), z up
        self.recording.log(self.rig, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _log_info(self, info: dict[str, Any]) -> None:
        rr, rec = self._rr, self.recording
        cam = str(info["name"])
        shown = {k: v for k, v in info.items() if k != "connected"}
        if self._infos.get(cam) == shown:
            return
        new_camera = cam not in self._infos and cam not in self._cameras
        self._infos[cam] = shown
        self._rays.pop(cam, None)
        T = np.asarray(info["extrinsics"]["T_rig_camera"], dtype=np.float64).reshape(4, 4)
        rec.log(
            paths.camera(self.rig, cam),
            rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
            static=True,
        )
        k = info["intrinsics"]
        # Rerun puts pixel centres at +0.5; librealsense's cx, cy count from the first centre
        K = np.array([[k["fx"], 0.0, k["cx"] + 0.5], [0.0, k["fy"], k["cy"] + 0.5], [0, 0, 1]])
        rec.log(
            paths.image(self.rig, cam),
            rr.Pinhole(
                image_from_camera=K,
                resolution=[info["width"], info["height"]],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.25,
            ),
            static=True,
        )
        color = info.get("color")
        if isinstance(color, dict):
            # the RGB camera: its own frame beside the left imager, its own lens
            Tc = np.asarray(color["extrinsics"]["T_color_depth"], dtype=np.float64).reshape(4, 4)
            T_depth_color = np.linalg.inv(Tc)
            rec.log(
                paths.color_camera(self.rig, cam),
                rr.Transform3D(translation=T_depth_color[:3, 3], mat3x3=T_depth_color[:3, :3]),
                static=True,
            )
            kc = color["intrinsics"]
            Kc = np.array([[kc["fx"], 0.0, kc["cx"] + 0.5], [0.0, kc["fy"], kc["cy"] + 0.5], [0, 0, 1]])  # fmt: skip
            rec.log(
                f"{paths.color_camera(self.rig, cam)}/image",
                rr.Pinhole(
                    image_from_camera=Kc, resolution=[color["width"], color["height"]],
                    camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.2,
                ),
                static=True,
            )  # fmt: skip
            self._color[cam] = (Tc, kc, int(color["width"]), int(color["height"]))
        else:
            self._color.pop(cam, None)
        if new_camera or (cam in self._color) != (cam in self._blueprint_color):
            if new_camera:
                self._cameras.append(cam)
            self._blueprint_color = set(self._color)
            self.recording.send_blueprint(self._blueprint())

    def _rays_for(self, cam: str, shape: tuple[int, ...]) -> _Rays | None:
        info = self._infos.get(cam)
        if info is None:
            return None
        key = (shape, self.step)
        rays = self._rays.get(cam)
        if rays is not None and rays.key == key:
            return rays
        k = info["intrinsics"]
        h, w = shape
        sx, sy = w / info["width"], h / info["height"]  # the frames may be of another size
        fx, fy = k["fx"] * sx, k["fy"] * sy
        cx, cy = (k["cx"] + 0.5) * sx - 0.5, (k["cy"] + 0.5) * sy - 0.5
        u = np.arange(0, w, self.step, dtype=np.float32)  # (w',)
        v = np.arange(0, h, self.step, dtype=np.float32)  # (h',)
        x = np.broadcast_to((u - cx) / fx, (len(v), len(u)))  # (h', w')
        y = np.broadcast_to(((v - cy) / fy)[:, None], (len(v), len(u)))  # (h', w')
        rays = _Rays(key, np.ascontiguousarray(x), np.ascontiguousarray(y))
        self._rays[cam] = rays
        return rays

    def _set_time(self, set_id: int, t_sync_ns: int) -> None:
        self.recording.set_time(paths.TIME_SET, sequence=set_id)
        self.recording.set_time(paths.TIME_CAPTURE, timestamp=np.datetime64(t_sync_ns, "ns"))

    def _log_camera(self, frame: CameraFrame, stage: str) -> None:
        rr, rec = self._rr, self.recording
        cam = frame.camera
        if frame.depth is not None:
            rec.log(
                paths.depth(self.rig, cam, stage),
                rr.DepthImage(frame.depth, meter=1.0 / frame.depth_scale),
            )
        if stage == "raw" and frame.ir is not None:
            model = "RGB" if frame.ir.ndim == 3 else "L"  # the left imager's colour mode
            rec.log(paths.ir(self.rig, cam), rr.Image(frame.ir, color_model=model))
        aligned = frame.color is not None and frame.color_aligned
        if stage == "raw" and frame.color is not None:
            rec.log(paths.color(self.rig, cam, aligned), rr.Image(frame.color, color_model="RGB"))
        if frame.depth is None:
            return
        rays = self._rays_for(cam, frame.depth.shape)
        if rays is None:
            return  # no calibration yet
        points, valid = backproject(frame.depth, frame.depth_scale, rays, self.step)
        colors = self._cloud_colors(frame, points, valid, aligned)
        rec.log(
            paths.cloud(self.rig, cam, stage),
            rr.Points3D(points, colors=colors, radii=rr.Radius.ui_points(1.0)),
        )

    def _cloud_colors(
        self,
        frame: CameraFrame,
        points: npt.NDArray[np.float32],
        valid: npt.NDArray[np.bool_],
        aligned: bool,
    ) -> npt.NDArray[np.uint8] | None:
        """Colours of the cloud's points `(N, 3)`: the RGB camera's where it sees them (its
        image projected through its own lens and pose), else the left imager's colour, else
        the grey IR."""
        step, depth = self.step, frame.depth
        assert depth is not None
        if frame.color is not None and aligned:
            return np.ascontiguousarray(frame.color[::step, ::step][valid])
        out = None
        if frame.ir is not None and frame.ir.shape[:2] == depth.shape:
            sub = frame.ir[::step, ::step][valid]  # (N,) or (N, 3)
            out = sub if sub.ndim == 2 else np.repeat(sub[:, None], 3, axis=1)
        lens = self._color.get(frame.camera)
        if frame.color is None or lens is None or not len(points):
            return out
        T, k, width, height = lens
        sx, sy = frame.color.shape[1] / width, frame.color.shape[0] / height
        p = points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]  # (N, 3) colour camera
        z = np.where(p[:, 2] > 1e-6, p[:, 2], np.inf)
        u = np.floor((k["fx"] * p[:, 0] / z + k["cx"]) * sx + 0.5).astype(np.int64)
        v = np.floor((k["fy"] * p[:, 1] / z + k["cy"]) * sy + 0.5).astype(np.int64)
        h, w = frame.color.shape[:2]
        seen = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        if out is None:
            out = np.full((len(points), 3), 64, np.uint8)  # unseen by the RGB camera: dark
        out = np.array(out, dtype=np.uint8)
        out[seen] = frame.color[v[seen], u[seen]]
        return out

    def _log_item(self, item: _SetItem | _DenoisedItem) -> None:
        rr, rec = self._rr, self.recording
        self._set_time(item.set_id, item.t_sync_ns)
        if isinstance(item, _DenoisedItem):
            self._log_camera(item.frame, "denoised")
            if item.t_denoise_ms is not None:
                path = paths.stat(self.rig, "latency_ms", f"denoise/{item.frame.camera}")
                rec.log(path, rr.Scalars(item.t_denoise_ms))
            self.counters.denoised_logged += 1
            return
        self._last_set = max(self._last_set, item.set_id)
        for frame in item.frames:
            self._log_camera(frame, "raw")
            time.sleep(0)  # let the capture threads have the GIL between cameras
            if frame.offset_ms is not None:
                path = paths.stat(self.rig, "sync_ms", f"offset/{frame.camera}")
                rec.log(path, rr.Scalars(frame.offset_ms))
        if item.skew_ms is not None:
            rec.log(paths.stat(self.rig, "sync_ms", "skew"), rr.Scalars(item.skew_ms))
        self.counters.logged += 1

    def _log_stats(self, status: ServiceStatus) -> None:
        rr, rec = self._rr, self.recording
        rec.set_time(paths.TIME_SET, sequence=self._last_set)
        rec.set_time(paths.TIME_CAPTURE, timestamp=np.datetime64(status.t_ns, "ns"))

        def scalar(plot: str, series: str, value: float | None) -> None:
            if value is not None:
                rec.log(paths.stat(self.rig, plot, series), rr.Scalars(float(value)))

        for cam, c in status.cameras.items():
            scalar("fps", cam, c.fps)
            scalar("latency_ms", f"publish/{cam}", c.latency_ms.p50)
            scalar("sets", f"frames_dropped/{cam}", c.dropped)
            scalar("sets", f"missing_from_sets/{cam}", c.missing_from_sets)
        sets = status.sets
        scalar("fps", "sets", sets.rate)
        scalar("sets", "partial", sets.partial)
        scalar("sets", "dropped", sets.dropped)
        scalar("sync_ms", "skew_p50", sets.skew_ms_p50)
        scalar("viewer", "logged", self.counters.logged)
        scalar("viewer", "dropped", self.counters.dropped)
