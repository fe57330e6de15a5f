"""One RealSense camera, live or from a recording, behind the CameraSource interface.

Depth (Z16) and the left infrared imager (Y8, or RGB8 in its colour mode) are streamed from the
stereo sensor into a frame queue. The two arrive as separate frames carrying the same frame
counter; they are paired here by that counter, which also drops the repeated frames a playback
can deliver and never pairs depth k with infrared k-1.

With colour on, the RGB camera's sensor streams RGB8 into the same queue. It is not triggered
by the sync cable, so its frames are paired with depth by time (`ColorPairing`, on the device's
clock, which stamps both sensors): a depth frame waits until a colour frame of a later time has
come (or `max_offset` plus a margin has passed), then takes the nearest colour frame within
`max_offset`, each once at most. That holds each colour camera's depth back by up to about half
a period. The RGB camera's intrinsics and the depth-to-colour extrinsics are the device's.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from capture_service.color import ColorPairing, DepthToColor
from capture_service.config import RealSenseDeviceConfig, RealSensePlaybackCameraConfig
from capture_service.errors import DeviceError
from capture_service.frames import Backend, CameraInfo, ColorFrame, ColorInfo, Frame, Intrinsics
from capture_service.sources.base import (
    CameraSource,
    DeviceLost,
    DeviceUnavailable,
    GlobalClock,
    SourceFinished,
)
from capture_service.sources.realsense.devices import (
    DeviceDescription,
    DeviceDirectory,
    color_sensor,
    describe,
    stereo_sensor,
)
from capture_service.sources.realsense.sdk import load_sdk

__all__ = [
    "SYNC_MODES",
    "RealSenseCamera",
    "RealSensePlayback",
]

log = logging.getLogger(__name__)

SYNC_MODES = {"none": 0, "master": 1, "slave": 2}  # the D415's inter_cam_sync_mode values
_POLL_MS = 100
# a frame number this close below the last one is a repeat; further below, a restart
_REPEAT_WINDOW = 3
# after this many failed tries in a row, wait this long (or for a device change) between tries
_SLOW_RETRY_S = 10.0
# a depth frame waits at most this long past `max_offset` for a later colour frame
_COLOR_WAIT_NS = 50_000_000


@dataclass
class _Half:
    """Depth or infrared pixels of one capture, copied out of the SDK's frame."""

    pixels: npt.NDArray[Any]
    t_device_ns: int
    t_global_ns: int | None  # set when the SDK already mapped the time to the host clock
    t_host_ns: int


def _profile_for(sensor: Any, stream: Any, fmt: Any, width: int, height: int, fps: int) -> Any:
    rs = load_sdk()
    for p in sensor.get_stream_profiles():
        if p.stream_type() != stream or p.format() != fmt or p.fps() != fps:
            continue
        v = p.as_video_stream_profile()
        # the left imager is infrared index 1 on a D4xx (the right one, 2, is not aligned)
        left = stream != rs.stream.infrared or p.stream_index() in (0, 1)
        if v.width() == width and v.height() == height and left:
            return p
    return None


def _color_profile(sensor: Any, width: int, height: int, fps: int) -> Any:
    rs = load_sdk()
    for p in sensor.get_stream_profiles():
        if p.stream_type() == rs.stream.color and p.format() == rs.format.rgb8 and p.fps() == fps:
            v = p.as_video_stream_profile()
            if v.width() == width and v.height() == height:
                return p
    return None


def _extrinsics(from_profile: Any, to_profile: Any) -> npt.NDArray[np.float64]:
    """The device's rigid transform between two streams as a 4x4 (librealsense's rotation is
    column-major)."""
    e = from_profile.get_extrinsics_to(to_profile)
    T = np.eye(4)
    T[:3, :3] = np.asarray(e.rotation, dtype=np.float64).reshape(3, 3).T
    T[:3, 3] = e.translation
    return T


