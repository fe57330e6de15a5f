"""Colour through the service: `run --color` and colour in a config publish every camera's
RGB images (and the left imager's colour) under the contract's keys, in the sets of their
depth, to a subscriber connected to the service alone; status and metrics count them."""

from __future__ import annotations

import threading
import urllib.request
from collections import defaultdict
from typing import Any

import numpy as np
import pytest
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient, ImageMessage, JsonMessage
from capture_service.config import default_mock_config, enable_color, parse_config
from capture_service.service import CaptureService
from capture_service.sources.mock.rig import MockRig
from capture_service.transport.wire import WireFormatError, decode_attachment

pytestmark = pytest.mark.slow

CAMERAS = ["cam0", "cam1", "cam2", "cam3"]


class Collector:
    """Drains a stream on a thread: every image's key and attachment, the pixels of some."""

    def __init__(self, client: CaptureClient, key: str, keep: int = 6) -> None:
        self.stream = client.subscribe(key, buffer=1024)
        self.images: list[tuple[str, dict[str, Any]]] = []
        self.kept: dict[tuple[str, int], np.ndarray] = {}
        self.json: list[JsonMessage] = []
        self._keep = keep
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.stream.get(timeout=0.1)
            if isinstance(msg, ImageMessage):
                self.images.append((msg.key, msg.meta))
                kind = msg.key.rsplit("/", 1)[-1]
                if kind in ("color", "ir") and sum(k[0] == msg.key for k in self.kept) < self._keep:
                    self.kept[(msg.key, msg.meta["frame"])] = msg.image.copy()
            elif isinstance(msg, JsonMessage):
                self.json.append(msg)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def test_run_color_publishes_every_cameras_colour_in_the_sets_of_its_depth(service_process):
    port = free_port()
    service = service_process(
        "run", "--color", "both", "--no-denoise", "--duration", "25", "--listen", endpoint(port),
    )  # fmt: skip
    with CaptureClient(connect=[endpoint(port)]) as client:
        assert wait_until(lambda: bool(client.status("mock", timeout=0.5)), 40), service.output
        info = client.camera_info("mock", "cam1")
        collector = Collector(client, "capture/mock/**")
        assert wait_until(
            lambda: sum(k.endswith("/color") for k, _ in collector.images) >= 4 * 90, 30
        ), service.output[-2000:]
        collector.stop()
        statuses = [m.data for m in collector.json if m.key == "capture/mock/status"]
    service.stop()
    assert service.proc.returncode == 0, service.output[-2000:]

    # camera info: the RGB camera's own lens and its extrinsics from the calibration
    assert info is not None and info["ir_format"] == "rgb8"
    color_info = info["color"]
    assert (color_info["width"], color_info["height"], color_info["fps"]) == (640, 360, 30)
    assert color_info["intrinsics"]["fx"] != info["intrinsics"]["fx"]
    T = np.array(color_info["extrinsics"]["T_color_depth"]).reshape(4, 4)
    assert 0.014 < np.linalg.norm(T[:3, 3]) < 0.016 and color_info["genlocked"] is False

    depth: dict[tuple[str, int], dict[str, Any]] = {}
    colour: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for key, meta in collector.images:
        if key.endswith("/depth/raw"):
            depth[(meta["camera"], meta["frame"])] = meta
        elif key.endswith("/color"):
            assert key == f"capture/mock/{meta['camera']}/color"
            colour[meta["camera"]].append(meta)
        elif key.endswith("/ir"):
            assert meta["format"] == "rgb8" and meta["stream"] == "ir"
    assert sorted(colour) == CAMERAS
    for cam, metas in colour.items():
        assert all(m["format"] == "rgb8" and m["stream"] == "color" and m["stage"] == "raw" for m in metas)  # fmt: skip
        # every depth frame in the window has its colour (the RGB camera runs at 30 fps too)
        window = [f for (c, f) in depth if c == cam and min(m["depth_frame"] for m in metas) <= f <= max(m["depth_frame"] for m in metas)]  # fmt: skip
        assert len(metas) >= 0.98 * len(window), (cam, len(metas), len(window))
        # each colour image is in the set of the depth frame it was paired with
        paired = [m for m in metas if (cam, m["depth_frame"]) in depth]
        assert len(paired) >= 0.95 * len(metas)
        for m in paired:
            twin = depth[(cam, m["depth_frame"])]
            assert (m["set"], m["t_sync_ns"]) == (twin["set"], twin["t_sync_ns"])
            assert abs(m["t_offset_ns"]) <= 1e9 / 30 / 2
            assert m["t_device_ns"] - twin["t_device_ns"] == m["t_offset_ns"]
        # its own counter, one image per RGB frame
        frames = [m["frame"] for m in metas]
        assert len(set(frames)) == len(frames)

    # the pixels are the mock's: the RGB camera's and the left imager's colour of that frame
    rig = MockRig(_colour_config("both"))
    checked = 0
    for (key, frame), image in sorted(collector.kept.items()):
        cam = key.split("/")[2]
        if key.endswith("/color"):
            meta = next(m for m in colour[cam] if m["frame"] == frame)
            shot = rig.cameras[CAMERAS.index(cam)].capture(meta["depth_frame"])
            assert shot.color is not None and shot.color.k == frame
            assert image.shape == (360, 640, 3) and np.array_equal(image, shot.color.image)
        else:
            shot = rig.cameras[CAMERAS.index(cam)].capture(frame)
            assert image.shape == (360, 640, 3) and np.array_equal(image, shot.ir)
        checked += 1
    assert checked >= 16

    # the framesets name each camera's colour frame, and the status counts them
    framesets = [m.data for m in collector.json if m.key == "capture/mock/frameset"]
    assert framesets and all(set(fs["frames"][c]) >= {"frame", "color"} for fs in framesets for c in fs["frames"])  # fmt: skip
    last = statuses[-1]["cameras"]
    for cam in CAMERAS:
        c = last[cam]["color"]
        assert c["published"] > 0 and c["genlocked"] is False and last[cam]["ir_format"] == "rgb8"
        assert -17 < c["offset_ms"]["min"] <= c["offset_ms"]["p50"] <= c["offset_ms"]["max"] < 17


