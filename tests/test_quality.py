"""The denoiser quality toolkit: metrics against truth, real-frame checks, tuning and reports."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import data_file

from capture_service.denoise import quality as q
from capture_service.denoise.baselines import BilateralDenoiser
from capture_service.denoise.report import (
    RAW,
    FigureFrame,
    Method,
    evaluate_real,
    evaluate_synthetic,
    write_report,
)
from capture_service.denoise.tuning import EdgeAwareMeanDenoiser, grid_points, tune
from capture_service.frames import Intrinsics

REAL_FRAME = "d415_real/0_M11_depth_0.png"
REPOSITORY = "d415_real/device_repository.json"
H, W = 96, 128
K = Intrinsics(width=W, height=H, fx=120.0, fy=120.0, cx=(W - 1) / 2, cy=(H - 1) / 2)


def plane(normal: tuple[float, float, float], distance_mm: float, k: Intrinsics = K) -> np.ndarray:
    """(H, W) float depth (mm) of the plane n . P = distance seen through `k`."""
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    xn = (np.arange(k.width) - k.cx) / k.fx
    yn = (np.arange(k.height) - k.cy) / k.fy
    denom = n[0] * xn[None, :] + n[1] * yn[:, None] + n[2]
    return distance_mm / denom


def mm(depth: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(depth), 0, 65535).astype(np.uint16)


def noisy(depth: np.ndarray, sigma_mm: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return mm(depth + rng.normal(0, sigma_mm, depth.shape))


# --- errors against truth ---------------------------------------------------------------------


def test_mae_rmse_known_values_and_pixel_weighted_merge():
    truth = np.full((8, 8), 1000, np.uint16)
    raw = truth.copy()
    raw[0, 0] = 0  # not measured: not scored
    truth[7, 7] = 0  # unknown truth: not scored
    est = raw.copy()
    est[2, 2:6] += 10  # 4 pixels 10 mm off, 2 pixels 4 mm under
    est[4, 1:3] -= 4
    acc = q.ErrorAccumulator()
    acc.add(est, raw, truth, K)
    r = acc.result()
    assert r["pixels"] == 62
    assert r["mae_mm"] == pytest.approx((40 + 8) / 62, abs=1e-4)
    assert r["rmse_mm"] == pytest.approx(np.sqrt((400 + 32) / 62), abs=1e-4)

    # a second frame of another size: the result is weighted by pixels, not by frames
    truth2 = np.full((4, 4), 2000, np.uint16)
    est2 = truth2 + np.uint16(2)
    other = q.ErrorAccumulator()
    other.add(est2, truth2, truth2, (100.0, 100.0, 1.5, 1.5))
    acc.merge(other)
    both = acc.result()
    assert both["frames"] == 2 and both["pixels"] == 62 + 16
    assert both["mae_mm"] == pytest.approx((48 + 32) / 78, abs=1e-4)
    assert both["rmse_mm"] == pytest.approx(np.sqrt((432 + 64) / 78), abs=1e-4)
    direct = q.ErrorAccumulator()
    direct.add(est, raw, truth, K)
    direct.add(est2, truth2, truth2, (100.0, 100.0, 1.5, 1.5))
    assert direct.result() == both


def test_normals_of_a_plane_against_itself_and_a_tilted_plane():
    frontal = mm(plane((0, 0, 1), 3000))
    tilt = np.radians(20)
    tilted = mm(plane((np.sin(tilt), 0, np.cos(tilt)), 3000))
    normals, ok = q.normals_from_depth(frontal, K)
    assert ok[1:-1, 1:-1].all() and not ok[0].any() and not ok[:, -1].any()
    assert np.allclose(normals[ok], [0, 0, 1], atol=1e-3)

    same = q.ErrorAccumulator()
    same.add(frontal, frontal, frontal, K)
    s = same.result()["normals"]
    assert s["mean_deg"] == pytest.approx(0, abs=1e-3) and s["under_10"] == 1.0

    other = q.ErrorAccumulator()
    other.add(tilted, tilted, frontal, K)
    t = other.result()["normals"]
    assert t["mean_deg"] == pytest.approx(20, abs=1.0)
    assert t["median_deg"] == pytest.approx(20, abs=1.0)
    assert t["under_10"] == 0 and t["under_20"] < 0.8 and t["under_30"] == 1.0
    assert t["pixels"] == (H - 2) * (W - 2)


def test_edge_band_on_a_step_edge():
    truth = np.full((H, W), 1000, np.uint16)
    truth[:, W // 2 :] = 1500
    edges = q.depth_edges(truth)
    assert np.array_equal(np.flatnonzero(edges.any(axis=0)), [W // 2 - 1, W // 2])
    assert edges[:, W // 2 - 1].all()
    band = q.edge_band(truth)
    assert np.array_equal(np.flatnonzero(band.all(axis=0)), np.arange(W // 2 - 3, W // 2 + 3))
    assert not band[:, : W // 2 - 3].any() and not band[:, W // 2 + 3 :].any()

    # errors only next to the edge: all in the band, none elsewhere
    est = truth.copy()
    est[:, W // 2 - 1] = 1100
    acc = q.ErrorAccumulator()
    acc.add(est, truth, truth, K)
    r = acc.result()
    assert r["edge_band"]["share"] == pytest.approx(6 / W, abs=1e-6)
    assert r["elsewhere"]["rmse_mm"] == 0 and r["elsewhere"]["mae_mm"] == 0
    assert r["edge_band"]["rmse_mm"] == pytest.approx(np.sqrt(100**2 / 6), abs=1e-3)
    # normals are not compared where the truth's own normal is undefined (on the edge)
    assert r["normals"]["pixels"] == (H - 2) * (W - 2 - 2)

    # a gentle slope is no edge; a neighbour with unknown truth makes one
    slope = mm(plane((0.3, 0, 1), 1000))
    assert not q.depth_edges(slope).any()
    holed = slope.copy()
    holed[40, 40] = 0
    assert q.depth_edges(holed).sum() == 8


def test_flying_share_counts_15_cm_off_but_not_5_cm():
    truth = np.full((10, 10), 2000, np.uint16)
    est = truth.copy()
    est[3, 3] += 150
    est[6, 6] -= 50
    acc = q.ErrorAccumulator()
    acc.add(est, truth, truth, K)
    assert acc.result()["flying_share"] == pytest.approx(1 / 100)


def test_invalid_stays_invalid_catches_a_filled_hole_and_valid_kept_a_dropped_pixel():
    truth = np.full((20, 20), 1000, np.uint16)
    raw = truth.copy()
    raw[5:8, 5:8] = 0
    est = np.where(raw == 0, 1000, raw).astype(np.uint16)  # the hole filled
    est[15, 15] = 0  # a dropped measurement
    acc = q.ErrorAccumulator()
    acc.add(est, raw, truth, K)
    r = acc.result()
    assert r["invalid_stays_invalid"] == {"violations": 9, "share": 1.0}
    assert r["valid_kept"] == pytest.approx(390 / 391)
    assert r["dropped"] == 1 and r["pixels"] == 390

    good = q.ErrorAccumulator()
    good.add(raw, raw, truth, K)
    assert good.result()["invalid_stays_invalid"]["violations"] == 0
    assert good.result()["valid_kept"] == 1.0


def test_check_float_depth():
    arr = np.array([[0.0, 1.5, np.nan], [np.inf, -np.inf, -0.2], [70.0, 3.0, 0.5]], np.float32)
    c = q.check_float_depth(arr)
    assert (c["nan"], c["posinf"], c["neginf"], c["negative"], c["over_range"]) == (1, 1, 1, 1, 1)
    assert not c["ok"]
    assert q.check_float_depth(np.ones((3, 3), np.float16))["ok"]
    with pytest.raises(ValueError, match="float"):
        q.check_float_depth(np.ones((2, 2), np.uint16))


# --- real frames: plane fits ------------------------------------------------------------------


def test_plane_fit_residual_of_a_noisy_plane_is_its_sigma_and_lower_when_smoothed():
    clean = plane((0.2, -0.1, 1), 2000)
    raw = noisy(clean, 3.0)
    raw[:, W - 30 :] += 300  # a step: its tiles are not flat
    raw[0:11, 0:11] = 0  # a hole: its tile is not fully valid
    valid = (raw > 0).astype(np.float32)  # a Gaussian of the valid pixels only
    smooth = cv2.GaussianBlur(raw.astype(np.float32), (0, 0), 2.0)
    smooth /= np.maximum(cv2.GaussianBlur(valid, (0, 0), 2.0), 1e-3)
    est = np.where(raw > 0, mm(smooth), 0).astype(np.uint16)
    r = q.real_frame_checks(est, raw, K)
    p = r["plane_fit"]
    tiles = (H // 11) * (W // 11)
    assert p["candidates"] == tiles - 1
    assert 0 < p["windows"] < p["candidates"]  # tiles across the step were left out
    assert p["raw_rms_mm"] == pytest.approx(3.0, rel=0.1)  # the noise, plus rounding
    assert p["estimate_rms_mm"] < 0.5 * p["raw_rms_mm"]
    assert r["invalid_stays_invalid"]["violations"] == 0 and r["valid_kept"] == 1.0
    # the tiles are chosen on raw alone: another estimate is measured on the same ones
    assert q.real_frame_checks(raw, raw, K)["plane_fit"]["windows"] == p["windows"]


def test_d415_intrinsics_from_the_device_repository():
    repo = data_file(REPOSITORY)
    k = q.d415_intrinsics(repo.read_text(), "M11", 640, 360)
    assert (k.width, k.height) == (640, 360)
    assert k.fx == pytest.approx(963.8802490234375 / 2)
    assert k.cx == pytest.approx(630.327880859375 / 2)  # the paper's loader: plain halving
    with pytest.raises(KeyError):
        q.d415_intrinsics(repo.read_text(), "nope", 640, 360)


def test_real_frame_checks_on_the_real_d415_frame():
    raw = cv2.imread(str(data_file(REAL_FRAME)), cv2.IMREAD_UNCHANGED)
    assert raw.shape == (360, 640) and raw.dtype == np.uint16
    k = q.d415_intrinsics(data_file(REPOSITORY).read_text(), "M11", 640, 360)
    est = EdgeAwareMeanDenoiser().denoise(raw, 0.001)
    r = q.real_frame_checks(est, raw, k)
    p = r["plane_fit"]
    assert r["invalid_stays_invalid"]["violations"] == 0 and r["valid_kept"] == 1.0
    assert p["windows"] >= 20
    for key in ("raw_rms_mm", "estimate_rms_mm", "raw_relative", "estimate_relative"):
        assert np.isfinite(p[key]) and p[key] > 0
    assert p["estimate_rms_mm"] < p["raw_rms_mm"]


# --- the edge-aware mean and librealsense's spatial filter -------------------------------------


def step_scene(sigma_mm: float = 4.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    truth = np.full((H, W), 1000, np.uint16)
    truth[:, W // 2 :] = 1300
    raw = noisy(truth.astype(np.float64), sigma_mm, seed)
    raw[30:34, 20:26] = 0  # a hole
    return raw, truth


def test_edge_aware_mean_keeps_a_step_sharp_and_reduces_noise():
    raw, truth = step_scene()
    out = EdgeAwareMeanDenoiser().denoise(raw, 0.001)
    assert out.dtype == np.uint16 and np.array_equal(out == 0, raw == 0)
    err = out.astype(np.float64) - truth
    raw_err = raw.astype(np.float64) - truth
    valid = raw > 0
    flat = valid.copy()
    flat[:, W // 2 - 4 : W // 2 + 4] = False
    flat[:3], flat[-3:], flat[:, :3], flat[:, -3:] = False, False, False, False
    assert err[flat].std() < 0.5 * raw_err[flat].std()
    for col in (W // 2 - 1, W // 2):  # the two columns next to the step
        assert np.abs(err[valid[:, col], col]).mean() < 4.0
    assert np.abs(err[valid]).max() < 30  # nothing is pulled across the 300 mm step
    # passes=0 is the identity; a wide range (no edge awareness) smears the step
    assert np.array_equal(EdgeAwareMeanDenoiser(passes=0).denoise(raw, 0.001), raw)
    wide = EdgeAwareMeanDenoiser(relative_range=5.0).denoise(raw, 0.001).astype(np.float64)
    assert np.abs(wide - truth)[valid[:, W // 2], W // 2].mean() > 50


def _rs_or_skip() -> None:
    from capture_service.sources.realsense.sdk import RealSenseUnavailable, load_sdk

    try:
        load_sdk()
    except RealSenseUnavailable as exc:
        pytest.skip(f"pyrealsense2 cannot be loaded here: {exc}")


def test_librealsense_spatial_alone_runs_keeps_holes_and_keeps_no_state():
    _rs_or_skip()
    from capture_service.denoise.tuning import (
        RealSenseSpatialDenoiser,
        RealSenseSpatialTemporalDenoiser,
    )

    raw, truth = step_scene(sigma_mm=6.0)
    second, _ = step_scene(sigma_mm=6.0, seed=1)
    den = RealSenseSpatialDenoiser(magnitude=2, alpha=0.5, delta=50.0)
    try:
        out = den.denoise(raw, 0.001, "cam")
        assert out.dtype == np.uint16 and np.array_equal(out == 0, raw == 0)
        flat = (raw > 0) & (np.abs(np.arange(W) - W // 2) > 4)[None, :]
        assert np.abs(out.astype(float) - truth)[flat].mean() < np.abs(raw.astype(float) - truth)[flat].mean()  # fmt: skip
        after = den.denoise(second, 0.001, "cam")
    finally:
        den.close()
    fresh = RealSenseSpatialDenoiser(magnitude=2, alpha=0.5, delta=50.0)
    try:
        assert np.array_equal(after, fresh.denoise(second, 0.001, "cam"))  # no temporal state
    finally:
        fresh.close()
    chain = RealSenseSpatialTemporalDenoiser(temporal_alpha=0.2, temporal_delta=50.0)
    try:
        chain.denoise(raw, 0.001, "cam")
        with_history = chain.denoise(second, 0.001, "cam")
    finally:
        chain.close()
    assert np.array_equal(with_history == 0, second == 0)
    assert not np.array_equal(with_history, after)  # the temporal filter used the first frame


# --- tuning -----------------------------------------------------------------------------------


def plane_frames() -> list[q.EvalFrame]:
    clean = plane((0.1, 0.05, 1), 1500)
    truth = mm(clean)
    frames = []
    for s in range(2):
        for i in range(2):
            raw = noisy(clean, 5.0, seed=10 * s + i)
            raw[10 + 5 * i : 14 + 5 * i, 30:40] = 0
            frames.append(q.EvalFrame(raw, truth, K, "plane", "sigma5", f"seq{s}", i))
    return frames


def test_tune_picks_the_truly_best_grid_point():
    frames = plane_frames()
    grid = {"relative_range": [0.02], "passes": [0, 1, 2, 3]}
    tuned = tune("edge-aware-mean", lambda p: EdgeAwareMeanDenoiser(**p), grid, frames)
    assert len(tuned.table) == 4
    scores = {}
    for params in grid_points(grid):
        acc = q.ErrorAccumulator()
        den = EdgeAwareMeanDenoiser(**params)
        for f in frames:
            acc.add(den.denoise(f.raw, 0.001, f.sequence), f.raw, f.truth, f.intrinsics)
        r = acc.result()
        scores[params["passes"]] = (r["rmse_mm"], r["mae_mm"])
    best = min(scores, key=lambda p: scores[p])
    assert tuned.params == {"relative_range": 0.02, "passes": best}
    assert best >= 2 and scores[best][0] < scores[1][0] < scores[0][0]
    assert tuned.score == pytest.approx(scores[best][0])
    assert [row["rmse_mm"] for row in tuned.table] == sorted(row["rmse_mm"] for row in tuned.table)


def test_tune_feeds_each_sequence_in_order_to_a_fresh_denoiser():
    seen: list[list[tuple[str, int]]] = []

    class Recorder:
        model_id = "recorder"
        providers: list[str] = []  # noqa: RUF012

        def __init__(self) -> None:
            self.calls: list[tuple[str, int]] = []
            seen.append(self.calls)

        def denoise(self, depth: np.ndarray, depth_scale: float, camera: str = "") -> np.ndarray:
            self.calls.append((camera, int(depth[0, 0])))
            return depth

    frames = plane_frames()
    marked = [
        q.EvalFrame(f.raw.copy(), f.truth, K, f.family, f.noise, f.sequence, f.index)
        for f in reversed(frames)
    ]
    for f in marked:
        f.raw[0, 0] = 100 + f.index
    tune("recorder", lambda p: Recorder(), {"x": [1, 2]}, marked)
    assert len(seen) == 2  # one denoiser per grid point
    for calls in seen:
        assert len(calls) == 4
        for seq in ("seq0", "seq1"):
            assert [v for cam, v in calls if cam == seq] == [100, 101]  # in index order


# --- the report -------------------------------------------------------------------------------


def test_report_writes_json_markdown_and_a_figure(tmp_path: Path):
    frames = plane_frames()
    methods = [
        RAW,
        Method("edge-aware-mean", "filter", EdgeAwareMeanDenoiser, {"relative_range": 0.02}),
        Method("bilateral", "filter", BilateralDenoiser, {"diameter": 5}),
    ]
    raw, truth = step_scene()
    tuned = tune("edge-aware-mean", lambda p: EdgeAwareMeanDenoiser(**p), {"passes": [1, 2]}, frames)  # fmt: skip
    results = {
        "meta": {"data": "synthetic planes"},
        "tuning": {"edge-aware-mean": tuned},
        "synthetic": evaluate_synthetic(frames, methods),
        "real": [evaluate_real("step", raw, K, methods)],
    }
    group = results["synthetic"][0]
    assert [m["name"] for m in group["methods"]] == ["raw", "edge-aware-mean", "bilateral"]
    assert group["methods"][1]["metrics"]["rmse_mm"] < group["methods"][0]["metrics"]["rmse_mm"]
    outputs = {m.name: m.make().denoise(raw, 0.001) for m in methods[1:] if m.make}
    figure_frames = [
        FigureFrame("step", raw, truth, outputs),
        FigureFrame("real-like", raw, None, outputs),
    ]
    paths = write_report(results, tmp_path, "eval", figure_frames)
    assert [p.name for p in paths] == ["eval.json", "eval.md", "eval.png"]

    data = json.loads((tmp_path / "eval.json").read_text())
    assert data["tuning"]["edge-aware-mean"]["params"] == tuned.params
    assert data["synthetic"][0]["methods"][2]["metrics"]["frames"] == 4
    md = (tmp_path / "eval.md").read_text()
    assert "## plane / sigma5 (4 frames)" in md and "## Real frame step" in md
    assert "| edge-aware-mean | relative_range=0.02 |" in md
    assert md.count("| raw |") == 2

    png = cv2.imread(str(tmp_path / "eval.png"), cv2.IMREAD_COLOR)
    tile_h = round(320 * H / W)
    assert png.shape == (3 * (tile_h + 18), (2 + 2) * 320, 3)  # 2 rows + 1 row; 4 columns
    assert png[18:, :320].max() > 0  # the raw tile is drawn


def test_the_toolkit_never_imports_torch():
    code = (
        "import sys; import capture_service.denoise.quality, capture_service.denoise.tuning,"
        " capture_service.denoise.report; assert 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