def _intrinsics(profile: Any) -> Intrinsics:
    k = profile.as_video_stream_profile().get_intrinsics()
    return Intrinsics(
        width=int(k.width),
        height=int(k.height),
        fx=float(k.fx),
        fy=float(k.fy),
        cx=float(k.ppx),
        cy=float(k.ppy),
        model=str(k.model).rsplit(".", 1)[-1],
        coeffs=tuple(float(c) for c in k.coeffs),
    )


class RealSenseCamera(CameraSource):
    """A D4xx found by serial in a device directory."""

    backend: Backend = "realsense"

    def __init__(
        self,
        cam: RealSenseDeviceConfig,
        T_rig_camera: npt.NDArray[np.float64],
        directory: DeviceDirectory,
    ) -> None:
        super().__init__(cam.name)
        self.cam = cam
        self.frame_timeout_s = cam.realsense.frame_timeout_s
        self._pose = T_rig_camera
        self.calibration_source = ""  # the file the pose comes from, for the camera's info
        self._directory = directory
        self._rs = load_sdk()
        self._advanced_json = self._read_advanced_json()
        self._lock = threading.Lock()
        self._interrupted = threading.Event()
        self._sensor: Any = None
        self._queue: Any = None
        self._generation = 0
        self._pending: dict[int, dict[str, _Half]] = {}
        self._last_number: int | None = None
        self._first: Frame | None = None
        self._clock = GlobalClock()
        self._depth_scale = cam.realsense.depth_units
        self.failures = 0  # failed connection attempts in a row
        self._reset_done = False
        self.hardware_resets = 0
        self.unpaired = 0  # frames whose partner never came
        self.repeated = 0  # frames delivered twice (playback)
        color = cam.color
        max_ms = color.max_offset_ms if color.max_offset_ms is not None else 500.0 / cam.fps
        self.color_pairing = ColorPairing(int(max_ms * 1e6)) if color.rgb else None
        self._color_sensor: Any = None
        self._held: list[Frame] = []  # depth frames waiting for a later colour frame
        self._newest_color_ns: int | None = None  # device time of the last colour frame
        self._align: DepthToColor | None = None
        self.info = self._probe()

    # --- what the device is ------------------------------------------------------------------

    def _read_advanced_json(self) -> str | None:
        path = self.cam.realsense.advanced_json
        if path is None:
            return None
        try:
            text = Path(path).read_text(encoding="utf-8")
            json.loads(text)
        except OSError as exc:
            raise DeviceError(
                f"camera {self.name}: cannot read advanced-mode JSON {path} ({exc.strerror})"
            ) from None
        except ValueError as exc:
            raise DeviceError(
                f"camera {self.name}: {path} is not valid JSON ({exc}); save it again from the "
                "RealSense Viewer"
            ) from None
        return text

    def _find(self) -> Any:
        device = self._directory.find(self.cam.serial)
        if device is None:
            raise DeviceUnavailable(f"no device with serial {self.cam.serial} attached")
        return device

    def _probe(self) -> CameraInfo:
        """Check the configured camera against the device before anything streams."""
        device = self._directory.find(self.cam.serial)
        if device is None:
            found = ", ".join(self._directory.serials()) or "none"
            raise DeviceError(
                f"camera {self.name}: no RealSense with serial {self.cam.serial} is attached "
                f"(attached: {found}); fix the serial in the config, or run "
                "`capture-service devices`"
            )
        desc = describe(device)
        if desc.usb2:
            log.warning(
                "%s (%s) is on a USB %s link: only these depth+IR modes work there: %s. "
                "Plug it into a USB 3 port with a USB 3 cable for the full rate.",
                self.name,
                desc.serial,
                desc.usb_type,
                desc.mode_text(),
            )
        sensor = stereo_sensor(device)
        self._check_device(device, sensor, desc)
        depth, _ = self.stream_profiles(sensor, desc)
        color = self.color_stream(device, desc)
        return self._info(sensor, depth, desc, color[1] if color else None)

    def _check_device(self, device: Any, sensor: Any, desc: DeviceDescription) -> None:
        rs = self._rs
        role = self.cam.sync_role
        if role != "none":
            if not sensor.supports(rs.option.inter_cam_sync_mode):
                raise DeviceError(
                    f"camera {self.name} ({desc.serial}): the device has no hardware sync option "
                    f"(firmware {desc.firmware}); update the firmware or set sync_role: none"
                )
            r = sensor.get_option_range(rs.option.inter_cam_sync_mode)
            if not r.min <= SYNC_MODES[role] <= r.max:
                raise DeviceError(
                    f"camera {self.name}: sync mode {SYNC_MODES[role]} ({role}) is outside the "
                    f"device's range {r.min:g}-{r.max:g}"
                )
        if self._advanced_json is not None and not self._advanced_mode_enabled(device):
            raise DeviceError(
                f"camera {self.name} ({desc.serial}): advanced mode is off, so "
                f"{self.cam.realsense.advanced_json} cannot be applied; turn it on once in the "
                "RealSense Viewer (it persists), or remove realsense.advanced_json"
            )

    def _advanced_mode_enabled(self, device: Any) -> bool:
        try:
            return bool(self._rs.rs400_advanced_mode(device).is_enabled())
        except RuntimeError:
            return False

    def stream_profiles(self, sensor: Any, desc: DeviceDescription) -> tuple[Any, Any]:
        rs, c = self._rs, self.cam
        ir_fmt, ir_name = (rs.format.rgb8, "RGB8") if c.color.ir_rgb else (rs.format.y8, "Y8")
        depth = _profile_for(sensor, rs.stream.depth, rs.format.z16, c.width, c.height, c.fps)
        ir = _profile_for(sensor, rs.stream.infrared, ir_fmt, c.width, c.height, c.fps)
        if depth is None or ir is None:
            raise DeviceError(
                f"camera {self.name} ({desc.serial}): {c.width}x{c.height}@{c.fps} depth Z16 + "
                f"infrared {ir_name} is not offered by the device (USB {desc.usb_type}); it offers: "
                f"{desc.mode_text()}"
            )
        return depth, ir

    def color_stream(self, device: Any, desc: DeviceDescription) -> tuple[Any, Any] | None:
        """The RGB camera's sensor and its RGB8 profile, None with colour off; DeviceError
        when the device has no such mode."""
        c = self.cam.color
        if not c.rgb:
            return None
        sensor = color_sensor(device)
        profile = (
            None if sensor is None else _color_profile(sensor, c.width, c.height, self.cam.fps)
        )
        if profile is None:
            offered = sorted({
                f"{p.as_video_stream_profile().width()}x{p.as_video_stream_profile().height()}@{p.fps()}"
                for p in (sensor.get_stream_profiles() if sensor is not None else [])
                if p.stream_type() == self._rs.stream.color and p.format() == self._rs.format.rgb8
            })  # fmt: skip
            raise DeviceError(
                f"camera {self.name} ({desc.serial}): the RGB camera offers no RGB8 "
                f"{c.width}x{c.height}@{self.cam.fps} (it offers: {', '.join(offered) or 'none'}); "
                "set color.width and color.height to one of them, or turn color.rgb off"
            )
        return sensor, profile

    def _info(
        self, sensor: Any, depth_profile: Any, desc: DeviceDescription, color_profile: Any = None
    ) -> CameraInfo:
        color = None
        if color_profile is not None:
            c = self.cam.color
            color = ColorInfo(
                width=c.width, height=c.height, fps=self.cam.fps,
                intrinsics=_intrinsics(color_profile),
                T_color_depth=_extrinsics(depth_profile, color_profile),
                aligned=c.align, genlocked=False, readout_ms=0.0,
            )  # fmt: skip
        return CameraInfo(
            name=self.name,
            serial=desc.serial,
            width=self.cam.width,
            height=self.cam.height,
            fps=self.cam.fps,
            depth_scale=self._scale_of(sensor),
            intrinsics=_intrinsics(depth_profile),
            T_rig_camera=self._pose,
            sync_role=self.cam.sync_role,
            firmware=desc.firmware,
            backend=self.backend,
            device_name=desc.name,
            usb_type=desc.usb_type,
            recording=self._recording_name(),
            calibration=self.calibration_source,
            color=color,
            ir_format="rgb8" if self.cam.color.ir_rgb else "y8",
        )

    def _recording_name(self) -> str:
        return ""

    def _scale_of(self, sensor: Any) -> float:
        rs = self._rs
        if sensor.supports(rs.option.depth_units) and not sensor.is_option_read_only(
            rs.option.depth_units
        ):
            return float(self.cam.realsense.depth_units)
        if hasattr(sensor, "get_depth_scale"):
            return float(sensor.get_depth_scale())
        return float(sensor.get_option(rs.option.depth_units))

    # --- configuring and streaming ---------------------------------------------------------

    def _set(self, sensor: Any, option: Any, value: float, what: str) -> None:
        if not sensor.supports(option):
            log.warning("%s: the device has no %s option; left as it is", self.name, what)
            return
        if sensor.is_option_read_only(option):
            if abs(sensor.get_option(option) - value) > 1e-9:
                log.warning(
                    "%s: %s is read-only on this device (%g), cannot set %g",
                    self.name,
                    what,
                    sensor.get_option(option),
                    value,
                )
            return
        sensor.set_option(option, value)

    def configure(self, device: Any, sensor: Any) -> None:
        """Options that must be set before streaming starts."""
        rs, rcfg = self._rs, self.cam.realsense
        if self._advanced_json is not None:
            rs.rs400_advanced_mode(device).load_json(self._advanced_json)
        else:
            preset = getattr(rs.rs400_visual_preset, self.cam.preset)
            self._set(sensor, rs.option.visual_preset, float(int(preset)), "visual preset")
        self._set(sensor, rs.option.emitter_enabled, 1.0 if rcfg.emitter else 0.0, "emitter")
        self._set(sensor, rs.option.depth_units, rcfg.depth_units, "depth units")
        self._set(
            sensor, rs.option.global_time_enabled, 1.0 if rcfg.global_time else 0.0, "global time"
        )
        if sensor.supports(rs.option.inter_cam_sync_mode):
            want = SYNC_MODES[self.cam.sync_role]
            sensor.set_option(rs.option.inter_cam_sync_mode, float(want))
            got = int(sensor.get_option(rs.option.inter_cam_sync_mode))
            if got != want:
                raise RuntimeError(f"inter_cam_sync_mode reads back {got}, not {want}")

    def _open_device(self) -> Any:
        return self._find()

    def _hardware_reset(self, device: Any) -> None:
        self.hardware_resets += 1
        log.warning("%s: resetting the device before the last attempt to open it", self.name)
        generation = self._directory.generation()
        try:
            device.hardware_reset()
        except RuntimeError as exc:
            log.warning("%s: hardware reset failed: %s", self.name, exc)
            return
        # it drops off the bus and enumerates again within a few seconds
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not self._interrupted.is_set():
            if self._directory.wait_for_change(generation, 0.5):
                generation = self._directory.generation()
                if self._directory.find(self.cam.serial) is not None:
                    return

    def connect(self) -> CameraInfo:
        if self._interrupted.is_set():
            raise DeviceUnavailable("stopping")
        self._generation = self._directory.generation()
        device = self._open_device()
        attempts = self.cam.realsense.open_attempts
        try:
            if self.failures == attempts - 1 and attempts > 1 and not self._reset_done:
                self._reset_done = True  # once per run of failures
                self._hardware_reset(device)
                device = self._open_device()
            self._start(device)
            self._first = self._next_frame(max(3 * self.frame_timeout_s, 1.0))
        except (RuntimeError, LookupError, DeviceLost, DeviceError, DeviceUnavailable) as exc:
            # DeviceError: it came back in a state we cannot use (a USB 2 port, say); keep trying
            self.disconnect()
            self.failures += 1
            if self.failures == attempts or isinstance(exc, DeviceError):
                log.warning(
                    "%s: could not start streaming (%s); retrying when a device is plugged in, "
                    "and every %.0f s",
                    self.name,
                    exc,
                    _SLOW_RETRY_S,
                )
            raise DeviceUnavailable(f"cannot start streaming: {exc}") from exc
        except BaseException:
            self.disconnect()  # never leave the sensor streaming behind an error
            raise
        self.failures = 0
        self._reset_done = False
        return self.info

    def _start(self, device: Any) -> None:
        sensor = stereo_sensor(device)
        desc = describe(device)
        depth, ir = self.stream_profiles(sensor, desc)
        color = self.color_stream(device, desc)
        self.configure(device, sensor)
        self._depth_scale = self._scale_of(sensor)
        self.info = self._info(sensor, depth, desc, color[1] if color else None)
        ci = self.info.color
        self._align = (
            DepthToColor(self.info.intrinsics, ci.intrinsics, ci.T_color_depth)
            if ci is not None and ci.aligned
            else None
        )
        queue = self._rs.frame_queue(32 if color else 16, keep_frames=False)
        with self._lock:
            self._sensor, self._queue = sensor, queue
            self._pending.clear()
            self._held.clear()
            self._newest_color_ns = None
            self._last_number = None
            self._clock.reset()
        sensor.open([depth, ir])
        try:
            sensor.start(queue)
        except RuntimeError:
            sensor.close()
            raise
        if color is not None:
            csensor, cprofile = color
            try:
                csensor.open(cprofile)
                csensor.start(queue)
            except RuntimeError:
                for step in (sensor.stop, sensor.close):
                    step()
                raise
            self._color_sensor = csensor

    def wait_before_retry(self, delay_s: float, stop: threading.Event) -> None:
        if self.failures >= self.cam.realsense.open_attempts:
            delay_s = max(delay_s, _SLOW_RETRY_S)
        deadline = time.monotonic() + delay_s
        generation = self._generation
        while not stop.is_set() and not self._interrupted.is_set():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            if self._directory.wait_for_change(generation, min(remaining, 0.2)):
                return  # something was plugged in or out: look again now

    def read(self, timeout_s: float) -> Frame:
        first, self._first = self._first, None
        if first is not None:
            return first
        return self._next_frame(timeout_s)

    def _next_frame(self, timeout_s: float) -> Frame:
        deadline = time.monotonic() + timeout_s
        while True:
            if self._interrupted.is_set():
                raise DeviceLost("stopping")
            queue = self._queue
            if queue is None:
                raise DeviceLost("not streaming")
            ok, sdk_frame = queue.try_wait_for_frame(_POLL_MS)
            if not ok:
                held = self._release()
                if held is not None:
                    return held
                self._check_alive(timeout_s, deadline)
                continue
            frame = self._take(sdk_frame)
            if frame is not None and self.color_pairing is not None:
                self._held.append(frame)
                frame = None
            if frame is None:
                frame = self._release()
            if frame is not None:
                return frame
            if time.monotonic() >= deadline:  # frames come, but no complete capture
                raise DeviceLost(
                    f"no complete depth + infrared pair for {timeout_s:.1f} s "
                    f"({self.unpaired} unpaired, {self.repeated} repeated frames)"
                )

    def _check_alive(self, timeout_s: float, deadline: float) -> None:
        generation = self._directory.generation()
        if generation != self._generation:
            self._generation = generation
            if self._directory.find(self.cam.serial) is None:
                raise DeviceLost("unplugged")
        if time.monotonic() >= deadline:
            raise DeviceLost(f"no frame for {timeout_s:.1f} s")

    def _take(self, f: Any) -> Frame | None:
        """Keep one depth or infrared frame; a Frame once both halves of a capture are here."""
        rs = self._rs
        t_host = time.time_ns()
        stream = f.get_profile().stream_type()
        if stream == rs.stream.color:
            self._take_color(f)
            return None
        kind = (
            "depth" if stream == rs.stream.depth else "ir" if stream == rs.stream.infrared else ""
        )
        if not kind:
            return None
        number = int(f.get_frame_number())
        if self._last_number is not None and number <= self._last_number:
            if number > self._last_number - _REPEAT_WINDOW:
                self.repeated += 1  # a playback delivering a frame again
                return None
            # the counter restarted (device reset, looped file): halves before it are stale
            self._last_number = None
            self._pending.clear()
        pixels = np.asanyarray(f.get_data()).copy()  # the SDK recycles its buffer
        half = _Half(pixels, self._device_time_ns(f), self._global_time_ns(f), t_host)
        slot = self._pending.setdefault(number, {})
        slot[kind] = half
        if len(slot) < 2:
            if len(self._pending) > 4:  # the partner of the oldest is not coming
                oldest = min(self._pending)
                del self._pending[oldest]
                self.unpaired += 1
            return None
        for n in [n for n in self._pending if n <= number]:
            if n != number:
                self.unpaired += 1
            del self._pending[n]
        self._last_number = number
        depth, ir = slot["depth"], slot["ir"]
        t_global = depth.t_global_ns
        if t_global is None:
            t_global = self._clock.to_host(depth.t_device_ns, depth.t_host_ns)
        return Frame(
            camera=self.name,
            serial=self.cam.serial,
            depth=depth.pixels,
            ir=ir.pixels,
            depth_scale=self._depth_scale,
            frame_number=number,
            t_device_ns=depth.t_device_ns,
            t_global_ns=t_global,
            t_host_ns=max(depth.t_host_ns, ir.t_host_ns),
            intrinsics=self.info.intrinsics,
        )

    def _take_color(self, f: Any) -> None:
        pairing = self.color_pairing
        if pairing is None:
            return
        image = np.asanyarray(f.get_data()).copy()  # (h, w, 3); the SDK recycles its buffer
        t = self._device_time_ns(f)
        pairing.offer(t, (image, int(f.get_frame_number()), t))
        self._newest_color_ns = (
            t if self._newest_color_ns is None else max(t, self._newest_color_ns)
        )

    def _release(self) -> Frame | None:
        """The oldest held depth frame once its colour is decided: a colour frame of a later
        time has come (so none nearer can), or it waited max_offset and a margin."""
        pairing = self.color_pairing
        if pairing is None or not self._held:
            return None
        frame = self._held[0]
        newest = self._newest_color_ns
        waited = time.time_ns() - frame.t_host_ns
        if (
            newest is None or newest < frame.t_device_ns
        ) and waited < pairing.max_offset_ns + _COLOR_WAIT_NS:
            return None
        self._held.pop(0)
        got = pairing.take(frame.t_device_ns)
        if got is not None:
            item, offset = got
            image, number, t_color = cast(tuple[npt.NDArray[np.uint8], int, int], item)
            if self._align is not None:
                image = self._align.align(frame.depth, frame.depth_scale, image)
            frame.color = ColorFrame(
                image=image, frame_number=number, t_device_ns=t_color,
                t_global_ns=frame.t_global_ns + offset, offset_ns=offset,
                aligned=self._align is not None,
            )  # fmt: skip
        return frame

    def _device_time_ns(self, f: Any) -> int:
        rs = self._rs
        md = rs.frame_metadata_value
        # mid-exposure in the camera's clock (µs) where the firmware reports it
        for key in (md.sensor_timestamp, md.frame_timestamp):
            if f.supports_frame_metadata(key):
                return int(f.get_frame_metadata(key)) * 1000
        return round(f.get_timestamp() * 1e6)

    def _global_time_ns(self, f: Any) -> int | None:
        if f.get_frame_timestamp_domain() == self._rs.timestamp_domain.global_time:
            return round(f.get_timestamp() * 1e6)
        return None

    def disconnect(self) -> None:
        with self._lock:
            sensor, self._sensor, self._queue = self._sensor, None, None
            csensor, self._color_sensor = self._color_sensor, None
            self._pending.clear()
            self._held.clear()
        self._first = None
        for s in (csensor, sensor):
            if s is None:
                continue
            for step in (s.stop, s.close):
                try:
                    step()
                except RuntimeError as exc:  # already stopped, or the device is gone
                    log.debug("%s: %s: %s", self.name, step.__name__, exc)

    def interrupt(self) -> None:
        self._interrupted.set()

    def close(self) -> None:
        self.disconnect()


