"""Rig calibration files: the built-in rig loads from calibration/, and every kind of bad file
is refused with the file and line of the problem and how to fix it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import endpoint, free_port

from capture_service.calibration import (
    BUILTIN_RIG,
    ROTATION_TOLERANCE,
    load_rig_calibration,
    parse_rig_calibration,
)
from capture_service.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]

GOOD = """\
rig: lab
cameras:
  left:
    firmware: "05.11.01.00"
    intrinsics: {width: 1280, height: 720, fx: 940.0, fy: 940.0, cx: 640.0, cy: 360.0}
    T_rig_camera:
      - [1.0, 0.0, 0.0, -0.3]
      - [0.0, 1.0, 0.0, 0.0]
      - [0.0, 0.0, 1.0, 1.2]
      - [0.0, 0.0, 0.0, 1.0]
"""


def test_the_built_in_rig_lives_in_the_top_level_calibration_folder():
    assert BUILTIN_RIG == ROOT / "calibration" / "h_frame_4x_d415.yaml"
    rig = load_rig_calibration()
    assert sorted(rig.cameras) == ["cam0", "cam1", "cam2", "cam3"]
    for cam in rig.cameras.values():
        R = cam.T_rig_camera[:3, :3]
        assert np.abs(R @ R.T - np.eye(3)).max() < 1e-9  # stored at full precision
        assert cam.intrinsics.width == 1280


def test_a_good_file_loads():
    rig = parse_rig_calibration(GOOD, "lab.yaml")
    assert rig.rig == "lab" and rig.cameras["left"].T_rig_camera[2, 3] == 1.2
    assert rig.cameras["left"].intrinsics.fx == 940.0


@pytest.mark.parametrize(
    ("old", "new", "line", "message"),
    [
        # a rotation off by more than the tolerance (a rounded file), on its own line
        ("[1.0, 0.0, 0.0, -0.3]", "[1.00001, 0.0, 0.0, -0.3]", 6, "rotation is not orthonormal"),
        ("[0.0, 0.0, 1.0, 1.2]", "[0.0, 0.0, -1.0, 1.2]", 6, "not orthonormal"),  # a mirror
        ("[0.0, 0.0, 1.0, 1.2]", "[0.0, 0.0, 1.0, 1200]", 6, "over 50 m from the rig origin"),
        ("[0.0, 0.0, 0.0, 1.0]", "[0.0, 0.0, 0.1, 1.0]", 6, "last row must be [0, 0, 0, 1]"),
        ("      - [0.0, 0.0, 0.0, 1.0]\n", "", 6, "got shape (3, 4)"),
        ("  left:", "  left cam:", 3, "may hold only letters, digits"),
        ('    firmware: "05.11.01.00"', "    serial_no: 1", 4, "unknown key 'serial_no'"),
        ("fx: 940.0,", "fx: -940.0,", 5, "intrinsics.fx must be a positive number"),
        ("cx: 640.0", "cx: 1640.0", 5, "principal point (1640, 360) lies outside"),
        ("rig: lab", "rig: [lab", 1, "invalid YAML"),
        ("cameras:", "kameras:", 1, "`cameras` must map"),
    ],
)
def test_a_bad_file_is_refused_at_its_line(old: str, new: str, line: int, message: str):
    text = GOOD.replace(old, new)
    assert text != GOOD
    with pytest.raises(ConfigError) as exc:
        parse_rig_calibration(text, "lab.yaml")
    text_of = str(exc.value)
    assert message in text_of
    if message != "invalid YAML":
        assert text_of.startswith(f"lab.yaml:{line}: "), text_of


def test_the_rotation_tolerance_is_one_millionth():
    eps = 0.6 * ROTATION_TOLERANCE  # within: accepted
    ok = GOOD.replace("[1.0, 0.0, 0.0, -0.3]", f"[{1 + eps / 2}, 0.0, 0.0, -0.3]")
    parse_rig_calibration(ok, "lab.yaml")
    bad = GOOD.replace("[1.0, 0.0, 0.0, -0.3]", f"[{1 + 3 * ROTATION_TOLERANCE}, 0.0, 0.0, -0.3]")
    with pytest.raises(ConfigError, match="not orthonormal"):
        parse_rig_calibration(bad, "lab.yaml")


def test_the_service_refuses_a_bad_calibration_in_one_line_and_names_the_file(tmp_path: Path):
    calib = tmp_path / "rig.yaml"
    text = BUILTIN_RIG.read_text().replace("0.974391160661, -0.071865016751", "0.98, -0.07", 1)
    calib.write_text(text)
    config = tmp_path / "service.yaml"
    config.write_text("calibration: rig.yaml\n")
    out = subprocess.run(
        [sys.executable, "-m", "capture_service", "run", "--config", str(config),
         "--duration", "1", "--listen", endpoint(free_port())],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr[-2000:]
    errors = [ln for ln in out.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1 and "Traceback" not in out.stderr
    line = text.splitlines().index("    T_rig_camera:") + 1  # cam0's
    assert f"{calib}:{line}: camera cam0: T_rig_camera's rotation is not orthonormal" in errors[0]
