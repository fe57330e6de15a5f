"""The denoise stage: workers that always take the newest frame set.

When inference is slower than capture, sets that were overtaken before a worker got to them
are skipped (and counted); nothing queues up, so the raw streams keep their rate whatever
the denoiser does. A set once started is denoised whole, its frames shared among the
workers: a subscriber gets every camera of the sets it gets denoised, each set in the time
of a frame per worker rather than of all its frames in turn.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from capture_service.frames import Frame, FrameSet
from capture_service.priority import lower_this_thread
from capture_service.stats import percentile

__all__ = [
    "WORKER_NICE",
    "DenoiseStage",
    "DenoiseStats",
    "DepthDenoiser",
    "ErrorStats",
    "PublishDenoised",
    "close_denoiser",
]

log = logging.getLogger(__name__)

WORKER_NICE = 10
RATE_WINDOW_S = 5.0  # the rates in the status are over this much of the recent past
KEEPING_UP = 0.9  # the stage keeps up while it denoises this share of the sets offered


class RecentRate:
    """Events per second over the last `RATE_WINDOW_S` (at most `keep` events remembered)."""

    def __init__(self, keep: int = 2000) -> None:
        self._times: deque[float] = deque(maxlen=keep)

    def add(self, t: float) -> None:
        self._times.append(t)

    def rate(self, now: float) -> float:
        recent = [t for t in self._times if now - t <= RATE_WINDOW_S]
        if len(recent) < 2:
            return 0.0
        if now - self._times[0] > RATE_WINDOW_S:  # the history covers the whole window
            return len(recent) / RATE_WINDOW_S
        # a younger stage: n events span n - 1 intervals
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-3)


class DepthDenoiser(Protocol):
    """What the stage needs of a denoiser: the network's runtime or a classical filter."""

    model_id: str
    providers: list[str]

    def denoise(
        self, depth: npt.NDArray[np.uint16], depth_scale: float, camera: str = ""
    ) -> npt.NDArray[np.uint16]:
        """Denoised z16 depth, zero exactly where `depth` is; `camera` keys temporal state."""
        ...


PublishDenoised = Callable[[Frame, npt.NDArray[np.uint16], int, int, float], None]


# The error against the truth is measured on every other row and column: a quarter of the
# pixels gives the same mean to well under a percent, at a quarter of the cost (on every
# pixel it cost a quarter of the fast model's own time in the denoise workers).
ERROR_STRIDE = 2


@dataclass
class ErrorStats:
    """Error against the clean depth (mock rig), millimetres, over pixels valid in both."""

    abs_sum: float = 0.0
    sq_sum: float = 0.0
    pixels: int = 0

    @staticmethod
    def measure(estimate: npt.NDArray[np.uint16], truth: npt.NDArray[np.uint16], valid: npt.NDArray[np.bool_], mm_per_unit: float) -> tuple[float, float, int]:  # fmt: skip
        """(sum of |error|, sum of error², pixels) over the `valid` pixels of one frame."""
        # float32 and a mask product, not float64 of the selected pixels: a few times faster,
        # and a z16 difference is exact in float32
        diff = estimate.astype(np.float32)
        diff -= truth
        diff *= valid
        flat = diff.ravel()
        n = int(np.count_nonzero(valid))
        return float(np.abs(flat).sum()) * mm_per_unit, float(flat @ flat) * mm_per_unit**2, n

    def add(self, measured: tuple[float, float, int]) -> None:
        self.abs_sum += measured[0]
        self.sq_sum += measured[1]
        self.pixels += measured[2]

    def summary(self) -> dict[str, float | None]:
        if not self.pixels:
            return {"mae_mm": None, "rmse_mm": None}
        return {
            "mae_mm": round(self.abs_sum / self.pixels, 3),
            "rmse_mm": round(float(np.sqrt(self.sq_sum / self.pixels)), 3),
        }


@dataclass
class DenoiseStats:
    sets_done: int = 0
    frames_done: int = 0
    errors: int = 0
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=300))
    offered: RecentRate = field(default_factory=RecentRate)
    denoised: RecentRate = field(default_factory=RecentRate)  # sets
    by_camera: dict[str, RecentRate] = field(default_factory=dict)  # frames
    raw_error: ErrorStats = field(default_factory=ErrorStats)
    denoised_error: ErrorStats = field(default_factory=ErrorStats)


class _SetProgress:
    """How many frames of a started set are still being denoised (under the stats lock)."""

    def __init__(self, frames: int) -> None:
        self.remaining = frames


