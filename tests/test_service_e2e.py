"""The daemon and a subscriber in two processes on loopback Zenoh."""

from __future__ import annotations

import re
import threading
import time
import zlib
from collections import defaultdict
from typing import Any

import numpy as np
import pytest
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient, ImageMessage, JsonMessage
from capture_service.config import default_mock_config
from capture_service.denoise import SHIPPED_MODEL
from capture_service.health import ServiceStatus
from capture_service.sources.mock.rig import MockRig

pytestmark = pytest.mark.slow

ATTACHMENT_KEYS = {
    "v", "rig", "camera", "serial", "stream", "stage", "format", "width", "height", "set",
    "frame", "t_device_ns", "t_sync_ns", "t_pub_ns",
}  # fmt: skip


class Collector:
    """Drains a stream on a thread; keeps metadata of everything, pixels of a sample."""

    def __init__(self, client: CaptureClient, key: str, keep_every: int = 20) -> None:
        self.stream = client.subscribe(key, buffer=512)
        self.images: list[tuple[str, dict[str, Any], int]] = []  # key, meta, crc32
        self.kept: dict[tuple[str, int], np.ndarray] = {}
        self.json: list[JsonMessage] = []
        self.keep_every = keep_every
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.stream.get(timeout=0.1)
            if isinstance(msg, ImageMessage):
                self.images.append((msg.key, msg.meta, zlib.crc32(msg.image.tobytes())))
                if msg.meta["frame"] % self.keep_every == 0:
                    self.kept[(msg.key, msg.meta["frame"])] = msg.image.copy()
            elif isinstance(msg, JsonMessage):
                self.json.append(msg)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def published_counts(output: str) -> dict[str, int]:
    match = re.search(r"frames ((?:cam\d=\d+ ?)+)", output)
    assert match, output[-2000:]
    return {k: int(v) for k, v in (item.split("=") for item in match.group(1).split())}


