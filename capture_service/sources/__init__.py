"""Camera backends. Each is imported only when a config uses it, so an optional SDK that is
missing or broken never breaks `import capture_service`."""

from __future__ import annotations

from capture_service.config import ServiceConfig
from capture_service.errors import ConfigError
from capture_service.sources.base import CameraReader, CameraSource

__all__ = ["CameraReader", "CameraSource", "create_sources"]


def create_sources(config: ServiceConfig) -> list[CameraSource]:
    """One source per configured camera, in config order."""
    for cam in config.cameras:
        if cam.backend != "mock":
            raise ConfigError(
                f"camera {cam.name}: backend {cam.backend!r} is not available in this version; "
                "use backend: mock"
            )
    from capture_service.sources.mock.rig import create_mock_sources

    return create_mock_sources(config)
