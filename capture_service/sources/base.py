"""The camera abstraction every backend implements, and the reader thread that drives one.

A backend only knows how to open a device, read one frame and close it. The reader thread owns
the life cycle: it reconnects with back-off when a device goes away, and hands every frame to a
callback that must not block.
"""

from __future__ import annotations

import itertools
import logging
import threading
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from typing import Literal

from capture_service.frames import CameraInfo, Frame

__all__ = [
    "MAX_DRIFT",
    "CameraReader",
    "CameraSource",
    "CameraState",
    "DeviceLost",
    "DeviceUnavailable",
    "GlobalClock",
    "SourceFinished",
]

log = logging.getLogger(__name__)

MAX_DRIFT = 500e-6

CameraState = Literal["connecting", "streaming", "disconnected", "finished", "stopped"]


class DeviceUnavailable(Exception):
    """The device is not there (yet): unplugged, busy or still enumerating."""


class DeviceLost(Exception):
    """The device went away while streaming, or stopped delivering frames."""


class SourceFinished(Exception):
    """A recording has played to its end: the camera has nothing more to give."""


class CameraSource(ABC):
    """One camera. `connect` and `disconnect` may be called again after a loss."""

    # no frame for this long means the device is lost
    frame_timeout_s: float = 1.0

    def __init__(self, name: str) -> None:
        self.name = name

    @abstractmethod
    def connect(self) -> CameraInfo:
        """Open the device and start streaming. Raises DeviceUnavailable if it is not there."""

    @abstractmethod
    def read(self, timeout_s: float) -> Frame:
        """Block until the next frame. Raises DeviceLost when none comes within `timeout_s`."""

    @abstractmethod
    def disconnect(self) -> None:
        """Stop streaming and release the device. Safe to call when not connected."""

    def wait_before_retry(self, delay_s: float, stop: threading.Event) -> None:
        """Pause between connection attempts; a backend may end it early when devices change."""
        stop.wait(delay_s)

    def interrupt(self) -> None:  # noqa: B027 - optional hook
        """Wake a blocked `read` or `connect` so the reader thread can stop promptly."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release everything for good (after the reader thread has stopped)."""


class GlobalClock:
    """Maps a camera's hardware timestamps to the host clock, like librealsense's global time.

    Transport latency is always positive, so the smallest (host - device) offsets seen are the
    best estimates of the clocks' true offset. The two clocks also drift apart (tens of ppm), so
    the estimate is the line through the smallest offset of the older and of the newer half of
    a long window: robust to a second of delayed frames, and it follows the drift.
    """

    def __init__(self, window: int = 300) -> None:
        self._samples: deque[tuple[int, int]] = deque(maxlen=window)  # (t_device, host - device)
        self._last_device_ns: int | None = None

    def reset(self) -> None:
        self._samples.clear()
        self._last_device_ns = None

    def to_host(self, t_device_ns: int, t_host_ns: int) -> int:
        if self._last_device_ns is not None and t_device_ns < self._last_device_ns:
            self.reset()  # the device clock restarted (device reset or reconnect)
        self._last_device_ns = t_device_ns
        self._samples.append((t_device_ns, t_host_ns - t_device_ns))
        n = len(self._samples)
        if n < 20:
            return t_device_ns + min(o for _, o in self._samples)
        half = n // 2
        old = min(itertools.islice(self._samples, 0, half), key=lambda s: s[1])
        new = min(itertools.islice(self._samples, half, n), key=lambda s: s[1])
        if new[0] == old[0]:
            return t_device_ns + new[1]
        # clocks drift by tens of ppm (NTP may slew the host by up to 500 ppm): a steeper slope
        # is latency noise, not drift
        slope = max(-MAX_DRIFT, min(MAX_DRIFT, (new[1] - old[1]) / (new[0] - old[0])))
        return t_device_ns + round(new[1] + slope * (t_device_ns - new[0]))


class CameraReader:
    """One thread per camera: connect, read, hand frames on, reconnect with back-off."""

    def __init__(
        self,
        source: CameraSource,
        on_frame: Callable[[Frame], None],
        on_state: Callable[[str, CameraState, CameraInfo | None], None] | None = None,
        frame_timeout_s: float | None = None,
        retry_initial_s: float = 0.1,
        retry_max_s: float = 2.0,
    ) -> None:
        self.source = source
        self._on_frame = on_frame
        self._on_state = on_state
        self._frame_timeout_s = frame_timeout_s or source.frame_timeout_s
        self._retry_initial_s = retry_initial_s
        self._retry_max_s = retry_max_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"reader-{source.name}", daemon=True)
        self.state: CameraState = "connecting"
        self.info: CameraInfo | None = None
        self.reconnects = 0
        self.errors = 0

    def start(self) -> None:
        self._thread.start()

    def request_stop(self) -> None:
        """Ask the thread to stop without waiting (stop several readers at once)."""
        self._stop.set()
        self.source.interrupt()

    def stop(self, timeout_s: float = 5.0) -> None:
        self.request_stop()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("%s: reader thread did not stop within %.1f s", self.source.name, timeout_s)
        else:
            self.source.close()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _set_state(self, state: CameraState) -> None:
        if state != self.state:
            self.state = state
            if self._on_state is not None:
                self._on_state(self.source.name, state, self.info)

    def _run(self) -> None:
        name = self.source.name
        delay = self._retry_initial_s
        first = True
        while not self._stop.is_set():
            try:
                self.info = self.source.connect()
            except SourceFinished as exc:
                log.info("%s: %s", name, exc)
                self._set_state("finished")
                return
            except Exception as exc:  # never let a backend error end the camera for good
                if not isinstance(exc, DeviceUnavailable):
                    self.errors += 1
                    log.exception("%s: connecting failed; retrying in %.2f s", name, delay)
                else:
                    log.debug("%s: not available (%s); retrying in %.2f s", name, exc, delay)
                self.source.wait_before_retry(delay, self._stop)
                delay = min(delay * 2, self._retry_max_s)
                continue
            if not first:
                self.reconnects += 1
                log.info("%s: reconnected", name)
            first = False
            delay = self._retry_initial_s
            try:
                self._set_state("streaming")
                while not self._stop.is_set():
                    frame = self.source.read(self._frame_timeout_s)
                    self._on_frame(frame)
            except SourceFinished as exc:
                log.info("%s: %s", name, exc)
                self._set_state("finished")
                return
            except DeviceLost as exc:
                if not self._stop.is_set():
                    log.warning("%s: disconnected (%s); will reconnect", name, exc)
                    self._set_state("disconnected")
            except Exception:  # a bug in a backend must not kill the other cameras
                self.errors += 1
                log.exception("%s: reader failed; restarting the camera", name)
                self._set_state("disconnected")
            finally:
                self.source.disconnect()
        self._set_state("stopped")
