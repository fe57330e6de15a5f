"""`capture-service view`: subscribe to a running service over Zenoh and log it to Rerun.

Runs anywhere the service's topics reach, so inspection costs the capture host nothing but
the Zenoh traffic. Raw depth and IR of one set arrive as separate messages; they are gathered
per set (using the frameset message to know which cameras to expect) and logged together.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from capture_service.client import CaptureClient, ImageMessage, JsonMessage, Stream
from capture_service.config import ViewerConfig
from capture_service.errors import UserError
from capture_service.health import ServiceStatus
from capture_service.transport.wire import Rejections
from capture_service.viewer.rerun_log import CameraFrame, RigLogger
from capture_service.viewer.sink import SinkSpec

__all__ = [
    "SET_TIMEOUT_S",
    "ZenohRigView",
    "check_frameset",
    "check_info",
    "find_rig",
    "view_service",
]

log = logging.getLogger(__name__)

SET_TIMEOUT_S = 0.5  # a set still incomplete after this is logged with what came


@dataclass
class _PendingSet:
    t_sync_ns: int
    first_seen: float
    depth: dict[str, ImageMessage] = field(default_factory=dict)
    ir: dict[str, ImageMessage] = field(default_factory=dict)
    color: dict[str, ImageMessage] = field(default_factory=dict)  # the RGB cameras'
    frameset: dict[str, Any] | None = None

    def complete(self) -> bool:
        if self.frameset is None:
            return False
        cams = self.frameset.get("frames", {})
        return all(c in self.depth and c in self.ir for c in cams)


def _int(data: Mapping[str, Any], key: str) -> int:
    value = data.get(key)
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise ValueError(f"{key!r} must be an integer >= 0, not {value!r:.40}")
    return value


def _number(data: Mapping[str, Any], key: str, positive: bool = False) -> float:
    value = data.get(key)
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"{key!r} must be a number, not {value!r:.40}")
    if positive and value <= 0:
        raise ValueError(f"{key!r} must be > 0, not {value!r}")
    return float(value)


def _mapping(data: Any, what: str) -> Mapping[str, Any]:
    if not isinstance(data, Mapping):
        raise ValueError(f"{what} must be a JSON object, not {type(data).__name__}")
    return data


def check_frameset(data: Any) -> tuple[int, int, dict[str, Any]]:
    """(set id, t_sync_ns, the message) of a well-formed frameset message; ValueError else."""
    data = _mapping(data, "a frameset")
    frames = _mapping(data.get("frames"), "'frames'")
    for cam, f in frames.items():
        _int(_mapping(f, f"frame {cam!r:.40}"), "t_sync_ns")
    if "skew_ns" in data:
        _number(data, "skew_ns")
    return _int(data, "set"), _int(data, "t_sync_ns"), dict(data)


def check_info(data: Any) -> dict[str, Any]:
    """A camera info message with what the viewer reads from it; ValueError else."""
    data = _mapping(data, "camera info")
    if not isinstance(data.get("name"), str):
        raise ValueError("camera info needs a 'name'")
    for key in ("width", "height"):
        if _int(data, key) == 0:
            raise ValueError(f"camera info {key!r} must be > 0")
    k = _mapping(data.get("intrinsics"), "'intrinsics'")
    for key in ("fx", "fy"):
        _number(k, key, positive=True)
    for key in ("cx", "cy"):
        _number(k, key)
    T = _mapping(data.get("extrinsics"), "'extrinsics'").get("T_rig_camera")
    values = np.asarray(T, dtype=object).ravel() if isinstance(T, list) else None
    if (
        values is None
        or values.size != 16
        or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in values
        )
    ):
        raise ValueError("'extrinsics.T_rig_camera' must be 16 numbers (4x4, row-major)")
    return dict(data)


class ZenohRigView:
    """Feeds one rig's Zenoh messages into a RigLogger."""

    def __init__(self, logger: RigLogger, cameras: Iterable[str]) -> None:
        self.logger = logger
        self.cameras = set(cameras)
        self._pending: dict[int, _PendingSet] = {}
        self._ir: dict[str, deque[tuple[int, npt.NDArray[np.uint8]]]] = {}
        self._done: deque[int] = deque(maxlen=64)  # set ids already logged

    def handle(self, msg: ImageMessage | JsonMessage) -> None:
        """Take one message; raises ValueError (changing nothing) for one that is not what
        its key promises, or that names a camera the rig does not have."""
        key = msg.key
        if isinstance(msg, JsonMessage):
            if key.endswith("/info"):
                info = check_info(msg.data)
                self._known(info["name"])
                self.logger.submit_info(info)
            elif key.endswith("/status"):
                self.logger.submit_stats(ServiceStatus.from_wire(msg.data))
            elif key.endswith("/frameset"):
                set_id, t_sync_ns, data = check_frameset(msg.data)
                for cam in data["frames"]:
                    self._known(cam)
                if self.logger.wants(set_id):
                    self._set(set_id, t_sync_ns).frameset = data
            return
        meta = msg.meta
        cam, set_id = self._known(meta["camera"]), int(meta["set"])
        if meta["stream"] == "ir":
            if meta["stage"] != "raw":
                return
            self._ir.setdefault(cam, deque(maxlen=32)).append((set_id, msg.image))
        elif meta["stream"] == "color":
            if self.logger.wants(set_id) and set_id not in self._done:
                self._set(set_id, int(meta["t_sync_ns"])).color[cam] = msg
            return
        elif meta["stream"] != "depth":
            return
        elif meta["stage"] == "denoised":
            frame = CameraFrame(cam, None, float(meta["depth_scale"]), self._ir_of(cam, set_id))
            self.logger.submit_denoised(
                frame, msg.image, set_id, int(meta["t_sync_ns"]), meta.get("t_denoise_ms")
            )
            return
        if not self.logger.wants(set_id) or set_id in self._done:
            return
        pending = self._set(set_id, int(meta["t_sync_ns"]))
        if meta["stream"] == "ir":
            pending.ir[cam] = msg
        elif meta["stage"] == "raw":
            pending.depth[cam] = msg

    def _known(self, cam: str) -> str:
        if cam not in self.cameras:
            raise ValueError(f"camera {cam!r:.40} is not one of the rig's ({', '.join(sorted(self.cameras))})")  # fmt: skip
        return cam

    def _ir_of(self, cam: str, set_id: int) -> npt.NDArray[np.uint8] | None:
        recent = self._ir.get(cam)
        if not recent:
            return None
        for sid, image in reversed(recent):
            if sid == set_id:
                return image
        return recent[-1][1]  # the scene moves little between nearby sets

    def _set(self, set_id: int, t_sync_ns: int) -> _PendingSet:
        pending = self._pending.get(set_id)
        if pending is None:
            pending = self._pending[set_id] = _PendingSet(t_sync_ns, time.monotonic())
        return pending

    def flush(self, force: bool = False) -> None:
        """Log the sets that are complete or waited long enough."""
        now = time.monotonic()
        for set_id in sorted(self._pending):
            p = self._pending[set_id]
            if not (force or p.complete() or now - p.first_seen > SET_TIMEOUT_S):
                continue
            del self._pending[set_id]
            self._done.append(set_id)
            offsets = {}
            skew = None
            if p.frameset is not None:
                skew = p.frameset.get("skew_ns", 0) / 1e6
                for cam, f in p.frameset.get("frames", {}).items():
                    offsets[cam] = (int(f["t_sync_ns"]) - p.t_sync_ns) / 1e6
            frames = []
            for cam in sorted(set(p.depth) | set(p.ir)):
                d, i, c = p.depth.get(cam), p.ir.get(cam), p.color.get(cam)
                scale = float(d.meta["depth_scale"]) if d is not None else 0.001
                frames.append(
                    CameraFrame(
                        cam,
                        d.image if d is not None else None,
                        scale,
                        i.image if i is not None else None,
                        offsets.get(cam),
                        color=c.image if c is not None else None,
                        color_aligned=c is not None and bool(c.meta.get("aligned")),
                    )
                )
            if frames:
                self.logger.submit_frames(set_id, p.t_sync_ns, frames, skew_ms=skew)


