"""Extrinsic calibration of a multi-camera rig from infrared images of a ChArUco board.

Every camera's intrinsics are its factory calibration (they come with the rig's calibration
file); what is estimated is where each camera sits in the rig. The pipeline:

1. detect the board's chessboard corners in every IR image (ArUco markers identify them, then
   sub-pixel refinement on the image gradient places them);
2. solve each camera's board pose per frame (planar PnP, the better of IPPE's two solutions,
   refined by Levenberg-Marquardt);
3. relate camera pairs over the frames in which both see the board (a robust mean of
   T_a_board * T_b_board^-1), and chain them out from the reference camera for a first guess;
4. refine every camera pose and every board pose together, minimising the reprojection error
   of all corners in all cameras (bundle adjustment with the board as the known structure);
   the reference camera stays where the existing calibration puts it, so the result stays in
   the rig frame that calibration defines (floor, forward, up).

For the report each pair is also solved on its own, over just the frame sets both cameras
share: a pair whose own estimate disagrees with the joint solution points at bad frame sets
(the board moving between unsynchronised exposures, mis-detections) or at a camera whose
intrinsics are wrong.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import yaml

from capture_service.calibration import RigCalibration
from capture_service.errors import UserError
from capture_service.frames import Intrinsics

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]
# progress(stage, done, total): stage "detect" once per frame set read (total None: the frames
# are a stream), then "refine" once per iteration of the joint refinement (total: the most
# iterations it takes)
Progress = Callable[[str, int, int | None], None]

SPEC_FORM = "charuco:SXxSY:SQUARE_M:MARKER_M:DICT"
SPEC_EXAMPLE = "charuco:7x5:0.04:0.03:DICT_5X5_100"

# A board pose that explains its corners worse than this (RMS, pixels) is a mis-detection or a
# board that moved during the exposure; it is left out rather than allowed to bend the solution.
MAX_VIEW_RMS_PX = 2.0
MIN_CORNERS = 6  # fewer corners than this give a pose too uncertain to be worth using
HUBER_PX = 1.0  # residuals beyond this count linearly in the joint refinement (outliers)


class BoardSpecError(UserError, ValueError):
    """A board SPEC text that cannot be parsed or describes no usable board."""


class CalibrationError(UserError):
    """The frames cannot calibrate the rig (a camera never sees the board, no shared views)."""


# --- the board --------------------------------------------------------------------------------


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


# --- detection and single-view poses -----------------------------------------------------------


@dataclass(frozen=True)
class BoardDetection:
    """The board's chessboard corners found in one image."""

    ids: I32  # (N,) corner ids (rows of `BoardSpec.corner_points`)
    corners: F64  # (N, 2) pixel coordinates (OpenCV's: pixel centres at integers)
    markers: int  # ArUco markers found


def _camera_model(intrinsics: Intrinsics) -> tuple[F64, F64]:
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
        K, dist = _camera_model(intrinsics)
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
    K, dist = _camera_model(intrinsics)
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
    return _pose(R, np.asarray(tvec, np.float64).reshape(3)), rms


# --- rigid-transform helpers --------------------------------------------------------------------


def _pose(R: F64, t: F64) -> F64:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _inverse(T: F64) -> F64:
    R, t = T[:3, :3], T[:3, 3]
    return _pose(R.T, -R.T @ t)


