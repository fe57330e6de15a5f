"""Rig calibration from a ChArUco board: the mock rig's board (drawn where its pose says), the
recovery of the mock's true camera poses from a wrong starting calibration, the calibration
file it writes, and the errors an operator can act on."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from capture_service.calibration import (
    RigCalibration,
    builtin_calibration_text,
    load_rig_calibration,
)
from capture_service.calibration.board import SPEC_FORM, BoardSpec, BoardSpecError, CalibrationError
from capture_service.calibration.charuco import calibrate_rig
from capture_service.calibration.detect import detect_board
from capture_service.config import MockRigConfig, default_mock_config
from capture_service.sources.mock.board import MockBoard
from capture_service.sources.mock.rig import MockRig

# 0.84 m x 0.6 m: a marker bit of about 5 px at 1280x720 from 2.4 m, the mock's distance
SPEC = "charuco:7x5:0.12:0.09:DICT_5X5_100"
FRAME_STEP = 54  # 1.8 s between frame sets at 30 fps: the board's tilt changes in between
N_SETS = 20


@pytest.fixture(scope="module")
def board() -> BoardSpec:
    return BoardSpec.parse(SPEC)


@pytest.fixture(scope="module")
def rig() -> MockRig:
    # 1280x720, as a real rig is calibrated: at 640x360 the corners' noise alone leaves about
    # 1 mm of error in the camera positions with this many frame sets, at 1280x720 0.2-0.4 mm
    config = default_mock_config()
    config.mock = MockRigConfig(seed=0, board=SPEC)
    for camera in config.cameras:
        camera.width, camera.height = 1280, 720
    return MockRig(config)


@pytest.fixture(scope="module")
def frame_sets(rig: MockRig) -> list[dict[str, np.ndarray]]:
    return [
        {cam.name: cam.capture(j).ir for cam in rig.cameras}
        for j in range(0, N_SETS * FRAME_STEP, FRAME_STEP)
    ]


def _rotation(axis: tuple[float, float, float], degrees: float) -> np.ndarray:
    rvec = np.asarray(axis, float) / np.linalg.norm(axis) * math.radians(degrees)
    return cv2.Rodrigues(rvec)[0]


def perturbed(calibration: RigCalibration) -> RigCalibration:
    """The calibration with every camera but the first moved by centimetres and degrees: an
    out-of-date calibration, as a rig has after someone bumped it."""
    cameras = {}
    for i, (name, cam) in enumerate(calibration.cameras.items()):
        T = cam.T_rig_camera.copy()
        if i > 0:
            T[:3, :3] = _rotation((1.0, -2.0, 0.5 * i), 1.5 * i) @ T[:3, :3]
            T[:3, 3] += np.array([0.03, -0.02, 0.01]) * i
        cameras[name] = replace(cam, T_rig_camera=T)
    return replace(calibration, cameras=cameras)


def pose_error(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(millimetres, degrees) between two camera poses."""
    rot = cv2.Rodrigues(np.ascontiguousarray(A[:3, :3].T @ B[:3, :3]))[0]
    return 1000 * float(np.linalg.norm(A[:3, 3] - B[:3, 3])), math.degrees(np.linalg.norm(rot))


@pytest.fixture(scope="module")
def result(rig: MockRig, frame_sets, board):
    calls: list[tuple[str, int, int | None]] = []
    out = calibrate_rig(
        frame_sets,
        board,
        perturbed(rig.calibration),
        progress=lambda stage, done, total: calls.append((stage, done, total)),
    )
    return out, calls


# --- the board -------------------------------------------------------------------------------


def test_spec_parses_and_round_trips(board):
    assert (board.squares_x, board.squares_y) == (7, 5)
    assert (board.square_m, board.marker_m, board.dictionary) == (0.12, 0.09, "DICT_5X5_100")
    assert BoardSpec.parse(board.to_text()) == board
    assert BoardSpec.parse(" charuco:7X5:0.12:0.09:dict_5x5_100 ") == board
    assert board.corner_points().shape == (6 * 4, 3)


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("", "bad board spec"),
        ("charuco:7x5:0.04:0.03", "bad board spec"),
        ("aruco:7x5:0.04:0.03:DICT_5X5_100", "bad board spec"),
        ("charuco:7x5:four:0.03:DICT_5X5_100", "must be numbers"),
        ("charuco:7x5:0.04:0.05:DICT_5X5_100", "smaller than the square"),
        ("charuco:7x5:0.04:0.03:DICT_9X9_7", "unknown dictionary"),
        ("charuco:2x5:0.04:0.03:DICT_5X5_100", "at least 3x3"),
        ("charuco:12x10:0.04:0.03:DICT_4X4_50", "need 60 markers but DICT_4X4_50 has 50"),
    ],
)
def test_a_bad_spec_names_the_expected_form(text, reason):
    with pytest.raises(BoardSpecError) as caught:
        BoardSpec.parse(text)
    message = str(caught.value)
    assert isinstance(caught.value, ValueError)
    assert reason in message and SPEC_FORM in message and "e.g. charuco:7x5:" in message


