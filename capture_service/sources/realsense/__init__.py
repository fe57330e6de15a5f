"""Intel RealSense cameras through librealsense (pyrealsense2): live devices and recordings.

Nothing here imports pyrealsense2 at module load; `sdk.load_sdk()` does, when a config asks for
a RealSense camera, and reports plainly when the SDK cannot load.
"""

from __future__ import annotations

import logging

import numpy as np

from capture_service.calibration import load_rig_calibration
from capture_service.config import ServiceConfig
from capture_service.sources.base import CameraSource
from capture_service.sources.realsense.devices import ContextDirectory, DeviceDirectory

log = logging.getLogger(__name__)


def create_realsense_sources(
    config: ServiceConfig, directory: DeviceDirectory | None = None
) -> list[CameraSource]:
    """One source per camera of a RealSense rig; `directory` defaults to the attached devices."""
    from capture_service.sources.realsense.camera import RealSenseCamera, RealSensePlayback

    calibration = load_rig_calibration(config.calibration)
    if config.calibration is None:
        log.warning(
            "no rig calibration configured: using the built-in H-frame's nominal poses where "
            "camera names match; set `calibration:` to your rig's calibration file"
        )
    sources: list[CameraSource] = []
    for cam in config.cameras:
        if config.calibration is not None or cam.name in calibration.cameras:
            pose = calibration.camera(cam.name).T_rig_camera  # names the fix if it is absent
        else:
            log.warning("%s: not in the calibration; its pose is the rig origin", cam.name)
            pose = np.eye(4)
        if cam.backend == "realsense-playback":
            sources.append(RealSensePlayback(cam, pose))
        else:
            if directory is None:
                directory = ContextDirectory()
            sources.append(RealSenseCamera(cam, pose, directory))
    return sources
