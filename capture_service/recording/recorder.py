"""The recorder stage: published sets to a recording folder, never slowing capture.

The dispatch thread only offers a set (`submit`: a bounded queue that drops the oldest set,
counted, when the disk or the encoders are slower than the rig). One writer thread and its two
encoder threads run niced, below capture but above the best-effort denoiser (RECORDER_NICE <
denoise.stage.WORKER_NICE): on a small host the recording takes the CPU it needs and the
denoiser what is left. A write error (read-only folder, disk full) or free space below the guard
stops recording with one log line and a status field; the service goes on publishing.
"""

from __future__ import annotations

import logging
import math
import shutil
import threading
import time
from pathlib import Path
from typing import Any

from capture_service.frames import FrameSet
from capture_service.priority import lower_this_thread
from capture_service.queues import DropOldest
from capture_service.recording.format import RecordingWriter

__all__ = [
    "FREE_SPACE_CHECK_S",
    "MAX_QUEUE_BYTES",
    "MIN_QUEUE_SETS",
    "RECORDER_NICE",
    "Recorder",
    "queue_length",
]

log = logging.getLogger(__name__)

# below capture (0), above the denoise workers (denoise.stage.WORKER_NICE, 10): the Linux
# scheduler gives a thread at nice 5 three times the CPU of one at 10 when they compete
RECORDER_NICE = 5
FREE_SPACE_CHECK_S = 1.0
MIN_QUEUE_SETS = 4
# the queue never holds more than this much of images (a 4-camera 1280x720 rig with truth
# makes 18 MB sets)
MAX_QUEUE_BYTES = 1 << 30


def queue_length(
    queue_s: float, sets_per_s: float, set_bytes: int, fixed: int | None = None
) -> int:
    """How many sets the recorder's queue holds: `fixed` when given, else `queue_s` seconds of
    the sets it is offered (the rig's set rate over `every`), at least MIN_QUEUE_SETS and at
    most MAX_QUEUE_BYTES of images."""
    if fixed is not None:
        return max(1, fixed)
    n = max(MIN_QUEUE_SETS, math.ceil(queue_s * sets_per_s))
    if set_bytes > 0:
        n = min(n, max(MIN_QUEUE_SETS, MAX_QUEUE_BYTES // set_bytes))
    return n


class Recorder:
    def __init__(
        self,
        folder: Path,
        session: dict[str, Any],
        calibration_yaml: str | None = None,
        every: int = 1,
        allow_partial: bool = False,
        queue_sets: int = 16,
        min_free_gb: float = 1.0,
        max_gb: float | None = None,
        max_write_mb_s: float | None = None,
        codec: str = "zstd",
        record_truth: bool = True,
    ) -> None:
        self.folder = folder
        self.every = max(1, every)
        self.allow_partial = allow_partial
        self.min_free_bytes = int(min_free_gb * 1e9)
        self.max_bytes = None if max_gb is None else int(max_gb * 1e9)
        # a disk shared with others (a NAS, the system disk) gets at most this much
        self.max_write_bytes_s = None if max_write_mb_s is None else max_write_mb_s * 1e6
        self._write_due = 0.0  # monotonic time by which the bytes written so far are "paid"
        self._writer = RecordingWriter(
            folder, session, calibration_yaml, allow_partial=allow_partial, codec=codec,
            record_truth=record_truth,
            encoder_setup=lambda: lower_this_thread(RECORDER_NICE, "a recorder's image encoder"),
        )  # fmt: skip
        self.codec = self._writer.codec
        self.queue_sets = queue_sets
        self._queue: DropOldest[FrameSet] = DropOldest(queue_sets)
        self._cond = threading.Condition()
        self._closing = False
        self.state = "recording"
        self.error: str | None = None
        self.offered = 0
        self.written = 0
        self.partial_skipped = 0
        self.refused = 0
        self.bytes = 0
        self.free_bytes: int | None = None  # at the last free-space check
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        log.info("recording to %s (segment %d, %s, %s; queue of %d sets)", folder, self._writer.segment, self._writer.format, self.codec, queue_sets)  # fmt: skip
        if self.codec != codec:
            log.warning("recording to %s: it holds a %s recording, so its images stay %s (recorder.codec: %s applies to new folders)", folder, self._writer.format, self.codec, codec)  # fmt: skip

    @property
    def dropped(self) -> int:
        """Sets dropped because the writer could not keep up."""
        return self._queue.dropped

    def submit(self, fs: FrameSet) -> None:
        """Offer a published set (never blocks)."""
        if fs.set_id % self.every:
            return
        with self._cond:
            if self.state != "recording" or self._closing:
                return  # closing writes what is queued, and no more: else it never ends
            self.offered += 1
            self._queue.push(fs)
            self._cond.notify()

    def _stop(self, state: str, message: str) -> None:
        with self._cond:
            self.state, self.error = state, message
            self._queue.drain()
        log.error("recording stopped: %s", message)

    def _run(self) -> None:
        lower_this_thread(RECORDER_NICE, "the recorder")
        next_space_check = 0.0
        while True:
            with self._cond:
                while not len(self._queue) and not self._closing:
                    self._cond.wait()
                fs = self._queue.pop()
                if fs is None:  # closing, and nothing left
                    break
            now = time.monotonic()
            if now >= next_space_check:
                next_space_check = now + FREE_SPACE_CHECK_S
                free = shutil.disk_usage(self.folder).free
                self.free_bytes = free
                if free < self.min_free_bytes:
                    self._stop("stopped", f"{self.folder}: only {free / 1e9:.2f} GB free (the guard is {self.min_free_bytes / 1e9:g} GB); free space or set recorder.min_free_gb")  # fmt: skip
                    continue
            try:
                n = self._writer.write_set(fs)
            except OSError as exc:
                self._stop("failed", f"cannot write to {self.folder}: {exc.strerror or exc}")
                continue
            except ValueError as exc:  # a set the format refuses: skip it, say so once
                self.refused += 1
                if self.refused == 1:
                    log.error("recording %s: skipped a set it cannot store: %s", self.folder, exc)
                continue
            with self._cond:
                if n:
                    self.written += 1
                    self.bytes += n
                else:
                    self.partial_skipped += 1
            if self.max_write_bytes_s and n:
                # the sets that arrive meanwhile wait in the queue, and beyond it are dropped
                self._write_due = (
                    max(self._write_due, time.monotonic()) + n / self.max_write_bytes_s
                )
                time.sleep(max(0.0, self._write_due - time.monotonic()))
            if self.max_bytes is not None and self.bytes >= self.max_bytes:
                self._stop("stopped", f"{self.folder}: reached --max-gb {self.max_bytes / 1e9:g} GB")  # fmt: skip
        try:
            self._writer.close()
        except OSError as exc:
            log.error("closing the recording %s failed: %s", self.folder, exc)

    def close(self, timeout_s: float = 30.0) -> None:
        """Write what is queued, then close the recording."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join(timeout_s)
        if self.state == "recording":
            self.state = "finished"
        log.info("recording %s: %s", self.folder, self.status())

    def status(self) -> dict[str, Any]:
        with self._cond:
            return {
                "state": self.state,
                "folder": str(self.folder),
                "segment": self._writer.segment,
                "codec": self.codec,
                "sets_offered": self.offered,
                "sets_written": self.written,
                "sets_dropped": self.dropped,
                "partial_skipped": self.partial_skipped,
                "refused": self.refused,
                "bytes": self.bytes,
                "free_bytes": self.free_bytes,
                "error": self.error,
            }
