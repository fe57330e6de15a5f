"""Camera backends. Each is imported only when a config uses it, so an optional SDK that is
missing or broken never breaks `import capture_service`."""

from __future__ import annotations

from typing import Any

from capture_service.config import ServiceConfig
from capture_service.errors import ConfigError
from capture_service.sources.base import CameraReader, CameraSource

__all__ = ["CameraReader", "CameraSource", "create_sources"]


def create_sources(config: ServiceConfig, devices: Any = None) -> list[CameraSource]:
    """One source per configured camera, in config order.

    `devices` is the RealSense device directory (the attached cameras when None).
    """
    backends = {cam.backend for cam in config.cameras}
    if backends <= {"realsense", "realsense-playback"}:
        from capture_service.sources.realsense import create_realsense_sources

        return create_realsense_sources(config, devices)
    if backends == {"replay"}:
        from capture_service.sources.replay import create_replay_sources

        return create_replay_sources(config)
    if backends == {"mock"}:
        from capture_service.sources.mock.rig import create_mock_sources

        return create_mock_sources(config)
    unsupported = sorted(backends - {"mock", "realsense", "realsense-playback", "replay"})
    if unsupported:
        raise ConfigError(
            f"backend {unsupported[0]!r} is not available in this version; use mock, realsense "
            "or realsense-playback"
        )
    raise ConfigError("one rig's cameras come from one kind of backend: mock, RealSense or replay")
