"""Finding RealSense devices: the directory of attached cameras and their descriptions."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import Any, Protocol

from capture_service.sources.realsense.sdk import load_sdk

__all__ = [
    "ChangeCounter",
    "ContextDirectory",
    "DeviceDescription",
    "DeviceDirectory",
    "StreamMode",
    "camera_info",
    "color_sensor",
    "describe",
    "description_json",
    "format_devices",
    "list_devices",
    "stereo_sensor",
    "stream_modes",
]

log = logging.getLogger(__name__)

# USB descriptors librealsense reports for a link slower than SuperSpeed
_USB2 = ("2.0", "2.1", "1.1")


@dataclass(frozen=True)
class StreamMode:
    stream: str  # "depth" or "infrared"
    format: str  # "z16", "y8", ...
    width: int
    height: int
    fps: int

    def __str__(self) -> str:
        return f"{self.stream} {self.width}x{self.height}@{self.fps} {self.format}"


@dataclass(frozen=True)
class DeviceDescription:
    serial: str
    name: str
    firmware: str
    usb_type: str
    product_line: str
    modes: tuple[StreamMode, ...] = field(default_factory=tuple)

    def mode_text(self) -> str:
        """The depth+IR modes as `640x360@30, ...`, for messages."""
        return ", ".join(f"{w}x{h}@{f}" for w, h, f in self.depth_ir_modes()) or "none"

    @property
    def usb2(self) -> bool:
        return self.usb_type.startswith(_USB2)

    def depth_ir_modes(self) -> list[tuple[int, int, int]]:
        """(width, height, fps) offered for both depth Z16 and infrared Y8."""
        depth = {(m.width, m.height, m.fps) for m in self.modes if m.stream == "depth"}
        ir = {
            (m.width, m.height, m.fps)
            for m in self.modes
            if m.stream == "infrared" and m.format == "y8"
        }
        return sorted(depth & ir)


def camera_info(device: Any, key: str, default: str = "") -> str:
    rs = load_sdk()
    info = getattr(rs.camera_info, key)
    return str(device.get_info(info)) if device.supports(info) else default


def stereo_sensor(device: Any) -> Any:
    """The sensor that streams depth (and the infrared imagers, on a D4xx)."""
    rs = load_sdk()
    for sensor in device.query_sensors():
        if sensor.is_depth_sensor():
            return sensor.as_depth_sensor()
    # a recorder wraps sensors without their depth-sensor interface; fall back on the streams
    for sensor in device.query_sensors():
        if any(p.stream_type() == rs.stream.depth for p in sensor.get_stream_profiles()):
            return sensor
    raise LookupError("the device has no depth sensor")


def color_sensor(device: Any) -> Any | None:
    """The sensor that streams the RGB camera (`stream.color`), or None."""
    rs = load_sdk()
    for sensor in device.query_sensors():
        if any(p.stream_type() == rs.stream.color for p in sensor.get_stream_profiles()):
            return sensor
    return None


def stream_modes(sensor: Any) -> tuple[StreamMode, ...]:
    modes = set()
    for p in sensor.get_stream_profiles():
        if not p.is_video_stream_profile():
            continue
        v = p.as_video_stream_profile()
        stream = str(p.stream_type()).rsplit(".", 1)[-1]
        fmt = str(p.format()).rsplit(".", 1)[-1]
        modes.add(StreamMode(stream, fmt, v.width(), v.height(), p.fps()))
    return tuple(sorted(modes, key=lambda m: (m.stream, m.format, m.width, m.height, m.fps)))


def describe(device: Any) -> DeviceDescription:
    try:
        modes = stream_modes(stereo_sensor(device))
    except LookupError:
        modes = ()
    return DeviceDescription(
        serial=camera_info(device, "serial_number", "?"),
        name=camera_info(device, "name", "unknown device"),
        firmware=camera_info(device, "firmware_version", "unknown"),
        usb_type=camera_info(device, "usb_type_descriptor", "unknown"),
        product_line=camera_info(device, "product_line", ""),
        modes=modes,
    )


class DeviceDirectory(Protocol):
    """Where cameras are looked up by serial, and told about arrivals and removals."""

    def find(self, serial: str) -> Any | None:
        """The device with this serial, or None when it is not attached."""

    def serials(self) -> list[str]:
        """Serials of every attached device."""

    def generation(self) -> int:
        """A counter that grows whenever a device arrives or goes away."""

    def wait_for_change(self, generation: int, timeout_s: float) -> bool:
        """Block until the counter passes `generation` (True) or `timeout_s` passes (False)."""


class ChangeCounter:
    """The `generation` / `wait_for_change` half of a DeviceDirectory."""

    def __init__(self) -> None:
        self._changed = threading.Condition()
        self._generation = 0

    def changed(self) -> None:
        """A device arrived or went away."""
        with self._changed:
            self._generation += 1
            self._changed.notify_all()

    def generation(self) -> int:
        with self._changed:
            return self._generation

    def wait_for_change(self, generation: int, timeout_s: float) -> bool:
        with self._changed:
            return self._changed.wait_for(lambda: self._generation > generation, timeout_s)


class ContextDirectory(ChangeCounter):
    """The attached cameras as librealsense's context sees them, with its change callback."""

    def __init__(self) -> None:
        super().__init__()
        rs = load_sdk()
        self._rs = rs
        self._ctx = rs.context()
        # runs on librealsense's thread: only count, the cameras look for themselves
        self._ctx.set_devices_changed_callback(lambda info: self.changed())

    def _devices(self) -> list[tuple[str, Any]]:
        found = []
        try:
            for dev in self._ctx.query_devices():
                found.append((camera_info(dev, "serial_number"), dev))
        except RuntimeError as exc:  # a device went away while we looked
            log.debug("listing devices: %s", exc)
        return found

    def find(self, serial: str) -> Any | None:
        return next((dev for s, dev in self._devices() if s == serial), None)

    def serials(self) -> list[str]:
        return [s for s, _ in self._devices()]


