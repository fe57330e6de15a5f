"""The data that flows through the pipeline: camera descriptions, frames and synchronised sets."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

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
            "connected": connected,
        }


@dataclass
class Frame:
    """One depth + infrared capture of one camera, pixel-aligned (IR is the left imager)."""

    camera: str
    serial: str
    depth: npt.NDArray[np.uint16]  # (H, W) in units of depth_scale metres, 0 = invalid
    ir: npt.NDArray[np.uint8]  # (H, W)
    depth_scale: float
    frame_number: int  # device frame counter; restarts when the device restarts
    t_device_ns: int  # sensor timestamp, in the camera's own clock
    t_global_ns: int  # the sensor timestamp mapped to the host clock (librealsense "global time")
    t_host_ns: int  # host wall-clock time at which the frame reached us
    intrinsics: Intrinsics
    truth: npt.NDArray[np.uint16] | None = None  # (H, W) clean depth, mock rig only
    # replay: the id of the set the frame was recorded in, which the replayed set keeps
    recorded_set: int | None = None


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
    """Raise ValueError unless `depth` is a (H, W) uint16 depth image (what denoisers take)."""
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise ValueError(f"depth must be a (H, W) uint16 image, got {depth.dtype} {depth.shape}")
