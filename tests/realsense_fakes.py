"""D415s built from librealsense's own software device, and a directory that can unplug them.

librealsense's context does not list software devices, so the directory is a plain list that
the backend searches by serial; everything else (sensors, options, profiles, frame queues,
metadata, recorder and playback) is the real SDK.
"""

from __future__ import annotations

import contextlib
import hashlib
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from capture_service.sources.realsense.devices import ChangeCounter
from capture_service.sources.realsense.sdk import load_sdk

MODES = ((640, 360, 30), (1280, 720, 30), (848, 480, 30), (848, 480, 60), (848, 480, 90))
COLOR_MODES = ((640, 360, 30), (1280, 720, 30), (640, 480, 30))  # some of the RGB camera's
# depth to colour: the RGB camera 15 mm along x, turned by 0.2 degrees about y
_A = np.radians(0.2)
T_COLOR_DEPTH = np.array([
    [np.cos(_A), 0.0, np.sin(_A), 0.015], [0.0, 1.0, 0.0, 0.0002],
    [-np.sin(_A), 0.0, np.cos(_A), 0.0003], [0.0, 0.0, 0.0, 1.0],
])  # fmt: skip
USB2_MODES = ((640, 360, 15), (640, 360, 6), (848, 480, 15))


def depth_pattern(serial: str, number: int, width: int, height: int) -> np.ndarray:
    """Depth in mm that differs per camera and per frame, with invalid (zero) pixels."""
    seed = int(hashlib.sha256(serial.encode()).hexdigest()[:8], 16)
    rng = np.random.default_rng([seed, number])
    depth = rng.integers(500, 6000, size=(height, width), dtype=np.uint16)
    depth[rng.random((height, width)) < 0.3] = 0
    return depth


def color_pattern(serial: str, number: int, width: int, height: int) -> np.ndarray:
    seed = int(hashlib.sha256(serial.encode()).hexdigest()[:8], 16)
    return np.random.default_rng([seed, number, 2]).integers(
        0, 256, size=(height, width, 3), dtype=np.uint8
    )


def ir_pattern(serial: str, number: int, width: int, height: int) -> np.ndarray:
    seed = int(hashlib.sha256(serial.encode()).hexdigest()[:8], 16)
    return np.random.default_rng([seed, number, 1]).integers(
        0, 256, size=(height, width), dtype=np.uint8
    )


