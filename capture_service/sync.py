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
from typing import Any

from capture_service.frames import Frame, FrameSet

__all__ = [
    "CameraSyncStats",
    "SyncAssembler",
    "SyncMonitor",
    "SyncStats",
]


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
        recorded = {f.recorded_set for f in p.frames.values()}
        if len(recorded) == 1:
            (hint,) = recorded
            # a replayed set keeps its recorded id while ids still increase
            if hint is not None and hint >= set_id:
                set_id = hint
        self._next_id = set_id + 1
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


@dataclass
class _Track:
    samples: deque[tuple[int, int]]  # (t_global_ns, unwrapped offset from the reference)
    last: int | None = None


class SyncMonitor:
    """Tells whether hardware-synchronised cameras really are: a slave whose trigger does not
    reach it free-runs, at a phase and drift of its own, and a camera further from the rig than
    the tolerance lands in sets of its own.

    Each frame's capture time is compared with the reference camera's (the master, else the
    first) modulo the frame period, and unwrapped, so a drift shows as a slope.
    """

    LOCK_NS = 1_500_000  # a triggered camera stays well within this of the master
    DRIFT_PPM = 20.0  # free-running D415 clocks differ by tens of ppm
    MIN_SAMPLES = 60
    MIN_DRIFT_SPAN_NS = 20_000_000_000

    def __init__(
        self,
        roles: dict[str, str],
        period_ns: int,
        tolerance_ns: int,
        window: int | None = None,
    ) -> None:
        masters = [name for name, role in roles.items() if role == "master"]
        self.reference = masters[0] if masters else next(iter(roles))
        self.roles = roles
        self.period_ns = period_ns
        self.tolerance_ns = tolerance_ns
        self._lock = threading.Lock()
        self._ref_ns: int | None = None
        # 30 s of frames at any rate, so the 20 s drift span always fits
        window = window or max(900, -(-30 * 10**9 // period_ns))
        self._tracks = {
            name: _Track(deque(maxlen=window)) for name in roles if name != self.reference
        }

    def observe(self, frame: Frame) -> None:
        """Called for every frame, from the reader threads."""
        with self._lock:
            if frame.camera == self.reference:
                self._ref_ns = frame.t_global_ns
                return
            track = self._tracks.get(frame.camera)
            if track is None or self._ref_ns is None:
                return
            p = self.period_ns
            offset = (frame.t_global_ns - self._ref_ns + p // 2) % p - p // 2
            if track.last is not None:  # follow a drift across the period boundary
                offset += round((track.last - offset) / p) * p
            track.last = offset
            track.samples.append((frame.t_global_ns, offset))

    def reset(self, camera: str) -> None:
        """Forget a camera's history (it reconnected: its phase may have changed)."""
        with self._lock:
            if camera == self.reference:
                for track in self._tracks.values():
                    track.samples.clear()
                    track.last = None
            elif camera in self._tracks:
                self._tracks[camera].samples.clear()
                self._tracks[camera].last = None

    def report(self) -> dict[str, Any]:
        """Per camera: offset from the reference (ms), drift (ppm), and the problems found."""
        cameras: dict[str, Any] = {}
        problems: list[dict[str, str]] = []
        with self._lock:
            tracks = {name: list(t.samples) for name, t in self._tracks.items()}
        p = self.period_ns
        for name, samples in tracks.items():
            if len(samples) < self.MIN_SAMPLES:
                cameras[name] = {"offset_ms": None, "drift_ppm": None}
                continue
            recent = sorted(o for _, o in samples[-self.MIN_SAMPLES :])
            median = recent[len(recent) // 2]
            wrapped = (median + p // 2) % p - p // 2
            drift = None
            span = samples[-1][0] - samples[0][0]
            if span >= self.MIN_DRIFT_SPAN_NS:
                t = [s[0] - samples[0][0] for s in samples]
                o = [s[1] for s in samples]
                mt, mo = sum(t) / len(t), sum(o) / len(o)
                var = sum((x - mt) ** 2 for x in t)
                drift = sum((x - mt) * (y - mo) for x, y in zip(t, o, strict=True)) / var * 1e6
            cameras[name] = {
                "offset_ms": round(wrapped / 1e6, 3),
                "drift_ppm": None if drift is None else round(drift, 1),
            }
            if self.roles[name] == "slave" and (
                abs(wrapped) > self.LOCK_NS or (drift is not None and abs(drift) > self.DRIFT_PPM)
            ):
                how = f"{wrapped / 1e6:+.1f} ms from {self.reference}"
                if drift is not None:
                    how += f", drifting {drift:+.0f} ppm"
                problems.append(
                    {
                        "camera": name,
                        "kind": "free_running",
                        "message": f"{name} is configured as a sync slave but free-runs ({how}): "
                        "check its sync cable and that the master is streaming",
                    }
                )
            elif abs(wrapped) > self.tolerance_ns:
                problems.append(
                    {
                        "camera": name,
                        "kind": "beyond_tolerance",
                        "message": f"{name}'s frames are {wrapped / 1e6:+.1f} ms from "
                        f"{self.reference}'s, beyond the sync tolerance of "
                        f"{self.tolerance_ns / 1e6:.1f} ms: they land in sets of their own; "
                        "sync the cameras or raise sync.tolerance_ms",
                    }
                )
        return {"reference": self.reference, "cameras": cameras, "problems": problems}
