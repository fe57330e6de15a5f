"""The mock rig as a simulated D415 rig: determinism, the noise model, invalid pixels, IR
consistency across views, and hardware-sync timing."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from capture_service.config import MockCameraConfig, ServiceConfig, default_mock_config
from capture_service.sources.base import DeviceLost, DeviceUnavailable
from capture_service.sources.mock.d415 import BASELINE_M, PRESETS, D415DepthModel
from capture_service.sources.mock.rig import MockRig


@pytest.fixture(scope="module")
def rig() -> MockRig:
    return MockRig(default_mock_config())


def rig_with(**camera_overrides: object) -> MockRig:
    cams = [
        MockCameraConfig(name=f"cam{i}", serial=f"S{i}", **camera_overrides)  # type: ignore[arg-type]
        for i in range(2)
    ]
    return MockRig(ServiceConfig(cameras=cams))


def test_same_seed_same_frames_other_seed_other_frames(rig):
    again = MockRig(default_mock_config())
    other_config = default_mock_config()
    other_config.mock.seed = 7
    other = MockRig(other_config)
    for j in (0, 17):
        a, b, c = (
            rig.cameras[2].capture(j),
            again.cameras[2].capture(j),
            other.cameras[2].capture(j),
        )
        assert np.array_equal(a.depth, b.depth) and np.array_equal(a.ir, b.ir)
        assert a.t_capture_ns - rig.start_ns == b.t_capture_ns - again.start_ns
        assert not np.array_equal(a.depth, c.depth)


def test_noise_is_fresh_every_frame_while_the_scene_barely_moves(rig):
    cam = rig.cameras[0]
    a, b = cam.capture(10), cam.capture(11)
    both = (a.depth > 0) & (b.depth > 0)
    # the static room is identical in truth but its measured depth differs frame to frame
    static = both & (a.truth == b.truth)
    assert static.mean() > 0.2
    assert (a.depth[static] != b.depth[static]).mean() > 0.3


def test_depth_error_grows_with_the_square_of_distance(rig):
    """RMS error ~ z^2 * subpixel / (f * baseline), measured against the clean depth."""
    cam = rig.cameras[1]
    fx = cam.info.intrinsics.fx
    sub = PRESETS["high_accuracy"].subpixel
    errors: dict[float, list[np.ndarray]] = {2.0: [], 3.0: [], 4.0: [], 5.0: []}  # metres
    for j in range(0, 40, 4):
        shot = cam.capture(j)
        valid = (shot.depth > 0) & (shot.truth > 0)
        z = shot.truth[valid].astype(np.float64) / 1000
        err = (shot.depth[valid].astype(np.float64) - shot.truth[valid]) / 1000
        for b in errors:
            sel = (z >= b - 0.1) & (z < b + 0.1)
            errors[b].append(err[sel])
    measured = {}
    for b, chunks in errors.items():
        e = np.concatenate(chunks)
        assert e.size > 1000, f"too few valid pixels near {b} m"
        # robust sigma: flying pixels at edges are outliers by design
        measured[b] = 1.4826 * np.median(np.abs(e - np.median(e)))
    for z, sigma in measured.items():
        theory = z * z * sub / (fx * BASELINE_M)
        assert 0.6 * theory < sigma < 1.6 * theory, (z, sigma, theory)
    ratio = measured[5.0] / measured[2.0]
    assert 4.0 < ratio < 8.0  # (5 / 2)^2 = 6.25


def test_depth_is_quantised_in_disparity(rig):
    cam = rig.cameras[0]
    fb = cam.info.intrinsics.fx * BASELINE_M
    shot = cam.capture(3)
    d = fb * 1000 / shot.depth[shot.depth > 0].astype(np.float64)  # back to disparity (px)
    steps = d * 32
    assert np.median(np.abs(steps - np.rint(steps))) < 0.05  # lands on 1/32 px steps


def test_presets_leave_the_documented_share_of_zeros():
    zeros = {}
    for preset in ("high_accuracy", "default", "high_density"):
        rig = rig_with(preset=preset)
        zeros[preset] = np.mean(
            [(rig.cameras[i].capture(j).depth == 0).mean() for i in (0, 1) for j in (0, 30)]
        )
    assert 0.5 < zeros["high_accuracy"] < 0.7  # like the real D415 frame in shared/data (59 %)
    assert 0.15 < zeros["default"] < zeros["high_accuracy"] - 0.1
    assert zeros["high_density"] < zeros["default"] - 0.1


def test_occlusion_shadows_are_invalid_and_valid_edge_pixels_fly(rig):
    """Measured against the scene's geometry (the clean depth), not the sensor model's code."""
    cam = rig.cameras[3]
    shot = cam.capture(0)
    z = shot.truth.astype(np.float64) / 1000.0  # 0 = out of range
    d = shot.depth.astype(np.float64) / 1000.0
    h, w = z.shape
    # occlusion shadows: the right imager (baseline to the right) sees pixel x at x - f B / z;
    # x is hidden when a surface to its right lands left of that column (by over a pixel)
    disp = np.where(z > 0, cam.info.intrinsics.fx * BASELINE_M / np.maximum(z, 1e-6), np.nan)
    u = np.where(z > 0, np.arange(w)[None, :] - disp, np.inf)
    from_right = np.minimum.accumulate(u[:, ::-1], axis=1)[:, ::-1]
    right_of = np.concatenate([from_right[:, 1:], np.full((h, 1), np.inf)], axis=1)
    shadow = (z > 0) & (right_of < u - 1.0)
    # depth edges: the 3x3 neighbourhood spans more than 4 % of the depth
    padded = np.pad(np.where(z > 0, z, np.nan), 1, mode="edge")
    window = np.stack([padded[dy : dy + h, dx : dx + w] for dy in range(3) for dx in range(3)])
    edge = (z > 0) & (np.nanmax(window, 0) - np.nanmin(window, 0) > 0.04 * z)
    plain = (z > 0) & ~shadow & ~edge
    assert shadow.sum() > 500 and edge.sum() > 1000  # the scene has both
    assert (d[shadow] == 0).mean() > 0.98  # what the right imager cannot see has no depth
    # flying pixels: the edge pixels that keep a depth mostly land off their own surface
    off = np.abs(d - z) > 0.03 * z
    valid = d > 0
    assert (valid & edge).sum() > 100
    assert off[valid & edge].mean() > 0.5
    assert off[valid & plain].mean() < 0.01  # while flat surfaces stay on their surface


def _edges(z: np.ndarray) -> np.ndarray:
    """Depth edges of clean depth `z` (m, 0 = none): the 3x3 neighbourhood spans over 4 %."""
    h, w = z.shape
    padded = np.pad(np.where(z > 0, z, np.nan), 1, mode="edge")
    window = np.stack([padded[dy : dy + h, dx : dx + w] for dy in range(3) for dx in range(3)])
    return (z > 0) & (np.nanmax(window, 0) - np.nanmin(window, 0) > 0.04 * z)


@pytest.mark.parametrize("edge_fly", [0.0, 0.5, 1.0])
def test_edge_fly_is_the_share_of_surviving_edge_pixels_that_leave_their_surface(rig, edge_fly):
    cam = rig.cameras[3]
    clean, ir = cam._renderer.render(0.0)
    preset = dataclasses.replace(PRESETS["high_accuracy"], edge_invalid=0.3, edge_fly=edge_fly)
    intr = cam.info.intrinsics
    model = D415DepthModel(intr.fx, intr.width, intr.height, preset)
    depth, truth = model.apply(clean, ir.copy(), np.random.default_rng(7))
    z, d = truth.astype(np.float64) / 1000.0, depth.astype(np.float64) / 1000.0
    survivors = (d > 0) & _edges(z)
    assert survivors.sum() > 1000
    off = (np.abs(d - z) > 0.03 * z)[survivors].mean()
    # a flying pixel lands uniformly between its surfaces, so a few of them land on one
    expected = {0.0: (0.0, 0.03), 0.5: (0.3, 0.55), 1.0: (0.65, 1.0)}[edge_fly]
    assert expected[0] <= off <= expected[1], off


def test_ir_texture_is_the_same_surface_pattern_from_another_camera(rig):
    """Back-project cam0's pixels to the rig frame, look at them from cam1: the IR agrees."""
    a, b = rig.cameras[0], rig.cameras[1]
    sa, sb = a.capture(0), b.capture(0)
    ka, kb = a.info.intrinsics, b.info.intrinsics
    v, u = np.nonzero(sa.truth > 0)
    z = sa.truth[v, u] / 1000.0
    pts_a = np.stack([(u - ka.cx) / ka.fx * z, (v - ka.cy) / ka.fy * z, z, np.ones_like(z)])
    pts_b = np.linalg.inv(b.info.T_rig_camera) @ a.info.T_rig_camera @ pts_a
    zb = pts_b[2]
    ub = np.rint(kb.fx * pts_b[0] / zb + kb.cx).astype(int)
    vb = np.rint(kb.fy * pts_b[1] / zb + kb.cy).astype(int)
    inside = (zb > 0) & (ub >= 0) & (ub < kb.width) & (vb >= 0) & (vb < kb.height)
    seen = inside.copy()
    seen[inside] = np.abs(sb.truth[vb[inside], ub[inside]] / 1000.0 - zb[inside]) < 0.01
    assert seen.sum() > 20000
    ir_a = sa.ir[v[seen], u[seen]].astype(np.float64)
    ir_b = sb.ir[vb[seen], ub[seen]].astype(np.float64)
    same = np.corrcoef(ir_a, ir_b)[0, 1]
    shuffled = np.corrcoef(ir_a, np.roll(ir_b, 997))[0, 1]
    assert same > 0.5 and same > shuffled + 0.4


