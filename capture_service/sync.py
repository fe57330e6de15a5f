"""The sync assembler: groups frames of all cameras into FrameSets by their aligned capture time.

Readers push frames from their own threads; the assembler never blocks them (a short lock, no
I/O). A set is emitted as soon as every camera has a frame in it, or, when a camera is late, once
its deadline has passed: then it is a partial set naming the cameras it lacks. A frame that shows
up after its set left is counted late and handed on by itself, so no data is lost.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from capture_service.frames import Frame, FrameSet


@dataclass
class CameraSyncStats:
    frames: int = 0  # frames pushed
    dropped: int = 0  # frames the device numbered but never delivered (counter gaps)
    late: int = 0  # frames that arrived after their set had been emitted
    duplicates: int = 0  # a second frame of this camera for a set that already had one
    restarts: int = 0  # frame counter went backwards (device reset or reconnect)
    missing: int = 0  # sets emitted without this camera


@dataclass
class SyncStats:
    complete: int = 0
    partial: int = 0
    cameras: dict[str, CameraSyncStats] = field(default_factory=dict)


@dataclass
class _Pending:
    t_ref_ns: int  # aligned time of the first frame
    opened_ns: int  # host monotonic time when it was opened
    frames: dict[str, Frame]


@dataclass(frozen=True)
class _Emitted:
    set_id: int
    t_ref_ns: int
    t_sync_ns: int
    cameras: frozenset[str]


class SyncAssembler:
    """Groups frames by `t_global_ns` within `tolerance_ns`; waits at most `deadline_ns`."""

    def __init__(
        self,
        cameras: list[str],
        tolerance_ns: int,
        deadline_ns: int,
        on_set: Callable[[FrameSet], None],
        on_late: Callable[[Frame, int, int], None] | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.cameras = list(cameras)
        self.tolerance_ns = tolerance_ns
        self.deadline_ns = deadline_ns
        self._on_set = on_set
        self._on_late = on_late
        self._clock_ns = clock_ns
        self._lock = threading.Lock()
        self._pending: list[_Pending] = []
        self._recent: deque[_Emitted] = deque(maxlen=64)
        self._last_counter: dict[str, int] = {}
        self._next_id = 0
        self.stats = SyncStats(cameras={c: CameraSyncStats() for c in self.cameras})

    def push(self, frame: Frame) -> None:
        """Add one frame (from any thread). May emit sets through the callbacks."""
        now = self._clock_ns()
        with self._lock:
            ready, late_set = self._add(frame, now)
            ready += self._expire(now)
        if late_set is not None and self._on_late is not None:
            self._on_late(frame, late_set.set_id, late_set.t_sync_ns)
        for fs in ready:
            self._on_set(fs)

    def poll(self) -> None:
        """Emit the sets whose deadline has passed. Call it every few milliseconds."""
        now = self._clock_ns()
        with self._lock:
            ready = self._expire(now)
        for fs in ready:
            self._on_set(fs)

    def flush(self) -> None:
        """Emit everything still pending (at shutdown)."""
        with self._lock:
            ready = self._expire(None)
        for fs in ready:
            self._on_set(fs)

    # --- internals (lock held) ---------------------------------------------------------------

    def _add(self, frame: Frame, now: int) -> tuple[list[FrameSet], _Emitted | None]:
        cam = frame.camera
        stats = self.stats.cameras.setdefault(cam, CameraSyncStats())
        stats.frames += 1
        last = self._last_counter.get(cam)
        if last is not None:
            if frame.frame_number <= last:
                stats.restarts += 1
            elif frame.frame_number > last + 1:
                stats.dropped += frame.frame_number - last - 1
        self._last_counter[cam] = frame.frame_number

        t = frame.t_global_ns
        best: _Pending | None = None
        for p in self._pending:
            if abs(t - p.t_ref_ns) <= self.tolerance_ns and (
                best is None or abs(t - p.t_ref_ns) < abs(t - best.t_ref_ns)
            ):
                best = p
        if best is not None and cam in best.frames:
            # this camera already has a frame in the nearest set: a duplicate, or the set is
            # really the previous one and this frame opens the next
            if abs(t - best.frames[cam].t_global_ns) <= self.tolerance_ns // 4:
                stats.duplicates += 1
                return [], None
            best = None
        if best is None:
            for e in reversed(self._recent):
                if abs(t - e.t_ref_ns) <= self.tolerance_ns and cam not in e.cameras:
                    stats.late += 1
                    return [], e
            best = _Pending(t, now, {})
            self._pending.append(best)
        best.frames[cam] = frame
        if len(best.frames) == len(self.cameras):
            self._pending.remove(best)
            return [self._emit(best)], None
        return [], None

    def _expire(self, now: int | None) -> list[FrameSet]:
        expired = [p for p in self._pending if now is None or now - p.opened_ns >= self.deadline_ns]
        if not expired:
            return []
        expired.sort(key=lambda p: p.t_ref_ns)
        for p in expired:
            self._pending.remove(p)
        return [self._emit(p) for p in expired]

    def _emit(self, p: _Pending) -> FrameSet:
        set_id = self._next_id
        self._next_id += 1
        missing = [c for c in self.cameras if c not in p.frames]
        if missing:
            self.stats.partial += 1
            for c in missing:
                self.stats.cameras[c].missing += 1
        else:
            self.stats.complete += 1
        times = sorted(f.t_global_ns for f in p.frames.values())
        t_sync = times[len(times) // 2]
        self._recent.append(_Emitted(set_id, p.t_ref_ns, t_sync, frozenset(p.frames)))
        ordered = {c: p.frames[c] for c in self.cameras if c in p.frames}
        return FrameSet(set_id=set_id, t_sync_ns=t_sync, frames=ordered, missing=missing)
