"""Rig calibration files: per-camera factory intrinsics and camera-to-rig poses.

The files live in `calibration/` at the top of the source tree (the wheel carries them as
`capture_service/rigs`). A file is checked in full when it is loaded, and every problem is
reported with the file and line it is on: a rotation that is not one, a translation no rig
has, a camera name that cannot be a key chunk, an unknown key.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from capture_service.errors import ConfigError
from capture_service.frames import Intrinsics
from capture_service.yaml_lines import load_with_lines, where

__all__ = [
    "BUILTIN_RIG",
    "MAX_COLOR_OFFSET_M",
    "MAX_TRANSLATION_M",
    "NOMINAL_COLOR",
    "NOMINAL_COLOR_INTRINSICS",
    "NOMINAL_T_COLOR_DEPTH",
    "RIGS_DIR",
    "ROTATION_TOLERANCE",
    "CameraCalibration",
    "ColorCalibration",
    "RigCalibration",
    "builtin_calibration_text",
    "load_rig_calibration",
    "parse_rig_calibration",
]


def _rigs_dir() -> Path:
    """Inside the package when installed from a wheel, else `calibration/` at the top."""
    package = Path(__file__).resolve().parents[1]
    installed = package / "rigs"
    return installed if installed.is_dir() else package.parent / "calibration"


RIGS_DIR = _rigs_dir()
BUILTIN_RIG = RIGS_DIR / "h_frame_4x_d415.yaml"

ROTATION_TOLERANCE = 1e-6  # |R R^T - I| and |det R - 1|; write files at full precision
MAX_TRANSLATION_M = 50.0  # farther from the rig origin than any lab
MAX_COLOR_OFFSET_M = 0.1  # a D415's RGB camera is about 15 mm from its left imager
_CAMERA_NAME = re.compile(r"[A-Za-z0-9_\-]+")
_CAMERA_KEYS = {
    "unit", "factory_serial", "serial", "firmware", "intrinsics", "T_rig_camera", "color",
}  # fmt: skip
_COLOR_KEYS = {"intrinsics", "T_color_depth"}
# A D415's RGB camera when a file gives none: its nominal lens (69.4 x 42.5 degrees at
# 1920x1080, here at 1280x720) and the nominal 15 mm from the left imager, without rotation.
# Real units differ by a few pixels and tenths of a degree: the device reports its own.
NOMINAL_COLOR_INTRINSICS = Intrinsics(1280, 720, 924.6, 925.8, 639.5, 359.5)
NOMINAL_T_COLOR_DEPTH = np.array(
    [[1.0, 0.0, 0.0, 0.015], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
_INTRINSICS_KEYS = {"width", "height", "fx", "fy", "cx", "cy", "model", "coeffs"}


@dataclass(frozen=True)
class ColorCalibration:
    """A camera's RGB camera: its intrinsics and where it sits against the depth camera."""

    intrinsics: Intrinsics  # at the resolution the file states
    T_color_depth: npt.NDArray[np.float64]  # (4, 4) depth camera -> colour camera, metres
    nominal: bool = False  # the D415's nominal values: the file gave none


NOMINAL_COLOR = ColorCalibration(NOMINAL_COLOR_INTRINSICS, NOMINAL_T_COLOR_DEPTH, nominal=True)


@dataclass(frozen=True)
class CameraCalibration:
    name: str
    intrinsics: Intrinsics  # at the resolution the file states
    T_rig_camera: npt.NDArray[np.float64]  # (4, 4)
    firmware: str = "mock"
    color: ColorCalibration = NOMINAL_COLOR  # the nominal D415's when the file gives none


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
    return BUILTIN_RIG.read_text(encoding="utf-8")


def load_rig_calibration(path: Path | None = None) -> RigCalibration:
    """Load and check a rig calibration YAML; the built-in H-frame rig when `path` is None."""
    if path is None:
        path, source = BUILTIN_RIG, f"<built-in {BUILTIN_RIG.name}>"
    else:
        source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{source}: cannot read calibration file ({exc.strerror})") from None
    return parse_rig_calibration(text, source)


def parse_rig_calibration(text: str, source: str = "<calibration>") -> RigCalibration:
    """Parse a calibration file's text; a problem raises one ConfigError naming its line."""
    data, root = load_with_lines(text, source)

    def fail(loc: tuple[int | str, ...], problem: str) -> ConfigError:
        return ConfigError(f"{where(source, root, loc)}: {problem}")

    if not isinstance(data, dict):
        raise fail((), "a rig calibration is a mapping with `rig` and `cameras`")
    cams_doc = data.get("cameras")
    if not isinstance(cams_doc, dict) or not cams_doc:
        raise fail(("cameras",), "`cameras` must map each camera's name to its calibration")
    cams = {}
    for raw_name, entry in cams_doc.items():
        name = str(raw_name)
        cams[name] = _camera(name, entry, lambda loc, msg, n=raw_name: fail(("cameras", n, *loc), msg))  # fmt: skip
    return RigCalibration(source, str(data.get("rig", "rig")), cams)