def test_hardware_sync_aligns_frame_boundaries_within_100us(rig):
    for j in (0, 100, 3000):  # up to 100 s in
        starts = [cam.capture(j).t_capture_ns for cam in rig.cameras]
        assert max(starts) - min(starts) < 100_000


def test_free_running_cameras_drift_apart():
    cams = [
        MockCameraConfig(name=f"cam{i}", serial=f"S{i}", mock={"clock_drift_ppm": ppm})  # type: ignore[arg-type]
        for i, ppm in enumerate((25.0, -25.0))
    ]
    rig = MockRig(ServiceConfig(cameras=cams))
    gaps = []
    for j in (0, 9000):  # 5 minutes apart
        a, b = (cam.trigger_time_ns(j) for cam in rig.cameras)
        gaps.append(a - b)
    assert abs(gaps[1] - gaps[0]) == pytest.approx(300e9 * 50e-6, rel=0.01)  # 50 ppm of 5 min


def test_device_clocks_differ_and_drift(rig):
    drifts = [cam.drift for cam in rig.cameras]
    offsets = [cam.clock_offset_ns for cam in rig.cameras]
    assert len(set(drifts)) == 4 and all(abs(d) <= 40e-6 for d in drifts)
    assert len(set(offsets)) == 4


def test_drop_probability_drops_that_share_of_frames():
    rig = rig_with(mock={"drop_probability": 0.2})
    dropped = np.mean([rig.cameras[0].capture(j).dropped for j in range(300)])
    assert 0.13 < dropped < 0.27


