"""Replaying a recording: its sets go through the normal pipeline (sync, publish, denoise,
viewer, recorder) as if the cameras were there, with the recorded set ids and timestamps.

One conductor thread reads the index and decodes the images a few sets ahead (zstd and
OpenCV release the GIL while decoding, so two decoder threads share the work), then releases
every camera's frame of a set at once, at the recorded pace scaled by `speed`. It releases a
set only when every camera has taken the previous one, so the cameras stay in step at any speed
and the sync stage regroups exactly the recorded sets; at speed 0 that hand-over is the only
pace.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from capture_service.config import ServiceConfig
from capture_service.errors import ConfigError
from capture_service.frames import CameraInfo, ColorFrame, ColorInfo, Frame, Intrinsics
from capture_service.recording.format import RecordedSet, RecordingError, RecordingReader
from capture_service.sources.base import CameraSource, DeviceLost, SourceFinished

__all__ = [
    "DECODERS",
    "MAX_GAP_NS",
    "PREFETCH_SETS",
    "ReplayCamera",
    "ReplayConductor",
    "camera_info_from_json",
    "color_info_from_json",
    "create_replay_sources",
    "replay_config",
]

log = logging.getLogger(__name__)

PREFETCH_SETS = 6
MAX_GAP_NS = 1_000_000_000  # longer pauses in a recording (a resumed session) play as this
DECODERS = 2
_END = object()  # the recording has played to its end


def _intrinsics(k: dict[str, Any], width: int, height: int) -> Intrinsics:
    return Intrinsics(
        width, height, float(k["fx"]), float(k["fy"]), float(k["cx"]), float(k["cy"]),
        str(k.get("model", "brown_conrady")), tuple(float(c) for c in k.get("coeffs", ())),
    )  # fmt: skip


def color_info_from_json(doc: Any) -> ColorInfo | None:
    """The RGB camera of a camera info's `color` (None when it had none)."""
    if doc is None:
        return None
    width, height = int(doc["width"]), int(doc["height"])
    T = np.asarray(doc["extrinsics"]["T_color_depth"], dtype=np.float64).reshape(4, 4)
    return ColorInfo(
        width=width, height=height, fps=int(doc["fps"]),
        intrinsics=_intrinsics(doc["intrinsics"], width, height), T_color_depth=T,
        aligned=bool(doc.get("aligned_to_depth", False)), genlocked=bool(doc.get("genlocked", False)),
        readout_ms=float(doc.get("readout_ms", 0.0)),
    )  # fmt: skip


