"""The ChArUco board: its SPEC text, its geometry and OpenCV's board object."""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from capture_service.errors import UserError

__all__ = [
    "SPEC_EXAMPLE",
    "SPEC_FORM",
    "BoardSpec",
    "BoardSpecError",
    "CalibrationError",
]

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]

SPEC_FORM = "charuco:SXxSY:SQUARE_M:MARKER_M:DICT"
SPEC_EXAMPLE = "charuco:7x5:0.04:0.03:DICT_5X5_100"


class BoardSpecError(UserError, ValueError):
    """A board SPEC text that cannot be parsed or describes no usable board."""


class CalibrationError(UserError):
    """The frames cannot calibrate the rig (a camera never sees the board, no shared views)."""


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: `squares_x` x `squares_y` chessboard squares of side `square_m`, with an
    ArUco marker of side `marker_m` from `dictionary` in every white square.

    The layout is OpenCV's (4.6 and later): the board frame's origin is the pattern's top-left
    corner, x along the `squares_x` squares, y down the `squares_y` squares, z into the board;
    the top-left square is black.
    """

    squares_x: int
    squares_y: int
    square_m: float
    marker_m: float
    dictionary: str

    def __post_init__(self) -> None:
        problems = []
        if self.squares_x < 3 or self.squares_y < 3:
            problems.append("it needs at least 3x3 squares")
        if not (math.isfinite(self.square_m) and self.square_m > 0):
            problems.append("the square side must be a positive length in metres")
        if not (math.isfinite(self.marker_m) and 0 < self.marker_m < self.square_m):
            problems.append("the marker side must be positive and smaller than the square side")
        if self.dictionary not in _dictionaries():
            problems.append(
                f"unknown dictionary {self.dictionary!r} (one of {', '.join(_dictionaries())})"
            )
        elif self.marker_count > _dictionary_size(self.dictionary):
            problems.append(
                f"{self.squares_x}x{self.squares_y} squares need {self.marker_count} markers "
                f"but {self.dictionary} has {_dictionary_size(self.dictionary)}"
            )
        if problems:
            raise BoardSpecError(
                f"board {self.to_text()!r}: {'; '.join(problems)} "
                f"(expected {SPEC_FORM}, e.g. {SPEC_EXAMPLE})"
            )

    @classmethod
    def parse(cls, text: str) -> BoardSpec:
        """Parse `charuco:SXxSY:SQUARE_M:MARKER_M:DICT`, e.g. `charuco:7x5:0.04:0.03:DICT_5X5_100`
        (lengths in metres)."""
        match = re.fullmatch(
            r"\s*charuco:(\d+)[xX](\d+):([^:]+):([^:]+):([A-Za-z0-9_]+)\s*", str(text)
        )
        if match is None:
            raise BoardSpecError(
                f"bad board spec {text!r}: expected {SPEC_FORM} (SX by SY squares, the square "
                f"and marker sides in metres, an OpenCV ArUco dictionary), e.g. {SPEC_EXAMPLE}"
            )
        sx, sy, square, marker, dictionary = match.groups()
        try:
            square_m, marker_m = float(square), float(marker)
        except ValueError:
            raise BoardSpecError(
                f"bad board spec {text!r}: square and marker sides must be numbers in metres "
                f"(expected {SPEC_FORM}, e.g. {SPEC_EXAMPLE})"
            ) from None
        return cls(int(sx), int(sy), square_m, marker_m, dictionary.upper())

    def to_text(self) -> str:
        """The SPEC text `parse` reads back to an equal board."""
        return (
            f"charuco:{self.squares_x}x{self.squares_y}:{float(self.square_m)!r}:"
            f"{float(self.marker_m)!r}:{self.dictionary}"
        )

    def __str__(self) -> str:
        return self.to_text()

    @property
    def marker_count(self) -> int:
        """Markers on the board: one per white square."""
        return self.squares_x * self.squares_y // 2

    @property
    def width_m(self) -> float:
        """The pattern's width (without a margin)."""
        return self.squares_x * self.square_m

    @property
    def height_m(self) -> float:
        return self.squares_y * self.square_m

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        """OpenCV's board object (cached: building one is not free)."""
        return _cv_board(self)

    def corner_points(self) -> F64:
        """The inner chessboard corners `(N, 3)` in the board frame (metres), by corner id."""
        return np.asarray(self.cv_board().getChessboardCorners(), np.float64).reshape(-1, 3)

    def image(self, px_per_m: float, margin_m: float | None = None) -> npt.NDArray[np.uint8]:
        """The board as an 8-bit image to print, `px_per_m` pixels per metre (300 dpi is
        300 / 0.0254), with a white margin (default: half a square) that marker detection needs
        around the outer squares.

        A square is `round(square_m * px_per_m)` pixels, so the print's squares are off by up
        to half a pixel; and printers scale. Print at 100 %, measure a square (over the whole
        row, for precision) and give the measured side in the SPEC: the calibration's scale,
        so every camera's distance, is the SPEC's square side."""
        if not (px_per_m > 0 and math.isfinite(px_per_m)):
            raise ValueError(f"px_per_m must be a positive number, got {px_per_m}")
        margin = 0.5 * self.square_m if margin_m is None else margin_m
        square_px = max(1, round(self.square_m * px_per_m))
        margin_px = max(0, round(margin * px_per_m))
        size = (
            self.squares_x * square_px + 2 * margin_px,
            self.squares_y * square_px + 2 * margin_px,
        )
        img = self.cv_board().generateImage(size, marginSize=margin_px, borderBits=1)
        return np.asarray(img, np.uint8)


@functools.cache
def _dictionaries() -> dict[str, int]:
    return {
        name: int(getattr(cv2.aruco, name))
        for name in dir(cv2.aruco)
        if name.startswith("DICT_") and name.upper() == name
    }


@functools.cache
def _dictionary_size(name: str) -> int:
    dictionary = cv2.aruco.getPredefinedDictionary(_dictionaries()[name])
    return int(dictionary.bytesList.shape[0])


@functools.cache
def _cv_board(spec: BoardSpec) -> cv2.aruco.CharucoBoard:
    dictionary = cv2.aruco.getPredefinedDictionary(_dictionaries()[spec.dictionary])
    return cv2.aruco.CharucoBoard(
        (spec.squares_x, spec.squares_y), spec.square_m, spec.marker_m, dictionary
    )
