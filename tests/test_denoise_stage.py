"""The denoise stage in the running service, and its newest-set-wins scheduling."""

from __future__ import annotations

import json
import threading
import time
from collections import defaultdict

import numpy as np
import pytest
from conftest import endpoint, free_port, wait_until
from test_service_e2e import Collector, published_counts

from capture_service.client import CaptureClient
from capture_service.denoise import FULL_MODEL, SHIPPED_MODEL
from capture_service.denoise.baselines import BilateralDenoiser
from capture_service.denoise.runtime import Denoiser
from capture_service.denoise.stage import DenoiseStage
from capture_service.frames import Frame, FrameSet, Intrinsics

MODEL_ID = f"{SHIPPED_MODEL.stem}@"
INTR = Intrinsics(640, 360, 500, 500, 320, 180)


def _sets(count: int, cameras: tuple[str, ...] = ("a", "b"), shape=(360, 640)) -> list[FrameSet]:
    depth = np.full(shape, 1500, np.uint16)
    ir = np.zeros(shape, np.uint8)
    return [
        FrameSet(k, 0, {c: Frame(c, c, depth, ir, 0.001, k, 0, 0, 0, INTR) for c in cameras})
        for k in range(count)
    ]


def test_a_slow_denoiser_skips_old_sets_and_never_queues():
    den = Denoiser(SHIPPED_MODEL, warmup_shape=(360, 640))
    done: list[tuple[int, str]] = []
    stage = DenoiseStage(den, lambda f, d, set_id, t, ms: done.append((set_id, f.camera)))
    try:
        for fs in _sets(60):  # 60 sets at once: far faster than it can denoise
            stage.submit(fs)
        # every set is done or skipped once the newest has been served
        assert wait_until(lambda: stage.status()["sets_done"] + stage.status()["skipped"] == 60, 60)  # fmt: skip
    finally:
        stage.close()
    sets_done = sorted({s for s, _ in done})
    assert stage.status()["sets_in"] == 60
    assert stage.status()["skipped"] > 30
    assert 59 in sets_done  # the newest set is always served
    assert all(len([1 for s, _ in done if s == k]) == 2 for k in sets_done)  # whole sets


def test_several_workers_keep_consistent_statistics():
    # a fast real denoiser and four workers updating the counters at once
    stage = DenoiseStage(BilateralDenoiser(), lambda *a: None, workers=4)
    try:
        for fs in _sets(400, ("a", "b", "c")):
            stage.submit(fs)
            status = stage.status()  # read while the workers write
            assert status["sets_done"] + status["skipped"] <= status["sets_in"]
        assert wait_until(lambda: (s := stage.status())["sets_done"] + s["skipped"] == 400, 60)
    finally:
        stage.close()
    status = stage.status()
    assert status["sets_in"] == 400 and status["frames_done"] == 3 * status["sets_done"]
    assert status["errors"] == 0 and status["latency_ms_p50"] > 0


class _SlowFilter:
    """A real denoiser held back per frame, noting which worker thread ran each frame."""

    model_id, providers = "bilateral-slow", ["cpu"]

    def __init__(self, seconds: float) -> None:
        self.seconds, self.inner, self.threads = seconds, BilateralDenoiser(), defaultdict(set)

    def denoise(self, depth, depth_scale, camera=""):
        time.sleep(self.seconds)
        self.threads[camera].add(threading.current_thread().name)
        return self.inner.denoise(depth, depth_scale, camera)


def test_the_workers_share_a_sets_frames_and_every_started_set_is_denoised_whole():
    den = _SlowFilter(0.1)
    done: dict[int, list[str]] = defaultdict(list)
    stage = DenoiseStage(den, lambda f, d, set_id, t, ms: done[set_id].append(f.camera), workers=2)
    cameras = ("a", "b", "c", "d")
    try:
        first = _sets(1, cameras, shape=(90, 160))[0]
        stage.submit(first)
        assert wait_until(lambda: stage.status()["sets_done"] == 1, 10)
        # one set, two workers: each took some of its four frames
        assert set().union(*den.threads.values()) == {"denoise-0", "denoise-1"}
        for fs in _sets(12, cameras, shape=(90, 160))[1:]:  # far faster than it can denoise
            stage.submit(fs)
            time.sleep(0.02)
        assert wait_until(lambda: (s := stage.status())["sets_done"] + s["skipped"] == 12, 20)
    finally:
        stage.close()
    status = stage.status()
    assert status["skipped"] > 0 and status["frames_done"] == 4 * status["sets_done"]
    assert 11 in done  # the newest set is always served
    assert all(sorted(c) == list(cameras) for c in done.values()), dict(done)


def _feed(stage: DenoiseStage, sets: list[FrameSet], fps: float) -> None:
    start = time.monotonic()
    for k, fs in enumerate(sets):
        time.sleep(max(0.0, start + k / fps - time.monotonic()))
        stage.submit(fs)