class FakeD415:
    """A software D415: stereo sensor with Z16 depth and Y8 left infrared, D415 options."""

    def __init__(
        self,
        serial: str,
        width: int = 640,
        height: int = 360,
        fps: int = 30,
        usb: str = "3.2",
        modes: tuple[tuple[int, int, int], ...] = MODES,
        clock_offset_ms: float = 0.0,
        color: tuple[int, int] | None = None,
        ir_rgb: bool = False,
        color_phase_ms: float = 7.0,
    ) -> None:
        """`color`: the RGB camera streams at this (width, height), its frames `color_phase_ms`
        after each depth capture on the device's clock (not triggered with depth), with a
        counter of its own; `ir_rgb`: the left imager streams RGB8 instead of Y8."""
        rs = load_sdk()
        self.rs = rs
        self.serial = serial
        self.width, self.height, self.fps = width, height, fps
        self.clock_offset_ms = clock_offset_ms
        self.color, self.ir_rgb, self.color_phase_ms = color, ir_rgb, color_phase_ms
        self.color_sent: dict[int, np.ndarray] = {}  # colour frame number -> pixels
        self.device = rs.software_device()
        for info, value in (
            (rs.camera_info.name, "Intel RealSense D415"),
            (rs.camera_info.serial_number, serial),
            (rs.camera_info.firmware_version, "5.16.0.1"),
            (rs.camera_info.usb_type_descriptor, usb),
            (rs.camera_info.product_line, "D400"),
        ):
            self.device.register_info(info, value)
        self.sensor = self.device.add_sensor("Stereo Module")
        self.profiles: dict[tuple[str, int, int, int], Any] = {}
        uid = 0
        for w, h, f in modes:
            ir_format, ir_bpp = (rs.format.rgb8, 3) if ir_rgb else (rs.format.y8, 1)
            for kind, stream, index, fmt, bpp in (
                ("depth", rs.stream.depth, 0, rs.format.z16, 2),
                ("ir", rs.stream.infrared, 1, ir_format, ir_bpp),
            ):
                vs = rs.video_stream()
                vs.type, vs.index, vs.uid = stream, index, uid
                vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = w, h, f, bpp, fmt
                vs.intrinsics = self._intrinsics(w, h)
                self.profiles[(kind, w, h, f)] = self.sensor.add_video_stream(vs)
                uid += 1
        self.sensor.add_read_only_option(rs.option.depth_units, 0.001)
        self.sensor.add_option(rs.option.inter_cam_sync_mode, rs.option_range(0, 2, 1, 0), True)
        self.sensor.add_option(rs.option.visual_preset, rs.option_range(0, 5, 1, 0), True)
        self.sensor.add_option(rs.option.emitter_enabled, rs.option_range(0, 1, 1, 1), True)
        self.sensor.add_option(rs.option.global_time_enabled, rs.option_range(0, 1, 1, 1), True)
        if color is not None:
            self.color_sensor = self.device.add_sensor("RGB Camera")
            for w, h, f in COLOR_MODES:
                vs = rs.video_stream()
                vs.type, vs.index, vs.uid = rs.stream.color, 0, uid
                vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = w, h, f, 3, rs.format.rgb8
                vs.intrinsics = self._intrinsics(w, h, fx_share=0.7225)  # its own, wider lens
                self.profiles[("color", w, h, f)] = self.color_sensor.add_video_stream(vs)
                uid += 1
            e = rs.extrinsics()
            e.rotation = T_COLOR_DEPTH[:3, :3].T.reshape(-1).tolist()  # column-major
            e.translation = T_COLOR_DEPTH[:3, 3].tolist()
            for key, depth_profile in self.profiles.items():
                if key[0] == "depth":
                    for ckey, cprofile in self.profiles.items():
                        if ckey[0] == "color":
                            depth_profile.register_extrinsics_to(cprofile, e)
        self.device.create_matcher(rs.matchers.di)
        self.number = 0
        self.injected: list[int] = []  # frame numbers the SDK accepted
        self.sync_mode_at_first_frame: float | None = None
        self.preset_at_first_frame: float | None = None
        self._keep: deque[np.ndarray] = deque(maxlen=256)  # the SDK reads these buffers later
        self._running = threading.Event()
        self._closed = threading.Event()
        self._thread: threading.Thread | None = None

    def pixels(self, number: int) -> tuple[np.ndarray, np.ndarray]:
        w, h = self.width, self.height
        if self.ir_rgb:
            return depth_pattern(self.serial, number, w, h), color_pattern(
                self.serial, number + 1_000_000, w, h
            )
        return depth_pattern(self.serial, number, w, h), ir_pattern(self.serial, number, w, h)

    @staticmethod
    def _intrinsics(w: int, h: int, fx_share: float = 0.7375) -> Any:
        rs = load_sdk()
        k = rs.intrinsics()
        k.width, k.height = w, h
        k.fx = k.fy = fx_share * w
        k.ppx, k.ppy = w / 2 - 0.5, h / 2 - 0.5
        k.model = rs.distortion.brown_conrady
        k.coeffs = [0.0] * 5
        return k

    def t_ms(self, number: int) -> float:
        return self.clock_offset_ms + number * 1000.0 / self.fps

    def inject(self, number: int, pixels: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """One capture: depth and infrared with frame counter `number`."""
        rs = self.rs
        w, h, f = self.width, self.height, self.fps
        depth, ir = pixels or self.pixels(number)
        t_ms = self.t_ms(number)
        self.sensor.set_metadata(rs.frame_metadata_value.sensor_timestamp, round(t_ms * 1000))
        self.sensor.set_metadata(rs.frame_metadata_value.frame_counter, number)
        for kind, arr, bpp in (("depth", depth, 2), ("ir", ir, 3 if self.ir_rgb else 1)):
            self._keep.append(arr)
            frame = rs.software_video_frame()
            frame.pixels = arr
            frame.stride = w * bpp
            frame.bpp = bpp
            frame.timestamp = t_ms
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = number
            frame.profile = self.profiles[(kind, w, h, f)].as_video_stream_profile()
            self.sensor.on_video_frame(frame)
        if self.color is not None:
            self._inject_color(number, t_ms + self.color_phase_ms)
        if self.sync_mode_at_first_frame is None:
            self.sync_mode_at_first_frame = self.sensor.get_option(rs.option.inter_cam_sync_mode)
            self.preset_at_first_frame = self.sensor.get_option(rs.option.visual_preset)
        self.injected.append(number)

    def _inject_color(self, number: int, t_ms: float) -> None:
        """The RGB camera's frame of its own counter (depth's + 100), on the same clock."""
        rs = self.rs
        assert self.color is not None
        w, h = self.color
        cnumber = number + 100
        image = color_pattern(self.serial, cnumber, w, h)
        self._keep.append(image)
        self.color_sensor.set_metadata(rs.frame_metadata_value.sensor_timestamp, round(t_ms * 1000))
        self.color_sensor.set_metadata(rs.frame_metadata_value.frame_counter, cnumber)
        frame = rs.software_video_frame()
        frame.pixels = image
        frame.stride, frame.bpp = w * 3, 3
        frame.timestamp = t_ms
        frame.domain = rs.timestamp_domain.hardware_clock
        frame.frame_number = cnumber
        frame.profile = self.profiles[("color", w, h, self.fps)].as_video_stream_profile()
        with contextlib.suppress(RuntimeError):  # the RGB camera is not streaming
            self.color_sensor.on_video_frame(frame)
            self.color_sent[cnumber] = image

    def start(self, own_thread: bool = True) -> None:
        """Inject captures at the frame rate (from a thread of its own unless in a FakeRig)."""
        self._running.set()
        if own_thread and self._thread is None:
            self._thread = threading.Thread(
                target=self._run, name=f"fake-{self.serial}", daemon=True
            )
            self._thread.start()

    def pause(self) -> None:
        self._running.clear()

    def close(self) -> None:
        self._closed.set()
        self._running.set()
        if self._thread is not None:
            self._thread.join(5)

    @property
    def running(self) -> bool:
        return self._running.is_set() and not self._closed.is_set()

    def tick(self, pixels: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """The next capture, if running (the sensor drops it when it is not streaming)."""
        if not self.running:
            return
        self.number += 1
        # a sensor that is not streaming refuses the frame: it is lost, as on USB
        with contextlib.suppress(RuntimeError):
            self.inject(self.number, pixels)

    def _run(self) -> None:
        _tick_at_rate([self], self.fps, self._closed)


def _tick_at_rate(fakes: list[FakeD415], fps: int, closed: threading.Event) -> None:
    period = 1.0 / fps
    next_t = time.monotonic()
    while not closed.is_set():
        # made first, then handed over together: synchronised cameras deliver at once
        pixels = [fake.pixels(fake.number + 1) for fake in fakes]
        for fake, px in zip(fakes, pixels, strict=True):
            fake.tick(px)
        next_t += period
        delay = next_t - time.monotonic()
        if delay > 0:
            closed.wait(delay)
        else:
            next_t = time.monotonic()


class FakeRig:
    """Hardware-synchronised fakes: the master's trigger makes every camera capture at once."""

    def __init__(self, fakes: list[FakeD415]) -> None:
        self.fakes = fakes
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-rig", daemon=True)

    def start(self) -> None:
        for fake in self.fakes:
            fake._running.set()
        self._thread.start()

    def _run(self) -> None:
        _tick_at_rate(self.fakes, self.fakes[0].fps, self._closed)

    def close(self) -> None:
        self._closed.set()
        self._thread.join(5)


class FakeDirectory(ChangeCounter):
    """The attached fakes, searched by serial; `unplug` and `plug` fire a device change."""

    def __init__(self, fakes: list[FakeD415]) -> None:
        super().__init__()
        self.fakes = {f.serial: f for f in fakes}
        self.attached = set(self.fakes)

    def find(self, serial: str) -> Any | None:
        return self.fakes[serial].device if serial in self.attached else None

    def serials(self) -> list[str]:
        return sorted(self.attached)

    def unplug(self, serial: str) -> None:
        self.attached.discard(serial)
        self.fakes[serial].pause()
        self.changed()

    def plug(self, serial: str) -> None:
        self.attached.add(serial)
        self.fakes[serial].start(own_thread=False)
        self.changed()
