"""Liveliness tokens: a consumer connected to the service sees each camera appear, vanish
when it is unplugged and come back, and the rig's own token go with the service."""

from __future__ import annotations

import threading

import pytest
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient
from capture_service.config import parse_config
from capture_service.service import CaptureService

pytestmark = pytest.mark.slow

CONFIG = """
denoiser: {enabled: false}
cameras:
  - {name: cam0, serial: S0, sync_role: master}
  - {name: cam1, serial: S1, sync_role: slave}
  - {name: cam2, serial: S2, sync_role: slave, mock: {disconnect_at_s: 2.5, disconnect_for_s: 2.0}}
  - {name: cam3, serial: S3, sync_role: slave}
"""


def test_camera_tokens_follow_the_cameras_and_the_rig_token_the_service():
    port = free_port()
    service = CaptureService(parse_config(CONFIG), listen=[endpoint(port)])
    events: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def record(key: str, alive: bool) -> None:
        with lock:
            events.append((key, alive))

    def seen(key: str, alive: bool) -> bool:
        with lock:
            return (key, alive) in events

    with CaptureClient(connect=[endpoint(port)]) as client:
        try:
            service.start()
            watcher = client.watch_alive("capture/mock/*/@alive", record)
            rig_watcher = client.watch_alive("capture/*/@alive", record)
            assert wait_until(lambda: len(client.cameras_alive("mock")) == 4, 30)
            assert client.cameras_alive() == [("mock", f"cam{i}") for i in range(4)]
            cam2 = "capture/mock/cam2/@alive"
            assert wait_until(lambda: seen(cam2, False), 20), events  # unplugged
            assert ("mock", "cam2") not in client.cameras_alive("mock")
            assert len(client.cameras_alive("mock")) == 3  # the others stay
            with lock:
                gone_at = events.index((cam2, False))
            assert wait_until(lambda: events[gone_at + 1 :].count((cam2, True)) > 0, 20), events
            assert wait_until(lambda: len(client.cameras_alive("mock")) == 4, 10)
        finally:
            service.close()
        # the service is gone: every token with it
        assert wait_until(lambda: seen("capture/mock/@alive", False), 10), events
        assert wait_until(lambda: not client.cameras_alive("mock", timeout=0.5), 10)
        with lock:
            others = [k for k, _ in events if "cam2" not in k and k != "capture/mock/@alive"]
        # cameras other than cam2 appeared once and vanished once (at the end)
        assert sorted(set(others)) == [f"capture/mock/cam{i}/@alive" for i in (0, 1, 3)]
        watcher.undeclare()
        rig_watcher.undeclare()
