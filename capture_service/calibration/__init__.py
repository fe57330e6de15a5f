"""Rig calibration files: per-camera factory intrinsics and camera-to-rig poses."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import numpy.typing as npt
import yaml

from capture_service.errors import ConfigError
from capture_service.frames import Intrinsics

BUILTIN_RIG = "h_frame_4x_d415.yaml"


@dataclass(frozen=True)
class CameraCalibration:
    name: str
    intrinsics: Intrinsics  # at the resolution the file states
    T_rig_camera: npt.NDArray[np.float64]  # (4, 4)
    firmware: str = "mock"


@dataclass(frozen=True)
class RigCalibration:
    source: str
    rig: str
    cameras: dict[str, CameraCalibration]

    def camera(self, name: str) -> CameraCalibration:
        try:
            return self.cameras[name]
        except KeyError:
            known = ", ".join(self.cameras) or "none"
            raise ConfigError(
                f"{self.source}: no calibration for camera {name!r} (it has: {known}); "
                "add it to the calibration file or rename the camera in the config"
            ) from None


def builtin_calibration_text() -> str:
    """The built-in rig's calibration file, as stored beside a recording."""
    return resources.files(__package__).joinpath(BUILTIN_RIG).read_text(encoding="utf-8")


def load_rig_calibration(path: Path | None = None) -> RigCalibration:
    """Load a rig calibration YAML; the built-in H-frame rig when `path` is None."""
    if path is None:
        ref = resources.files(__package__).joinpath(BUILTIN_RIG)
        text, source = ref.read_text(encoding="utf-8"), f"<built-in {BUILTIN_RIG}>"
    else:
        try:
            text, source = Path(path).read_text(encoding="utf-8"), str(path)
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read calibration file ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
        cams = {}
        for name, entry in data["cameras"].items():
            k = entry["intrinsics"]
            T = np.asarray(entry["T_rig_camera"], dtype=np.float64)
            if T.shape != (4, 4):
                raise ValueError(f"camera {name}: T_rig_camera must be 4x4, got {T.shape}")
            R = T[:3, :3]
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
                raise ValueError(f"camera {name}: T_rig_camera's rotation is not orthonormal")
            intr = Intrinsics(
                width=int(k["width"]),
                height=int(k["height"]),
                fx=float(k["fx"]),
                fy=float(k["fy"]),
                cx=float(k["cx"]),
                cy=float(k["cy"]),
            )
            cams[str(name)] = CameraCalibration(
                str(name), intr, T, str(entry.get("firmware", "mock"))
            )
        return RigCalibration(source, str(data.get("rig", "rig")), cams)
    except (KeyError, TypeError, ValueError, AttributeError, yaml.YAMLError) as exc:
        raise ConfigError(f"{source}: invalid rig calibration: {exc}") from None
