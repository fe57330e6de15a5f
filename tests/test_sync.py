"""The sync assembler on synthetic timestamp streams."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from capture_service.frames import Frame, FrameSet, Intrinsics
from capture_service.sync import SyncAssembler

PERIOD = 33_333_333
TOL = PERIOD // 2
DEADLINE = 50_000_000
CAMS = ["cam0", "cam1", "cam2", "cam3"]
INTR = Intrinsics(8, 4, 5.0, 5.0, 4.0, 2.0)
BLANK = np.zeros((4, 8), np.uint16)
BLANK_IR = np.zeros((4, 8), np.uint8)


class FakeClock:
    def __init__(self) -> None:
        self.now = 0

    def __call__(self) -> int:
        return self.now


def frame(cam: str, n: int, t: int) -> Frame:
    return Frame(cam, cam, BLANK, BLANK_IR, 0.001, n, t, t, t, INTR)


@pytest.fixture
def rig() -> tuple[SyncAssembler, list[FrameSet], list[tuple[Frame, int, int]], FakeClock]:
    sets: list[FrameSet] = []
    late: list[tuple[Frame, int, int]] = []
    clock = FakeClock()
    asm = SyncAssembler(
        CAMS, TOL, DEADLINE, sets.append, lambda f, i, t: late.append((f, i, t)), clock
    )
    return asm, sets, late, clock


def feed(asm: SyncAssembler, clock: FakeClock, events: list[tuple[int, Frame]]) -> None:
    """Push frames at their arrival times (host clock), polling in between."""
    for arrival, f in sorted(events, key=lambda e: e[0]):
        clock.now = arrival
        asm.poll()
        asm.push(f)
    clock.now += 10 * DEADLINE
    asm.poll()


def test_jittered_synchronised_streams_make_complete_sets(rig):
    asm, sets, late, clock = rig
    rng = np.random.default_rng(1)
    events = []
    for k in range(100):
        for i, cam in enumerate(CAMS):
            t = k * PERIOD + int(rng.normal(0, 200_000))  # 0.2 ms jitter
            events.append((t + 2_000_000 + int(rng.exponential(1e6)) + i, frame(cam, k, t)))
    feed(asm, clock, events)
    assert len(sets) == 100
    assert all(s.complete for s in sets)
    assert [s.set_id for s in sets] == list(range(100))
    assert all(s.skew_ns < 2_000_000 for s in sets)
    # each set holds frame k of every camera
    assert all({f.frame_number for f in s.frames.values()} == {s.set_id} for s in sets)
    assert asm.stats.complete == 100 and asm.stats.partial == 0 and not late


def test_drifting_free_running_camera_still_pairs_with_the_nearest_frame(rig):
    asm, sets, _late, clock = rig
    events = []
    for k in range(300):
        for i, cam in enumerate(CAMS):
            # cam3's clock runs 400 ppm fast and starts 10 ms late: it drifts across the period
            t = k * PERIOD if i < 3 else int(10_000_000 + k * PERIOD * (1 - 400e-6))
            events.append((t + 3_000_000, frame(cam, k, t)))
    feed(asm, clock, events)
    assert len(sets) == 300
    assert all(s.complete for s in sets)
    skews = [s.skew_ns for s in sets]
    assert skews[0] == pytest.approx(10_000_000, abs=1000)
    assert skews[-1] < skews[0]  # the drift closes the gap over time
    for s in sets:
        assert len({f.frame_number for f in s.frames.values()}) == 1


def test_missing_camera_gives_partial_sets_naming_it(rig):
    asm, sets, _late, clock = rig
    events = []
    for k in range(60):
        for cam in CAMS:
            if cam == "cam2" and 20 <= k < 40:
                continue  # unplugged
            t = k * PERIOD
            events.append((t + 3_000_000, frame(cam, k if cam != "cam2" or k < 20 else k - 40, t)))
    feed(asm, clock, events)
    assert len(sets) == 60
    partial = [s for s in sets if not s.complete]
    assert len(partial) == 20
    assert all(s.missing == ["cam2"] and "cam2" not in s.frames for s in partial)
    assert all(len(s.frames) == 3 for s in partial)
    assert asm.stats.cameras["cam2"].missing == 20
    assert asm.stats.cameras["cam0"].missing == 0


def test_partial_set_is_emitted_at_the_deadline_not_before(rig):
    asm, sets, _late, clock = rig
    clock.now = 1_000
    for cam in CAMS[:3]:
        asm.push(frame(cam, 0, 0))
    clock.now = 1_000 + DEADLINE - 1
    asm.poll()
    assert sets == []
    clock.now = 1_000 + DEADLINE
    asm.poll()
    assert len(sets) == 1 and sets[0].missing == ["cam3"]


def test_restarted_frame_counter_is_not_counted_as_drops(rig):
    asm, sets, _late, clock = rig
    events = []
    for k in range(40):
        for cam in CAMS:
            n = k if cam != "cam1" or k < 20 else k - 20  # cam1 restarts at 0 (reconnect)
            events.append((k * PERIOD + 3_000_000, frame(cam, n, k * PERIOD)))
    feed(asm, clock, events)
    assert len(sets) == 40 and all(s.complete for s in sets)
    s1 = asm.stats.cameras["cam1"]
    assert s1.restarts == 1 and s1.dropped == 0


def test_counter_gaps_are_counted_as_device_drops(rig):
    asm, sets, _late, clock = rig
    events = []
    for k in range(30):
        for cam in CAMS:
            if cam == "cam0" and k in (5, 6, 17):
                continue
            events.append((k * PERIOD + 3_000_000, frame(cam, k, k * PERIOD)))
    feed(asm, clock, events)
    assert asm.stats.cameras["cam0"].dropped == 3
    assert asm.stats.cameras["cam1"].dropped == 0
    assert sum(1 for s in sets if s.missing == ["cam0"]) == 3


def test_out_of_order_arrival_within_the_deadline_is_grouped_correctly(rig):
    asm, sets, late, clock = rig
    events = []
    for k in range(50):
        for i, cam in enumerate(CAMS):
            t = k * PERIOD
            # cam2's frames arrive two periods late, interleaved with newer frames of the others
            delay = 3_000_000 + (2 * PERIOD - 20_000_000 if cam == "cam2" else 0)
            events.append((t + delay + i, frame(cam, k, t)))
    asm.deadline_ns = 3 * PERIOD
    feed(asm, clock, events)
    assert len(sets) == 50 and all(s.complete for s in sets)
    for s in sets:
        assert len({f.frame_number for f in s.frames.values()}) == 1
    assert not late


def test_frame_after_its_set_left_is_late_and_handed_on(rig):
    asm, sets, late, clock = rig
    events = []
    for k in range(10):
        for cam in CAMS:
            t = k * PERIOD
            delay = 3_000_000 + (DEADLINE + 30_000_000 if cam == "cam3" and k == 4 else 0)
            events.append((t + delay, frame(cam, k, t)))
    feed(asm, clock, events)
    assert len(sets) == 10
    (partial,) = [s for s in sets if not s.complete]
    assert partial.missing == ["cam3"]
    assert len(late) == 1
    late_frame, set_id, t_sync = late[0]
    assert late_frame.camera == "cam3" and late_frame.frame_number == 4
    assert set_id == partial.set_id and t_sync == partial.t_sync_ns
    assert asm.stats.cameras["cam3"].late == 1


def test_duplicate_frame_is_dropped_not_grouped(rig):
    asm, sets, _late, clock = rig
    clock.now = 0
    for cam in CAMS[:2]:
        asm.push(frame(cam, 0, 0))
    asm.push(frame("cam0", 0, 100))  # the same frame again
    for cam in CAMS[2:]:
        asm.push(frame(cam, 0, 0))
    assert len(sets) == 1 and sets[0].complete
    assert asm.stats.cameras["cam0"].duplicates == 1


def test_flush_emits_pending_sets(rig):
    asm, sets, _late, _clock = rig
    asm.push(frame("cam0", 0, 0))
    asm.flush()
    assert len(sets) == 1 and sets[0].missing == ["cam1", "cam2", "cam3"]


# --- the sync monitor ----------------------------------------------------------------------

ROLES = {"cam0": "master", "cam1": "slave", "cam2": "slave", "cam3": "none"}


def feed_monitor(
    monitor,
    seconds: float,
    offsets: dict[str, Callable[[float], float]],
    jitter_ns: int = 150_000,
    start_s: float = 0.0,
):
    """Frames of every camera for `seconds`; offsets[cam](t) is its capture-time offset (ns)."""
    rng = np.random.default_rng(3)
    first = int(start_s * 30)
    for n in range(first, first + int(seconds * 30)):
        t0 = 10**12 + n * PERIOD
        for cam in ROLES:
            off = offsets.get(cam, lambda t: 0.0)(n / 30) if cam != "cam0" else 0.0
            t = t0 + int(off + (rng.normal(0, jitter_ns) if cam != "cam0" else 0))
            monitor.observe(frame(cam, n, t))


def test_sync_monitor_passes_a_triggered_rig():
    from capture_service.sync import SyncMonitor

    monitor = SyncMonitor(ROLES, PERIOD, TOL)
    feed_monitor(monitor, 25, {"cam3": lambda t: 9e6 + 40e-6 * t * 1e9})
    report = monitor.report()
    assert report["reference"] == "cam0"
    assert report["problems"] == []  # cam3 free-runs, as configured (sync_role none)
    assert abs(report["cameras"]["cam1"]["offset_ms"]) < 0.2
    assert abs(report["cameras"]["cam1"]["drift_ppm"]) < 5
    assert report["cameras"]["cam3"]["drift_ppm"] == pytest.approx(40, abs=3)


def test_sync_monitor_finds_a_slave_that_free_runs():
    from capture_service.sync import SyncMonitor

    # in phase by chance, but drifting at 35 ppm: caught by the drift once 20 s are seen
    monitor = SyncMonitor(ROLES, PERIOD, TOL)
    feed_monitor(monitor, 10, {"cam2": lambda t: 35e-6 * t * 1e9})
    assert monitor.report()["problems"] == []  # too short to tell
    feed_monitor(monitor, 15, {"cam2": lambda t: 35e-6 * t * 1e9}, start_s=10)
    problems = monitor.report()["problems"]
    assert [(p["camera"], p["kind"]) for p in problems] == [("cam2", "free_running")]
    assert "+35 ppm" in problems[0]["message"] and "sync cable" in problems[0]["message"]

    # out of phase: caught within two seconds; and across the period boundary (unwrapped)
    monitor = SyncMonitor(ROLES, PERIOD, TOL)
    feed_monitor(monitor, 3, {"cam1": lambda t: PERIOD / 2 - 1e6 + 2e-3 * t * 1e9})
    problems = monitor.report()["problems"]
    assert [(p["camera"], p["kind"]) for p in problems] == [("cam1", "free_running")]


def test_sync_monitor_flags_cameras_beyond_the_tolerance():
    from capture_service.sync import SyncMonitor

    monitor = SyncMonitor(ROLES, PERIOD, 2_000_000)
    feed_monitor(monitor, 3, {"cam3": lambda t: 5e6})
    problems = monitor.report()["problems"]
    assert [(p["camera"], p["kind"]) for p in problems] == [("cam3", "beyond_tolerance")]
    assert "+5.0 ms from cam0's" in problems[0]["message"]
    monitor.reset("cam3")  # reconnected: judged afresh
    assert monitor.report()["problems"] == []