def test_a_host_that_stops_reading_loses_the_frames_it_missed_alike_on_every_camera():
    rig = MockRig(default_mock_config())
    for cam in rig.cameras:
        cam.connect()
    try:
        for cam in rig.cameras:
            cam.read(1.0)
        time.sleep(4.0)  # the host takes no frames; the cameras go on capturing
        read = [[cam.read(1.0) for cam in rig.cameras] for _ in range(16)]
        ages = [time.time_ns() - f.t_host_ns for f in read[-1]]
    finally:
        for cam in rig.cameras:
            cam.close()
    numbers = [[f.frame_number for f in frames] for frames in read]
    assert all(len(set(n)) == 1 for n in numbers), numbers  # every camera lost the same triggers
    steps = np.diff([n[0] for n in numbers])
    assert steps.max() > 45, numbers  # about 3 s of triggers skipped at once ...
    assert max(ages) < 1.5e9, ages  # ... so what arrives is recent again, not 4 s old
    assert (steps == 1).sum() >= 10  # and the frames after the skip come one by one


def test_unplugged_camera_times_out_then_refuses_to_connect_then_returns():
    rig = rig_with(mock={"disconnect_at_s": 0.2, "disconnect_for_s": 1.5})
    cam = rig.cameras[0]
    cam.connect()
    frames = []
    with pytest.raises(DeviceLost):
        while True:
            frames.append(cam.read(0.5))
    assert 4 <= len(frames) <= 8  # about 0.2 s of frames at 30 fps
    with pytest.raises(DeviceUnavailable):
        cam.connect()
    time.sleep(max(0.0, (rig.start_ns + 1.75e9 - time.monotonic_ns()) / 1e9))
    cam.connect()
    first = cam.read(1.0)
    assert first.frame_number == 0  # a reconnected device restarts its counter
    assert first.t_device_ns < frames[-1].t_device_ns  # ... and its clock
    cam.close()