def test_the_mock_config_checks_its_board():
    assert MockRigConfig().board is None
    with pytest.raises(ValidationError, match="expected charuco:SXxSY"):
        MockRigConfig(board="charuco:7x5:0.12")


def test_the_printable_image_is_detected_in_full(board):
    image = board.image(px_per_m=500)  # 60 px squares, a margin of half a square
    assert image.shape == (5 * 60 + 60, 7 * 60 + 60) and image.dtype == np.uint8
    found = detect_board(image, board)
    assert found is not None and sorted(found.ids) == list(range(24))
    # corner (0, 0) of the pattern is one square in from its top-left corner, after the margin
    first = found.corners[list(found.ids).index(0)]
    assert np.allclose(first, (30 + 60 - 0.5, 30 + 60 - 0.5), atol=0.2)


def test_the_boards_motion_comes_from_the_seed(board):
    a, b, other = MockBoard(board, 0), MockBoard(board, 0), MockBoard(board, 1)
    poses = [a.pose(t) for t in (0.0, 5.0, 20.0)]
    assert all(np.array_equal(p, b.pose(t)) for p, t in zip(poses, (0.0, 5.0, 20.0), strict=True))
    assert not np.allclose(poses[0], other.pose(0.0))
    # it tilts: the normal swings by tens of degrees over half a minute
    normals = np.array([a.pose(t)[:3, 2] for t in np.arange(0, 30, 0.5)])
    spread = np.degrees(np.arccos(np.clip(normals @ normals.mean(axis=0), -1, 1)))
    assert spread.max() > 25 and np.allclose(np.linalg.det(a.pose(3.0)[:3, :3]), 1)


def test_without_a_board_the_mock_has_none():
    config = default_mock_config(num_cameras=1)
    config.cameras[0].width, config.cameras[0].height = 160, 90
    rig = MockRig(config)
    assert rig.board is None and rig.board_pose(0) is None and rig.cameras[0].board_pose(0) is None


def test_the_mock_draws_the_board_where_its_pose_puts_it(rig, frame_sets, board):
    """Detected corners against the true pose's projection: the rendering's geometry (and the
    detector) to a fraction of a pixel; the depth is the board's plane."""
    corners = board.corner_points()
    errors, depth_errors = [], []
    for cam in rig.cameras:
        k = cam.info.intrinsics
        T_cam_rig = np.linalg.inv(cam.info.T_rig_camera)
        for j in (0, 7 * FRAME_STEP, 13 * FRAME_STEP):
            shot = cam.capture(j)
            found = detect_board(shot.ir, board, k)
            assert found is not None, (cam.name, j)
            T = T_cam_rig @ cam.board_pose(j)
            P = corners[found.ids] @ T[:3, :3].T + T[:3, 3]
            uv = np.c_[k.fx * P[:, 0] / P[:, 2] + k.cx, k.fy * P[:, 1] / P[:, 2] + k.cy]
            errors.append(found.corners - uv)
            # the clean depth at the corners' pixels is the board's plane there
            u, v = np.rint(found.corners).astype(int).T
            xn, yn = (u - k.cx) / k.fx, (v - k.cy) / k.fy
            n = T[:3, 2]
            plane = (n @ T[:3, 3]) / (n[0] * xn + n[1] * yn + n[2])
            depth_errors.append(shot.truth[v, u] / 1000 - plane)
    e = np.concatenate(errors)
    assert np.sqrt(np.mean(np.sum(e**2, axis=1))) < 0.3
    assert np.linalg.norm(e.mean(axis=0)) < 0.03  # no shift, nothing a calibration would absorb
    # (the odd corner pixel shows a balloon in front, or the sensor's range limit)
    assert np.mean(np.abs(np.concatenate(depth_errors)) < 0.001) > 0.95
    # the pose at a capture time is the pose frame j shows
    cam0 = rig.cameras[0]
    assert np.array_equal(rig.board_pose(cam0.trigger_time_ns(5)), cam0.board_pose(5))


# --- calibration -------------------------------------------------------------------------------


