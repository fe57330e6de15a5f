"""Recording a camera's raw SDK stream to a librealsense file, for the realsense-playback source."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capture_service.config import RealSenseCameraConfig
from capture_service.errors import UserError
from capture_service.sources.realsense.camera import RealSenseCamera
from capture_service.sources.realsense.devices import (
    ContextDirectory,
    DeviceDirectory,
    describe,
    stereo_sensor,
)
from capture_service.sources.realsense.sdk import load_sdk

__all__ = ["RawRecording", "record_raw"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RawRecording:
    path: Path
    serial: str
    depth_frames: int
    ir_frames: int
    seconds: float


def record_raw(
    cam: RealSenseCameraConfig,
    out: Path,
    duration_s: float | None,
    directory: DeviceDirectory | None = None,
    stop: threading.Event | None = None,
    progress: Callable[[int, float], None] | None = None,
    overwrite: bool = False,
) -> RawRecording:
    """Stream one camera's depth and infrared into `out` (.db3) until `duration_s` or `stop`."""
    out = Path(out)
    if out.suffix != ".db3":
        raise UserError(
            f"{out}: librealsense {load_sdk().__version__} records only .db3 files; "
            "name the output something.db3"
        )
    if out.exists() and not overwrite:
        raise UserError(f"{out} exists; remove it or pass --overwrite")
    if not out.parent.is_dir():
        raise UserError(f"{out.parent}: no such folder; create it first")
    rs = load_sdk()
    directory = directory or ContextDirectory()
    camera = RealSenseCamera(cam, np.eye(4), directory)  # checks serial, mode and options
    device = directory.find(cam.serial)
    if device is None:
        raise UserError(f"camera {cam.name}: serial {cam.serial} went away")
    camera.configure(device, stereo_sensor(device))
    if out.exists():  # --overwrite, and the camera is there to record
        out.unlink()
    stop = stop or threading.Event()
    recorder = rs.recorder(str(out), device)
    sensor = stereo_sensor(recorder)
    depth, ir = camera.stream_profiles(sensor, describe(device))
    queue = rs.frame_queue(64, keep_frames=False)
    counts = {"depth": 0, "ir": 0}
    started = time.monotonic()
    next_report = started + 1.0
    opened = streaming = False
    try:
        sensor.open([depth, ir])
        opened = True
        sensor.start(queue)
        streaming = True
        while not stop.is_set():
            elapsed = time.monotonic() - started
            if duration_s is not None and elapsed >= duration_s:
                break
            ok, f = queue.try_wait_for_frame(100)
            if ok:
                kind = "depth" if f.get_profile().stream_type() == rs.stream.depth else "ir"
                counts[kind] += 1
            if progress is not None and time.monotonic() >= next_report:
                next_report += 1.0
                progress(counts["depth"], elapsed)
    finally:
        if streaming:
            sensor.stop()
        if opened:
            sensor.close()
        del sensor, recorder  # the file is complete once the recorder is released
    seconds = time.monotonic() - started
    log.info(
        "%s: %d depth and %d infrared frames in %.1f s", out, counts["depth"], counts["ir"], seconds
    )
    return RawRecording(out, cam.serial, counts["depth"], counts["ir"], seconds)