def camera_info_from_json(name: str, doc: dict[str, Any], folder: Path) -> CameraInfo:
    """A recorded camera's info (the contract's `info` JSON), now served by backend replay."""
    try:
        k = doc["intrinsics"]
        T = np.asarray(doc["extrinsics"]["T_rig_camera"], dtype=np.float64).reshape(4, 4)
        width, height = int(doc["width"]), int(doc["height"])
        ir_format = doc.get("ir_format", "y8")
        if ir_format not in ("y8", "rgb8"):
            raise ValueError(f"ir_format {ir_format!r}")
        return CameraInfo(
            name=name,
            serial=str(doc["serial"]),
            width=width,
            height=height,
            fps=int(doc["fps"]),
            depth_scale=float(doc["depth_scale"]),
            intrinsics=_intrinsics(k, width, height),
            T_rig_camera=T,
            sync_role=doc.get("sync_role", "none"),
            firmware=str(doc.get("firmware", "")),
            backend="replay",
            device_name=str(doc.get("device_name", "Intel RealSense D415")),
            recording=str(folder),
            calibration=str(doc.get("calibration", "")),
            color=color_info_from_json(doc.get("color")),
            ir_format=ir_format,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(
            f"{folder / 'session.json'}: camera {name}'s info is damaged ({exc!r}); restore "
            "session.json from a backup"
        ) from None


class ReplayConductor:
    """Reads a recording and hands each camera its frames, in step, at the recorded pace."""

    def __init__(self, folder: Path, cameras: list[str], speed: float, loop: bool) -> None:
        self.folder = Path(folder)
        try:
            self.reader = RecordingReader(self.folder)
        except RecordingError as exc:
            raise ConfigError(str(exc)) from None
        recorded = self.reader.session.get("cameras")
        if not isinstance(recorded, dict) or not recorded:
            raise ConfigError(
                f"{self.folder / 'session.json'}: names no cameras; restore it from a backup"
            )
        unknown = [c for c in cameras if c not in recorded]
        if unknown:
            raise ConfigError(
                f"replay: the recording {self.folder} has no camera {unknown[0]!r} (it has: "
                f"{', '.join(recorded)}); name the cameras as recorded"
            )
        self.infos = {c: camera_info_from_json(c, recorded[c], self.folder) for c in cameras}
        self.cameras = list(cameras)
        self.speed = speed
        self.loop = loop
        self.sets_played = 0
        self.loops = 0
        self._queues: dict[str, queue.Queue[Frame | object]] = {
            c: queue.Queue(maxsize=1) for c in cameras
        }
        self._taken = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.error: str | None = None

    # --- life cycle: started by the first camera that connects, stopped by close() ---------

    def start(self) -> None:
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="replay", daemon=True)
                self._thread.start()

    def close(self) -> None:
        self._stop.set()
        with self._taken:
            self._taken.notify_all()
        if self._thread is not None:
            self._thread.join(5.0)

    def take(self, camera: str, timeout_s: float) -> Frame:
        try:
            item = self._queues[camera].get(timeout=timeout_s)
        except queue.Empty:
            raise DeviceLost("the recording delivered no frame in time") from None
        with self._taken:
            self._taken.notify_all()
        if item is _END:
            self._queues[camera].put(_END)  # later reads (after a reconnect) end too
            raise SourceFinished(f"{self.folder} played to its end")
        assert isinstance(item, Frame)
        return item

    # --- the conductor -----------------------------------------------------------------------

    def _sets(self) -> Iterator[RecordedSet]:
        try:
            for s in self.reader.sets():
                if any(c in s.cameras for c in self.cameras):
                    yield s
        except RecordingError as exc:
            # the sets before the damage have played; say what stopped it
            self.error = str(exc)
            log.error("replay stopped: %s", exc)

    def _decoded(self, pool: ThreadPoolExecutor) -> Iterator[tuple[RecordedSet, Any]]:
        ahead: deque[tuple[RecordedSet, Future[Any]]] = deque()
        sets = self._sets()
        for s in sets:
            ahead.append((s, pool.submit(lambda s=s: (s.load(), s.load_color()))))
            if len(ahead) >= PREFETCH_SETS:
                head, fut = ahead.popleft()
                yield head, fut
            if self._stop.is_set():
                return
        while ahead:
            yield ahead.popleft()

    def _run(self) -> None:
        try:
            with ThreadPoolExecutor(DECODERS, thread_name_prefix="replay-decode") as pool:
                id_offset = t_offset = frame_offset = 0
                while not self._stop.is_set():
                    first_t = last_t = last_id = None
                    due = float(time.monotonic_ns())
                    max_frame = 0
                    for rec, fut in self._decoded(pool):
                        try:
                            images, colors = fut.result()
                        except RecordingError as exc:
                            log.warning("replay: set %d skipped: %s", rec.set_id, exc)
                            continue
                        if first_t is None:
                            first_t = rec.t_sync_ns
                        if self.speed > 0:
                            # a pause between recording sessions plays as a short one
                            prev = rec.t_sync_ns if last_t is None else last_t
                            gap = min(max(rec.t_sync_ns - prev, 0), MAX_GAP_NS)
                            due += gap / self.speed
                            delay = (due - time.monotonic_ns()) / 1e9
                            if delay > 0 and self._stop.wait(delay):
                                return
                        frames = {}
                        for name in self.cameras:
                            if name not in rec.cameras or name not in images:
                                continue
                            meta = rec.cameras[name]
                            depth, ir, truth = images[name]
                            max_frame = max(max_frame, int(meta["frame"]))
                            color = None
                            cmeta = rec.color_meta(name)
                            if name in colors and cmeta is not None:
                                color = ColorFrame(
                                    image=colors[name],
                                    frame_number=cmeta["frame"] + frame_offset,
                                    t_device_ns=cmeta["t_device_ns"] + t_offset,
                                    t_global_ns=cmeta["t_global_ns"] + t_offset,
                                    offset_ns=cmeta["offset_ns"],
                                    aligned=bool(cmeta["aligned"]),
                                )
                            frames[name] = Frame(
                                camera=name,
                                serial=self.infos[name].serial,
                                depth=depth,
                                ir=ir,
                                depth_scale=float(meta["depth_scale"]),
                                frame_number=int(meta["frame"]) + frame_offset,
                                t_device_ns=int(meta["t_device_ns"]) + t_offset,
                                t_global_ns=int(meta["t_global_ns"]) + t_offset,
                                t_host_ns=time.time_ns(),
                                intrinsics=self.infos[name].intrinsics,
                                truth=truth,
                                recorded_set=rec.set_id + id_offset,
                                color=color,
                            )
                        if not self._release(frames):
                            return
                        self.sets_played += 1
                        last_t, last_id = rec.t_sync_ns, rec.set_id
                    if not self.loop or first_t is None or last_t is None or last_id is None:
                        break
                    # the next pass goes on from here: ids, counters and times keep rising
                    period = round(1e9 / max(i.fps for i in self.infos.values()))
                    t_offset += last_t - first_t + period
                    id_offset += last_id + 1
                    frame_offset += max_frame + 1
                    self.loops += 1
                    log.info("replay: %s played to its end; again (pass %d)", self.folder,
                             self.loops + 1)  # fmt: skip
        finally:
            for q in self._queues.values():
                self._put(q, _END)

    def _release(self, frames: dict[str, Frame]) -> bool:
        """Hand each camera its frame once every camera has taken the previous one."""
        with self._taken:
            while not all(self._queues[c].empty() for c in frames):
                if self._stop.is_set():
                    return False
                self._taken.wait(0.1)
        for name, frame in frames.items():
            self._put(self._queues[name], frame)
        return not self._stop.is_set()

    def _put(self, q: queue.Queue[Frame | object], item: Frame | object) -> None:
        while not self._stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return
            except queue.Full:
                continue
        # stopping: make room so that a reader blocked in take() still sees the end
        with contextlib.suppress(queue.Empty):
            q.get_nowait()
        q.put_nowait(item)