def test_subscriber_receives_every_raw_frame_intact(service_process):
    client_port, service_port = free_port(), free_port()
    with CaptureClient(listen=[endpoint(client_port)], connect=[]) as client:
        collector = Collector(client, "capture/mock/**")
        service = service_process(
            "run", "--duration", "10",
            "--listen", endpoint(service_port), "--connect", endpoint(client_port),
        )  # fmt: skip
        # while it runs: camera info answers as a queryable
        assert wait_until(lambda: client.camera_info("mock", "cam2") is not None, 30)
        info = client.camera_info("mock", "cam2")
        assert service.wait(60) == 0, service.output[-3000:]
        time.sleep(0.5)
        collector.stop()

    assert info is not None
    assert info["serial"] == "MOCK00000002" and info["backend"] == "mock"
    assert info["width"] == 640 and info["height"] == 360 and info["depth_scale"] == 0.001
    assert info["sync_role"] == "slave" and len(info["extrinsics"]["T_rig_camera"]) == 16
    assert set(info["intrinsics"]) >= {"fx", "fy", "cx", "cy", "model", "coeffs"}

    published = published_counts(service.output)
    depth = [(k, m, c) for k, m, c in collector.images if k.endswith("/depth/raw")]
    by_cam: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for key, meta, _ in depth:
        assert key == f"capture/mock/{meta['camera']}/depth/raw"
        by_cam[meta["camera"]].append(meta)
    assert sorted(by_cam) == ["cam0", "cam1", "cam2", "cam3"]
    # the service's own account of the run (its last line): no set dropped, and each camera's
    # frames published are its sets' (every set holds each camera's frame but a partial one)
    stopped = re.search(r"stopped: (\d+) sets published \(\d+ complete, (\d+) partial\), (\d+) dropped", service.output)  # fmt: skip
    assert stopped, service.output[-2000:]
    sets_published, sets_partial, sets_dropped = map(int, stopped.groups())
    assert sets_dropped == 0
    for cam, metas in by_cam.items():
        assert abs(published[cam] - sets_published) <= sets_partial + 2, (cam, published, stopped)
        frames = {m["frame"] for m in metas}
        assert len(frames) == len(metas)  # no duplicates
        # the subscriber got what the service says it published ...
        assert len(frames) >= 0.99 * published[cam], (cam, len(frames), published[cam])
        # ... and that is every frame the camera numbered from the first to the last it got
        span = max(frames) - min(frames) + 1
        assert len(frames) >= 0.99 * span, (cam, len(frames), span)

    # attachments follow the contract
    for _, meta, _ in depth:
        assert set(meta) >= ATTACHMENT_KEYS
        assert meta["v"] == 1 and meta["rig"] == "mock" and meta["stream"] == "depth"
        assert meta["stage"] == "raw" and meta["format"] == "z16" and meta["depth_scale"] == 0.001
        assert (meta["width"], meta["height"]) == (640, 360)
        assert meta["serial"] == f"MOCK0000000{meta['camera'][-1]}"
        assert meta["t_pub_ns"] >= meta["t_host_ns"]
    # the frames of one set share its id and rig-aligned time; a synced rig puts frame k of
    # every camera into one set
    sets: dict[int, list[dict[str, Any]]] = defaultdict(list)
    for _, meta, _ in depth:
        sets[meta["set"]].append(meta)
    for metas in sets.values():
        assert len({m["t_sync_ns"] for m in metas}) == 1
        assert len({m["frame"] for m in metas}) == 1
    ir = {(m["camera"], m["frame"]): m for k, m, _ in collector.images if k.endswith("/ir")}
    for _, meta, _ in depth[:200]:
        twin = ir[(meta["camera"], meta["frame"])]
        assert twin["format"] == "y8" and twin["set"] == meta["set"]

    # pixels are byte-equal to what the mock rig renders for that frame (same seed)
    rig = MockRig(default_mock_config())
    checked = 0
    kept = [(k, v) for k, v in sorted(collector.kept.items()) if "/denoised" not in k[0]]
    for (key, frame), image in kept[:24]:
        cam = rig.cameras[int(key.split("/")[2][-1])]
        shot = cam.capture(frame)
        expected = shot.depth if key.endswith("/depth/raw") else shot.ir
        assert image.tobytes() == expected.tobytes(), (key, frame)
        checked += 1
    assert checked == 24

    # framesets: complete and tightly synchronised; status: every camera at 30 fps
    framesets = [m.data for m in collector.json if m.key == "capture/mock/frameset"]
    assert len(framesets) >= 0.99 * min(published.values())
    partial = [(fs["set"], fs["missing"]) for fs in framesets if not fs["complete"]]
    assert len(partial) <= 2 + 0.01 * len(framesets), partial
    skews = sorted(fs["skew_ns"] for fs in framesets)
    assert skews[len(skews) // 2] < 1_000_000  # median under 1 ms
    statuses = [m.data for m in collector.json if m.key == "capture/mock/status"]
    assert len(statuses) >= 6
    # the typed model reads every status the service sent, and gives back the same JSON
    assert all(ServiceStatus.from_wire(s).to_wire() == s for s in statuses)
    first, last = statuses[1], statuses[-2]
    for cam in ("cam0", "cam1", "cam2", "cam3"):
        assert last["cameras"][cam]["connected"] is True and last["cameras"][cam]["fps"] > 0
        assert last["cameras"][cam]["published"] > first["cameras"][cam]["published"]
        assert last["cameras"][cam]["latency_ms"]["p50"] is not None


def test_status_command_reports_a_running_service(service_process):
    port = free_port()
    service = service_process("run", "--duration", "20", "--listen", endpoint(port))
    from capture_service.cli import main

    with CaptureClient(connect=[endpoint(port)]) as client:
        assert wait_until(lambda: bool(client.status("mock", timeout=0.5)), 30)
        (status,) = client.status("mock")
        # images cross between processes on one host through Zenoh's shared memory
        via_shm: list[bool] = []
        sub = client.session.declare_subscriber(
            "capture/mock/cam0/depth/raw", lambda s: via_shm.append(s.payload.as_shm() is not None)
        )
        assert wait_until(lambda: len(via_shm) >= 20, 10)
        sub.undeclare()
        assert sum(via_shm) >= 0.9 * len(via_shm)
    assert status["rig"] == "mock" and set(status["cameras"]) == {"cam0", "cam1", "cam2", "cam3"}
    assert main(["status", "--connect", endpoint(port)]) == 0
    service.stop()
    assert service.proc.returncode == 0
    assert "shutting down" in service.output


def test_listen_command_prints_rates_of_a_running_service(service_process):
    import subprocess
    import sys

    port = free_port()
    service = service_process("run", "--duration", "30", "--listen", endpoint(port))
    with CaptureClient(connect=[endpoint(port)]) as client:
        assert wait_until(lambda: bool(client.status("mock", timeout=0.5)), 30)
    result = subprocess.run(
        [sys.executable, "-m", "capture_service", "listen", "--connect", endpoint(port),
         "--key", "capture/mock/cam1/**", "--duration", "4"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    service.stop()
    assert result.returncode == 0, result.stderr
    out = result.stdout.splitlines()
    lines = [line for line in out if line.startswith("capture/mock/cam1/depth/raw")]
    assert len(lines) >= 3  # at least two intervals and the summary
    rates = [float(line.split()[1]) for line in lines[1:]]
    assert all(r > 10 for r in rates)  # frames flow; exact rates belong to benchmarks
    assert any(line.startswith("summary over") for line in out)
    assert all(line.split()[5] != "-" for line in lines)  # a host→pub latency for raw depth
    assert "\x1b" not in result.stdout  # piped: plain lines
    assert not any(line.startswith("capture/mock/cam0") for line in out)


@pytest.mark.parametrize("flags", [[], ["--no-denoise"]], ids=["default", "no-denoise"])
def test_run_denoises_by_default_with_the_shipped_model(service_process, flags):
    """With no flags the mock rig's depth is denoised by the shipped model on the OpenVINO
    engine; --no-denoise publishes raw depth only. Raw keeps its full rate either way."""
    client_port, service_port = free_port(), free_port()
    with CaptureClient(listen=[endpoint(client_port)], connect=[]) as client:
        collector = Collector(client, "capture/mock/**", keep_every=1000)
        service = service_process(
            "run", "--duration", "8", "--listen", endpoint(service_port),
            "--connect", endpoint(client_port), *flags,
        )  # fmt: skip
        assert service.wait(60) == 0, service.output[-3000:]
        time.sleep(0.3)
        collector.stop()
    denoised = [m for k, m, _ in collector.images if k.endswith("/depth/denoised")]
    raw = defaultdict(int)
    for k, m, _ in collector.images:
        if k.endswith("/depth/raw"):
            raw[m["camera"]] += 1
    published = published_counts(service.output)
    assert all(raw[c] >= 0.99 * published[c] for c in published)
    status = [m.data for m in collector.json if m.key == "capture/mock/status"][-1]["denoiser"]
    if flags:
        assert not denoised and status == {"enabled": False}
    else:
        shipped = f"{SHIPPED_MODEL.stem}@"
        assert denoised and all(m["model"].startswith(shipped) for m in denoised)
        assert status["providers"] == ["OpenVINO CPU (fp32)"]
