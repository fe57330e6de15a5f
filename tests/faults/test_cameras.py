"""A fault-injected run: drops, a late camera and an unplugged camera."""

from __future__ import annotations

import time
from collections import defaultdict
from pathlib import Path

import pytest
from conftest import endpoint, free_port
from test_service_e2e import Collector, published_counts

from capture_service.client import CaptureClient

pytestmark = pytest.mark.slow

CONFIG = """
rig: mock
zenoh:
  listen: [{listen}]
  connect: [{connect}]
cameras:
  - {{name: cam0, serial: S0, sync_role: master}}
  - {{name: cam1, serial: S1, sync_role: slave, mock: {{drop_probability: 0.05}}}}
  - {{name: cam2, serial: S2, sync_role: slave, mock: {{late_probability: 0.05, late_ms: 120}}}}
  - {{name: cam3, serial: S3, sync_role: slave, mock: {{disconnect_at_s: 2.0, disconnect_for_s: 3.0}}}}
mock: {{seed: 3}}
status_interval_s: 0.5
"""


def test_faults_keep_the_other_cameras_streaming_and_the_unplugged_one_returns(
    tmp_path, service_process
):
    client_port, service_port = free_port(), free_port()
    cfg = tmp_path / "faults.yaml"
    cfg.write_text(CONFIG.format(listen=endpoint(service_port), connect=endpoint(client_port)))
    with CaptureClient(listen=[endpoint(client_port)], connect=[]) as client:
        collector = Collector(client, "capture/mock/**", keep_every=10**9)
        info = client.subscribe("capture/mock/cam3/info", buffer=64)
        service = service_process("run", "--config", str(cfg), "--duration", "10")
        assert service.wait(60) == 0, service.output[-3000:]
        time.sleep(0.5)
        collector.stop()
        infos = []
        while (msg := info.get(timeout=0.2)) is not None:
            infos.append(msg.data)

    published = published_counts(service.output)
    arrivals: dict[str, list[int]] = defaultdict(list)  # t_pub of raw depth per camera
    for key, meta, _ in collector.images:
        if key.endswith("/depth/raw"):
            arrivals[meta["camera"]].append(meta["t_pub_ns"])
    start = min(min(v) for v in arrivals.values())

    def rate(cam: str, t0: float, t1: float) -> float:
        n = sum(1 for t in arrivals[cam] if start + t0 * 1e9 <= t < start + t1 * 1e9)
        return n / (t1 - t0)

    # the healthy cameras keep their rate while cam3 is away (2 s .. 5 s), and cam3 comes back
    # on its own and streams again at theirs. Relative to the rate before: on a host too slow
    # to render the mock rig in real time every camera runs below 30 fps, and did before too.
    before = {cam: rate(cam, 0.2, 1.8) for cam in ("cam0", "cam2")}
    assert rate("cam0", 2.5, 4.5) > max(20, 0.85 * before["cam0"]), before
    assert rate("cam2", 2.5, 4.5) > max(18, 0.8 * before["cam2"]), before
    assert rate("cam3", 2.5, 4.5) == 0
    assert rate("cam3", 6.5, 8.5) > max(20, 0.85 * rate("cam0", 6.5, 8.5))
    for cam, n in published.items():
        assert len(arrivals[cam]) >= 0.99 * n

    framesets = [m.data for m in collector.json if m.key == "capture/mock/frameset"]
    during = [fs for fs in framesets if start + 2.6e9 <= fs["t_sync_ns"] < start + 4.5e9]
    assert during and all("cam3" in fs["missing"] for fs in during)
    assert all("cam3" not in fs["frames"] for fs in during)

    statuses = [m.data for m in collector.json if m.key == "capture/mock/status"]
    assert any(s["cameras"]["cam3"]["connected"] is False for s in statuses)
    final = statuses[-1]["cameras"]
    assert final["cam3"]["connected"] is True and final["cam3"]["reconnects"] >= 1
    assert final["cam3"]["restarts"] >= 1  # its frame counter restarted
    assert final["cam1"]["dropped"] > 0 and final["cam0"]["dropped"] == 0
    assert final["cam2"]["late"] > 0
    assert final["cam3"]["missing_from_sets"] > 60
    # drops, late frames and a replug are no reason to doubt the hardware sync
    assert all(s["sync"]["problems"] == [] for s in statuses)
    assert statuses[-1]["sync"]["cameras"]["cam1"]["offset_ms"] is not None
    # the info topic said so too: connected, gone, back (and gone again at shutdown)
    states = [i["connected"] for i in infos]
    first_loss = states.index(False)
    assert True in states[first_loss:]


def test_a_slave_without_its_sync_cable_is_reported(tmp_path, service_process):
    from conftest import wait_until

    from capture_service.config import load_config

    config = Path(__file__).parents[2] / "deploy" / "mock-rig-sync-fault.yaml"
    assert not load_config(config).cameras[2].mock.sync_cable
    port = free_port()
    service = service_process(
        "run", "--config", str(config), "--listen", endpoint(port), "--duration", "60"
    )
    with CaptureClient(connect=[endpoint(port)]) as client:

        def reported() -> list[dict]:
            # the service denoises beside four cameras: on a loaded 2-core host an answer
            # can take more than a second
            answers = client.status("mock", timeout=3.0)
            return answers[0]["sync"]["problems"] if answers else []

        assert wait_until(lambda: reported() != [], 40), service.output[-2000:]
        problems = reported()
    service.stop()
    assert [(p["camera"], p["kind"]) for p in problems] == [("cam2", "free_running")]
    assert "sync: cam2 is configured as a sync slave but free-runs" in service.output
