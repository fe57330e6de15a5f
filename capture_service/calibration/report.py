"""A calibration's result: the camera poses, how well they explain the corners, the pairs'
agreement, the report text and the YAML it writes."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from capture_service.calibration.board import BoardSpec, CalibrationError

__all__ = [
    "CalibrationResult",
    "PairConsistency",
]

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]


@dataclass(frozen=True)
class PairConsistency:
    """How well the direct estimate of one camera pair agrees with the joint solution."""

    a: str
    b: str
    frames: int  # frame sets in which both saw the board
    rotation_deg: float
    translation_mm: float


@dataclass(frozen=True)
class CalibrationResult:
    """Camera poses in the rig frame and how well they explain the board's corners."""

    rig: str
    board: BoardSpec
    reference: str  # kept at its pose in the base calibration
    T_rig_camera: dict[str, F64]  # (4, 4) per camera
    rms_px: dict[str, float]  # reprojection RMS of the joint solution, per camera
    max_px: dict[str, float]  # its largest corner error
    frames_used: dict[str, int]  # frame sets whose view of that camera entered the solution
    corners_used: dict[str, int]
    views_rejected: dict[str, int]  # views left out: too few corners, or a bad single-view pose
    pairs: tuple[PairConsistency, ...]
    frame_sets: int  # frame sets read
    frame_sets_used: int  # those with the board in at least two cameras
    moved: dict[str, tuple[float, float]]  # (degrees, mm) from the base calibration's pose
    iterations: int

    def report(self) -> str:
        """A table per camera and per pair, and warnings on what looks wrong."""
        lines = [
            f"rig {self.rig}: {len(self.T_rig_camera)} cameras, board {self.board.to_text()}, "
            f"{self.frame_sets_used} of {self.frame_sets} frame sets used (board seen by two "
            f"or more cameras); reference {self.reference} kept at its calibrated pose",
            "",
            f"{'camera':<10} {'frames':>6} {'corners':>7} {'rms px':>7} {'max px':>7} "
            f"{'rejected':>8} {'moved deg':>9} {'moved mm':>8}",
        ]
        for name in self.T_rig_camera:
            deg, mm = self.moved[name]
            lines.append(
                f"{name:<10} {self.frames_used[name]:>6} {self.corners_used[name]:>7} "
                f"{self.rms_px[name]:>7.3f} {self.max_px[name]:>7.2f} "
                f"{self.views_rejected[name]:>8} {deg:>9.3f} {mm:>8.1f}"
            )
        lines += ["", f"{'pair':<21} {'frames':>6} {'rot deg':>8} {'trans mm':>8}"]
        for p in self.pairs:
            lines.append(
                f"{p.a + '-' + p.b:<21} {p.frames:>6} {p.rotation_deg:>8.3f} "
                f"{p.translation_mm:>8.2f}"
            )
        warnings = []
        for name, rms in self.rms_px.items():
            if rms > 1.0:
                warnings.append(
                    f"{name}: reprojection RMS {rms:.2f} px (expect well under 0.5 px): wrong "
                    "intrinsics, a board that is not flat, or a wrong SPEC"
                )
            if self.frames_used[name] < 5:
                warnings.append(
                    f"{name}: only {self.frames_used[name]} frame sets: move the board through "
                    "more of its view, tilted, for a well-conditioned pose"
                )
        for p in self.pairs:
            if p.rotation_deg > 0.5 or p.translation_mm > 10.0:
                warnings.append(
                    f"{p.a}-{p.b}: the pair's own estimate is {p.rotation_deg:.2f} deg, "
                    f"{p.translation_mm:.1f} mm off the joint solution: frame sets that are "
                    "not synchronised while the board moves, or mis-detections"
                )
        if warnings:
            lines += ["", *(f"warning: {w}" for w in warnings)]
        return "\n".join(lines) + "\n"

    def to_yaml(self, base_calibration_text: str) -> str:
        """A calibration file in the format of the base one, its camera poses replaced.

        Intrinsics, units, serials, firmware and any other key come from the base, as do its
        leading comments; the poses are written at full precision (repr of each float), so the
        file reads back to exactly these matrices."""
        try:
            base = yaml.safe_load(base_calibration_text)
            cameras = base["cameras"]
        except (yaml.YAMLError, TypeError, KeyError) as exc:
            raise CalibrationError(f"the base calibration cannot be read: {exc}") from None
        missing = [c for c in self.T_rig_camera if c not in cameras]
        if missing:
            raise CalibrationError(
                f"the base calibration has no camera {', '.join(missing)}: calibrate against "
                "the file the rig's config uses"
            )
        out = []
        for line in base_calibration_text.splitlines():
            if not line.startswith("#"):
                break
            if not line.startswith(_NOTE):  # an earlier calibration's note: replaced below
                out.append(line)
        rms = ", ".join(f"{c} {v:.3f}" for c, v in self.rms_px.items())
        out += [
            f"{_NOTE}T_rig_camera from {self.frame_sets_used} frame sets of ChArUco board",
            f"{_NOTE}{self.board.to_text()}, {self.reference} kept at its previous pose;",
            f"{_NOTE}reprojection RMS (px): {rms}.",
        ]
        for key, value in base.items():
            if key != "cameras":
                out.append(_dump({key: value}))
        out.append("cameras:")
        for name, entry in cameras.items():
            out.append(f"  {name}:")
            if name not in self.T_rig_camera:
                out.append("    # not calibrated here: the pose is the base file's")
            keys = list(entry)
            if name in self.T_rig_camera and "T_rig_camera" not in keys:
                keys.append("T_rig_camera")
            for key in keys:
                if key == "T_rig_camera" and name in self.T_rig_camera:
                    out.append("    T_rig_camera:")
                    for row in self.T_rig_camera[name]:
                        out.append("      - [" + ", ".join(repr(float(x)) for x in row) + "]")
                else:
                    out.extend("    " + line for line in _dump({key: entry[key]}).splitlines())
        return "\n".join(out) + "\n"


_NOTE = "# calibrate: "  # starts the comment lines to_yaml adds to a file's header


def _dump(value: Mapping[str, Any]) -> str:
    """Keys of a YAML mapping, block style with leaf collections in flow style (one line each),
    as the shipped file has them."""
    lines = []
    for key, item in value.items():
        if isinstance(item, dict | list):
            flow = yaml.safe_dump(item, default_flow_style=True, sort_keys=False, width=1000)
            lines.append(f"{key}: {flow.strip()}")
        else:
            lines.append(yaml.safe_dump({key: item}, default_flow_style=False).rstrip("\n"))
    return "\n".join(lines)
