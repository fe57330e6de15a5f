"""The paper's `device_repository.json`: each D415's depth intrinsics, by device name.

This is the one place that reads the file (`MultiViewDataset` reading an export, `export-ddd`
extending one, `evaluate --real` finding a real frame's intrinsics) and the one place that
converts its matrices, so everything here agrees with Sterzentsenko et al.'s loader
(VCL3D/DeepDepthDenoising, `importers/intrinsics.py`): it takes each device's first "Depth
Intrinsics" entry, the camera matrix of the D415's 1280x720 mode (row-major), and divides fx,
fy, cx and cy by its decimation scale. Plain division, no half-pixel shift: at 640x360 cx is
half the 1280x720 value, a quarter pixel from `Intrinsics.scaled`'s pixel-centre convention,
(cx + 0.5) / 2 - 0.5. A network trained with the paper's code saw the loader's values, and an
export read back here gets exactly the intrinsics it was written from.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from capture_service.errors import UserError
from capture_service.frames import Intrinsics

__all__ = [
    "FILENAME",
    "KEY",
    "RESOLUTION",
    "RepositoryError",
    "parse_repository",
    "read_repository",
    "repository_intrinsics",
    "repository_matrix",
]

FILENAME = "device_repository.json"
# the mode of the loader's matrices, and their key in each device's "Depth Intrinsics" list
RESOLUTION = (1280, 720)
KEY = "1280x720"


class RepositoryError(UserError):
    """A file that is not a device repository the paper's loader could read."""


def parse_repository(doc: str | list[Any], source: str | Path = FILENAME) -> dict[str, list[float]]:
    """The 1280x720 depth matrix (9 numbers, row-major) of every device, by name, as the loader
    reads them from `doc` (the JSON text, or the list it holds); `source` names it in errors."""
    try:
        entries = json.loads(doc) if isinstance(doc, str) else doc
    except ValueError as exc:
        raise RepositoryError(f"{source}: cannot be read as JSON ({exc})") from None
    out: dict[str, list[float]] = {}
    try:
        if not isinstance(entries, list):
            raise TypeError("not a list")
        for entry in entries:
            matrix = [float(v) for v in entry["Depth Intrinsics"][0][KEY]]
            if len(matrix) != 9:
                raise ValueError(f"device {entry['Device']}: {len(matrix)} numbers, not 9")
            out[str(entry["Device"])] = matrix
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise RepositoryError(
            f'{source}: not a device repository (a list of objects with "Device" and '
            f'"Depth Intrinsics": [{{"{KEY}": [9 numbers]}}]; {exc})'
        ) from None
    return out


def read_repository(path: Path) -> dict[str, list[float]]:
    """`parse_repository` of the file at `path`."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, ValueError) as exc:
        raise RepositoryError(f"{path}: cannot be read as JSON ({exc})") from None
    return parse_repository(text, path)


def repository_intrinsics(
    repository: Mapping[str, Sequence[float]], device: str, width: int, height: int
) -> Intrinsics:
    """A device's intrinsics for `width` x `height` images, as the loader computes them: the
    1280x720 matrix's fx, cx divided by 1280 / width and fy, cy by 720 / height.

    For 16:9 images that is the loader's one decimation scale. Other sizes are scaled per axis,
    the inverse of `repository_matrix` (what `export-ddd` writes for them); a D415's own 4:3
    modes see a cropped field of view, which the 1280x720 matrix does not describe. Raises
    KeyError for a device the repository does not list.
    """
    if device not in repository:
        raise KeyError(f"device {device!r} is not in the repository")
    m = repository[device]
    sx, sy = width / RESOLUTION[0], height / RESOLUTION[1]
    return Intrinsics(
        width=width, height=height, fx=m[0] * sx, fy=m[4] * sy, cx=m[2] * sx, cy=m[5] * sy
    )


def repository_matrix(intrinsics: Intrinsics) -> list[float]:
    """The 1280x720 matrix (row-major) that the loader turns back into `intrinsics`: the image's
    own values multiplied by 1280 / width and 720 / height (the inverse of
    `repository_intrinsics`)."""
    sx = RESOLUTION[0] / intrinsics.width
    sy = RESOLUTION[1] / intrinsics.height
    return [
        intrinsics.fx * sx, 0.0, intrinsics.cx * sx,
        0.0, intrinsics.fy * sy, intrinsics.cy * sy,
        0.0, 0.0, 1.0,
    ]  # fmt: skip