def _nearest_rotation(M: F64) -> F64:
    """The rotation nearest to `M` (Frobenius norm): orthonormal to rounding error."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    return np.asarray(U @ D @ Vt, np.float64)


def _orthonormal(T: F64) -> F64:
    return _pose(_nearest_rotation(T[:3, :3]), T[:3, 3])


def _angle_deg(R: F64) -> float:
    """The rotation angle of R, in degrees (accurate for small angles too)."""
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(R))
    return math.degrees(float(np.linalg.norm(rvec)))


def _difference(A: F64, B: F64) -> tuple[float, float]:
    """How far pose B is from pose A: (rotation degrees, translation millimetres)."""
    return _angle_deg(A[:3, :3].T @ B[:3, :3]), 1000.0 * float(np.linalg.norm(A[:3, 3] - B[:3, 3]))


def _mean_pose(poses: list[F64]) -> F64:
    """A robust mean of rigid transforms: the chordal mean, again over the estimates within
    three times the median distance of it (one bad frame should not pull it)."""
    Ts = np.asarray(poses)

    def mean(sel: npt.NDArray[np.bool_]) -> F64:
        return _pose(_nearest_rotation(Ts[sel, :3, :3].sum(axis=0)), Ts[sel, :3, 3].mean(axis=0))

    keep = np.ones(len(Ts), bool)
    first = mean(keep)
    if len(Ts) >= 4:
        # a rotation difference of 1 degree weighs like 10 mm at these ranges
        dev = np.array([rot + trans / 10.0 for rot, trans in (_difference(first, T) for T in Ts)])
        keep = dev <= max(3.0 * float(np.median(dev)), 1e-9)
        return mean(keep)
    return first


def _skew(v: F64) -> F64:
    """Cross-product matrices of vectors `(..., 3)`: skew(a) @ b = a x b."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _apply_increment(T: F64, delta: F64) -> F64:
    """exp(delta) * T for a left increment delta = (rotation vector, translation)."""
    dR, _ = cv2.Rodrigues(np.ascontiguousarray(delta[:3]))
    return _pose(dR @ T[:3, :3], dR @ T[:3, 3] + delta[3:])


# --- the joint refinement ------------------------------------------------------------------------


@dataclass
class _View:
    """One camera's sight of the board in one frame set."""

    frame: int
    camera: str
    ids: I32
    uv: F64  # (N, 2) detected corners
    K: F64
    dist: F64
    T_camera_board: F64  # from this view alone


def _huber(e: F64) -> tuple[F64, float]:
    """IRLS weights for residual norms `e` and the Huber cost (k = HUBER_PX)."""
    k = HUBER_PX
    w = np.where(e <= k, 1.0, k / np.maximum(e, 1e-300))
    cost = float(np.sum(np.where(e <= k, 0.5 * e * e, k * (e - 0.5 * k))))
    return w, cost


def _project(view: _View, X: F64, T_cam_ref: F64, T_ref_board: F64) -> tuple[F64, F64]:
    """Predicted corners `(N, 2)` and d(pixel)/d(point in camera frame) `(N, 2, 3)`."""
    T = T_cam_ref @ T_ref_board
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))
    uv, jac = cv2.projectPoints(X, rvec, np.ascontiguousarray(T[:3, 3]), view.K, view.dist)
    # the derivative by the translation is the derivative by the camera-frame point
    return (
        np.asarray(uv, np.float64).reshape(-1, 2),
        np.asarray(jac[:, 3:6], np.float64).reshape(-1, 2, 3),
    )


def _cost(
    views: list[_View], X: F64, T_cam_ref: dict[str, F64], T_ref_board: dict[int, F64]
) -> float:
    total = 0.0
    for v in views:
        uv, _ = _project(v, X[v.ids], T_cam_ref[v.camera], T_ref_board[v.frame])
        total += _huber(np.linalg.norm(uv - v.uv, axis=1))[1]
    return total