def _camera(name: str, entry: Any, fail: Any) -> CameraCalibration:
    if not _CAMERA_NAME.fullmatch(name):
        raise fail((), f"camera name {name!r} may hold only letters, digits, _ and -")
    if not isinstance(entry, dict):
        raise fail((), f"camera {name}: expected a mapping with intrinsics and T_rig_camera")
    for key in entry:
        if key not in _CAMERA_KEYS:
            raise fail((key,), f"camera {name}: unknown key {key!r} (allowed: {', '.join(sorted(_CAMERA_KEYS))})")  # fmt: skip
    intr = _intrinsics(name, entry.get("intrinsics"), fail, ("intrinsics",))
    T = _pose(name, entry.get("T_rig_camera"), fail)
    color = NOMINAL_COLOR
    if "color" in entry:
        color = _color(name, entry["color"], fail)
    return CameraCalibration(name, intr, T, str(entry.get("firmware", "mock")), color)


def _color(name: str, entry: Any, fail: Any) -> ColorCalibration:
    if not isinstance(entry, dict):
        raise fail(("color",), f"camera {name}: color must be a mapping with intrinsics and T_color_depth")  # fmt: skip
    for key in entry:
        if key not in _COLOR_KEYS:
            raise fail(("color", key), f"camera {name}: unknown color key {key!r} (allowed: {', '.join(sorted(_COLOR_KEYS))})")  # fmt: skip
    intr = _intrinsics(name, entry.get("intrinsics"), fail, ("color", "intrinsics"))
    T = _pose(name, entry.get("T_color_depth"), fail, ("color", "T_color_depth"))
    if np.linalg.norm(T[:3, 3]) > MAX_COLOR_OFFSET_M:
        raise fail(("color", "T_color_depth"), f"camera {name}: T_color_depth's translation {T[:3, 3].round(4).tolist()} puts the RGB camera over {MAX_COLOR_OFFSET_M * 100:g} cm from the left imager; on a D415 it is about 15 mm (metres, depth to colour)")  # fmt: skip
    return ColorCalibration(intr, T)


def _intrinsics(name: str, k: Any, fail: Any, loc: tuple[str, ...]) -> Intrinsics:
    what = ".".join(loc)
    if not isinstance(k, dict):
        raise fail(loc, f"camera {name}: {what} must be a mapping of width, height, fx, fy, cx, cy")  # fmt: skip
    for key in k:
        if key not in _INTRINSICS_KEYS:
            raise fail((*loc, key), f"camera {name}: unknown {what} key {key!r} (allowed: {', '.join(sorted(_INTRINSICS_KEYS))})")  # fmt: skip
    values: dict[str, float] = {}
    for key in ("width", "height", "fx", "fy", "cx", "cy"):
        v = k.get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v <= 0:
            raise fail((*loc, key), f"camera {name}: {what}.{key} must be a positive number, got {v!r}")  # fmt: skip
        values[key] = float(v)
    width, height = values["width"], values["height"]
    if width != int(width) or height != int(height):
        raise fail((*loc, "width"), f"camera {name}: {what} width and height are whole pixels")  # fmt: skip
    if not (0 < values["cx"] < width and 0 < values["cy"] < height):
        raise fail((*loc, "cx"), f"camera {name}: the principal point ({values['cx']:g}, {values['cy']:g}) lies outside the {width:g}x{height:g} image")  # fmt: skip
    coeffs = k.get("coeffs", [0.0] * 5)
    if not isinstance(coeffs, list) or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in coeffs):  # fmt: skip
        raise fail((*loc, "coeffs"), f"camera {name}: {what}.coeffs must be a list of numbers")  # fmt: skip
    return Intrinsics(
        width=int(width), height=int(height), fx=values["fx"], fy=values["fy"],
        cx=values["cx"], cy=values["cy"], model=str(k.get("model", "brown_conrady")),
        coeffs=tuple(float(c) for c in coeffs),
    )  # fmt: skip


def _pose(
    name: str, rows: Any, fail: Any, loc: tuple[str, ...] = ("T_rig_camera",)
) -> npt.NDArray[np.float64]:
    key = loc[-1]
    try:
        T = np.asarray(rows, dtype=np.float64)
    except (TypeError, ValueError):
        raise fail(loc, f"camera {name}: {key} must be 4 rows of 4 numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise fail(loc, f"camera {name}: {key} must be 4 rows of 4 finite numbers, got shape {T.shape}")  # fmt: skip
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise fail(loc, f"camera {name}: {key}'s last row must be [0, 0, 0, 1]")
    R = T[:3, :3]
    error = float(np.abs(R @ R.T - np.eye(3)).max())
    if error > ROTATION_TOLERANCE or abs(np.linalg.det(R) - 1.0) > ROTATION_TOLERANCE:
        raise fail(loc, (
            f"camera {name}: {key}'s rotation is not orthonormal (|R R^T - I| = "
            f"{error:.2g}, det {np.linalg.det(R):.6f}; tolerance {ROTATION_TOLERANCE:g}); write "
            "it at full precision, as `capture-service calibrate` does"
        ))  # fmt: skip
    if np.linalg.norm(T[:3, 3]) > MAX_TRANSLATION_M:
        raise fail(loc, f"camera {name}: T_rig_camera's translation {T[:3, 3].round(3).tolist()} is over {MAX_TRANSLATION_M:g} m from the rig origin; it is in metres")  # fmt: skip
    return T
