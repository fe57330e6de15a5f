"""Shared fixtures: free loopback ports, service processes that always end, Zenoh clients."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

# Rerun collects usage analytics unless CI is set (its only switch below a user's own config;
# see docs/viewer.md): tests and the services and viewers they start never send any.
os.environ.setdefault("CI", "1")

# small real inputs that ship with the tests (tests/data/README.md: what, where from, licence)
TEST_DATA = Path(__file__).resolve().parent / "data"


def data_file(relative: str) -> Path:
    """A file of tests/data; the calling test (or fixture) skips, naming it, where it is not
    there (a copy of the tests without their data)."""
    path = TEST_DATA / relative
    if not path.is_file():
        pytest.skip(f"{path} is not there (tests/data/README.md lists the files the tests read)")
    return path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (never 7447)."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port != 7447:
            return port


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


class ServiceProcess:
    """`capture-service ...` in a child process; stderr collected for assertions."""

    def __init__(self, args: list[str], log_path: Path) -> None:
        self.log_path = log_path
        self._log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "capture_service", *args],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=env,
        )

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout)
        finally:
            self._log.flush()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                # it hangs: its threads' stacks into the log (faulthandler), then the kill
                self.proc.send_signal(signal.SIGUSR1)
                time.sleep(2)
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()

    @property
    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()


@pytest.fixture
def service_process(tmp_path: Path) -> Iterator[type]:
    started: list[ServiceProcess] = []

    def start(*args: str) -> ServiceProcess:
        proc = ServiceProcess(list(args), tmp_path / f"service-{len(started)}.log")
        started.append(proc)
        return proc

    yield start  # type: ignore[misc]
    for proc in started:
        proc.stop()


def wait_until(predicate: object, timeout: float, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return True
        time.sleep(interval)
    return False


def images_by_set(client: object, key: str, seconds: float = 4.0) -> dict[int, object]:
    """What a `CaptureClient` subscribed to `key` receives for `seconds`: each image by the
    set it belongs to (the last one of a set where the key matches several cameras)."""
    stream = client.subscribe(key, buffer=256)  # type: ignore[attr-defined]
    received: dict[int, object] = {}
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = stream.get(timeout=0.2)
        if msg is not None:
            received[int(msg.meta["set"])] = msg.image.copy()
    return received
