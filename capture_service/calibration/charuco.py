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

from collections.abc import Iterable, Mapping
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from capture_service.calibration import RigCalibration
from capture_service.calibration.board import BoardSpec, CalibrationError
from capture_service.calibration.bundle import BoardView, Progress, project, refine
from capture_service.calibration.detect import (
    MAX_VIEW_RMS_PX,
    camera_model,
    detect_board,
    estimate_board_pose,
)
from capture_service.calibration.report import CalibrationResult, PairConsistency
from capture_service.calibration.se3 import difference, inverse, mean_pose, orthonormal
from capture_service.frames import Intrinsics

__all__ = ["calibrate_rig"]

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]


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
    views: list[BoardView] = []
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
                models[(name, w, h)] = (intr, *camera_model(intr))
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
            views.append(BoardView(index, name, detection.ids, detection.corners, K, dist, pose[0]))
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
    by_frame: dict[int, list[BoardView]] = {}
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
                    T_ab = va.T_camera_board @ inverse(vb.T_camera_board)
                    pair_frames.setdefault((va.camera, vb.camera), []).append(T_ab)
    pair_pose = {pair: mean_pose(Ts) for pair, Ts in pair_frames.items()}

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
                    best = (len(Ts), b, inverse(T_ab) @ T_cam_ref[a])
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
        f: mean_pose([inverse(T_cam_ref[v.camera]) @ v.T_camera_board for v in vs])
        for f, vs in shared.items()
    }
    T_cam_ref, T_ref_board, iterations = refine(
        used, X, reference, T_cam_ref, T_ref_board, progress
    )

    T_rig_ref = orthonormal(calibration.camera(reference).T_rig_camera)
    T_rig_camera = {c: orthonormal(T_rig_ref @ inverse(T_cam_ref[c])) for c in cameras}
    errors: dict[str, list[F64]] = {c: [] for c in cameras}
    for v in used:
        uv, _ = project(v, X[v.ids], T_cam_ref[v.camera], T_ref_board[v.frame])
        errors[v.camera].append(np.linalg.norm(uv - v.uv, axis=1))
    err = {c: np.concatenate(e) for c, e in errors.items()}
    pairs = []
    for (a, b), Ts in pair_frames.items():
        joint = T_cam_ref[a] @ inverse(T_cam_ref[b])
        rot, trans = difference(joint, _pair_pose(shared, X, a, b, pair_pose[(a, b)]))
        pairs.append(PairConsistency(a, b, len(Ts), rot, trans))
    moved = {}
    for c in cameras:
        old = calibration.cameras[c].T_rig_camera if c in calibration.cameras else None
        moved[c] = (0.0, 0.0) if old is None else difference(orthonormal(old), T_rig_camera[c])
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


def _pair_pose(shared: dict[int, list[BoardView]], X: F64, a: str, b: str, guess: F64) -> F64:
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
    T_cam_ref, _, _ = refine(views, X, a, {a: np.eye(4), b: inverse(guess)}, T_a_board, None)
    return inverse(T_cam_ref[b])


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
