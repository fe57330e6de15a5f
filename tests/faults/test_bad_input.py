"""Bad input everywhere: each is refused with one clear message, counted where it arrives at
run time, and nothing else stops."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import endpoint, free_port, wait_until

from capture_service.calibration import BUILTIN_RIG
from capture_service.client import CaptureClient
from capture_service.config import default_mock_config
from capture_service.denoise import SHIPPED_MODEL
from capture_service.recording.format import RecordingReader, encode_image
from capture_service.service import CaptureService

pytestmark = pytest.mark.slow


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "capture_service", *args, "--duration", "2",
         "--listen", endpoint(free_port())],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def _with_card(path: Path, data: bytes) -> None:
    """`data` as a model with a card that vouches for exactly these bytes."""
    path.write_bytes(data)
    card = json.loads(SHIPPED_MODEL.with_suffix(".json").read_text())
    card["onnx"].update(file=path.name, bytes=len(data), sha256=hashlib.sha256(data).hexdigest())
    path.with_suffix(".json").write_text(json.dumps(card))


def _wrong_shaped_model() -> bytes:
    """A valid ONNX model with other inputs and outputs than the contract's."""
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, None, None])
    y = helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 3, None, None])
    graph = helper.make_graph([helper.make_node("Identity", ["image"], ["out"])], "g", [x], [y])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()


def test_bad_files_are_refused_in_one_line_each(tmp_path: Path):
    corrupt = tmp_path / "corrupt.onnx"
    _with_card(corrupt, b"\x08\x07 not a model" * 100)
    wrong = tmp_path / "wrong.onnx"
    _with_card(wrong, _wrong_shaped_model())
    wrong_types = tmp_path / "types.yaml"
    wrong_types.write_text("sync:\n  tolerance_ms: fast\ncameras: 4\n")
    bent = tmp_path / "rig.yaml"
    bent.write_text(BUILTIN_RIG.read_text().replace("0.974391160661, -0.071865016751", "0.99, -0.07", 1))  # fmt: skip
    calib = tmp_path / "calib.yaml"
    calib.write_text(f"calibration: {bent}\n")
    pose_line = bent.read_text().splitlines().index("    T_rig_camera:") + 1  # cam0's
    for args, expected in (
        (["run", "--denoise", str(corrupt)], f"{corrupt}"),
        (["run", "--denoise", str(wrong)], f"{wrong}"),
        (["run", "--config", str(wrong_types)], f"{wrong_types}:2: sync.tolerance_ms"),
        (["run", "--config", str(calib)], f"{bent}:{pose_line}: camera cam0: T_rig_camera's rotation is not orthonormal"),
    ):  # fmt: skip
        out = _run(*args)
        errors = [ln for ln in out.stderr.splitlines() if "error:" in ln]
        assert out.returncode == 2, out.stderr[-2000:]
        assert len(errors) == 1 and expected in errors[0], out.stderr[-2000:]
        assert "Traceback" not in out.stderr


def test_garbage_and_huge_requests_on_control_keys_change_nothing(tmp_path: Path):
    config = default_mock_config()
    config.denoiser.enabled = False
    config.recorder.directory = tmp_path / "rec"
    port = free_port()
    with CaptureService(config, listen=[endpoint(port)]) as service, CaptureClient(connect=[endpoint(port)]) as client:  # fmt: skip
        assert wait_until(lambda: service.status().to_wire()["sets"]["published"] > 10, 60)
        payloads = [b"", b"\x00" * 64, b"{" * 10_000, json.dumps({"path": "../" * 40}).encode(),
                    np.random.default_rng(1).bytes(1 << 20)]  # fmt: skip
        for name in ("status", "config", "record/start", "record/stop", "record/nothing", "unknown"):  # fmt: skip
            for payload in payloads:
                replies = list(client.session.get(f"capture/mock/@control/{name}", payload=payload, timeout=5))  # fmt: skip
                for reply in replies:
                    if reply.ok is not None:
                        doc = json.loads(reply.ok.payload.to_bytes())
                        if name.startswith("record/"):
                            assert doc["ok"] is False and doc["error"]
                        else:
                            assert doc["rig"] == "mock" if name == "status" else "cameras" in doc
        before = service.status().to_wire()["sets"]["published"]
        time.sleep(1.0)
        status = service.status().to_wire()
    assert status["sets"]["published"] > before + 20  # still publishing
    assert status["recorder"]["state"] == "off" and not (tmp_path / "rec").exists()


def test_a_frame_of_the_wrong_size_is_rejected_and_counted(tmp_path: Path):
    # a recording whose one image was replaced by one of another size (a damaged copy)
    folder = tmp_path / "rec"
    config = default_mock_config()
    config.denoiser.enabled = False
    config.recorder.enabled, config.recorder.directory = True, folder
    with CaptureService(config, listen=[endpoint(free_port())]) as service:
        assert wait_until(lambda: service.status().to_wire()["recorder"]["sets_written"] >= 12, 60)
    sets = list(RecordingReader(folder).sets())
    victim = sets[5]
    small = encode_image(np.zeros((180, 320), np.uint8))  # in the recording's own format
    (folder / victim.cameras["cam2"]["ir"]).write_bytes(small)
    out = subprocess.run(
        [sys.executable, "-m", "capture_service", "replay", str(folder), "--speed", "0",
         "--no-denoise", "--listen", endpoint(free_port())],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert f"cam2: frame {victim.cameras['cam2']['frame']} rejected (1 so far): ir is uint8 (180, 320), the camera's mode is uint8 (360, 640)" in out.stderr  # fmt: skip
    assert "Traceback" not in out.stderr
    # the other cameras' frames of that set, and every other set, went out
    published = [int(n) for n in __import__("re").findall(r"cam0=(\d+)", out.stderr)]
    assert published and published[-1] == len(sets)
