"""A denoise worker killed mid-stream: a stand-alone one takes nothing with it, and one the
service supervises (`denoiser.isolation: process`) comes back, counted."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient, ImageMessage

pytestmark = pytest.mark.slow


def _count(stream, seconds: float) -> int:
    n, end = 0, time.monotonic() + seconds
    while time.monotonic() < end:
        n += isinstance(stream.get(timeout=0.1), ImageMessage)
    return n


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_killed_stand_alone_worker_leaves_the_raw_streams_running(service_process):
    ep = endpoint(free_port())
    service = service_process("run", "--no-denoise", "--duration", "60", "--listen", ep)
    worker = service_process("denoise", "--connect", ep, "--duration", "60")
    with CaptureClient(connect=[ep]) as client:
        raw = client.subscribe("capture/mock/cam0/depth/raw", buffer=256)
        den = client.subscribe("capture/mock/*/depth/denoised", buffer=64)
        assert wait_until(lambda: den.get(timeout=0.2) is not None, 60), worker.output[-2000:]
        worker.proc.send_signal(signal.SIGKILL)
        worker.proc.wait(10)
        assert wait_until(lambda: not client.denoise_workers(timeout=0.5), 10)
        _count(raw, 0.5)
        assert _count(raw, 2.0) > 45  # about 30 a second go on
        status = client.status("mock")[0]
    assert status["sets"]["dropped"] == 0 and all(c["connected"] for c in status["cameras"].values())  # fmt: skip
    service.stop()
    assert service.proc.returncode == 0, service.output[-2000:]


def test_a_supervised_worker_is_restarted_and_counted(service_process, tmp_path: Path):
    ep = endpoint(free_port())
    config = tmp_path / "isolated.yaml"
    config.write_text("denoiser: {isolation: process}\n")
    service = service_process("run", "--config", str(config), "--duration", "90", "--listen", ep)
    with CaptureClient(connect=[ep]) as client:
        raw = client.subscribe("capture/mock/cam0/depth/raw", buffer=256)
        den = client.subscribe("capture/mock/*/depth/denoised", buffer=64)
        assert wait_until(lambda: den.get(timeout=0.2) is not None, 90), service.output[-3000:]
        first = client.status("mock")[0]["denoiser"]
        assert first["isolation"] == "process" and first["worker"]["running"]
        assert first["worker"]["restarts"] == 0
        pid = first["worker"]["pid"]
        os.kill(pid, signal.SIGKILL)
        _count(raw, 0.5)
        assert _count(raw, 2.0) > 45  # raw goes on while the worker is gone

        def restarted() -> bool:
            w = client.status("mock")[0]["denoiser"]["worker"]
            return w["restarts"] == 1 and w["running"] and w["pid"] != pid

        assert wait_until(restarted, 60), service.output[-3000:]
        while den.get(timeout=0) is not None:  # what came before the restart
            pass
        assert wait_until(lambda: den.get(timeout=0.2) is not None, 60)  # denoising again
        worker = client.status("mock")[0]["denoiser"]["worker"]
        assert worker["last_exit"] == -signal.SIGKILL
    service.stop()
    assert service.proc.returncode == 0, service.output[-2000:]
    assert "ended with signal SIGKILL; raw streams go on" in service.output
    assert not _alive(worker["pid"])  # the service ended its worker too


def test_a_supervised_worker_does_not_outlive_a_killed_service(service_process, tmp_path: Path):
    ep = endpoint(free_port())
    config = tmp_path / "isolated.yaml"
    config.write_text("denoiser: {isolation: process}\n")
    service = service_process("run", "--config", str(config), "--duration", "90", "--listen", ep)
    with CaptureClient(connect=[ep]) as client:
        assert wait_until(lambda: (s := client.status("mock", timeout=0.5)) and s[0]["denoiser"]["worker"]["running"], 90)  # fmt: skip
        pid = client.status("mock")[0]["denoiser"]["worker"]["pid"]
    service.proc.send_signal(signal.SIGKILL)
    service.proc.wait(10)
    assert wait_until(lambda: not _alive(pid), 15)  # it noticed and stopped
