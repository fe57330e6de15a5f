"""Recording started and stopped remotely (`@control/record/start|stop`, `record start|stop`):
what works, and every bad request refused with an error reply that changes nothing."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient
from capture_service.config import default_mock_config
from capture_service.recording.format import RecordingReader
from capture_service.service import CaptureService

pytestmark = pytest.mark.slow
CAMERAS = ["cam0", "cam1", "cam2", "cam3"]


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[CaptureService, str, Path]]:  # fmt: skip
    root = tmp_path_factory.mktemp("control") / "recordings"
    config = default_mock_config()
    config.denoiser.enabled = False
    config.recorder.directory = root
    port = free_port()
    svc = CaptureService(config, listen=[endpoint(port)])
    svc.start()
    try:
        yield svc, endpoint(port), root
    finally:
        svc.close()


def _request(client: CaptureClient, name: str, payload: bytes) -> dict:
    replies = list(client.session.get(f"capture/mock/@control/record/{name}", payload=payload, timeout=10))  # fmt: skip
    assert len(replies) == 1 and replies[0].ok is not None
    return json.loads(replies[0].ok.payload.to_bytes())


def test_a_recording_started_and_stopped_remotely(service):
    svc, ep, root = service
    with CaptureClient(connect=[ep]) as client:
        reply = client.start_recording("mock", "lab1", every=2)
        assert reply["ok"], reply
        assert reply["folder"] == str((root / "lab1").resolve())
        assert reply["recorder"]["state"] == "recording"
        assert wait_until(lambda: svc.status().to_wire()["recorder"]["sets_written"] >= 6, 30)
        again = client.start_recording("mock", "lab2")
        assert not again["ok"] and "already recording to" in again["error"]
        assert not (root / "lab2").exists()
        stopped = client.stop_recording("mock")
        assert stopped["ok"] and stopped["recorder"]["state"] == "finished"
        assert stopped["recorder"]["sets_written"] >= 6
        assert not client.stop_recording("mock")["ok"]  # nothing to stop now
    sets = list(RecordingReader(root / "lab1").sets())
    assert len(sets) == stopped["recorder"]["sets_written"]
    assert all(s.set_id % 2 == 0 and sorted(s.cameras) == CAMERAS for s in sets)
    assert svc.status().to_wire()["recorder"]["state"] == "finished"


def test_a_timed_recording_stops_by_itself(service):
    svc, ep, root = service
    with CaptureClient(connect=[ep]) as client:
        reply = client.start_recording("mock", str(root / "timed"), duration_s=1.0)
        assert reply["ok"], reply
        assert wait_until(lambda: svc.status().to_wire()["recorder"]["state"] == "finished", 20)
    assert svc.status().to_wire()["recorder"]["sets_written"] > 0


@pytest.mark.parametrize(
    ("payload", "error"),
    [
        (b"{not json", "not JSON"),
        (b"[1, 2]", "must be a JSON object"),
        (b"{}", 'needs "path"'),
        (json.dumps({"path": "x", "format": "mp4"}).encode(), "unknown key 'format'"),
        (json.dumps({"path": "x", "every": "2"}).encode(), "every must be a whole number"),
        (json.dumps({"path": "x", "every": 0}).encode(), "every must be positive"),
        (json.dumps({"path": "x", "duration_s": True}).encode(), "duration_s must be a number"),
        (json.dumps({"path": "/etc/evil"}).encode(), "is outside the folders"),
        (json.dumps({"path": "../escape"}).encode(), "is outside the folders"),
        (json.dumps({"path": "x" * 20_000}).encode(), "at most 16384"),
        (b"\xff\xfe garbage", "not JSON"),
    ],
)
def test_a_bad_request_gets_an_error_reply_and_changes_nothing(service, payload: bytes, error: str):  # fmt: skip
    svc, ep, root = service
    before = svc.status().to_wire()
    with CaptureClient(connect=[ep]) as client:
        reply = _request(client, "start", payload)
        assert reply == {"ok": False, "error": reply["error"]} and error in reply["error"], reply
    after = svc.status().to_wire()
    assert after["recorder"]["state"] == before["recorder"]["state"]
    assert not (root.parent / "escape").exists() and not Path("/etc/evil").exists()
    assert after["sets"]["published"] > before["sets"]["published"] or wait_until(
        lambda: svc.status().to_wire()["sets"]["published"] > before["sets"]["published"], 5
    )  # still publishing


def test_record_start_and_stop_from_the_command_line(service):
    svc, ep, root = service

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "capture_service", "record", *args, "--connect", ep],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip

    started = cli("start", "cli-run", "--every", "3")
    assert started.returncode == 0, started.stderr
    assert f"recording to {(root / 'cli-run').resolve()}" in started.stdout
    assert wait_until(lambda: svc.status().to_wire()["recorder"]["sets_written"] >= 2, 30)
    refused = cli("start", "other")
    lines = refused.stderr.strip().splitlines()
    assert refused.returncode == 2 and len(lines) == 1 and "already recording" in lines[0]
    stopped = cli("stop")
    assert stopped.returncode == 0 and "sets written" in stopped.stdout, stopped.stderr
    outside = cli("start", "/tmp/elsewhere")
    assert outside.returncode == 2 and "outside the folders" in outside.stderr


def test_nobody_answering_is_one_clear_error():
    with CaptureClient(connect=[endpoint(free_port())]) as client:
        reply = client.stop_recording("nothing-here", timeout=0.5)
    assert not reply["ok"] and "no service answered" in reply["error"]
