"""The Rerun viewer: --rerun specs, the logging thread's queue, and .rrd files read back with
Rerun's own reader (entities, frame counts, depth equal to what Zenoh subscribers received)."""

from __future__ import annotations

import logging
import sys
import threading
import time
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import endpoint, free_port, images_by_set
from test_cli import run_cli

from capture_service.client import CaptureClient
from capture_service.config import ViewerConfig, default_mock_config, parse_config
from capture_service.errors import UserError
from capture_service.frames import FrameSet
from capture_service.service import CaptureService
from capture_service.viewer.sink import SinkSpec, connect_url, parse_spec


def read_rrd(path: Path) -> dict[str, dict[str, Any]]:
    """Per entity: static component names, and per set id the record batch row of each row."""
    import rerun as rr

    out: dict[str, dict[str, Any]] = defaultdict(lambda: {"static": set(), "rows": []})
    with warnings.catch_warnings():  # save writes no footer (docs/viewer.md, Memory)
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = rr.chunk.RrdReader(str(path))
    for chunk in reader.stream().to_chunks():
        rb = chunk.to_record_batch()
        entry = out[chunk.entity_path]
        if chunk.is_static:
            entry["static"].update(n for n in rb.schema.names if ":" in n)
            continue
        sets = rb.column("set").to_pylist() if "set" in rb.schema.names else [None] * rb.num_rows
        for i, set_id in enumerate(sets):
            entry["rows"].append((set_id, rb, i))
    return out


def depth_of(rb: Any, i: int) -> np.ndarray:
    fmt = rb.column("DepthImage:format")[i].values[0].as_py()
    raw = rb.column("DepthImage:buffer")[i].values[0].values.to_numpy(zero_copy_only=False)
    return np.asarray(raw).view(np.uint16).reshape(fmt["height"], fmt["width"])


# --- specs ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "spec"),
    [
        ("spawn", SinkSpec("spawn")),
        ("spawn=9999", SinkSpec("spawn", "9999")),
        ("connect", SinkSpec("connect")),
        (
            "connect=rerun+http://10.0.0.5:9876/proxy",
            SinkSpec("connect", "rerun+http://10.0.0.5:9876/proxy"),
        ),
        ("serve", SinkSpec("serve")),
        ("save=out/run.rrd", SinkSpec("save", "out/run.rrd")),
        ("none", SinkSpec("none")),
        ("off", SinkSpec("none")),
    ],
)
def test_parse_spec(text, spec):
    assert parse_spec(text) == spec


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("view", "unknown mode 'view'"),
        ("save", "save needs a file"),
        ("save=", "nothing after '='"),
        ("serve=http", "not a port number"),
        ("connect=http://host:9876", "a viewer URL starts with rerun"),
        ("connect=host", "expected URL, HOST:PORT or PORT"),
        ("none=x", "takes no target"),
    ],
)
def test_parse_spec_rejects_bad_input(text, message):
    with pytest.raises(UserError, match=message):
        parse_spec(text)


def test_connect_url_expands_host_and_port():
    assert connect_url(SinkSpec("connect")) == "rerun+http://127.0.0.1:9876/proxy"
    assert connect_url(SinkSpec("connect", "lab-pc:9000")) == "rerun+http://lab-pc:9000/proxy"
    assert connect_url(SinkSpec("connect", "9000")) == "rerun+http://127.0.0.1:9000/proxy"


def test_config_viewer_section_is_validated():
    base = "cameras:\n  - {name: cam0, serial: '1'}\nviewer:\n"
    cfg = parse_config(base + "  mode: save\n  target: x.rrd\n  every_nth: 2\n")
    assert (cfg.viewer.mode, cfg.viewer.target, cfg.viewer.bind) == ("save", "x.rrd", "127.0.0.1")
    with pytest.raises(UserError, match="every_nth"):
        parse_config(base + "  every_nth: 0\n")
    config = default_mock_config()
    config.viewer.mode = "save"  # no target
    with pytest.raises(UserError, match="save needs a file"):
        CaptureService(config)


def test_bad_rerun_spec_and_unwritable_path_exit_2(tmp_path):
    result = run_cli("run", "--rerun", "bogus", "--duration", "1")
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("capture-service: error: --rerun")
    port = free_port()
    bad = tmp_path / "missing" / "x.rrd"
    result = run_cli("run", "--listen", endpoint(port), "--rerun", f"save={bad}", "--duration", "1")
    assert result.returncode == 2
    assert f"--rerun save={bad}: cannot write there" in result.stderr
    assert "Traceback" not in result.stderr


