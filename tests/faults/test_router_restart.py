"""The lab's router restarts mid-stream: the service and a subscriber, both its clients,
reconnect by themselves and the frames flow again; the service never stops."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient, ImageMessage

pytestmark = pytest.mark.slow


def _received(stream, seconds: float) -> int:
    n, end = 0, time.monotonic() + seconds
    while time.monotonic() < end:
        n += isinstance(stream.get(timeout=0.1), ImageMessage)
    return n


def test_service_and_subscriber_reconnect_after_the_router_restarts(service_process, tmp_path: Path):  # fmt: skip
    hub = endpoint(free_port())
    router = service_process("router", "--listen", hub, "--duration", "120")
    assert wait_until(lambda: "listening on" in router.output, 30), router.output
    config = tmp_path / "client.yaml"
    config.write_text(f"zenoh: {{mode: client, listen: [], connect: ['{hub}']}}\ndenoiser: {{enabled: false}}\n")  # fmt: skip
    service = service_process("run", "--config", str(config), "--duration", "120")
    with CaptureClient(connect=[hub], mode="client") as client:
        raw = client.subscribe("capture/mock/cam1/depth/raw", buffer=256)
        assert wait_until(lambda: raw.get(timeout=0.2) is not None, 60), service.output[-2000:]
        assert _received(raw, 1.0) > 20
        router.proc.send_signal(signal.SIGKILL)
        router.proc.wait(10)
        assert _received(raw, 1.5) == 0  # the router is gone: nothing arrives
        router = service_process("router", "--listen", hub, "--duration", "120")
        assert wait_until(lambda: raw.get(timeout=0.2) is not None, 30), service.output[-2000:]
        assert _received(raw, 2.0) > 45  # flowing again at about 30 a second
        status = client.status("mock", timeout=5)
        assert status and status[0]["cameras"]["cam1"]["connected"]
    assert service.proc.poll() is None  # it rode it out
    service.stop()
    router.stop()
    assert service.proc.returncode == 0, service.output[-2000:]
