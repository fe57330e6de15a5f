"""A service or router stopped while a subscriber is connected starts again at once on the same
port; a port another program listens on is still refused in one line."""

from __future__ import annotations

import errno
import socket
import subprocess
import sys
import time

import pytest
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient, ImageMessage
from capture_service.transport.session import port_listened_on

pytestmark = pytest.mark.slow

# generous for a loaded 2-core machine: a start takes about 3 s, and the bug refused at once
FIRST_FRAME_S = 30.0


def plain_bind_refused(port: int) -> bool:
    """Whether a bind without SO_REUSEADDR is refused: the port holds a closed connection in
    TIME_WAIT (or a listener)."""
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def time_wait_port() -> int:
    """A port with nothing listening on it and a connection its own side closed first, in
    TIME_WAIT (as a service leaves behind that stopped with a subscriber connected)."""
    with socket.socket() as listener:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        port = listener.getsockname()[1]
        with socket.create_connection(("127.0.0.1", port)) as client:
            accepted, _ = listener.accept()
            accepted.close()  # this side first: TIME_WAIT on `port`
            client.recv(1)  # the peer's end of stream, then it closes too
    return port


def test_the_probe_refuses_a_listener_and_passes_through_time_wait():
    with socket.socket() as listener:
        listener.bind(("0.0.0.0", 0))
        listener.listen()
        port = listener.getsockname()[1]
        assert port_listened_on("127.0.0.1", port)  # also behind a wildcard listener
        assert port_listened_on("0.0.0.0", port)
    port = time_wait_port()
    assert plain_bind_refused(port)  # what the old probe did: refused
    assert not port_listened_on("127.0.0.1", port)


def first_frame(client: CaptureClient, service, timeout: float) -> float | None:
    """Seconds until the client gets a depth frame; None when the service exits or the time
    is over."""
    stream = client.subscribe("capture/mock/cam0/depth/raw")
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout and service.proc.poll() is None:
        if isinstance(stream.get(timeout=0.1), ImageMessage):
            return time.monotonic() - t0
    return None


def test_the_service_starts_again_at_once_on_the_same_port(service_process):
    port = free_port()
    time_waits = 0
    for attempt in range(4):  # the first start and three restarts
        service = service_process("run", "--no-denoise", "--listen", endpoint(port))
        with CaptureClient(connect=[endpoint(port)]) as client:
            seconds = first_frame(client, service, FIRST_FRAME_S)
            assert seconds is not None, (attempt, service.output[-2000:])
            service.stop()  # SIGINT while the subscriber is still connected
        assert service.proc.returncode == 0, (attempt, service.output[-2000:])
        time_waits += plain_bind_refused(port)
    # the restarts met what the bug tripped on: the port held closed connections, no listener
    assert time_waits > 0


def test_a_port_another_program_listens_on_is_still_refused_in_one_line():
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        port = listener.getsockname()[1]
        result = subprocess.run(
            [sys.executable, "-m", "capture_service", "run", "--no-denoise", "--duration", "5",
             "--listen", endpoint(port)],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    assert result.returncode == 2, result.stderr[-2000:]
    errors = [line for line in result.stderr.splitlines() if "error" in line]
    assert errors == [
        f"capture-service: error: cannot listen on {endpoint(port)}: the port is in use (is a "
        "capture service already running?); stop that process or pick another --listen endpoint"
    ], result.stderr
    assert "Traceback" not in result.stderr


def test_the_router_starts_again_at_once_on_the_same_port(service_process):
    port = free_port()
    for attempt in range(2):
        router = service_process("router", "--listen", endpoint(port))
        with CaptureClient(connect=[endpoint(port)]) as client:
            connected = wait_until(lambda: bool(client.session.info.routers_zid()), 20)
            assert connected and router.proc.poll() is None, (attempt, router.output[-2000:])
            router.stop()  # while the client is connected
        assert router.proc.returncode == 0, (attempt, router.output[-2000:])
