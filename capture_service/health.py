"""The service's health: what it counts per camera and per set, the typed status it publishes
(the contract's status JSON, `docs/wire-format.md`, "Status") and the stats line it logs.

`ServiceStatus` is the one description of that JSON: the service fills it, `to_wire()` turns
it into the message, and every reader (the metrics, the viewer, the client's `health()`, the
benchmarks) parses the message back with `ServiceStatus.from_wire()`. Every section allows
fields it does not name, so that a reader keeps what a newer service adds.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict

from capture_service import __version__
from capture_service.config import CameraConfig
from capture_service.frames import Frame, FrameSet
from capture_service.stats import percentile
from capture_service.sync import SyncStats

__all__ = [
    "STATUS_VERSION",
    "CameraHealth",
    "CameraStatus",
    "ColorStatus",
    "DenoiserStatus",
    "Quantiles",
    "RecorderState",
    "RecorderStatus",
    "RigHealth",
    "Ros2Status",
    "ServiceStatus",
    "SetsStatus",
    "Spread",
    "SyncCamera",
    "SyncProblem",
    "SyncStatus",
    "ViewerStatus",
    "stats_line",
]

STATUS_VERSION = 1  # `v` of the status JSON; a change that breaks a reader bumps it

RecorderState = Literal["off", "recording", "stopped", "failed", "finished"]


class _Section(BaseModel):
    # readers keep what a newer service adds; the service itself fills every named field
    model_config = ConfigDict(extra="allow", frozen=True)


class Quantiles(_Section):
    """Milliseconds over the recent window; None before the first sample."""

    p50: float | None = None
    p99: float | None = None


class Spread(_Section):
    """Milliseconds over the recent window: median and range; None before the first sample."""

    p50: float | None = None
    min: float | None = None
    max: float | None = None


class ColorStatus(_Section):
    """The RGB camera of one camera: it is not triggered by the rig's sync, so its images are
    paired with depth by time and the offset is its own drifting phase."""

    published: int
    unpaired: int  # depth frames published without an RGB image near enough in time
    genlocked: bool = False
    offset_ms: Spread  # colour minus depth capture time, last 300 frames


class CameraStatus(_Section):
    state: str  # connecting, streaming, disconnected, finished (a recording's end), stopped
    connected: bool
    fps: float  # published per second over the last second
    published: int
    dropped: int  # numbered by the device, never delivered
    late: int  # arrived after their set was published
    missing_from_sets: int
    restarts: int  # frame counter restarts
    reconnects: int
    rejected: int  # frames in a shape the camera does not have
    latency_ms: Quantiles  # arrival on the host to publication
    ir_format: Literal["y8", "rgb8"]
    color: ColorStatus | None = None  # only with the camera's RGB camera on


class SetsStatus(_Section):
    rate: float
    published: int
    complete: int
    partial: int
    dropped: int  # before publication: the publisher fell behind
    skew_ms_p50: float | None = None
    skew_ms_max: float | None = None


class SyncCamera(_Section):
    offset_ms: float | None = None  # from the reference camera's capture phase
    drift_ppm: float | None = None


class SyncProblem(_Section):
    camera: str
    kind: Literal["free_running", "beyond_tolerance"]
    message: str


class SyncStatus(_Section):
    reference: str | None = None
    cameras: dict[str, SyncCamera] = {}
    problems: list[SyncProblem] = []


class DenoiserStatus(_Section):
    """In the service's own threads: model, counters, latency and the error against truth
    (mock rig); with `isolation: process`: `isolation` and the worker's `worker` section;
    off: `enabled` false alone."""

    enabled: bool
    model: str | None = None
    sets_in: int | None = None
    sets_done: int | None = None
    frames_done: int | None = None
    skipped: int | None = None
    errors: int | None = None
    latency_ms_p50: float | None = None
    offered_fps: float | None = None  # sets per second offered, over the last few seconds
    fps_by_camera: dict[str, float] | None = None  # frames denoised per second, the same
    keeping_up: bool | None = None  # at least 90 % of the sets offered are denoised
    # raw and denoised: mae_mm, rmse_mm
    error_vs_truth: dict[str, dict[str, float | None]] | None = None
    isolation: str | None = None
    worker: dict[str, Any] | None = None


class RecorderStatus(_Section):
    """`state` alone when off; the folder and its counters otherwise; `error` when failed."""

    state: RecorderState
    folder: str | None = None
    sets_written: int | None = None
    sets_dropped: int | None = None
    bytes: int | None = None
    free_bytes: int | None = None
    error: str | None = None


class Ros2Status(_Section):
    enabled: bool
    errors: int = 0


class ViewerStatus(_Section):
    mode: str  # none, spawn, connect, serve, save
    logged: int | None = None
    dropped: int | None = None


class ServiceStatus(_Section):
    """The status JSON of one rig, version `v`."""

    v: int
    rig: str
    version: str
    t_ns: int  # wall clock of the status
    uptime_s: float
    cameras: dict[str, CameraStatus]
    sets: SetsStatus
    sync: SyncStatus
    denoiser: DenoiserStatus
    ros2: Ros2Status
    recorder: RecorderStatus
    viewer: ViewerStatus

    def to_wire(self) -> dict[str, Any]:
        """The JSON object the status topic and `@control/status` carry: the sections' own
        fields as given (a field left out, such as `color` of a camera without one, stays
        out)."""
        return self.model_dump(mode="json", exclude_unset=True)

    @classmethod
    def from_wire(cls, data: Any) -> ServiceStatus:
        """A received status; pydantic's ValidationError (a ValueError) when it is not one."""
        return cls.model_validate(data)