def test_spawn_without_a_display_says_what_to_do_instead(monkeypatch):
    from capture_service.viewer.sink import spawn_viewer

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if sys.platform.startswith("linux"):
        with pytest.raises(UserError, match="save=PATH or --rerun serve"):
            spawn_viewer(free_port(), ViewerConfig())


# --- the logging thread --------------------------------------------------------------------


def _tiny_set(set_id: int) -> FrameSet:
    from capture_service.frames import Frame, Intrinsics

    intr = Intrinsics(width=8, height=4, fx=5.0, fy=5.0, cx=3.5, cy=1.5)
    frame = Frame(
        camera="cam0", serial="S", depth=np.full((4, 8), 1000, np.uint16),
        ir=np.full((4, 8), 128, np.uint8), depth_scale=0.001, frame_number=set_id,
        t_device_ns=0, t_global_ns=set_id, t_host_ns=set_id, intrinsics=intr,
    )  # fmt: skip
    return FrameSet(
        set_id=set_id, t_sync_ns=1_700_000_000_000_000_000 + set_id, frames={"cam0": frame}
    )


def test_full_queue_drops_and_counts_instead_of_blocking(tmp_path):
    from capture_service.viewer.rerun_log import RigLogger

    config = ViewerConfig(every_nth=1, queue_sets=4)
    logger = RigLogger("rig", SinkSpec("save", str(tmp_path / "q.rrd")), config, ["cam0"])
    busy = threading.Event()  # the logging thread is inside set 0
    release = threading.Event()
    real_log_item = logger._log_item
    calls = []

    def blocking_log_item(item):
        calls.append(item.set_id)
        if item.set_id == 0:
            busy.set()
            assert release.wait(10)
        if item.set_id == 38:
            raise RuntimeError("a broken frame")  # counted, the thread carries on
        real_log_item(item)

    logger._log_item = blocking_log_item  # type: ignore[method-assign]
    try:
        assert logger.submit_set(_tiny_set(0))
        assert busy.wait(10)  # set 0 has left the queue and is being logged, blocked
        t0 = time.perf_counter()
        for set_id in range(1, 41):
            assert logger.submit_set(_tiny_set(set_id))
        assert time.perf_counter() - t0 < 0.5  # producers never wait for the viewer
        assert logger.counters.dropped == 40 - config.queue_sets
        assert calls == [0]
    finally:
        release.set()
        logger.close()
    # set 0 and the newest four sets reached the logging thread; the oldest waiting were dropped
    assert calls == [0, 37, 38, 39, 40]
    assert (logger.counters.logged, logger.counters.errors) == (4, 1)
    assert logger.status()["dropped"] == 36


def test_errors_in_the_logging_thread_are_counted(tmp_path):
    from capture_service.viewer.rerun_log import RigLogger

    config = ViewerConfig(every_nth=2)
    logger = RigLogger("rig", SinkSpec("save", str(tmp_path / "e.rrd")), config, ["cam0"])
    real_log_item = logger._log_item

    def flaky(item):
        if item.set_id == 2:
            raise RuntimeError("boom")
        real_log_item(item)

    logger._log_item = flaky  # type: ignore[method-assign]
    for set_id in range(6):  # three sets offered: the queue (4) never drops one
        logger.submit_set(_tiny_set(set_id))
    logger.close()
    c = logger.counters
    assert (c.logged, c.errors, c.skipped) == (2, 1, 3)


def test_close_warns_once_and_disconnects_when_the_flush_fails(tmp_path, caplog):
    """A viewer that went away makes the SDK's flush raise: one warning, no traceback, and the
    sink is closed all the same."""
    from capture_service.viewer.rerun_log import RigLogger

    logger = RigLogger("rig", SinkSpec("save", str(tmp_path / "c.rrd")), ViewerConfig(), ["cam0"])
    rec = logger.recording
    real_disconnect = rec.disconnect
    calls: list[Any] = []

    def failing_flush(*, timeout_sec: float) -> None:
        calls.append(("flush", timeout_sec))
        raise RuntimeError("gRPC has been unable to connect for 6s")

    def disconnect() -> None:
        calls.append("disconnect")
        real_disconnect()

    rec.flush = failing_flush  # type: ignore[method-assign]
    rec.disconnect = disconnect  # type: ignore[method-assign]
    with caplog.at_level("INFO", logger="capture_service.viewer"):
        logger.close(timeout_s=3.0)
    assert calls == [("flush", 3.0), "disconnect"]
    problems = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(problems) == 1
    assert problems[0].levelno == logging.WARNING and problems[0].exc_info is None
    assert "unable to connect" in problems[0].getMessage()


# --- the viewer process and its address --------------------------------------------------


