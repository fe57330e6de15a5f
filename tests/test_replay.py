"""Replaying a recording: the recorded sets go through the pipeline again with their ids,
timestamps and pixels; recording the replay yields the same pixels; loops keep ids rising."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient, ImageMessage
from capture_service.config import default_mock_config, parse_config
from capture_service.errors import ConfigError
from capture_service.recording.format import RecordingReader
from capture_service.service import CaptureService
from capture_service.sources.replay import ReplayConductor, replay_config

pytestmark = pytest.mark.slow
CAMERAS = ["cam0", "cam1", "cam2", "cam3"]


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """About 40 sets of the mock rig, with its clean depth, recorded by the service."""
    folder = tmp_path_factory.mktemp("replay") / "rec"
    config = default_mock_config()
    config.mock.truth = True
    config.denoiser.enabled = False
    config.recorder.enabled, config.recorder.directory = True, folder
    service = CaptureService(config, listen=[endpoint(free_port())])
    service.start()
    try:
        assert wait_until(
            lambda: service.status().to_wire()["recorder"].get("sets_written", 0) >= 40, 90
        )
    finally:
        service.close()
    return folder


def _recorded(folder: Path) -> dict[int, dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    return {s.set_id: s.load() for s in RecordingReader(folder).sets()}


def test_replaying_and_recording_again_yields_the_same_sets(recording: Path, tmp_path: Path):
    original = {s.set_id: s for s in RecordingReader(recording).sets()}
    again, port = tmp_path / "again", free_port()
    log = tmp_path / "replay.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "capture_service", "replay", str(recording), "--no-denoise",
         "--speed", "0.25", "--record", str(again), "--listen", endpoint(port)],
        stdout=log.open("wb"), stderr=subprocess.STDOUT,
    )  # fmt: skip
    seen: dict[tuple[str, int], dict] = {}
    try:
        assert wait_until(lambda: "publishing under" in log.read_text(), 60), log.read_text()
        with CaptureClient(connect=[endpoint(port)]) as client:
            stream = client.subscribe("capture/mock/*/depth/raw", buffer=1024)
            info = client.camera_info("mock", "cam1", timeout=10)
            while proc.poll() is None:
                msg = stream.get(timeout=0.2)
                if isinstance(msg, ImageMessage):
                    seen[(msg.meta["camera"], msg.meta["set"])] = msg.meta
        assert proc.wait(60) == 0, log.read_text()[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    output = log.read_text()
    assert "played to its end" in output and "Traceback" not in output
    assert info is not None and info["backend"] == "replay" and info["recording"] == str(recording)
    assert info["serial"] == RecordingReader(recording).session["cameras"]["cam1"]["serial"]

    # a subscriber sees the recorded set ids and capture times
    assert seen, output[-2000:]
    for (cam, set_id), meta in seen.items():
        assert set_id in original, f"set {set_id} was never recorded"
        rec = original[set_id]
        assert meta["t_sync_ns"] == rec.t_sync_ns
        assert meta["frame"] == rec.cameras[cam]["frame"]
        assert meta["t_device_ns"] == rec.cameras[cam]["t_device_ns"]

    # recorded again: the same sets, pixel for pixel
    replayed = RecordingReader(again)
    sets = list(replayed.sets())
    assert [s.set_id for s in sets] == sorted(original), output[-2000:]
    first = _recorded(recording)
    for s in sets:
        assert s.set_id in original and s.t_sync_ns == original[s.set_id].t_sync_ns
        for cam, (depth, ir, truth) in s.load().items():
            d0, i0, t0 = first[s.set_id][cam]
            assert np.array_equal(depth, d0) and np.array_equal(ir, i0)
            assert truth is not None and np.array_equal(truth, t0)
    assert replayed.session["cameras"]["cam0"]["backend"] == "replay"


def test_a_looped_replay_goes_on_with_rising_ids_times_and_counters(recording: Path):
    first = _recorded(recording)
    ids = sorted(first)
    conductor = ReplayConductor(recording, CAMERAS, speed=0, loop=True)
    taken: list[list] = []
    try:
        conductor.start()
        for _ in range(2 * len(ids) + 3):  # two passes and the start of a third
            taken.append([conductor.take(cam, 10.0) for cam in CAMERAS])
    finally:
        conductor.close()
    assert conductor.loops >= 2
    set_ids = [frames[0].recorded_set for frames in taken]
    assert set_ids[: len(ids)] == ids  # the first pass: the recorded ids
    assert all(a < b for a, b in itertools.pairwise(set_ids))
    for k, frames in enumerate(taken):
        recorded = first[ids[k % len(ids)]]
        for frame in frames:
            assert frame.recorded_set == set_ids[k]
            depth, ir, _truth = recorded[frame.camera]
            assert np.array_equal(frame.depth, depth) and np.array_equal(frame.ir, ir)
    for i in range(len(CAMERAS)):
        times = [frames[i].t_global_ns for frames in taken]
        counters = [frames[i].frame_number for frames in taken]
        assert all(a < b for a, b in itertools.pairwise(times))
        assert all(a < b for a, b in itertools.pairwise(counters))


def test_the_replay_keeps_the_recorded_pace(recording: Path):
    sets = list(RecordingReader(recording).sets())
    span_s = (sets[-1].t_sync_ns - sets[0].t_sync_ns) / 1e9
    conductor = ReplayConductor(recording, ["cam0", "cam2"], speed=2.0, loop=False)
    start = time.monotonic()
    count = 0
    try:
        conductor.start()
        with pytest.raises(Exception, match="played to its end"):
            while True:
                conductor.take("cam0", 10.0)
                conductor.take("cam2", 10.0)
                count += 1
    finally:
        conductor.close()
    assert count == len(sets)
    # never faster than the recording at twice its pace (slower only when the host is busy)
    assert time.monotonic() - start >= 0.9 * span_s / 2


def test_replay_config_takes_the_recorded_cameras(recording: Path, tmp_path: Path):
    base = default_mock_config()
    base.zenoh.prefix = "lab"
    config = replay_config(recording, base, speed=0.5)
    assert [c.name for c in config.cameras] == CAMERAS
    assert {c.backend for c in config.cameras} == {"replay"}
    assert config.cameras[0].sync_role == "master" and config.zenoh.prefix == "lab"
    assert config.replay.speed == 0.5 and config.mock.truth  # the clean depth was recorded

    text = f"replay: {{recording: {recording}}}\ncameras:\n" + "".join(
        f"  - {{name: {c}, serial: S{c}, backend: replay}}\n" for c in CAMERAS
    )
    assert parse_config(text, base_dir=tmp_path).replay.recording == recording


def test_replay_refusals_name_the_problem(recording: Path, tmp_path: Path):
    with pytest.raises(ConfigError, match=r"needs replay\.recording"):
        parse_config("cameras:\n  - {name: cam0, serial: A, backend: replay}\n")
    with pytest.raises(ConfigError, match=r"cfg.yaml:1: replay.recording: .* holds no recording"):
        parse_config(
            f"replay: {{recording: {tmp_path}}}\ncameras:\n  - {{name: cam0, serial: A, backend: replay}}\n",
            source="cfg.yaml", base_dir=tmp_path,
        )  # fmt: skip
    with pytest.raises(
        ConfigError, match=r"has no camera 'left' \(it has: cam0, cam1, cam2, cam3\)"
    ):
        ReplayConductor(recording, ["left"], speed=1, loop=False)
    with pytest.raises(ConfigError, match="cannot be mixed"):
        parse_config(
            f"replay: {{recording: {recording}}}\ncameras:\n"
            "  - {name: cam0, serial: A, backend: replay}\n"
            "  - {name: cam1, serial: B, backend: realsense}\n"
        )
    for args, message in (
        ([str(tmp_path / "nothing")], "no such folder"),
        ([str(tmp_path)], "session.json"),
        ([str(recording), "--speed", "-1"], "--speed -1"),
        ([str(recording), "--record", str(recording)], "the recording being played"),
    ):
        out = subprocess.run(
            [sys.executable, "-m", "capture_service", "replay", *args],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert out.returncode == 2, out.stderr
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], out.stderr
    info = json.loads((recording / "session.json").read_text())
    assert info["cameras"]["cam0"]["backend"] == "mock"


def test_export_ddd_writes_the_service_recording_in_the_papers_layout(recording: Path, tmp_path: Path):  # fmt: skip
    out = tmp_path / "ddd"
    result = subprocess.run(
        [sys.executable, "-m", "capture_service", "export-ddd", str(recording), str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    sets = list(RecordingReader(recording).sets())
    assert f"{len(sets)} sets of cam0 as cam0" in result.stdout and str(out) in result.stdout
    data = sorted(p.name for p in (out / recording.name / "Data").iterdir())
    # <id>_<device>_<type>_.png for depth and color of every camera of every set
    kinds = {tuple(name.split("_")[1:]) for name in data}
    assert {(c, k, ".png") for c in CAMERAS for k in ("depth", "color")} <= kinds
    first = sets[0].load()
    depth = cv2.imread(str(out / recording.name / "Data" / f"{0:08d}_cam2_depth_.png"), cv2.IMREAD_ANYDEPTH)  # fmt: skip
    assert np.array_equal(depth, first["cam2"][0])  # millimetres already: the same values
    again = subprocess.run(
        [sys.executable, "-m", "capture_service", "export-ddd", str(recording), str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    lines = again.stderr.strip().splitlines()
    assert again.returncode == 2 and len(lines) == 1 and "error:" in lines[0], again.stderr
