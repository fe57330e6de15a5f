"""Prometheus metrics of a running service: scraped over HTTP and parsed with the official
client's parser, the figures agree with the status topic's."""

from __future__ import annotations

import socket
import threading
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
        assert wait_until(lambda: service.status().to_wire()["sets"]["published"] > 30, 60)
        first = _scrape(config.metrics.port)
        status = service.status().to_wire()
        t_first = time.monotonic()
        time.sleep(1.5)
        fps_before = service.status().to_wire()["cameras"]["cam0"]["fps"]
        second = _scrape(config.metrics.port)
        fps_after = service.status().to_wire()["cameras"]["cam0"]["fps"]
        window_s = time.monotonic() - t_first
        counted = service.status().to_wire()["cameras"]["cam0"]["published"] - status["cameras"]["cam0"]["published"]  # fmt: skip
        service.recording.start(tmp_path / "rec" / "a")
        assert wait_until(lambda: service.status().to_wire()["recorder"]["sets_written"] > 2, 30)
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


def test_a_failed_start_closes_what_it_opened_and_leaves_the_port_free(tmp_path):
    """The metrics server opens last: when it fails, the recorder, the denoise workers, the
    publishers and the session opened before it are all closed again, and a service started
    at once on the same port runs."""
    before = {t for t in threading.enumerate()}
    port = free_port()
    config = default_mock_config()
    config.recorder.enabled = True
    config.recorder.directory = tmp_path / "rec"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        config.metrics.port = taken.getsockname()[1]
        service = CaptureService(config, listen=[endpoint(port)])
        with pytest.raises(ConfigError, match="metrics: cannot listen"):
            service.start()
    recorder = service.recording.recorder
    assert recorder is not None and recorder.state == "finished"  # it was open, and is closed
    assert service.publisher is None and service.denoise is None
    assert service.session.is_closed()
    left = [t.name for t in threading.enumerate() if t not in before and t.is_alive()]
    assert left == [], left
    service.close()  # after a failed start: nothing left to close, and no error
    config.metrics.port = None
    config.recorder.enabled = False
    config.denoiser.enabled = False
    with CaptureService(config, listen=[endpoint(port)]) as again:
        assert wait_until(lambda: again.status().sets.published > 5, 60)