@pytest.mark.parametrize(
    ("bind", "host"),
    [
        ("127.0.0.1", "127.0.0.1"),
        ("0.0.0.0", "127.0.0.1"),
        ("", "127.0.0.1"),
        ("::", "::1"),
        ("[::]", "::1"),
        ("192.168.1.20", "192.168.1.20"),
        ("fd00::5", "fd00::5"),
        ("localhost", "localhost"),
    ],
)
def test_reachable_host_maps_wildcards_to_loopback(bind, host):
    from capture_service.viewer.sink import reachable_host

    assert reachable_host(bind) == host


def test_spawn_checks_and_connects_on_the_bind_address(monkeypatch):
    """With viewer.bind 127.0.0.2 (standing in for a LAN address), a viewer listening there is
    found and streamed to on that address, not on 127.0.0.1."""
    import socket

    import rerun as rr

    from capture_service.viewer import sink

    listener = socket.socket()
    try:
        listener.bind(("127.0.0.2", 0))
    except OSError:
        listener.close()
        pytest.skip("127.0.0.2 is not a loopback address here")
    listener.listen()
    port = listener.getsockname()[1]
    urls: list[str] = []
    monkeypatch.setattr(rr, "GrpcSink", lambda url: urls.append(url) or url)
    monkeypatch.setattr(sink, "spawn_viewer", lambda *a: pytest.fail("should reuse the viewer"))

    class Recording:
        def set_sinks(self, *sinks: Any, default_blueprint: Any = None) -> None:
            pass

    try:
        opened = sink.open_sink(
            Recording(), SinkSpec("spawn", str(port)), ViewerConfig(bind="127.0.0.2")
        )
    finally:
        listener.close()
    assert urls == [f"rerun+http://127.0.0.2:{port}/proxy"]
    assert opened.viewer is None


def _fake_viewer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, script: str) -> Path:
    """Make spawn_viewer run `script` (sh) as the viewer, with its temp files in tmp_path."""
    import tempfile

    from capture_service.viewer import sink

    exe = tmp_path / "fake-rerun"
    exe.write_text("#!/bin/sh\n" + script)
    exe.chmod(0o755)
    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setattr(sink, "viewer_executable", lambda: str(exe))
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    monkeypatch.setattr(sink, "STOP_TIMEOUT_S", 0.3)
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setenv("PIDFILE", str(tmp_path / "pid"))
    return temp


@pytest.mark.skipif(sys.platform == "win32", reason="a POSIX shell script stands in for rerun")
def test_a_viewer_that_fails_is_reported_and_its_log_removed(tmp_path, monkeypatch):
    from capture_service.viewer.sink import spawn_viewer

    temp = _fake_viewer(tmp_path, monkeypatch, "echo 'Error: no usable GPU adapter'\nexit 1\n")
    with pytest.raises(UserError, match="did not start \\(Error: no usable GPU adapter\\)"):
        spawn_viewer(free_port(), ViewerConfig(), timeout_s=5.0)
    assert list(temp.iterdir()) == []


@pytest.mark.skipif(sys.platform == "win32", reason="a POSIX shell script stands in for rerun")
def test_a_viewer_that_never_answers_is_killed_and_reaped(tmp_path, monkeypatch):
    import os

    from capture_service.viewer.sink import spawn_viewer

    # ignores SIGTERM, never listens: terminate() is not enough, kill() is
    temp = _fake_viewer(
        tmp_path, monkeypatch, "echo $$ > \"$PIDFILE\"\ntrap '' TERM\nexec sleep 30\n"
    )
    port = free_port()
    with pytest.raises(UserError, match=f"no answer on port {port}"):
        spawn_viewer(port, ViewerConfig(), timeout_s=1.0)
    pid = int((tmp_path / "pid").read_text())
    with pytest.raises(ProcessLookupError):  # gone and reaped, not a zombie
        os.kill(pid, 0)
    assert list(temp.iterdir()) == []


# --- daemon runs, read back ----------------------------------------------------------------