def test_calibration_recovers_the_mock_rigs_poses(rig, result):
    out, calls = result
    truth = rig.calibration
    assert out.reference == "cam0" and out.frame_sets == out.frame_sets_used == N_SETS
    for name, cam in truth.cameras.items():
        mm, deg = pose_error(cam.T_rig_camera, out.T_rig_camera[name])
        assert mm < 2.0 and deg < 0.2, (name, mm, deg)
        assert out.rms_px[name] < 0.4, (name, out.rms_px[name])
        assert out.frames_used[name] >= N_SETS - 3
        R = out.T_rig_camera[name][:3, :3]
        assert np.abs(R @ R.T - np.eye(3)).max() < 1e-12 and np.linalg.det(R) > 0
    # the wrong starting poses are reported as moved back by what they were off
    start = perturbed(truth)
    for name in list(truth.cameras)[1:]:
        mm, deg = pose_error(start.cameras[name].T_rig_camera, out.T_rig_camera[name])
        assert out.moved[name] == pytest.approx((deg, mm), rel=1e-6, abs=1e-9)
        assert mm > 30
    for pair in out.pairs:
        assert pair.rotation_deg < 0.1 and pair.translation_mm < 3.0, pair
    assert len(out.pairs) == 6
    assert {stage for stage, _, _ in calls} == {"detect", "refine"}
    assert ("detect", N_SETS, None) in calls
    report = out.report()
    assert "cam3" in report and "cam0-cam3" in report and "warning" not in report


def test_the_written_file_loads_back_to_the_result(result, tmp_path):
    out, _ = result
    base = load_rig_calibration()
    path = tmp_path / "h_frame_calibrated.yaml"
    path.write_text(out.to_yaml(builtin_calibration_text()), encoding="utf-8")
    loaded = load_rig_calibration(path)
    assert loaded.rig == base.rig and list(loaded.cameras) == list(base.cameras)
    for name, cam in loaded.cameras.items():
        assert np.array_equal(cam.T_rig_camera, out.T_rig_camera[name])
        assert cam.intrinsics == base.cameras[name].intrinsics
        assert cam.firmware == base.cameras[name].firmware
    text = path.read_text(encoding="utf-8")
    assert "factory_serial: '805212060269'" in text or 'factory_serial: "805212060269"' in text
    assert text.startswith(builtin_calibration_text().splitlines()[0]) and SPEC in text
    # calibrating the calibrated file again replaces its note rather than adding another
    again = out.to_yaml(text)
    assert again == text and again.count("# calibrate: ") == 3


def test_another_reference_camera_keeps_its_pose(rig, frame_sets, board):
    truth = rig.calibration
    out = calibrate_rig(frame_sets[:8], board, truth, reference="cam2")
    assert out.reference == "cam2" and out.moved["cam2"][1] < 1e-6
    for name, cam in truth.cameras.items():
        mm, deg = pose_error(cam.T_rig_camera, out.T_rig_camera[name])
        assert mm < 3.0 and deg < 0.3, (name, mm, deg)
    with pytest.raises(CalibrationError, match="reference camera 'cam9' is not in the frames"):
        calibrate_rig(frame_sets[:3], board, truth, reference="cam9")


def test_a_camera_that_never_sees_the_board_is_named(rig, frame_sets, board):
    blank = {name: np.full_like(image, 70) for name, image in frame_sets[0].items()}
    frames = [{**s, "cam3": blank["cam3"]} for s in frame_sets[:4]]
    with pytest.raises(CalibrationError) as caught:
        calibrate_rig(frames, board, rig.calibration)
    message = str(caught.value)
    assert message.startswith("cam3 never saw board " + SPEC)
    assert "board found in 0 of 4 images" in message and "emitter is off" in message


def test_cameras_that_share_no_view_are_refused(rig, frame_sets, board):
    # each frame set has one camera's image: nothing relates any two cameras
    names = ["cam0", "cam1", "cam2", "cam3"]
    alone = [{name: s[name]} for s, name in zip(frame_sets[:4], names, strict=True)]
    with pytest.raises(CalibrationError, match=r"no frame set has board .* in two cameras at once"):
        calibrate_rig(alone, board, rig.calibration)
    # two pairs that never meet: cam2 and cam3 cannot be placed relative to cam0
    split = [{n: s[n] for n in ("cam0", "cam1")} for s in frame_sets[:3]] + [
        {n: s[n] for n in ("cam2", "cam3")} for s in frame_sets[3:6]
    ]
    with pytest.raises(CalibrationError, match="cam2, cam3 never saw the board in a frame set "
                       "together with cam0, cam1"):  # fmt: skip
        calibrate_rig(split, board, rig.calibration)
    with pytest.raises(CalibrationError, match="no frame sets"):
        calibrate_rig([], board, rig.calibration)
