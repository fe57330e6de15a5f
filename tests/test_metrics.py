"""Prometheus metrics of a running service: scraped over HTTP and parsed with the official
client's parser, the figures agree with the status topic's."""

from __future__ import annotations

import socket
import time
import urllib.request

import pytest
from conftest import endpoint, free_port, wait_until
from prometheus_client.parser import text_string_to_metric_families

from capture_service.config import default_mock_config
from capture_service.errors import ConfigError
from capture_service.service import CaptureService

pytestmark = pytest.mark.slow


def _scrape(port: int) -> dict[str, dict[tuple[tuple[str, str], ...], float]]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as reply:
        assert reply.status == 200
        assert reply.headers["Content-Type"].startswith("text/plain")
        text = reply.read().decode()
    out: dict[str, dict[tuple[tuple[str, str], ...], float]] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            out.setdefault(sample.name, {})[tuple(sorted(sample.labels.items()))] = sample.value
    return out


def test_metrics_are_the_status_figures_in_prometheus_form(tmp_path):
    config = default_mock_config()
    config.denoiser.enabled = False
    config.recorder.directory = tmp_path / "rec"
    config.metrics.port = free_port()
    with CaptureService(config, listen=[endpoint(free_port())]) as service:
        assert service.metrics.bind == "127.0.0.1"
        assert service.metrics._server.server_address[0] == "127.0.0.1"  # loopback only
        assert wait_until(lambda: service.status()["sets"]["published"] > 30, 60)
        first = _scrape(config.metrics.port)
        status = service.status()
        t_first = time.monotonic()
        time.sleep(1.5)
        fps_before = service.status()["cameras"]["cam0"]["fps"]
        second = _scrape(config.metrics.port)
        fps_after = service.status()["cameras"]["cam0"]["fps"]
        window_s = time.monotonic() - t_first
        counted = service.status()["cameras"]["cam0"]["published"] - status["cameras"]["cam0"]["published"]  # fmt: skip
        service.start_recording(tmp_path / "rec" / "a")
        assert wait_until(lambda: service.status()["recorder"]["sets_written"] > 2, 30)
        third = _scrape(config.metrics.port)
    cam0 = (("camera", "cam0"), ("rig", "mock"))
    published = first["capture_camera_frames_published_total"][cam0]
    assert 0 < published <= status["cameras"]["cam0"]["published"]
    assert second["capture_camera_frames_published_total"][cam0] > published  # a counter grows
    # the gauge is the status's frames per second of this camera (read at the scrape), and
    # that agrees with the camera's own counter over the same seconds: not per set of four
    # cameras, not a count, not per stats interval (about 30 here; the host's load moves it)
    fps = second["capture_camera_fps"][cam0]
    assert fps in (fps_before, fps_after), (fps, fps_before, fps_after)
    assert 0.5 * counted / window_s <= fps <= 2.0 * counted / window_s, (fps, counted, window_s)
    assert second["capture_camera_connected"][cam0] == 1.0
    assert {dict(lbl)["camera"] for lbl in second["capture_camera_fps"]} == {"cam0", "cam1", "cam2", "cam3"}  # fmt: skip
    assert second["capture_sets_published_total"][(("rig", "mock"),)] >= status["sets"]["published"]
    q50 = (("camera", "cam0"), ("quantile", "0.5"), ("rig", "mock"))
    assert 0 < second["capture_camera_publish_latency_seconds"][q50] < 0.5
    assert second["capture_info"][(("rig", "mock"), ("version", status["version"]))] == 1.0
    assert second["capture_denoiser_enabled"][(("rig", "mock"),)] == 0.0
    off = (("rig", "mock"), ("state", "off"))
    recording = (("rig", "mock"), ("state", "recording"))
    assert second["capture_recorder_state"][off] == 1.0
    assert third["capture_recorder_state"][recording] == 1.0 and third["capture_recorder_state"][off] == 0.0  # fmt: skip
    assert third["capture_recorder_sets_written_total"][(("rig", "mock"),)] > 2
    assert third["capture_recorder_disk_free_bytes"][(("rig", "mock"),)] > 0


def test_a_busy_metrics_port_is_one_clear_message():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        config = default_mock_config()
        config.denoiser.enabled = False
        config.metrics.port = taken.getsockname()[1]
        service = CaptureService(config, listen=[endpoint(free_port())])
        with pytest.raises(
            ConfigError, match=r"metrics: cannot listen on 127\.0\.0\.1:\d+ .*--metrics-port"
        ):
            service.start()
        service.close()