def list_devices() -> list[DeviceDescription]:
    """Descriptions of every attached RealSense camera (no streaming)."""
    rs = load_sdk()
    return [describe(dev) for dev in rs.context().query_devices()]


def _mode_summary(modes: list[tuple[int, int, int]]) -> str:
    by_size: dict[tuple[int, int], list[int]] = {}
    for w, h, f in modes:
        by_size.setdefault((w, h), []).append(f)
    return ", ".join(
        f"{w}x{h} @ {'/'.join(str(f) for f in sorted(fps))}"
        for (w, h), fps in sorted(by_size.items())
    )


def format_devices(descriptions: list[DeviceDescription], sdk: str) -> str:
    """What `capture-service devices` prints."""
    if not descriptions:
        return (
            f"No RealSense camera attached (librealsense {sdk} found none).\n"
            "Check the USB 3 cable and port, and that the udev rules are installed "
            "(deploy/udev/99-realsense-libusb.rules; see the README).\n"
            "Without cameras, `capture-service run` runs the mock rig of four simulated D415s."
        )
    n = len(descriptions)
    lines = [f"{n} RealSense camera{'s' if n > 1 else ''} attached (librealsense {sdk}):"]
    for d in descriptions:
        usb = f"USB {d.usb_type}" + ("  (USB 2: reduced modes)" if d.usb2 else "")
        lines.append(f"  {d.serial}  {d.name}  firmware {d.firmware}  {usb}")
        lines.append(f"    depth Z16 + infrared Y8: {_mode_summary(d.depth_ir_modes()) or 'none'}")
    return "\n".join(lines)


def description_json(d: DeviceDescription) -> dict[str, object]:
    return {
        "serial": d.serial,
        "name": d.name,
        "firmware": d.firmware,
        "usb_type": d.usb_type,
        "product_line": d.product_line,
        "modes": [
            {
                "stream": m.stream,
                "format": m.format,
                "width": m.width,
                "height": m.height,
                "fps": m.fps,
            }
            for m in d.modes
        ],
    }
