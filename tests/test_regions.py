"""Errors by region with bootstrap intervals, flicker, and the held-out sensor simulator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from capture_service.denoise import heldout_noise
from capture_service.denoise.regions import (
    REGIONS,
    Flicker,
    RegionScores,
    paired_ratio_ci,
    region_masks,
)

FX = 500.0  # a D415's focal length at 640x360


def scene(h: int = 60, w: int = 80) -> np.ndarray:
    """A wall at 2 m with a box at 1 m in front of it, z16 mm."""
    z = np.full((h, w), 2000, np.uint16)
    z[20:40, 30:50] = 1000
    return z


def test_regions_split_the_scored_pixels_as_documented():
    truth = scene()
    raw = truth.copy()
    raw[5:9, 5:9] = 0  # a hole far from the edge
    raw[20, 35] = 1500  # a flying pixel on the box's edge
    m = region_masks(raw, truth)
    assert set(m) == set(REGIONS)
    assert m["flying"][20, 35] and not m["all"][20, 35]
    # edge band, rim and interior are disjoint parts of "all"
    parts = m["edge_band"].astype(int) + m["hole_rim"] + m["interior"]
    assert parts.max() == 1 and not (parts.astype(bool) & ~m["all"]).any()
    assert m["hole_rim"][4, 6] and m["hole_rim"][9, 9] and not m["hole_rim"][10, 10]
    assert m["edge_band"][19, 40] and m["edge_band"][41, 40] and not m["edge_band"][45, 40]
    assert not m["interior"][13, 13] and m["interior"][15, 15]  # 6 px from the hole
    assert not (m["all"] & (raw == 0)).any()


def test_region_errors_and_their_intervals():
    rng = np.random.default_rng(0)
    truth = scene()
    scores = RegionScores()
    for w in range(6):
        raw = (truth + rng.normal(0, 5 + w, truth.shape)).astype(np.uint16)
        scores.add(f"world{w}", raw, truth, region_masks(raw, truth))
    s = scores.summary(bootstrap=500)
    assert s["worlds"] == 6
    r = s["all"]
    assert 5 < r["rmse_mm"] < 11 and r["rmse_ci"][0] <= r["rmse_mm"] <= r["rmse_ci"][1]
    assert r["rmse_ci"][1] - r["rmse_ci"][0] > 0.1  # worlds differ: the interval says so
    assert s["flying"] is None  # nothing flies here
    # a method compared with itself: ratio 1, no spread
    assert paired_ratio_ci(scores, scores, "all") == {"ratio": 1.0, "ci": [1.0, 1.0]}


def test_a_better_method_has_a_paired_ratio_below_one():
    rng = np.random.default_rng(1)
    truth = scene()
    noisy, better = RegionScores(), RegionScores()
    for w in range(5):
        e = rng.normal(0, 8, truth.shape)
        raw = (truth + e).astype(np.uint16)
        m = region_masks(raw, truth)
        noisy.add(f"w{w}", raw, truth, m)
        better.add(f"w{w}", (truth + e / 2).astype(np.uint16), truth, m)
    ratio = paired_ratio_ci(better, noisy, "interior")
    assert ratio is not None and 0.45 < ratio["ratio"] < 0.55 and ratio["ci"][1] < 0.6


def test_flicker_is_the_temporal_spread_on_interior_pixels():
    rng = np.random.default_rng(2)
    truth = scene()
    interior = region_masks(truth, truth)["interior"]
    still, noisy = Flicker(), Flicker()
    still.add([truth] * 10, interior)
    noisy.add([(truth + rng.normal(0, 4, truth.shape)).astype(np.uint16) for _ in range(10)], interior)  # fmt: skip
    assert still.mean_mm() == 0.0
    assert 3.0 < noisy.mean_mm() < 4.0  # the mean of a sample std of sigma 4
    with pytest.raises(ValueError, match="two or more"):
        still.add([truth], interior)


# --- the held-out sensor ----------------------------------------------------------------------


@pytest.mark.parametrize("setting", sorted(heldout_noise.SETTINGS))
def test_the_heldout_sensor_is_reproducible_and_keeps_its_truth(setting):
    clean = scene(90, 120)
    a = heldout_noise.apply(clean, FX, setting, np.random.default_rng(5))
    b = heldout_noise.apply(clean, FX, setting, np.random.default_rng(5))
    c = heldout_noise.apply(clean, FX, setting, np.random.default_rng(6))
    assert np.array_equal(a[0], b[0]) and not np.array_equal(a[0], c[0])
    noisy, truth = a
    assert np.array_equal(truth, clean)  # all in range
    valid = noisy > 0
    assert 0.4 < valid.mean() < 0.97
    err = noisy[valid].astype(float) - truth[valid]
    assert 0 < np.median(np.abs(err)) < 15  # a few mm at 1-2 m


def test_the_heldout_sensor_casts_the_shadow_left_of_a_foreground_edge():
    """Wall at 2 m (disparity 13.75 px), a near surface at 1 m (27.5 px) from column 60 on:
    the right imager misses the wall for about 13.75 px left of the edge."""
    clean = np.full((30, 160), 2000, np.uint16)
    clean[:, 60:] = 1000
    disp = (FX * 0.055 / (clean / 1000.0)).astype(np.float32)
    hidden = heldout_noise._shadow(disp, clean > 0)
    assert hidden[15, 47:60].all() and not hidden[15, :45].any() and not hidden[15, 60:].any()


def test_the_heldout_sensor_flies_pixels_between_the_surfaces_and_drops_out_of_range():
    clean = scene(90, 120)
    clean[0:10, :] = 9500  # beyond its 8 m range
    noisy, truth = heldout_noise.apply(clean, FX, "stereo_plain", np.random.default_rng(7))
    assert (truth[0:10] == 0).all() and (noisy[0:10] == 0).all()
    edge = np.zeros_like(clean, bool)
    edge[18:42, 28:52] = True
    edge[21:39, 31:49] = False  # the box's outline, 2 px either side
    v = noisy[edge & (noisy > 0)].astype(float)
    assert ((v > 1100) & (v < 1900)).any()  # some land between the box and the wall


def test_training_never_draws_the_heldout_sensor():
    """It is for testing only: no training module imports it, and no training noise
    setting shares a name with it."""
    from capture_service.sources.mock.worlds import NOISE

    root = Path(__file__).resolve().parent.parent / "capture_service"
    for path in [*(root / "training").glob("*.py"), *(root / "sources" / "mock").glob("*.py")]:
        assert "heldout_noise" not in path.read_text(), path
    assert not set(heldout_noise.SETTINGS) & set(NOISE)