class ReplayCamera(CameraSource):
    """One recorded camera, fed by the shared conductor."""

    def __init__(self, conductor: ReplayConductor, name: str, frame_timeout_s: float) -> None:
        super().__init__(name)
        self.conductor = conductor
        self.frame_timeout_s = frame_timeout_s
        self.info = conductor.infos[name]

    def connect(self) -> CameraInfo:
        self.conductor.start()  # the first camera starts it; a reconnect goes on where it was
        return self.info

    def read(self, timeout_s: float) -> Frame:
        return self.conductor.take(self.name, timeout_s)

    def disconnect(self) -> None:
        """Nothing to release: the recording plays on until close()."""

    def close(self) -> None:
        self.conductor.close()


def create_replay_sources(config: ServiceConfig) -> list[CameraSource]:
    folder = config.replay.recording
    if folder is None:  # the config's validation names the fix
        raise ConfigError("backend replay needs replay.recording: the folder to play")
    conductor = ReplayConductor(
        folder, [c.name for c in config.cameras], config.replay.speed, config.replay.loop
    )
    # a paused or slow recording is not a lost camera: allow for the longest recorded gap
    timeout = 2.0 + 1.5 * MAX_GAP_NS / 1e9 / max(config.replay.speed, 1e-3)
    return [ReplayCamera(conductor, c.name, timeout) for c in config.cameras]


def replay_config(
    folder: Path, base: ServiceConfig | None = None, speed: float = 1.0, loop: bool = False
) -> ServiceConfig:
    """A config that plays `folder`: its cameras as recorded (names, serials, modes, sync
    roles), the rig's name; everything else (Zenoh, denoiser, viewer, recorder) from `base`."""
    from capture_service.config import ReplayCameraConfig, ReplayConfig, default_mock_config

    try:
        reader = RecordingReader(folder)
    except RecordingError as exc:
        raise ConfigError(str(exc)) from None
    recorded = reader.session.get("cameras")
    if not isinstance(recorded, dict) or not recorded:
        raise ConfigError(f"{Path(folder) / 'session.json'}: names no cameras; restore it from a backup")  # fmt: skip
    from capture_service.config import ColorConfig

    cameras = []
    for name, doc in recorded.items():
        info = camera_info_from_json(name, doc, Path(folder))
        c = info.color
        color = ColorConfig(
            rgb=c is not None, width=c.width if c else 640, height=c.height if c else 360,
            align=bool(c and c.aligned), ir_rgb=info.ir_format == "rgb8",
        )  # fmt: skip
        cameras.append(
            ReplayCameraConfig(
                name=name,
                serial=info.serial,
                backend="replay",
                width=info.width,
                height=info.height,
                fps=info.fps,
                sync_role=info.sync_role,
                color=color,
            )
        )
    config = (base or default_mock_config()).model_copy(deep=True)
    updates: dict[str, Any] = {
        "cameras": cameras,
        "replay": ReplayConfig(recording=Path(folder), speed=speed, loop=loop),
    }
    rig = reader.session.get("rig")
    if isinstance(rig, str) and rig:
        updates["rig"] = rig
    # the mock's clean depth plays as its own stream when it was recorded
    first = next(iter(reader.sets()), None)
    truth = first is not None and any(c.get("truth") for c in first.cameras.values())
    config = ServiceConfig.model_validate(config.model_dump() | updates)
    config.mock.truth = config.mock.truth or truth
    return config
