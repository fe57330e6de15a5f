"""The data that flows through the pipeline: camera descriptions, frames and synchronised sets."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from capture_service.shapes import check_shape

__all__ = [
    "Backend",
    "CameraInfo",
    "ColorFrame",
    "ColorInfo",
    "Frame",
    "FrameSet",
    "Intrinsics",
    "IrFormat",
    "SyncRole",
    "check_z16",
]

SyncRole = Literal["master", "slave", "none"]
Backend = Literal["mock", "realsense", "realsense-playback", "replay"]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the depth stream (pixels), as librealsense reports them."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "brown_conrady"
    coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same lens at another resolution of the same field of view (e.g. 1280x720 -> 640x360)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            # pixel centres: the continuous coordinate of pixel i is i + 0.5
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            model=self.model,
            coeffs=self.coeffs,
        )

    def matrix(self) -> npt.NDArray[np.float64]:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_json(self) -> dict[str, Any]:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "model": self.model,
            "coeffs": list(self.coeffs),
        }


IrFormat = Literal["y8", "rgb8"]


@dataclass(frozen=True)
class ColorInfo:
    """The RGB camera of a D415: its own lens, its pose against the depth camera, its timing.

    `T_color_depth` maps depth-camera coordinates (the left imager's: x right, y down, z
    forward, metres) to the colour camera's. With `aligned`, the colour stream is published
    registered to depth: pixel (u, v) of a colour image is what the colour camera saw of the
    point behind depth pixel (u, v), at the depth's size; `intrinsics` and `T_color_depth`
    still describe the colour camera itself."""

    width: int
    height: int
    fps: int
    intrinsics: Intrinsics
    T_color_depth: npt.NDArray[np.float64]  # (4, 4) depth camera -> colour camera, metres
    aligned: bool = False
    # the RGB camera free-runs: it is not triggered by the rig's sync, and rolling shutter
    # reads its rows out over this long (0 when unknown)
    genlocked: bool = False
    readout_ms: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            "width": self.width,
            "height": self.height,
            "fps": self.fps,
            "format": "rgb8",
            "intrinsics": self.intrinsics.to_json(),
            "extrinsics": {"T_color_depth": [float(v) for v in self.T_color_depth.reshape(-1)]},
            "aligned_to_depth": self.aligned,
            "genlocked": self.genlocked,
            "readout_ms": self.readout_ms,
        }


@dataclass(frozen=True)
class CameraInfo:
    """Everything a consumer needs to interpret one camera's frames (the contract's `info` JSON)."""

    name: str
    serial: str
    width: int
    height: int
    fps: int
    depth_scale: float  # metres per z16 unit
    intrinsics: Intrinsics
    T_rig_camera: npt.NDArray[np.float64]  # (4, 4) camera-to-rig, metres
    sync_role: SyncRole
    firmware: str
    backend: Backend
    device_name: str = "Intel RealSense D415"
    usb_type: str = ""  # USB descriptor of the link ("3.2"), empty when not on USB
    recording: str = ""  # backend replay: the file the frames are played from
    calibration: str = ""  # the rig calibration file T_rig_camera comes from ("" when none)
    # the RGB camera, when it streams; the left imager's format (rgb8: its colour mode)
    color: ColorInfo | None = None
    ir_format: IrFormat = "y8"

    def to_json(self, connected: bool = True) -> dict[str, Any]:
        return {
            "serial": self.serial,
            "name": self.name,
            "device_name": self.device_name,
            "width": self.width,
            "height": self.height,
            "fps": self.fps,
            "depth_scale": self.depth_scale,
            "intrinsics": self.intrinsics.to_json(),
            "extrinsics": {"T_rig_camera": [float(v) for v in self.T_rig_camera.reshape(-1)]},
            "sync_role": self.sync_role,
            "firmware": self.firmware,
            "backend": self.backend,
            "usb_type": self.usb_type,
            "recording": self.recording,
            "calibration": self.calibration,
            "ir_format": self.ir_format,
            "color": self.color.to_json() if self.color is not None else None,
            "connected": connected,
        }


@dataclass
class ColorFrame:
    """One image of a camera's RGB camera, paired with the depth frame nearest in time.

    The RGB camera is not triggered by the rig's sync: its frames keep their own counter and
    timestamps, and `offset_ns` says how far from its depth frame it was taken."""

    image: npt.NDArray[np.uint8]  # (H, W, 3) RGB; the depth's (H, W) when aligned
    frame_number: int  # the RGB sensor's own frame counter
    t_device_ns: int  # start of exposure (first row), in the camera's own clock
    t_global_ns: int  # the same mapped to the host clock, as for depth
    offset_ns: int  # this frame's time minus its depth frame's (t_global_ns), signed
    aligned: bool = False  # registered to the depth image (at the depth's size)


@dataclass
class Frame:
    """One depth + infrared capture of one camera, pixel-aligned (IR is the left imager).

    `ir` is `(H, W)` y8, or `(H, W, 3)` rgb8 when the left imager runs in its colour mode;
    `color` is the RGB camera's image, when it streams."""

    camera: str
    serial: str
    depth: npt.NDArray[np.uint16]  # (H, W) in units of depth_scale metres, 0 = invalid
    ir: npt.NDArray[np.uint8]  # (H, W), or (H, W, 3) in the left imager's colour mode
    depth_scale: float
    frame_number: int  # device frame counter; restarts when the device restarts
    t_device_ns: int  # sensor timestamp, in the camera's own clock
    t_global_ns: int  # the sensor timestamp mapped to the host clock (librealsense "global time")
    t_host_ns: int  # host wall-clock time at which the frame reached us
    intrinsics: Intrinsics
    truth: npt.NDArray[np.uint16] | None = None  # (H, W) clean depth, mock rig only
    # replay: the id of the set the frame was recorded in, which the replayed set keeps
    recorded_set: int | None = None
    color: ColorFrame | None = None  # the RGB camera's image paired with this frame


@dataclass
class FrameSet:
    """Frames of several cameras taken at the same instant (within the sync tolerance)."""

    set_id: int
    t_sync_ns: int  # rig-aligned capture time of the set: the median of its frames' times
    frames: dict[str, Frame]  # by camera name
    missing: list[str] = field(default_factory=list)  # camera names absent from this set

    @property
    def complete(self) -> bool:
        return not self.missing

    @property
    def skew_ns(self) -> int:
        """Spread of the member frames' aligned capture times."""
        times = [f.t_global_ns for f in self.frames.values()]
        return max(times) - min(times) if times else 0


def check_z16(depth: npt.NDArray[Any]) -> None:
    """Raise ValueError (a ShapeError) unless `depth` is a (H, W) uint16 depth image (what
    denoisers take)."""
    check_shape("depth", depth, "H W", dtype=np.uint16)
