"""`capture-service calibrate` as an operator runs it: live from a running mock rig that shows
a ChArUco board, and from a recording of it made through `record start`, each from a wrong
starting calibration, back to the mock's true poses."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from conftest import endpoint, free_port, wait_until

from capture_service.calibration import BUILTIN_RIG, load_rig_calibration

pytestmark = pytest.mark.slow
SPEC = "charuco:7x5:0.12:0.09:DICT_5X5_100"


def _perturbed(path: Path) -> None:
    """The built-in rig with cam1..cam3 moved by centimetres and degrees (cam0 stays: it is
    the reference that fixes the rig frame)."""
    doc = yaml.safe_load(BUILTIN_RIG.read_text())
    rng = np.random.default_rng(5)
    for name in ("cam1", "cam2", "cam3"):
        T = np.array(doc["cameras"][name]["T_rig_camera"], dtype=np.float64)
        R, _ = cv2.Rodrigues(rng.normal(0, np.radians(2), 3))
        T[:3, :3] = T[:3, :3] @ R
        T[:3, 3] += rng.normal(0, 0.04, 3)
        doc["cameras"][name]["T_rig_camera"] = T.tolist()
    path.write_text(yaml.safe_dump(doc, sort_keys=False))


def _errors(path: Path) -> dict[str, tuple[float, float]]:
    """Per camera (mm, degrees) from the mock's true poses."""
    truth, got = load_rig_calibration(), load_rig_calibration(path)
    out = {}
    for name, cam in truth.cameras.items():
        A, B = cam.T_rig_camera, got.cameras[name].T_rig_camera
        mm = float(np.linalg.norm(A[:3, 3] - B[:3, 3]) * 1000)
        cos = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
        out[name] = (mm, float(np.degrees(np.arccos(np.clip(cos, -1, 1)))))
    return out


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "capture_service", *args],
        capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def test_calibrate_live_and_from_a_recording_recovers_the_mock_poses(service_process, tmp_path: Path):  # fmt: skip
    start = tmp_path / "wrong.yaml"
    _perturbed(start)
    assert max(mm for mm, _ in _errors(start).values()) > 30  # really wrong to start with
    config = tmp_path / "board.yaml"
    config.write_text(
        f"mock: {{board: '{SPEC}'}}\ndenoiser: {{enabled: false}}\n"
        f"recorder: {{directory: {tmp_path / 'recordings'}}}\n"
    )
    ep = endpoint(free_port())
    service = service_process("run", "--config", str(config), "--duration", "120", "--listen", ep)
    assert wait_until(lambda: "publishing under" in service.output, 60), service.output[-2000:]
    time.sleep(1.0)

    live = tmp_path / "live.yaml"
    result = _cli("calibrate", "--board", SPEC, "--out", str(live), "--calibration", str(start),
                  "--sets", "12", "--interval", "1.0", "--connect", ep)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert "rms px" in result.stdout and f"wrote {live}" in result.stdout
    # 12 sets over 12 s of the board's motion: 0.5 to 2.8 mm in seven runs; 16 sets over 8 s
    # saw too few poses and reached 5.5 mm
    for name, (mm, deg) in _errors(live).items():
        assert mm < 4.0 and deg < 0.15, (name, mm, deg, result.stdout)

    started = _cli("record", "start", "calib", "--every", "10", "--connect", ep)
    assert started.returncode == 0, started.stderr
    assert wait_until(lambda: "recorded" in service.output and len(list((tmp_path / "recordings" / "calib").glob("seg-*/*_ir.npy.zst"))) >= 4 * 20, 90)  # fmt: skip
    assert _cli("record", "stop", "--connect", ep).returncode == 0
    service.stop()

    out = tmp_path / "from-recording.yaml"
    result = _cli("calibrate", "--board", SPEC, "--out", str(out), "--calibration", str(start),
                  "--recording", str(tmp_path / "recordings" / "calib"))  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    errors = _errors(out)
    # 640x360 and 20 sets a third of a second apart: millimetres (the accuracy at 1280x720
    # with more varied poses is tests/test_calibrate.py's)
    for name, (mm, deg) in errors.items():
        assert mm < 5.0 and deg < 0.15, (name, mm, deg, result.stdout)
    assert errors["cam0"] == (0.0, 0.0) or errors["cam0"][0] < 1e-6  # the reference stays

    again = _cli("calibrate", "--board", SPEC, "--out", str(out), "--recording", str(tmp_path))
    lines = again.stderr.strip().splitlines()
    assert again.returncode == 2 and len(lines) == 1 and "--overwrite" in lines[0]
    bad = _cli("calibrate", "--board", "charuco:7x5", "--out", str(tmp_path / "x.yaml"), "--recording", str(tmp_path))  # fmt: skip
    assert bad.returncode == 2 and "charuco:SXxSY" in bad.stderr and "Traceback" not in bad.stderr