@dataclass
class CameraHealth:
    """One camera's counters, updated by the dispatch thread."""

    published: int = 0
    last_published: int = 0  # at the previous rate sample
    fps: float = 0.0
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=300))
    rejected: int = 0  # frames a source handed over in a shape the camera does not have
    color_published: int = 0  # the RGB camera's images published
    color_unpaired: int = 0  # depth frames published without one (none near enough in time)
    color_offset_ms: deque[float] = field(default_factory=lambda: deque(maxlen=300))

    def color_status(self) -> ColorStatus:
        offsets = list(self.color_offset_ms)
        return ColorStatus(
            published=self.color_published,
            unpaired=self.color_unpaired,
            genlocked=False,
            offset_ms=Spread(
                p50=percentile(offsets, 50),
                min=min(offsets) if offsets else None,
                max=max(offsets) if offsets else None,
            ),
        )


class RigHealth:
    """The rig's counters: frames and sets published, dropped and rejected, rates, latency and
    skew. Written by the dispatch and reader threads (single increments), read by status()."""

    def __init__(self, rig: str, cameras: Iterable[CameraConfig]) -> None:
        self.rig = rig
        cams = list(cameras)
        self.cameras = {c.name: CameraHealth() for c in cams}
        self._color = {c.name: c.color.rgb for c in cams}  # its RGB camera is on
        self._ir_rgb = {c.name: c.color.ir_rgb for c in cams}  # IR in the colour mode
        self.sets_published = 0
        self.sets_dropped = 0
        self._sets_last = 0
        self.set_rate = 0.0
        self.skew_ms: deque[float] = deque(maxlen=300)
        self.started_ns = 0
        self.foreign_rejected = 0  # frames from cameras the config does not name

    def start(self) -> None:
        self.started_ns = time.monotonic_ns()

    def frame_published(self, frame: Frame, t_pub_ns: int) -> None:
        m = self.cameras[frame.camera]
        m.published += 1
        m.latency_ms.append((t_pub_ns - frame.t_host_ns) / 1e6)
        if frame.color is not None:
            m.color_published += 1
            m.color_offset_ms.append(frame.color.offset_ns / 1e6)
        elif self._color[frame.camera]:
            m.color_unpaired += 1

    def set_published(self, fs: FrameSet) -> None:
        self.sets_published += 1
        self.skew_ms.append(fs.skew_ns / 1e6)

    def frame_rejected(self, camera: str) -> int:
        """Count a refused frame; how many of the camera's were refused so far."""
        m = self.cameras.get(camera)
        if m is None:  # a camera the config does not name: counted apart
            self.foreign_rejected += 1
            return self.foreign_rejected
        m.rejected += 1
        return m.rejected

    def update_rates(self, dt: float) -> None:
        for m in self.cameras.values():
            m.fps = (m.published - m.last_published) / dt
            m.last_published = m.published
        self.set_rate = (self.sets_published - self._sets_last) / dt
        self._sets_last = self.sets_published

    def camera_status(
        self, name: str, state: str, reconnects: int, sync: SyncStats
    ) -> CameraStatus:
        m, s = self.cameras[name], sync.cameras[name]
        extra = {"color": m.color_status()} if self._color[name] else {}
        return CameraStatus(
            state=state,
            connected=state == "streaming",
            fps=round(m.fps, 2),
            published=m.published,
            dropped=s.dropped,
            late=s.late,
            missing_from_sets=s.missing,
            restarts=s.restarts,
            reconnects=reconnects,
            rejected=m.rejected,
            latency_ms=Quantiles(
                p50=percentile(m.latency_ms, 50), p99=percentile(m.latency_ms, 99)
            ),
            ir_format="rgb8" if self._ir_rgb[name] else "y8",
            **extra,
        )

    def sets_status(self, sync: SyncStats) -> SetsStatus:
        return SetsStatus(
            rate=round(self.set_rate, 2),
            published=self.sets_published,
            complete=sync.complete,
            partial=sync.partial,
            dropped=self.sets_dropped,
            skew_ms_p50=percentile(self.skew_ms, 50),
            skew_ms_max=max(self.skew_ms) if self.skew_ms else None,
        )

    def status(
        self,
        cameras: dict[str, CameraStatus],
        sync_stats: SyncStats,
        sync: Mapping[str, Any],
        denoiser: Mapping[str, Any],
        ros2: Ros2Status,
        recorder: Mapping[str, Any],
        viewer: Mapping[str, Any],
    ) -> ServiceStatus:
        """The whole status: the rig's own counters and the stages' sections."""
        return ServiceStatus(
            v=STATUS_VERSION,
            rig=self.rig,
            version=__version__,
            t_ns=time.time_ns(),
            uptime_s=round((time.monotonic_ns() - self.started_ns) / 1e9, 3),
            cameras=cameras,
            sets=self.sets_status(sync_stats),
            sync=SyncStatus.model_validate(sync),
            denoiser=DenoiserStatus.model_validate(denoiser),
            ros2=ros2,
            recorder=RecorderStatus.model_validate(recorder),
            viewer=ViewerStatus.model_validate(viewer),
        )

    def stats_line(self, status: ServiceStatus) -> str:
        """The one-line summary the service logs every `stats_interval_s` (and hands systemd)."""
        latency = [v for m in self.cameras.values() for v in m.latency_ms]
        return stats_line(status, latency)