class DenoiseStage:
    def __init__(self, denoiser: DepthDenoiser, publish: PublishDenoised, workers: int = 1) -> None:
        self.denoiser = denoiser
        self._publish = publish
        # the hand-off: the newest set not yet started (a newer one replaces it, counted as
        # skipped), and the frames of started sets that no worker has taken yet
        self._cond = threading.Condition()
        self._waiting: FrameSet | None = None
        self._frames: deque[tuple[Frame, FrameSet, _SetProgress]] = deque()
        self._closed = False
        self._offered = 0
        self._skipped = 0
        self.stats = DenoiseStats()
        # several workers update the statistics and status() reads them from another thread
        self._stats_lock = threading.Lock()
        self._threads = [
            threading.Thread(target=self._run, name=f"denoise-{i}", daemon=True)
            for i in range(workers)
        ]
        for t in self._threads:
            t.start()

    def submit(self, fs: FrameSet) -> None:
        """Offer the newest set (never blocks). An older set still waiting is skipped."""
        with self._cond:
            self._offered += 1
            if self._waiting is not None:
                self._skipped += 1
            self._waiting = fs
            self._cond.notify()
        with self._stats_lock:
            self.stats.offered.add(time.monotonic())

    def close(self, timeout_s: float = 10.0) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        for t in self._threads:
            t.join(timeout_s)

    def _take(self) -> tuple[Frame, FrameSet, _SetProgress] | None:
        """The next frame to denoise: one of a started set first, else the first of the
        newest waiting set; None once closed."""
        with self._cond:
            while not self._closed:
                if self._frames:
                    return self._frames.popleft()
                fs, self._waiting = self._waiting, None
                if fs is None:
                    self._cond.wait()
                elif not fs.frames:  # nothing to denoise: done as it starts
                    self._set_done()
                else:
                    progress = _SetProgress(len(fs.frames))
                    self._frames.extend((frame, fs, progress) for frame in fs.frames.values())
                    if len(fs.frames) > 1:  # idle workers take the others
                        self._cond.notify_all()
            return None

    def _set_done(self) -> None:
        with self._stats_lock:
            self.stats.sets_done += 1
            self.stats.denoised.add(time.monotonic())

    def _run(self) -> None:
        # Capture comes first: the worker runs niced, so on a small host the readers and
        # publishers keep their rate and denoising takes what CPU is left.
        lower_this_thread(WORKER_NICE, "the denoise worker")
        while (taken := self._take()) is not None:
            frame, fs, progress = taken
            try:
                self._denoise_frame(frame, fs)
            except Exception:  # one bad frame must not stop the stage
                with self._stats_lock:
                    self.stats.errors += 1
                log.exception("%s: denoising frame %d failed", frame.camera, frame.frame_number)
            with self._stats_lock:
                progress.remaining -= 1
                last = progress.remaining == 0
            if last:
                self._set_done()

    def _denoise_frame(self, frame: Frame, fs: FrameSet) -> None:
        t0 = time.perf_counter()
        denoised = self.denoiser.denoise(frame.depth, frame.depth_scale, frame.camera)
        t_ms = 1000 * (time.perf_counter() - t0)
        self._publish(frame, denoised, fs.set_id, fs.t_sync_ns, t_ms)
        errors = None
        if frame.truth is not None:
            raw, truth = frame.depth[::ERROR_STRIDE, ::ERROR_STRIDE], frame.truth[::ERROR_STRIDE, ::ERROR_STRIDE]  # fmt: skip
            valid = (raw > 0) & (truth > 0)
            mm = frame.depth_scale * 1000.0
            errors = (
                ErrorStats.measure(raw, truth, valid, mm),
                ErrorStats.measure(denoised[::ERROR_STRIDE, ::ERROR_STRIDE], truth, valid, mm),
            )
        with self._stats_lock:
            self.stats.frames_done += 1
            self.stats.by_camera.setdefault(frame.camera, RecentRate()).add(time.monotonic())
            self.stats.latency_ms.append(t_ms)
            if errors is not None:
                self.stats.raw_error.add(errors[0])
                self.stats.denoised_error.add(errors[1])

    def status(self) -> dict[str, object]:
        with self._stats_lock:
            st = self.stats
            counts = {
                "sets_in": self._offered, "sets_done": st.sets_done,
                "frames_done": st.frames_done, "skipped": self._skipped, "errors": st.errors,
            }  # fmt: skip
            latency = list(st.latency_ms)
            now = time.monotonic()
            offered, done = st.offered.rate(now), st.denoised.rate(now)
            fps = {cam: round(r.rate(now), 2) for cam, r in sorted(st.by_camera.items())}
            error_vs_truth = {"raw": st.raw_error.summary(), "denoised": st.denoised_error.summary()}  # fmt: skip
        return {
            "enabled": True,
            "model": self.denoiser.model_id,
            "providers": self.denoiser.providers,
            **counts,
            "latency_ms_p50": percentile(latency, 50),
            # the last few seconds: what the rig offered, what each camera got denoised, and
            # whether that is (nearly) every set
            "offered_fps": round(offered, 2),
            "fps_by_camera": fps,
            "keeping_up": offered == 0.0 or done >= KEEPING_UP * offered,
            "error_vs_truth": error_vs_truth,
        }


def close_denoiser(denoiser: object) -> None:
    """Close a denoiser that holds resources (the SDK filters' software devices); the others
    have no close()."""
    close = getattr(denoiser, "close", None)
    if callable(close):
        close()