class RealSensePlayback(RealSenseCamera):
    """A librealsense recording (.db3) played through the same code as a live camera.

    Its camera info says backend `replay` (the contract's word for recorded frames) and names
    the file in `recording`."""

    backend: Backend = "replay"

    def __init__(
        self, cam: RealSensePlaybackCameraConfig, T_rig_camera: npt.NDArray[np.float64]
    ) -> None:
        assert cam.realsense.file is not None  # the config validator requires it
        self._file = Path(cam.realsense.file)
        if not self._file.exists():
            raise DeviceError(
                f"camera {cam.name}: recording {self._file} not found; check realsense.file"
            )
        self._ctx = load_sdk().context()
        self._playback: Any = None
        super().__init__(cam, T_rig_camera, _NoDirectory())

    def _load(self) -> Any:
        try:
            device = self._ctx.load_device(str(self._file))
        except RuntimeError as exc:
            raise DeviceError(
                f"camera {self.name}: cannot open recording {self._file}: {exc}"
            ) from None
        playback = device.as_playback()
        playback.set_real_time(self.cam.realsense.realtime)
        return device

    def _probe(self) -> CameraInfo:
        device = self._load()
        try:
            desc = describe(device)
            sensor = stereo_sensor(device)
            depth, _ = self.stream_profiles(sensor, desc)
            if self.cam.serial != desc.serial:
                log.info(
                    "%s: %s was recorded from serial %s (config says %s)",
                    self.name,
                    self._file,
                    desc.serial,
                    self.cam.serial,
                )
            return self._info(sensor, depth, desc)
        finally:
            self._ctx.unload_device(str(self._file))

    def configure(self, device: Any, sensor: Any) -> None:
        pass  # a recording plays as it was recorded

    def _recording_name(self) -> str:
        return self._file.name

    def _hardware_reset(self, device: Any) -> None:
        pass  # a file has no hardware

    def _open_device(self) -> Any:
        device = self._load()
        self._playback = device.as_playback()
        return device

    def _check_alive(self, timeout_s: float, deadline: float) -> None:
        playback = self._playback
        if playback is not None and playback.current_status() == self._rs.playback_status.stopped:
            if self.cam.realsense.loop:
                raise DeviceLost("end of recording; playing it again")
            raise SourceFinished(f"{self._file} played to its end")
        super()._check_alive(timeout_s, deadline)

    def disconnect(self) -> None:
        super().disconnect()
        if self._playback is not None:
            self._playback = None
            try:
                self._ctx.unload_device(str(self._file))
            except RuntimeError as exc:
                log.debug("%s: unload: %s", self.name, exc)


class _NoDirectory:
    """A recording has no device to look up (it is loaded from its file): nothing is ever
    plugged in or out."""

    def find(self, serial: str) -> Any | None:
        return None

    def serials(self) -> list[str]:
        return []

    def generation(self) -> int:
        return 0

    def wait_for_change(self, generation: int, timeout_s: float) -> bool:
        time.sleep(min(timeout_s, 0.2))
        return False