def stats_line(status: ServiceStatus, publish_latency_ms: list[float]) -> str:
    """The stats line of `status`, with the publish latency over every camera's recent frames."""
    cams = " | ".join(
        f"{name} {c.fps:4.1f} fps" + ("" if c.state == "streaming" else f" ({c.state})")
        for name, c in status.cameras.items()
    )
    p50, p99 = percentile(publish_latency_ms, 50), percentile(publish_latency_ms, 99)
    sets = status.sets
    lat_txt = f"{p50:.1f}/{p99:.1f} ms" if p50 is not None and p99 is not None else "-"
    line = (
        f"{cams} | sets {sets.rate:4.1f}/s partial {sets.partial} dropped {sets.dropped}"
        f" | publish latency p50/p99 {lat_txt}"
    )
    v = status.viewer
    if v.mode != "none":
        line += f" | viewer logged {v.logged} sets, dropped {v.dropped}"
    r = status.recorder
    if r.state != "off" and r.sets_written is not None:
        line += f" | recorded {r.sets_written} sets, dropped {r.sets_dropped}"
        if r.state != "recording":
            line += f" ({r.state})"
    d = status.denoiser
    if d.enabled and d.isolation is None:
        line += f" | denoised {d.sets_done} sets, skipped {d.skipped}"
        err = d.error_vs_truth or {}
        raw = (err.get("raw") or {}).get("mae_mm")
        den = (err.get("denoised") or {}).get("mae_mm")
        if raw is not None and den is not None:
            line += f", MAE vs truth raw {raw:.1f} mm -> denoised {den:.1f} mm"
        if d.fps_by_camera:
            rates = " ".join(f"{cam} {fps:.1f}" for cam, fps in d.fps_by_camera.items())
            line += f", fps {rates}"
        elif d.keeping_up is False:  # offered sets and nothing denoised yet
            line += ", fps -"
        if d.keeping_up is False:
            line += (
                f" of {d.offered_fps or 0:.1f} sets/s offered: cannot keep up (a faster "
                "model, more denoiser.workers or a GPU)"
            )
    return line