def _colour_config(mode: str) -> Any:
    config = default_mock_config()
    enable_color(config, mode)
    return config


def test_colour_in_a_config_is_published_counted_and_scraped():
    config = parse_config(
        "cameras:\n"
        "  - {name: cam0, serial: A1, sync_role: master, color: {rgb: true, width: 1280, height: 720}}\n"
        "  - {name: cam1, serial: B1, sync_role: slave, color: {rgb: true, align: true}}\n"
        "  - {name: cam2, serial: C1, sync_role: slave}\n"
        "denoiser: {enabled: false}\n"
        "metrics: {port: 0}\n"
    )
    port = free_port()
    with (
        CaptureService(config, listen=[endpoint(port)]) as service,
        CaptureClient(connect=[endpoint(port)]) as client,
    ):
        stream = client.subscribe("capture/mock/*/color", buffer=64)
        got: dict[str, ImageMessage] = {}

        def ready() -> bool:
            msg = stream.get(timeout=0.2)
            if isinstance(msg, ImageMessage):
                got.setdefault(msg.meta["camera"], msg)
            return (
                len(got) >= 2
                and service.status().to_wire()["cameras"]["cam0"]["color"]["published"] > 30
            )

        assert wait_until(ready, 40)
        status = service.status().to_wire()
        metrics = urllib.request.urlopen(f"http://127.0.0.1:{service.metrics.port}/metrics", timeout=5).read().decode()  # fmt: skip
    assert sorted(got) == ["cam0", "cam1"]  # cam2 has no colour
    assert got["cam0"].rgb.shape == (720, 1280, 3) and got["cam0"].meta["aligned"] is False
    assert got["cam1"].rgb.shape == (360, 640, 3) and got["cam1"].meta["aligned"] is True
    assert "color" not in status["cameras"]["cam2"]
    assert 'capture_camera_color_frames_published_total{camera="cam0",rig="mock"}' in metrics
    assert 'capture_camera_color_offset_seconds{camera="cam1",quantile="0.5",rig="mock"}' in metrics
    assert 'camera="cam2"' not in "".join(
        line for line in metrics.splitlines() if "_color_" in line
    )


def test_readers_check_the_colour_keys():
    good = (
        b'{"v":1,"rig":"r","camera":"c","serial":"s","stream":"color","stage":"raw",'
        b'"format":"rgb8","width":2,"height":2,"set":1,"frame":3,"t_device_ns":5,'
        b'"t_sync_ns":6,"t_pub_ns":7,"depth_frame":4,"t_offset_ns":-2000}'
    )
    assert decode_attachment(good)["t_offset_ns"] == -2000
    with pytest.raises(WireFormatError, match="'depth_frame' is -4"):
        decode_attachment(good.replace(b'"depth_frame":4', b'"depth_frame":-4'))
    with pytest.raises(WireFormatError, match=r"'t_offset_ns' is 1\.5"):
        decode_attachment(good.replace(b"-2000", b"1.5"))
    with pytest.raises(WireFormatError, match="'format' is 'y8'"):
        decode_attachment(good.replace(b'"rgb8"', b'"y8"'))
    # the left imager's colour mode is ir in rgb8
    ir = good.replace(b'"color"', b'"ir"').replace(b',"depth_frame":4,"t_offset_ns":-2000', b"")
    assert decode_attachment(ir)["format"] == "rgb8"
