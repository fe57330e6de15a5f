"""librealsense's own depth post-processing (spatial + temporal filters) as a denoiser, for
comparison with the network. Needs pyrealsense2; frames pass through a software device so that
the SDK's filters see real rs2 frames."""

from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from capture_service.frames import check_z16
from capture_service.sources.realsense.sdk import load_sdk

__all__ = [
    "RealSenseFilterDenoiser",
    "SdkChain",
]


@dataclass
class SdkChain:
    """One camera's filters (the temporal one keeps state) and the device that makes frames."""

    shape: tuple[int, int]
    depth_scale: float
    sensor: Any
    profile: Any
    queue: Any
    spatial: Any
    temporal: Any
    device: Any  # kept alive: the sensor belongs to it
    number: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


class RealSenseFilterDenoiser:
    """The SDK's spatial edge-preserving filter followed by its temporal filter, per camera.

    Holes stay holes: the temporal filter's persistence could fill a pixel from earlier frames,
    so the output is zeroed where the input is zero (the contract's rule for denoised maps).
    """

    temporal = True  # keeps per-camera state: feed a camera's frames in order

    def __init__(
        self,
        spatial_alpha: float = 0.5,
        spatial_delta: float = 20.0,
        temporal_alpha: float = 0.4,
        temporal_delta: float = 20.0,
    ) -> None:
        self._rs = load_sdk()
        self._params = (spatial_alpha, spatial_delta, temporal_alpha, temporal_delta)
        self.model_id = (
            f"realsense-spatial{spatial_alpha:g}/{spatial_delta:g}"
            f"-temporal{temporal_alpha:g}/{temporal_delta:g}"
        )
        self.providers = ["librealsense"]
        self._chains: dict[str, SdkChain] = {}
        self._lock = threading.Lock()

    def _make_chain(self, shape: tuple[int, int], depth_scale: float) -> SdkChain:
        rs = self._rs
        h, w = shape
        device = rs.software_device()
        sensor = device.add_sensor("Depth")
        k = rs.intrinsics()
        k.width, k.height = w, h
        k.fx = k.fy = 0.785 * w  # a D415's 65 degree field of view (the disparity transform uses f)
        k.ppx, k.ppy = w / 2, h / 2
        k.model, k.coeffs = rs.distortion.none, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = rs.stream.depth, 0, 0
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = w, h, 30, 2, rs.format.z16
        vs.intrinsics = k
        profile = sensor.add_video_stream(vs)
        sensor.add_read_only_option(rs.option.depth_units, depth_scale)
        queue = rs.frame_queue(2, keep_frames=True)
        sensor.open(profile)
        sensor.start(queue)
        a_s, d_s, a_t, d_t = self._params
        spatial = rs.spatial_filter()
        spatial.set_option(rs.option.filter_smooth_alpha, a_s)
        spatial.set_option(rs.option.filter_smooth_delta, d_s)
        temporal = rs.temporal_filter()
        temporal.set_option(rs.option.filter_smooth_alpha, a_t)
        temporal.set_option(rs.option.filter_smooth_delta, d_t)
        return SdkChain(shape, depth_scale, sensor, profile, queue, spatial, temporal, device)

    def _chain(self, camera: str, shape: tuple[int, int], depth_scale: float) -> SdkChain:
        with self._lock:
            chain = self._chains.get(camera)
            if chain is None or chain.shape != shape or chain.depth_scale != depth_scale:
                if chain is not None:
                    _stop(chain)
                chain = self._make_chain(shape, depth_scale)
                self._chains[camera] = chain
            return chain

    def denoise(
        self, depth: npt.NDArray[np.uint16], depth_scale: float, camera: str = ""
    ) -> npt.NDArray[np.uint16]:
        check_z16(depth)
        rs = self._rs
        pixels = np.ascontiguousarray(depth)
        chain = self._chain(camera, (pixels.shape[0], pixels.shape[1]), depth_scale)
        with chain.lock:
            chain.number += 1
            frame = rs.software_video_frame()
            frame.pixels = pixels
            frame.stride = pixels.shape[1] * 2
            frame.bpp = 2
            frame.timestamp = chain.number * 1000.0 / 30
            frame.domain = rs.timestamp_domain.system_time
            frame.frame_number = chain.number
            frame.profile = chain.profile.as_video_stream_profile()
            chain.sensor.on_video_frame(frame)
            sdk_frame = chain.queue.wait_for_frame(1000)
            out = chain.temporal.process(chain.spatial.process(sdk_frame))
            result = np.asanyarray(out.get_data()).copy()
        result[depth == 0] = 0
        lost = (result == 0) & (depth > 0)
        result[lost] = depth[lost]  # never invalidate a measured pixel
        return result

    def close(self) -> None:
        with self._lock:
            for chain in self._chains.values():
                _stop(chain)
            self._chains.clear()


def _stop(chain: SdkChain) -> None:
    for step in (chain.sensor.stop, chain.sensor.close):
        with contextlib.suppress(RuntimeError):  # already stopped
            step()
