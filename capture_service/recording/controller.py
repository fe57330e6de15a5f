"""The service's recording: the configured recorder, and starts and stops asked for over Zenoh
(`@control/record/start`, `record/stop`) or by a program holding the service.

One recorder at a time. Starts and stops are serialised against each other and against the
service's close; a timed recording ends from its own thread, since closing waits for the disk.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from capture_service import __version__
from capture_service.config import ServiceConfig, dump_config
from capture_service.frames import CameraInfo, FrameSet
from capture_service.recording.control import ControlError, parse_start, resolve_folder
from capture_service.recording.format import RecordingError
from capture_service.recording.recorder import Recorder, queue_length

__all__ = ["RecordingController"]

log = logging.getLogger(__name__)


class RecordingController:
    """Owns the service's `Recorder`: opens, replaces and closes it, and reports its state.

    `running` says whether the service publishes (a start is refused otherwise).
    """

    def __init__(self, config: ServiceConfig, running: Callable[[], bool]) -> None:
        self.config = config
        self._running = running
        self._infos: list[CameraInfo] = []
        self.recorder: Recorder | None = None
        self._error: str | None = None  # why the configured recording could not start
        self._folder: Path = config.recorder.directory
        self._lock = threading.Lock()  # starts and stops against each other and close
        self._until: float | None = None  # monotonic end of a timed recording

    def open(self, infos: Sequence[CameraInfo]) -> None:
        """Know the cameras (for the session file), and start the configured recording if the
        config asks for one. A folder that cannot be written leaves the service publishing,
        the recorder `failed` with the reason in its status."""
        self._infos = list(infos)
        if not self.config.recorder.enabled:
            return
        folder = self.config.recorder.directory
        try:
            self.recorder = self._new_recorder(folder)
        except OSError as exc:
            self._error = f"cannot record to {folder}: {exc.strerror or exc}"
            log.error("recording stopped: %s; publishing goes on", self._error)

    def submit(self, fs: FrameSet) -> None:
        """Offer a published set (never blocks)."""
        recorder = self.recorder  # read once: a remote stop may replace it
        if recorder is not None:
            recorder.submit(fs)

    def start(
        self,
        folder: Path,
        duration_s: float | None = None,
        every: int | None = None,
        max_gb: float | None = None,
    ) -> dict[str, Any]:
        """Start recording into `folder` (resumed when it holds a recording); the recorder's
        status. Raises ControlError when refused: already recording, or the folder unusable."""
        with self._lock:
            if not self._running():
                raise ControlError("the service is not running")
            current = self.recorder
            if current is not None and current.state == "recording":
                raise ControlError(f"already recording to {current.folder}; stop that first")
            if current is not None:
                current.close()  # a recording that stopped by itself: its files are closed
            try:
                Path(folder).mkdir(parents=True, exist_ok=True)
                recorder = self._new_recorder(Path(folder), every=every, max_gb=max_gb)
            except RecordingError as exc:
                raise ControlError(str(exc)) from None
            except OSError as exc:
                raise ControlError(f"cannot record to {folder}: {exc.strerror or exc}") from None
            self.recorder, self._error = recorder, None
            self._folder = Path(folder)
            self._until = None if duration_s is None else time.monotonic() + duration_s
            return recorder.status()

    def stop(self) -> dict[str, Any]:
        """Stop recording (what is queued is written first); the final status. Raises
        ControlError when nothing is being recorded."""
        with self._lock:
            recorder = self.recorder
            if recorder is None or recorder.state != "recording":
                raise ControlError("not recording")
            recorder.close()
            self._until = None
            return recorder.status()

    def remote_start(self, payload: bytes) -> dict[str, Any]:
        """`@control/record/start`: JSON request in, JSON reply out; refusals change nothing."""
        try:
            request = parse_start(payload)
            roots = self.config.recorder.allowed_roots or [self.config.recorder.directory]
            folder = resolve_folder(request.path, roots)
            status = self.start(folder, request.duration_s, request.every, request.max_gb)
        except ControlError as exc:
            log.warning("refused a remote recording start: %s", exc)
            return {"ok": False, "error": str(exc)}
        log.info("recording to %s, started remotely", folder)
        return {"ok": True, "folder": str(folder), "recorder": status}

    def remote_stop(self, payload: bytes) -> dict[str, Any]:
        """`@control/record/stop`: stops the recording; the reply has its final counters."""
        try:
            status = self.stop()
        except ControlError as exc:
            return {"ok": False, "error": str(exc)}
        return {"ok": True, "folder": status["folder"], "recorder": status}

    def poll(self, now: float) -> None:
        """End a timed recording whose time is up (called by the dispatch thread)."""
        until = self._until
        if until is not None and now >= until:
            self._until = None
            # closing waits for the disk: never in the dispatcher
            threading.Thread(target=self._end_timed, name="record-stop", daemon=True).start()

    def _end_timed(self) -> None:
        try:
            status = self.stop()
        except ControlError:
            return  # stopped meanwhile
        log.info("recording %s: its duration is over (%d sets)", status["folder"], status["sets_written"])  # fmt: skip

    def status(self) -> dict[str, Any]:
        recorder = self.recorder
        if recorder is not None:
            return recorder.status()
        if self._error is not None:
            return {"state": "failed", "folder": str(self._folder), "error": self._error}
        return {"state": "off"}

    def close(self) -> None:
        """Write what is queued and close the recording (after the last set was offered)."""
        with self._lock:
            if self.recorder is not None:
                self.recorder.close()

    def _new_recorder(
        self, folder: Path, every: int | None = None, max_gb: float | None = None
    ) -> Recorder:
        from capture_service.calibration import builtin_calibration_text

        cfg = self.config
        rec = cfg.recorder
        session = {
            "rig": cfg.rig,
            "software": f"capture-service {__version__}",
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "cameras": {i.name: i.to_json() for i in self._infos},
            "config": dump_config(cfg),
        }
        calibration = cfg.calibration
        text = (
            calibration.read_text(encoding="utf-8") if calibration else builtin_calibration_text()
        )
        every = every or rec.every
        # the queue holds queue_s seconds of the sets the recorder is offered
        cams = cfg.cameras
        sets_per_s = max((c.fps for c in cams), default=30) / every
        # the clean depth is part of the output only when asked for (--truth; a replay of a
        # recording that holds it): the mock's frames always carry it, for the live error
        truth = cfg.mock.truth
        set_bytes = sum(
            c.width * c.height * (3 + 2 * truth + 2 * c.color.ir_rgb)
            + 3
            * c.color.rgb
            * (c.width * c.height if c.color.align else c.color.width * c.color.height)
            for c in cams
        )
        queue_sets = queue_length(rec.queue_s, sets_per_s, set_bytes, rec.queue_sets)
        return Recorder(
            folder, session, text, every=every, allow_partial=rec.allow_partial,
            queue_sets=queue_sets, min_free_gb=rec.min_free_gb, max_gb=max_gb or rec.max_gb,
            max_write_mb_s=rec.max_write_mb_s, codec=rec.codec, record_truth=truth,
        )  # fmt: skip
