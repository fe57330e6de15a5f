"""Intel RealSense cameras through librealsense (pyrealsense2): live devices and recordings.

Nothing here imports pyrealsense2 at module load; `sdk.load_sdk()` does, when a config asks for
a RealSense camera, and reports plainly when the SDK cannot load.
"""

from __future__ import annotations

import logging

import numpy as np

from capture_service.calibration import load_rig_calibration
from capture_service.config import (
    RealSenseCameraConfig,
    RealSensePlaybackCameraConfig,
    ServiceConfig,
)
from capture_service.sources.base import CameraSource
from capture_service.sources.realsense.devices import ContextDirectory, DeviceDirectory

__all__ = [
    "ContextDirectory",
    "DeviceDirectory",
    "attached_rig_config",
    "create_realsense_sources",
    "rig_config_for",
]

log = logging.getLogger(__name__)


def create_realsense_sources(
    config: ServiceConfig, directory: DeviceDirectory | None = None
) -> list[CameraSource]:
    """One source per camera of a RealSense rig; `directory` defaults to the attached devices."""
    from capture_service.sources.realsense.camera import RealSenseCamera, RealSensePlayback

    calibration = load_rig_calibration(config.calibration)
    sources: list[CameraSource] = []
    uncalibrated: list[str] = []
    for cam in config.cameras:
        if config.calibration is not None or cam.name in calibration.cameras:
            pose = calibration.camera(cam.name).T_rig_camera  # names the fix if it is absent
        else:
            pose = np.eye(4)
            uncalibrated.append(cam.name)
        if isinstance(cam, RealSensePlaybackCameraConfig):
            source: RealSenseCamera = RealSensePlayback(cam, pose)
        else:
            # create_sources routes only realsense and realsense-playback cameras here
            assert isinstance(cam, RealSenseCameraConfig), cam.backend
            if directory is None:
                directory = ContextDirectory()
            source = RealSenseCamera(cam, pose, directory)
        if cam.name not in uncalibrated:
            source.calibration_source = calibration.source
        sources.append(source)
    for name in uncalibrated:
        log.warning("%s: not in the calibration; its pose is the rig origin", name)
    if config.calibration is None:
        log.warning(
            "no rig calibration configured: using the built-in H-frame's nominal poses where "
            "camera names match; set `calibration:` to your rig's calibration file"
        )
    return sources


def attached_rig_config() -> ServiceConfig | None:
    """A rig of every attached RealSense camera (by serial order), or None when there is none."""
    from capture_service.sources.realsense.devices import list_devices
    from capture_service.sources.realsense.sdk import RealSenseUnavailable

    try:
        found = list_devices()
    except RealSenseUnavailable as exc:
        log.info("%s; using the mock rig", exc)
        return None
    return rig_config_for([d.serial for d in found])


def rig_config_for(serials: list[str]) -> ServiceConfig | None:
    """cam0, cam1, ... in serial order at 640x360 @ 30; cam0 is the sync master of several."""
    if not serials:
        return None
    several = len(serials) > 1
    cameras = [
        RealSenseCameraConfig(
            name=f"cam{i}",
            serial=serial,
            backend="realsense",
            sync_role=("master" if i == 0 else "slave") if several else "none",
        )
        for i, serial in enumerate(sorted(serials))
    ]
    return ServiceConfig(rig="rig", cameras=cameras)
