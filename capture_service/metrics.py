"""Prometheus metrics of a running service: the status topic's figures, in the text format a
lab's monitoring scrapes (`--metrics-port`, `metrics:` config).

A collector reads the service's status (`health.ServiceStatus`) at each scrape, so nothing is counted twice and no
metric can drift from what the status topic says. The HTTP server is prometheus-client's own,
bound to loopback unless configured otherwise: the figures say what a lab records and when.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from typing import Any, get_args

from prometheus_client import CollectorRegistry, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from capture_service.errors import ConfigError
from capture_service.health import (
    CameraStatus,
    DenoiserStatus,
    RecorderState,
    RecorderStatus,
    ServiceStatus,
    SetsStatus,
)

__all__ = [
    "PREFIX",
    "MetricsServer",
    "StatusCollector",
]

log = logging.getLogger(__name__)

PREFIX = "capture"
_RECORDER_STATES = get_args(RecorderState)


def _ms(value: Any) -> float | None:
    return None if value is None else float(value) / 1000.0


def _rig_counters(
    group: str, section: object, rig: str, rows: tuple[tuple[str, str, str], ...]
) -> Iterator[Metric]:
    """One counter per (status field, metric name, help) row: `capture_<group>_<name>_total`."""
    for key, name, text in rows:
        family = CounterMetricFamily(f"{PREFIX}_{group}_{name}", text, labels=["rig"])
        family.add_metric([rig], float(getattr(section, key, None) or 0))
        yield family


class StatusCollector(Collector):
    """Turns one status (the contract's status JSON, typed) into metric families."""

    def __init__(self, status: Callable[[], ServiceStatus]) -> None:
        self._status = status

    def collect(self) -> Iterator[Metric]:
        try:
            status = self._status()
        except Exception:  # a scrape must never take the service down
            log.exception("metrics: reading the status failed")
            return
        rig = status.rig
        yield from self._service(status, rig)
        yield from self._cameras(status.cameras, rig)
        yield from self._sets(status.sets, rig)
        yield from self._denoiser(status.denoiser, rig)
        yield from self._recorder(status.recorder, rig)

    @staticmethod
    def _service(status: ServiceStatus, rig: str) -> Iterator[Metric]:
        info = GaugeMetricFamily(f"{PREFIX}_info", "The service: always 1, its version as a label.", labels=["rig", "version"])  # fmt: skip
        info.add_metric([rig, status.version], 1.0)
        yield info
        up = GaugeMetricFamily(f"{PREFIX}_uptime_seconds", "Seconds since the service started.", labels=["rig"])  # fmt: skip
        up.add_metric([rig], status.uptime_s)
        yield up

    @staticmethod
    def _cameras(cameras: dict[str, CameraStatus], rig: str) -> Iterator[Metric]:
        labels = ["rig", "camera"]
        fps = GaugeMetricFamily(f"{PREFIX}_camera_fps", "Frames published per second, per camera.", labels=labels)  # fmt: skip
        connected = GaugeMetricFamily(f"{PREFIX}_camera_connected", "1 while the camera streams.", labels=labels)  # fmt: skip
        counters = {
            key: CounterMetricFamily(f"{PREFIX}_camera_{name}", text, labels=labels)
            for key, name, text in (
                ("published", "frames_published", "Frames published."),
                ("dropped", "frames_dropped", "Frames the device numbered but never delivered."),
                ("late", "frames_late", "Frames that arrived after their set was published."),
                ("missing_from_sets", "sets_missed", "Sets published without this camera."),
                ("reconnects", "reconnects", "Reconnections after the camera was lost."),
                ("rejected", "frames_rejected", "Frames refused for a shape the camera has not."),
            )
        }
        latency = GaugeMetricFamily(
            f"{PREFIX}_camera_publish_latency_seconds",
            "From the frame's arrival on the host to its publication, by quantile.",
            labels=[*labels, "quantile"],
        )
        color_counters = {
            key: CounterMetricFamily(f"{PREFIX}_camera_color_{name}", text, labels=labels)
            for key, name, text in (
                ("published", "frames_published", "The RGB camera's images published."),
                (
                    "unpaired",
                    "frames_unpaired",
                    "Depth frames published without an RGB image near enough in time.",
                ),
            )
        }
        color_offset = GaugeMetricFamily(
            f"{PREFIX}_camera_color_offset_seconds",
            "The RGB camera's images minus their depth frames' capture time over recent frames "
            "(quantile 0.5; 0 = min, 1 = max): it is not triggered by the rig's sync.",
            labels=[*labels, "quantile"],
        )
        for name, cam in cameras.items():
            color = cam.color
            if color is not None:
                for key, family in color_counters.items():
                    family.add_metric([rig, name], float(getattr(color, key)))
                for q, key in (("0", "min"), ("0.5", "p50"), ("1", "max")):
                    value = _ms(getattr(color.offset_ms, key))
                    if value is not None:
                        color_offset.add_metric([rig, name, q], value)
            fps.add_metric([rig, name], cam.fps)
            connected.add_metric([rig, name], 1.0 if cam.connected else 0.0)
            for key, family in counters.items():
                family.add_metric([rig, name], float(getattr(cam, key)))
            for q, key in (("0.5", "p50"), ("0.99", "p99")):
                value = _ms(getattr(cam.latency_ms, key))
                if value is not None:
                    latency.add_metric([rig, name, q], value)
        yield fps
        yield connected
        yield from counters.values()
        yield latency
        yield from color_counters.values()
        yield color_offset

    @staticmethod
    def _sets(sets: SetsStatus, rig: str) -> Iterator[Metric]:
        rate = GaugeMetricFamily(f"{PREFIX}_sets_per_second", "Synchronised sets published per second.", labels=["rig"])  # fmt: skip
        rate.add_metric([rig], sets.rate)
        yield rate
        yield from _rig_counters("sets", sets, rig, (
            ("published", "published", "Synchronised sets published."),
            ("complete", "complete", "Sets with every camera."),
            ("partial", "partial", "Sets missing a camera."),
            ("dropped", "dropped", "Sets dropped before publication (the publisher fell behind)."),
        ))  # fmt: skip
        skew = GaugeMetricFamily(
            f"{PREFIX}_sync_skew_seconds",
            "Spread of a set's aligned capture times over recent sets (quantile 0.5, and 1 = max).",
            labels=["rig", "quantile"],
        )
        for q, value_ms in (("0.5", sets.skew_ms_p50), ("1", sets.skew_ms_max)):
            value = _ms(value_ms)
            if value is not None:
                skew.add_metric([rig, q], value)
        yield skew

    @staticmethod
    def _denoiser(den: DenoiserStatus, rig: str) -> Iterator[Metric]:
        enabled = GaugeMetricFamily(f"{PREFIX}_denoiser_enabled", "1 when the service denoises.", labels=["rig"])  # fmt: skip
        enabled.add_metric([rig], 1.0 if den.enabled else 0.0)
        yield enabled
        if not den.enabled:
            return
        yield from _rig_counters("denoiser", den, rig, (
            ("sets_done", "sets_denoised", "Sets denoised."),
            ("frames_done", "frames_denoised", "Depth frames denoised."),
            ("skipped", "sets_skipped", "Sets not denoised because a newer one was waiting."),
            ("errors", "errors", "Denoising failures."),
        ))  # fmt: skip
        latency = GaugeMetricFamily(
            f"{PREFIX}_denoiser_latency_seconds",
            "Inference time of one set, by quantile.",
            labels=["rig", "quantile"],
        )
        value = _ms(den.latency_ms_p50)
        if value is not None:
            latency.add_metric([rig, "0.5"], value)
        yield latency
        fps = GaugeMetricFamily(
            f"{PREFIX}_denoiser_fps",
            "Depth frames denoised per second over the last few seconds, per camera.",
            labels=["rig", "camera"],
        )
        for camera, rate in (den.fps_by_camera or {}).items():
            fps.add_metric([rig, camera], rate)
        yield fps
        if den.keeping_up is not None:
            keeping = GaugeMetricFamily(
                f"{PREFIX}_denoiser_keeping_up",
                "1 while at least 90 % of the sets offered are denoised.",
                labels=["rig"],
            )
            keeping.add_metric([rig], 1.0 if den.keeping_up else 0.0)
            yield keeping

    @staticmethod
    def _recorder(rec: RecorderStatus, rig: str) -> Iterator[Metric]:
        state = GaugeMetricFamily(f"{PREFIX}_recorder_state", "1 for the recorder's state.", labels=["rig", "state"])  # fmt: skip
        current = rec.state
        for name in _RECORDER_STATES:
            state.add_metric([rig, name], 1.0 if name == current else 0.0)
        yield state
        yield from _rig_counters("recorder", rec, rig, (
            ("sets_written", "sets_written", "Sets written to the recording."),
            ("sets_dropped", "sets_dropped", "Sets dropped because the disk fell behind."),
            ("bytes", "written_bytes", "Bytes written to the recording."),
        ))  # fmt: skip
        if rec.free_bytes is not None:
            free = GaugeMetricFamily(f"{PREFIX}_recorder_disk_free_bytes", "Free space where the recording goes.", labels=["rig"])  # fmt: skip
            free.add_metric([rig], float(rec.free_bytes))
            yield free


class MetricsServer:
    """prometheus-client's HTTP server on `bind:port` (port 0: a free one, see `.port`)."""

    def __init__(self, status: Callable[[], ServiceStatus], port: int, bind: str = "127.0.0.1") -> None:  # fmt: skip
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(StatusCollector(status))
        try:
            self._server, self._thread = start_http_server(port, addr=bind, registry=self.registry)
        except OSError as exc:
            raise ConfigError(
                f"metrics: cannot listen on {bind}:{port} ({exc.strerror or exc}); pick another "
                "port (--metrics-port) or stop what uses it"
            ) from None
        self.port = int(self._server.server_address[1])
        self.bind = bind
        log.info("metrics on http://%s:%d/metrics", bind, self.port)

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(5.0)
