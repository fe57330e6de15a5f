"""Finding the board in one IR image, and the board's pose from that image alone."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from capture_service.calibration.board import BoardSpec, CalibrationError
from capture_service.calibration.se3 import from_rt
from capture_service.frames import Intrinsics

__all__ = [
    "MAX_VIEW_RMS_PX",
    "MIN_CORNERS",
    "BoardDetection",
    "camera_model",
    "detect_board",
    "estimate_board_pose",
]

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]

# A board pose that explains its corners worse than this (RMS, pixels) is a mis-detection or a
# board that moved during the exposure; it is left out rather than allowed to bend the solution.
MAX_VIEW_RMS_PX = 2.0
MIN_CORNERS = 6  # fewer corners than this give a pose too uncertain to be worth using


@dataclass(frozen=True)
class BoardDetection:
    """The board's chessboard corners found in one image."""

    ids: I32  # (N,) corner ids (rows of `BoardSpec.corner_points`)
    corners: F64  # (N, 2) pixel coordinates (OpenCV's: pixel centres at integers)
    markers: int  # ArUco markers found


def camera_model(intrinsics: Intrinsics) -> tuple[F64, F64]:
    """OpenCV's camera matrix and distortion coefficients for librealsense intrinsics."""
    coeffs = np.asarray(intrinsics.coeffs, np.float64)
    # librealsense's Brown-Conrady coefficients are OpenCV's (k1, k2, p1, p2, k3); the D415's
    # depth and IR streams report zeros, so other models only matter when they are not zero
    if intrinsics.model not in ("brown_conrady", "none") and np.any(coeffs != 0):
        raise CalibrationError(
            f"distortion model {intrinsics.model!r} is not supported (brown_conrady or none)"
        )
    return intrinsics.matrix(), coeffs


def detect_board(
    image: npt.NDArray[np.uint8], board: BoardSpec, intrinsics: Intrinsics | None = None
) -> BoardDetection | None:
    """Find the board's corners in an 8-bit IR image; None when it is not there.

    OpenCV's detector finds the markers (outlines refined on their contours) and from them
    the chessboard corners; with the camera's intrinsics it predicts the corners from the
    markers' pose, which copes better with perspective. Each corner is then refined again
    with cornerSubPix in a window that stays within the white gap between the corner and the
    markers beside it: the detector's own refinement lets those marker edges in and pulls
    corners towards the board's centre (0.035 px at 640x360 on the mock rig, which shrinks
    the board and moves every camera about 1 mm in depth); in the narrow window the pull is
    gone, for a little more noise, which averages out over frames and corners, bias does not.
    """
    gray = np.ascontiguousarray(image)
    markers_params = cv2.aruco.DetectorParameters()
    markers_params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    charuco_params = cv2.aruco.CharucoParameters()
    charuco_params.tryRefineMarkers = True  # find markers the first pass missed, by the board
    if intrinsics is not None:
        K, dist = camera_model(intrinsics)
        charuco_params.cameraMatrix = K
        charuco_params.distCoeffs = dist
    detector = cv2.aruco.CharucoDetector(board.cv_board(), charuco_params, markers_params)
    corners, ids, _, marker_ids = detector.detectBoard(gray)
    if ids is None or len(ids) == 0:
        return None
    ids = np.asarray(ids, np.int32).reshape(-1)
    found = np.asarray(corners, np.float32).reshape(-1, 1, 2)
    square_px = _square_size_px(ids, found.reshape(-1, 2), board)
    if square_px is not None:
        gap_px = square_px * (board.square_m - board.marker_m) / (2 * board.square_m)
        half = int(min(8, max(2, math.floor(0.6 * gap_px))))
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
        refined = cv2.cornerSubPix(gray, found.copy(), (half, half), (-1, -1), criteria)
        # a corner that runs off (half hidden, or a flat window) keeps the detector's place
        moved = np.linalg.norm((refined - found).reshape(-1, 2), axis=1)
        found = np.where((moved <= 0.5 * half)[:, None, None], refined, found)
    return BoardDetection(
        ids=ids,
        corners=np.asarray(found, np.float64).reshape(-1, 2),
        markers=0 if marker_ids is None else len(marker_ids),
    )


def _square_size_px(ids: I32, corners: npt.NDArray[np.float32], board: BoardSpec) -> float | None:
    """The median image distance between neighbouring corners: a square's side in pixels."""
    per_row = board.squares_x - 1  # corner id = row * per_row + column
    where = {int(i): n for n, i in enumerate(ids)}
    sides = []
    for i, n in where.items():
        right = i + 1 if (i + 1) % per_row else None  # not past the row's end
        for other in (right, i + per_row):  # the next corner along the row, and below
            if other is not None and other in where:
                sides.append(float(np.linalg.norm(corners[n] - corners[where[other]])))
    return float(np.median(sides)) if sides else None


def estimate_board_pose(
    detection: BoardDetection, board: BoardSpec, intrinsics: Intrinsics
) -> tuple[F64, float] | None:
    """T_camera_board `(4, 4)` and its reprojection RMS (px) from one detection; None when
    too few corners, or all on one line, fix a pose.

    IPPE gives both poses a planar target allows (they differ when the board is small or
    seen face-on); the one that explains the corners better is refined with
    Levenberg-Marquardt."""
    if len(detection.ids) < MIN_CORNERS:
        return None
    if board.cv_board().checkCharucoCornersCollinear(detection.ids.reshape(-1, 1)):
        return None
    K, dist = camera_model(intrinsics)
    obj = board.corner_points()[detection.ids]
    img = detection.corners
    n, rvecs, tvecs, errors = cv2.solvePnPGeneric(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if n == 0:
        return None
    best = int(np.argmin(np.asarray(errors).reshape(-1)))
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvecs[best].copy(), tvecs[best].copy())
    projected, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - img) ** 2, axis=1))))
    R = np.asarray(cv2.Rodrigues(rvec)[0], np.float64)
    return from_rt(R, np.asarray(tvec, np.float64).reshape(3)), rms