def _refine(
    views: list[_View],
    X: F64,
    reference: str,
    T_cam_ref: dict[str, F64],
    T_ref_board: dict[int, F64],
    progress: Progress | None,
    max_iterations: int = 60,
) -> tuple[dict[str, F64], dict[int, F64], int]:
    """Bundle adjustment of the camera poses (T_camera_reference; the reference's is the
    identity and stays so) and the board poses (T_reference_board per frame set) over all
    views: Levenberg-Marquardt on Huber-weighted reprojection errors, with left increments
    exp(delta) * T (no singular rotation parameters), solved by eliminating the board poses
    (the Schur complement), so that the cost grows with the number of frame sets, not with
    its cube."""
    cams = [c for c in T_cam_ref if c != reference]
    cam_index = {c: i for i, c in enumerate(cams)}
    frames = sorted(T_ref_board)
    nc = len(cams)
    lam = 1e-3
    cost = _cost(views, X, T_cam_ref, T_ref_board)
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        if progress is not None:
            progress("refine", iterations, max_iterations)
        H_cc = np.zeros((6 * nc, 6 * nc))
        g_c = np.zeros(6 * nc)
        H_ff = {f: np.zeros((6, 6)) for f in frames}
        g_f = {f: np.zeros(6) for f in frames}
        H_cf: dict[tuple[int, int], F64] = {}
        for v in views:
            Xv = X[v.ids]
            Tc, Tf = T_cam_ref[v.camera], T_ref_board[v.frame]
            uv, J_P = _project(v, Xv, Tc, Tf)
            r = uv - v.uv  # (N, 2)
            w, _ = _huber(np.linalg.norm(r, axis=1))
            Y = Xv @ Tf[:3, :3].T + Tf[:3, 3]  # corners in the reference frame
            # the board's increment moves Y by w x Y + v, seen through the camera's rotation
            dP_df = np.concatenate(
                [-Tc[:3, :3] @ _skew(Y), np.broadcast_to(Tc[:3, :3], (len(Y), 3, 3))], axis=2
            )
            J_f = J_P @ dP_df  # (N, 2, 6)
            H_ff[v.frame] += np.einsum("n,nki,nkj->ij", w, J_f, J_f)
            g_f[v.frame] += np.einsum("n,nki,nk->i", w, J_f, r)
            if v.camera == reference:
                continue
            P = Y @ Tc[:3, :3].T + Tc[:3, 3]
            dP_dc = np.concatenate([-_skew(P), np.broadcast_to(np.eye(3), (len(P), 3, 3))], axis=2)
            J_c = J_P @ dP_dc
            i = cam_index[v.camera]
            sl = slice(6 * i, 6 * i + 6)
            H_cc[sl, sl] += np.einsum("n,nki,nkj->ij", w, J_c, J_c)
            g_c[sl] += np.einsum("n,nki,nk->i", w, J_c, r)
            H_cf[(i, v.frame)] = H_cf.get((i, v.frame), 0.0) + np.einsum(
                "n,nki,nkj->ij", w, J_c, J_f
            )
        by_frame: dict[int, list[int]] = {f: [] for f in frames}
        for i, f in H_cf:
            by_frame[f].append(i)
        while True:
            # Marquardt's damping, scaled per parameter; the Schur complement over frames
            S = H_cc + lam * np.diag(np.diag(H_cc)) + 1e-12 * np.eye(6 * nc)
            rhs = -g_c.copy()
            D_inv = {}
            for f in frames:
                D = H_ff[f] + lam * np.diag(np.diag(H_ff[f])) + 1e-12 * np.eye(6)
                D_inv[f] = np.linalg.inv(D)
                for i in by_frame[f]:
                    B_i = H_cf[(i, f)]
                    rhs[6 * i : 6 * i + 6] += B_i @ D_inv[f] @ g_f[f]
                    for j in by_frame[f]:
                        S[6 * i : 6 * i + 6, 6 * j : 6 * j + 6] -= B_i @ D_inv[f] @ H_cf[(j, f)].T
            delta_c = np.asarray(np.linalg.solve(S, rhs) if nc else np.zeros(0), np.float64)
            new_cam = dict(T_cam_ref)
            for c, i in cam_index.items():
                new_cam[c] = _apply_increment(T_cam_ref[c], delta_c[6 * i : 6 * i + 6])
            new_board = {}
            step = float(np.max(np.abs(delta_c))) if nc else 0.0
            for f in frames:
                b = -g_f[f]
                for i in by_frame[f]:
                    b = b - H_cf[(i, f)].T @ delta_c[6 * i : 6 * i + 6]
                delta_f = D_inv[f] @ b
                step = max(step, float(np.max(np.abs(delta_f))))
                new_board[f] = _apply_increment(T_ref_board[f], delta_f)
            new_cost = _cost(views, X, new_cam, new_board)
            if new_cost <= cost:
                converged = cost - new_cost <= 1e-12 * max(cost, 1e-30) or step < 1e-12
                T_cam_ref, T_ref_board, cost = new_cam, new_board, new_cost
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
            if lam > 1e8:  # no step lowers the cost any more: a minimum
                converged = True
                break
        if converged:
            break
    return T_cam_ref, T_ref_board, iterations


# --- the result ----------------------------------------------------------------------------------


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


# --- the whole calibration -----------------------------------------------------------------------