def test_the_status_gives_each_cameras_rate_and_whether_the_stage_keeps_up():
    """Fed at 20 sets a second, a denoiser that takes a few ms per frame serves every set:
    each camera's rate is about 20 and the stage keeps up. The full model, hundreds of ms a
    frame, serves a few: its rate is far below, and the status says it does not keep up."""
    fast = DenoiseStage(BilateralDenoiser(), lambda *a: None)
    try:  # small frames: well under a millisecond each, even niced on a busy host
        _feed(fast, _sets(40, shape=(90, 160)), fps=20)
        status = fast.status()
    finally:
        fast.close()
    assert status["keeping_up"] is True
    assert set(status["fps_by_camera"]) == {"a", "b"}
    assert all(15 < r < 25 for r in status["fps_by_camera"].values()), status
    assert 15 < status["offered_fps"] < 25
    slow = DenoiseStage(Denoiser(FULL_MODEL, warmup_shape=(360, 640)), lambda *a: None)
    try:
        _feed(slow, _sets(40), fps=20)
        status = slow.status()
    finally:
        slow.close()
    assert status["keeping_up"] is False
    assert all(r < 10 for r in status["fps_by_camera"].values()), status


def test_a_recent_rate_counts_intervals_and_forgets_beyond_its_window():
    from capture_service.denoise.stage import RATE_WINDOW_S, RecentRate

    rate = RecentRate()
    assert rate.rate(100.0) == 0.0
    for k in range(11):  # 11 events 0.1 s apart: 10 a second, however young
        rate.add(100.0 + 0.1 * k)
    assert rate.rate(101.0) == pytest.approx(10.0)
    for k in range(11, 200):  # 20 s of history, then 10 a second over the window
        rate.add(100.0 + 0.1 * k)
    assert rate.rate(119.95) == pytest.approx(10.0, rel=0.05)
    assert rate.rate(119.95 + RATE_WINDOW_S + 1) == 0.0  # nothing lately


@pytest.mark.slow
@pytest.mark.parametrize(
    "engine",
    [
        "{engine: onnxruntime}",
        # OpenVINO in bf16 with two workers: two streams of one thread each
        "{engine: openvino, precision: bf16, workers: 2}",
    ],
    ids=["onnxruntime", "openvino-bf16"],
)
def test_service_publishes_denoised_depth_beside_raw(tmp_path, service_process, engine):
    if "openvino" in engine:
        pytest.importorskip("openvino")
    client_port, service_port = free_port(), free_port()
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(
        f"zenoh: {{listen: ['{endpoint(service_port)}'], connect: ['{endpoint(client_port)}']}}\n"
        "cameras:\n" + "".join(
            f"  - {{name: cam{i}, serial: S{i}, sync_role: {'master' if i == 0 else 'slave'}}}\n"
            for i in range(4)
        ) + f"denoiser: {{enabled: true, model: '{SHIPPED_MODEL}', {engine[1:-1]}}}\n"
        "status_interval_s: 0.5\n"
    )  # fmt: skip
    with CaptureClient(listen=[endpoint(client_port)], connect=[]) as client:
        collector = Collector(client, "capture/mock/**", keep_every=1)
        # long enough for status messages after the first denoised frames on a slow host
        # (onnxruntime: one 640x360 call took 0.8 s on one thread of this 2-core machine)
        service = service_process("run", "--config", str(cfg), "--duration", "16")
        assert service.wait(60) == 0, service.output[-3000:]
        time.sleep(0.5)
        collector.stop()

    raw = {(m["camera"], m["frame"]): m for k, m, _ in collector.images if k.endswith("/depth/raw")}
    den = [(k, m) for k, m, _ in collector.images if k.endswith("/depth/denoised")]
    assert den, service.output[-2000:]
    # raw keeps its full rate whatever the denoiser does
    published = published_counts(service.output)
    per_cam = defaultdict(int)
    for cam, _ in raw:
        per_cam[cam] += 1
    assert all(per_cam[c] >= 0.99 * published[c] for c in published)
    for _key, meta in den:
        twin = raw[(meta["camera"], meta["frame"])]
        assert meta["stage"] == "denoised" and meta["format"] == "z16"
        assert (meta["set"], meta["t_sync_ns"]) == (twin["set"], twin["t_sync_ns"])
        assert meta["model"].startswith(MODEL_ID) and meta["t_denoise_ms"] > 0
    # zero exactly where raw is zero
    checked = 0
    for key, meta in den[:8]:
        raw_key = key.replace("/depth/denoised", "/depth/raw")
        raw_img = collector.kept.get((raw_key, meta["frame"]))
        den_img = collector.kept.get((key, meta["frame"]))
        if raw_img is not None and den_img is not None:
            assert np.array_equal(den_img == 0, raw_img == 0)
            checked += 1
    assert checked > 0
    statuses = [m.data for m in collector.json if m.key == "capture/mock/status"]
    d = statuses[-1]["denoiser"]
    # the last status may have gone out before the last frames were done
    assert (
        d["enabled"] is True
        and max(m["denoiser"]["frames_done"] for m in statuses) > 0
        and d["model"].startswith(MODEL_ID)
    )
    if "openvino" in engine:
        # fp32 only where the CPU has no bf16 arithmetic
        (label,) = d["providers"]
        # the shipped (filtered) form runs all in bf16; see docs/model-format.md
        assert label in ("OpenVINO CPU (bf16)", "OpenVINO CPU (fp32)")
        assert d["model"].endswith("+bf16") == ("bf16" in label)
    else:
        assert d["providers"] == ["CPUExecutionProvider"]
    err = d["error_vs_truth"]
    assert err["raw"]["mae_mm"] > 0 and err["denoised"]["mae_mm"] > 0
    assert "denoised" in service.output and "MAE vs truth" in service.output
    json.dumps(statuses[-1])  # plain JSON all the way down
