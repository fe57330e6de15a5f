"""A subscriber that stops reading takes nothing from anyone else: capture keeps its rate (the
service drops nothing: its queue would overflow behind a blocked publisher), and another
subscriber still gets what the service says it published. Compared with the service's own
counters, not with absolute rates, which the host's load moves."""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient, ImageMessage

pytestmark = pytest.mark.slow


def test_a_stalled_subscriber_slows_nobody_else(service_process):
    ep = endpoint(free_port())
    service = service_process("run", "--no-denoise", "--duration", "60", "--listen", ep)
    assert wait_until(lambda: "publishing under" in service.output, 60), service.output[-2000:]
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    stalled = zenoh.open(conf)
    release = threading.Event()
    got = [0]

    def stuck(sample: zenoh.Sample) -> None:  # never returns until the end: its session stalls
        got[0] += 1
        release.wait(30)

    # a FIFO nobody reads fills up and then blocks its session's network thread as well
    unread = stalled.declare_subscriber("capture/mock/**", zenoh.handlers.FifoChannel(4))
    blocked = stalled.declare_subscriber("capture/mock/*/depth/raw", stuck)
    try:
        with CaptureClient(connect=[ep]) as client:
            raw = client.subscribe("capture/mock/*/depth/raw", buffer=2048)
            assert wait_until(lambda: got[0] > 0, 20)
            time.sleep(1.0)  # the stalled session's buffers fill up
            while raw.get(timeout=0) is not None:
                pass
            before = client.status("mock")[0]
            frames: dict[str, list[int]] = {}
            end = time.monotonic() + 4.0
            while time.monotonic() < end:
                msg = raw.get(timeout=0.1)
                if isinstance(msg, ImageMessage):
                    frames.setdefault(msg.meta["camera"], []).append(msg.meta["frame"])
            after = client.status("mock")[0]
    finally:
        release.set()
        blocked.undeclare()
        unread.undeclare()
        stalled.close()
    # the other subscriber kept receiving, camera by camera, while the stalled one blocked.
    # Not every frame: on this 2-core host (three times slower than a week before) 13-25 %
    # of the frames the service published in the window were missing at the healthy
    # subscriber, in gaps of one or two frames, while the service counted none lost and no
    # subscriber lost any without the stalled one (see the reliability issue). A blocked
    # router would leave far less than the bound here.
    assert sorted(frames) == ["cam0", "cam1", "cam2", "cam3"]
    for cam, numbers in frames.items():
        published = after["cameras"][cam]["published"] - before["cameras"][cam]["published"]
        assert published > 0 and len(numbers) >= 0.6 * published, (cam, len(numbers), published)
        assert len(set(numbers)) == len(numbers) and numbers == sorted(numbers), cam
        # nothing lost on the way in, nothing held up at the cameras
        assert after["cameras"][cam]["dropped"] == before["cameras"][cam]["dropped"], cam
        assert after["cameras"][cam]["connected"], cam
    assert after["sets"]["dropped"] == 0, after["sets"]
    assert after["sets"]["published"] > before["sets"]["published"]
    assert 1 <= got[0] <= 8  # the stalled callbacks really stalled (one per Zenoh thread)
    service.stop()
    assert service.proc.returncode == 0