def find_rig(client: CaptureClient, rig: str, timeout_s: float) -> ServiceStatus:
    """The status of the service to view (the first that answers)."""
    deadline = time.monotonic() + timeout_s
    while True:
        answers = client.health(rig=rig, timeout=min(2.0, timeout_s))
        if answers:
            if len(answers) > 1:
                names = ", ".join(a.rig for a in answers)
                log.warning(
                    "several rigs answered (%s); viewing %s (--rig picks one)",
                    names,
                    answers[0].rig,
                )
            return answers[0]
        if time.monotonic() >= deadline:
            raise UserError(
                f"no capture service answered for rig {rig!r} within {timeout_s:g} s; "
                "is one running, and does --connect point at it?"
            )
        time.sleep(0.2)


def view_service(
    client: CaptureClient,
    spec: SinkSpec,
    config: ViewerConfig,
    rig: str = "*",
    stop: threading.Event | None = None,
    duration_s: float | None = None,
    timeout_s: float = 5.0,
) -> dict[str, Any]:
    """Log a running service to Rerun until `stop` is set or `duration_s` passes."""
    stop = stop or threading.Event()
    status = find_rig(client, rig, timeout_s)
    rig_name = status.rig
    cameras = sorted(status.cameras)
    denoised = status.denoiser.enabled
    logger = RigLogger(rig_name, spec, config, cameras=cameras, denoised=denoised)
    view = ZenohRigView(logger, cameras)
    rejections = Rejections(log, "the viewer")
    base = f"{client.prefix}/{rig_name}"
    streams: list[Stream] = []
    try:
        for cam in cameras:
            info = client.camera_info(rig_name, cam)
            if info is not None:
                logger.submit_info(info)
        keys = {
            "*/depth/raw": 32,
            "*/depth/denoised": 16,
            "*/ir": 32,
            "*/color": 32,
            "*/info": 16,
            "frameset": 32,
            "status": 4,
        }
        streams = [client.subscribe(f"{base}/{key}", buffer=n) for key, n in keys.items()]
        logger.submit_stats(status)
        log.info("viewing %s (%d cameras) in Rerun; Ctrl-C to stop", base, len(cameras))
        started = time.monotonic()
        while not stop.is_set():
            if duration_s is not None and time.monotonic() - started >= duration_s:
                break
            got = 0
            for stream in streams:
                for _ in range(64):
                    msg = stream.get(timeout=0)  # skips and counts what does not decode
                    if msg is None:
                        break
                    try:
                        view.handle(msg)
                    except ValueError as exc:
                        rejections.add(msg.key, exc)
                    got += 1
            view.flush()
            if not got:
                stop.wait(0.005)
        view.flush(force=True)
    finally:
        for stream in streams:
            stream.close()
        logger.close()
    ring_dropped = sum(s.dropped for s in streams)
    rejected = rejections.total + sum(s.rejected for s in streams)
    result = dict(logger.status(), subscription_dropped=ring_dropped, rejected=rejected)
    log.info("viewer stopped: %s", result)
    return result