@pytest.mark.slow
def test_run_with_rerun_save_reads_back(tmp_path):
    """The service logs one set in every_nth; the .rrd holds every camera's depth, IR, cloud,
    Pinhole and pose, and a depth image equal to the one a Zenoh subscriber received."""
    path = tmp_path / "run.rrd"
    port = free_port()
    config = default_mock_config()
    config.viewer.every_nth = 3
    service = CaptureService(config, listen=[endpoint(port)], rerun=parse_spec(f"save={path}"))
    service.start()
    try:
        with CaptureClient(connect=[endpoint(port)]) as client:
            received = images_by_set(client, "capture/mock/cam1/depth/raw")
    finally:
        service.close()
    status = service.viewer_status
    assert status is not None and status["errors"] == 0
    # every set offered was logged or dropped (counted), none lost silently
    assert status["logged"] + status["dropped"] == status["submitted"]
    print("viewer status:", status)

    rrd = read_rrd(path)
    cams = [c.name for c in config.cameras]
    for cam in cams:
        assert {"Transform3D:mat3x3", "Transform3D:translation"} <= rrd[f"/mock/{cam}"]["static"]
        assert "Pinhole:image_from_camera" in rrd[f"/mock/{cam}/image"]["static"]
        for sub in ("image/depth/raw", "image/ir", "cloud/raw"):
            rows = rrd[f"/mock/{cam}/{sub}"]["rows"]
            set_ids = [s for s, _, _ in rows]
            assert all(s % 3 == 0 for s in set_ids), (cam, sub)
            assert len(set(set_ids)) == len(set_ids)
            # one set in three of what was published, give or take a partial set
            assert abs(len(rows) - status["logged"]) <= 3, (cam, sub, len(rows))
        assert f"/mock/stats/fps/{cam}" in rrd
    assert status["logged"] >= 20  # ~30 sets/s for 4 s, one in three

    logged = {s: (rb, i) for s, rb, i in rrd["/mock/cam1/image/depth/raw"]["rows"]}
    common = sorted(set(logged) & set(received))
    assert len(common) >= 10
    for set_id in common[:5]:
        rb, i = logged[set_id]
        np.testing.assert_array_equal(depth_of(rb, i), received[set_id])
        assert rb.column("DepthImage:meter")[i].values[0].as_py() == pytest.approx(1000.0)


@pytest.mark.slow
def test_run_with_the_denoiser_in_a_process_logs_its_denoised_depth(tmp_path):
    """denoiser.isolation process: the supervised worker's denoised depth reaches the
    in-service viewer (only the in-thread stage fed it before), equal to what a Zenoh
    subscriber received, with its point cloud."""
    path = tmp_path / "isolated.rrd"
    port = free_port()
    config = default_mock_config()
    config.denoiser.isolation = "process"
    service = CaptureService(config, listen=[endpoint(port)], rerun=parse_spec(f"save={path}"))
    received: dict[tuple[str, int], np.ndarray] = {}  # (camera, set) -> denoised depth
    service.start()
    try:
        with CaptureClient(connect=[endpoint(port)]) as client:
            stream = client.subscribe("capture/mock/*/depth/denoised", buffer=64)
            deadline = time.monotonic() + 120  # the worker starts and loads its model first
            while time.monotonic() < deadline and not (
                service.viewer.counters.denoised_logged >= 6 and len(received) >= 6
            ):
                msg = stream.get(timeout=0.2)
                if msg is not None:
                    received[(msg.meta["camera"], int(msg.meta["set"]))] = msg.image.copy()
    finally:
        service.close()
    status = service.viewer_status
    assert status is not None and status["errors"] == 0
    assert status["denoised_logged"] >= 6, status

    rrd = read_rrd(path)
    cams = [c.name for c in config.cameras]
    logged = {
        (cam, s): (rb, i)
        for cam in cams
        for s, rb, i in rrd.get(f"/mock/{cam}/image/depth/denoised", {"rows": []})["rows"]
    }
    assert len(logged) == status["denoised_logged"], (len(logged), status)
    common = sorted(set(logged) & set(received))
    assert common, (sorted(logged), sorted(received))
    for key in common:
        rb, i = logged[key]
        np.testing.assert_array_equal(depth_of(rb, i), received[key])
    assert any(rrd.get(f"/mock/{cam}/cloud/denoised", {"rows": []})["rows"] for cam in cams)


@pytest.mark.slow
def test_view_logs_a_running_service(tmp_path, service_process):
    port = free_port()
    service = service_process("run", "--listen", endpoint(port), "--duration", "20")
    path = tmp_path / "view.rrd"
    result = run_cli(
        "view", "--connect", endpoint(port), "--rerun", f"save={path}", "--duration", "3",
        "--timeout", "15", timeout=60,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr + service.output
    rrd = read_rrd(path)
    for cam in ("cam0", "cam1", "cam2", "cam3"):
        assert "Pinhole:image_from_camera" in rrd[f"/mock/{cam}/image"]["static"]
        assert "Transform3D:translation" in rrd[f"/mock/{cam}"]["static"]
        for sub in ("image/depth/raw", "image/ir", "cloud/raw"):
            rows = rrd[f"/mock/{cam}/{sub}"]["rows"]
            assert len(rows) >= 5, (cam, sub, len(rows))
            assert all(s % 3 == 0 for s, _, _ in rows)
    assert "/mock/stats/fps/cam0" in rrd
