"""The service under systemd's notify protocol: READY once it publishes, the watchdog fed
while it runs, STOPPING when it stops; nothing sent (and nothing breaks) without systemd."""

from __future__ import annotations

import itertools
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import endpoint, free_port

pytestmark = pytest.mark.slow


def test_ready_watchdog_and_stopping_reach_the_notify_socket(tmp_path: Path):
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.5)
    env = dict(os.environ, NOTIFY_SOCKET=str(path), WATCHDOG_USEC="600000")  # 0.6 s
    proc = subprocess.Popen(
        [sys.executable, "-m", "capture_service", "run", "--no-denoise", "--duration", "6",
         "--listen", endpoint(free_port())],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    messages: list[tuple[float, str]] = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                messages.append((time.monotonic(), sock.recv(4096).decode()))
            except TimeoutError:
                continue
        while True:  # what was sent before it exited
            try:
                messages.append((time.monotonic(), sock.recv(4096).decode()))
            except (TimeoutError, BlockingIOError):
                break
        assert proc.wait(30) == 0, proc.stderr.read().decode()[-2000:] if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        sock.close()
    texts = [m for _, m in messages]
    ready = [i for i, m in enumerate(texts) if "READY=1" in m.splitlines()]
    assert len(ready) == 1 and "STATUS=publishing 4 cameras of rig mock" in texts[ready[0]]
    pings = [t for t, m in messages if m == "WATCHDOG=1"]
    # fed at a third of the period for the whole run (about 6 s / 0.2 s)
    assert len(pings) >= 15, texts
    assert max(b - a for a, b in itertools.pairwise(pings)) < 0.6 * 2  # never starved
    assert any(m.startswith("STATUS=cam0 ") for m in texts)  # the stats line
    assert texts[-1] == "STOPPING=1" or "STOPPING=1" in texts[-3:]
    assert texts.index("STOPPING=1") > ready[0]


def test_without_systemd_nothing_is_sent_and_nothing_breaks(monkeypatch):
    from capture_service.systemd import Notifier

    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    monkeypatch.setenv("WATCHDOG_PID", "1")  # another process's watchdog
    notifier = Notifier()
    assert not notifier.enabled and notifier.watchdog_s is None
    notifier.notify("READY=1")  # a no-op
    monkeypatch.setenv("NOTIFY_SOCKET", "/nonexistent/notify.sock")
    broken = Notifier()
    broken.notify("READY=1")  # one warning, no exception
    broken.notify("WATCHDOG=1")