def calibrate_rig(
    frames: Iterable[Mapping[str, npt.NDArray[np.uint8]]],
    board: BoardSpec,
    calibration: RigCalibration,
    reference: str | None = None,
    progress: Progress | None = None,
) -> CalibrationResult:
    """Calibrate the rig's camera poses from frame sets of IR images of `board`.

    Each frame set maps camera names to 8-bit IR images taken at the same moment (a
    synchronised set: the board must not move between its images). Intrinsics come from
    `calibration` (scaled to each image's size); `reference` (default: the calibration's first
    camera that is in the frames) keeps its pose from `calibration`, which fixes the rig
    frame. Raises CalibrationError when a camera never sees the board or the cameras' shared
    views do not connect them all."""
    X = board.corner_points()
    views: list[_View] = []
    seen: dict[str, int] = {}  # images per camera
    found: dict[str, int] = {}  # images in which the board was found
    rejected: dict[str, int] = {}
    models: dict[tuple[str, int, int], tuple[Intrinsics, F64, F64]] = {}
    n_sets = 0
    for index, frame_set in enumerate(frames):
        n_sets += 1
        for name, image in frame_set.items():
            gray = _gray(name, image)
            h, w = gray.shape
            if (name, w, h) not in models:
                intr = calibration.camera(name).intrinsics
                if (intr.width, intr.height) != (w, h):
                    intr = intr.scaled(w, h)
                models[(name, w, h)] = (intr, *_camera_model(intr))
            intr, K, dist = models[(name, w, h)]
            seen[name] = seen.get(name, 0) + 1
            found.setdefault(name, 0)
            rejected.setdefault(name, 0)
            detection = detect_board(gray, board, intr)
            if detection is None:
                continue
            found[name] += 1
            pose = estimate_board_pose(detection, board, intr)
            if pose is None or pose[1] > MAX_VIEW_RMS_PX:
                rejected[name] += 1
                continue
            views.append(_View(index, name, detection.ids, detection.corners, K, dist, pose[0]))
        if progress is not None:
            progress("detect", index + 1, None)
    if n_sets == 0:
        raise CalibrationError("no frame sets to calibrate from")
    cameras = [c for c in calibration.cameras if c in seen] + [
        c for c in seen if c not in calibration.cameras
    ]
    never = [c for c in cameras if not any(v.camera == c for v in views)]
    if never:
        detail = "; ".join(
            f"{c}: board found in {found[c]} of {seen[c]} images"
            + (f", {rejected[c]} left out (too few corners or a poor fit)" if rejected[c] else "")
            for c in never
        )
        raise CalibrationError(
            f"{', '.join(never)} never saw board {board.to_text()} well enough to use ({detail}). "
            "Check the SPEC matches the printed board (squares, sizes, dictionary), that the "
            "board is in that camera's view and large enough (a marker bit of at least 3 px), "
            "and that the IR emitter is off"
        )
    if reference is None:
        reference = cameras[0]
    elif reference not in cameras:
        raise CalibrationError(
            f"reference camera {reference!r} is not in the frames (they have: {', '.join(cameras)})"
        )

    # frame sets with the board in two or more cameras: the only ones that relate cameras
    by_frame: dict[int, list[_View]] = {}
    for v in views:
        by_frame.setdefault(v.frame, []).append(v)
    shared = {f: vs for f, vs in by_frame.items() if len(vs) >= 2}
    if not shared:
        raise CalibrationError(
            f"no frame set has board {board.to_text()} in two cameras at once, so nothing "
            "relates the cameras' poses: hold the board where neighbouring cameras both see it"
        )
    pair_frames: dict[tuple[str, str], list[F64]] = {}
    order = {c: i for i, c in enumerate(cameras)}
    for vs in shared.values():
        for va in vs:
            for vb in vs:
                if order[va.camera] < order[vb.camera]:
                    # T_a_b = T_a_board * T_board_b
                    T_ab = va.T_camera_board @ _inverse(vb.T_camera_board)
                    pair_frames.setdefault((va.camera, vb.camera), []).append(T_ab)
    pair_pose = {pair: _mean_pose(Ts) for pair, Ts in pair_frames.items()}

    # a first guess: chain pairwise poses out from the reference, over the pairs with the most
    # shared frame sets first (a maximum spanning tree)
    T_cam_ref: dict[str, F64] = {reference: np.eye(4)}
    while len(T_cam_ref) < len(cameras):
        best: tuple[int, str, F64] | None = None
        for (a, b), Ts in pair_frames.items():
            if (a in T_cam_ref) == (b in T_cam_ref):
                continue
            if best is None or len(Ts) > best[0]:
                T_ab = pair_pose[(a, b)]
                if a in T_cam_ref:  # T_b_ref = T_b_a * T_a_ref
                    best = (len(Ts), b, _inverse(T_ab) @ T_cam_ref[a])
                else:
                    best = (len(Ts), a, T_ab @ T_cam_ref[b])
        if best is None:
            apart = [c for c in cameras if c not in T_cam_ref]
            raise CalibrationError(
                f"{', '.join(apart)} never saw the board in a frame set together with "
                f"{', '.join(T_cam_ref)}, so their poses cannot be related to {reference}'s: "
                "hold the board where cameras of both groups see it at once"
            )
        T_cam_ref[best[1]] = best[2]
    used = [v for vs in shared.values() for v in vs]
    T_ref_board = {
        f: _mean_pose([_inverse(T_cam_ref[v.camera]) @ v.T_camera_board for v in vs])
        for f, vs in shared.items()
    }
    T_cam_ref, T_ref_board, iterations = _refine(
        used, X, reference, T_cam_ref, T_ref_board, progress
    )

    T_rig_ref = _orthonormal(calibration.camera(reference).T_rig_camera)
    T_rig_camera = {c: _orthonormal(T_rig_ref @ _inverse(T_cam_ref[c])) for c in cameras}
    errors: dict[str, list[F64]] = {c: [] for c in cameras}
    for v in used:
        uv, _ = _project(v, X[v.ids], T_cam_ref[v.camera], T_ref_board[v.frame])
        errors[v.camera].append(np.linalg.norm(uv - v.uv, axis=1))
    err = {c: np.concatenate(e) for c, e in errors.items()}
    pairs = []
    for (a, b), Ts in pair_frames.items():
        joint = T_cam_ref[a] @ _inverse(T_cam_ref[b])
        rot, trans = _difference(joint, _pair_pose(shared, X, a, b, pair_pose[(a, b)]))
        pairs.append(PairConsistency(a, b, len(Ts), rot, trans))
    moved = {}
    for c in cameras:
        old = calibration.cameras[c].T_rig_camera if c in calibration.cameras else None
        moved[c] = (0.0, 0.0) if old is None else _difference(_orthonormal(old), T_rig_camera[c])
    return CalibrationResult(
        rig=calibration.rig,
        board=board,
        reference=reference,
        T_rig_camera=T_rig_camera,
        rms_px={c: float(np.sqrt(np.mean(e**2))) for c, e in err.items()},
        max_px={c: float(e.max()) for c, e in err.items()},
        frames_used={c: sum(1 for v in used if v.camera == c) for c in cameras},
        corners_used={c: len(e) for c, e in err.items()},
        views_rejected=rejected,
        pairs=tuple(sorted(pairs, key=lambda p: (order[p.a], order[p.b]))),
        frame_sets=n_sets,
        frame_sets_used=len(shared),
        moved=moved,
        iterations=iterations,
    )


def _pair_pose(shared: dict[int, list[_View]], X: F64, a: str, b: str, guess: F64) -> F64:
    """T_a_b from the frame sets in which both a and b see the board, refined over just those
    views as the joint solution is over all: the pair's own estimate, for the consistency
    check (a mean of per-frame poses would be several times noisier than what it checks)."""
    views = []
    T_a_board = {}
    for f, vs in shared.items():
        va = next((v for v in vs if v.camera == a), None)
        vb = next((v for v in vs if v.camera == b), None)
        if va is not None and vb is not None:
            views += [va, vb]
            T_a_board[f] = va.T_camera_board
    T_cam_ref, _, _ = _refine(views, X, a, {a: np.eye(4), b: _inverse(guess)}, T_a_board, None)
    return _inverse(T_cam_ref[b])


def _gray(name: str, image: npt.NDArray[Any]) -> npt.NDArray[np.uint8]:
    """The image as a 2D uint8 array; a clear error for anything else."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise CalibrationError(
            f"{name}: expected an 8-bit IR image (H, W) uint8, got {img.dtype} {img.shape}"
        )
    return img
