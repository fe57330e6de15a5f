"""The held-out evaluation's parts: baselines as the SDK documents them, tuning that widens
its grid until the optimum is inside, scoring static views by region."""

from __future__ import annotations

import numpy as np
import pytest

from capture_service.denoise import heldout_eval as E
from capture_service.denoise import heldout_noise
from capture_service.denoise.tuning import RealSenseDisparityChain

FX = 500.0


def plane(h: int = 48, w: int = 64) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    z = 1500 + 2 * x + y  # a slanted wall, mm
    z[12:30, 20:40] = 900  # a box in front
    return z.astype(np.uint16)


def static_views(setting: str = "stereo_plain", n: int = 2, frames: int = 4) -> list[E.StaticView]:
    rng = np.random.default_rng(11)
    out = []
    for i in range(n):
        clean = plane()
        captures, truth = [], clean
        for _ in range(frames):
            noisy, truth = heldout_noise.apply(clean, FX, setting, rng)
            captures.append(noisy)
        out.append(E.StaticView(f"w{i}", "test", setting, "cam0", captures, truth))
    return out


class Offset:
    """Adds a constant to every valid pixel: a denoiser with one knob and a known optimum."""

    temporal = False

    def __init__(self, offset: float) -> None:
        self.offset = offset
        self.model_id = f"offset{offset:g}"
        self.providers = ["numpy"]

    def denoise(self, depth, depth_scale, camera=""):
        out = np.clip(depth.astype(np.float64) + self.offset, 1, 65535).astype(np.uint16)
        out[depth == 0] = 0
        return out


def offset_views() -> list[E.StaticView]:
    truth = plane()
    raw = (truth - 40).astype(np.uint16)  # 40 mm too near everywhere
    return [E.StaticView("w0", "test", "none", "cam0", [raw], truth)]


def test_tuning_widens_its_grid_until_the_optimum_is_inside():
    axes = {"offset": E.Axis((1.0, 2.0, 4.0), lo=0.0)}
    t = E.tune_widening("offset", lambda p: Offset(**p), axes, offset_views())
    assert t.params == {"offset": 32.0} and t.position == {"offset": "inside"}
    assert {r["params"]["offset"] for r in t.table} >= {8.0, 16.0, 32.0, 64.0}


def test_tuning_stops_at_the_librarys_limit_and_says_so():
    axes = {"offset": E.Axis((1.0, 2.0, 4.0), lo=0.0, hi=20.0)}
    t = E.tune_widening("offset", lambda p: Offset(**p), axes, offset_views())
    assert t.params == {"offset": 20.0} and t.position == {"offset": "limit"}


@pytest.mark.parametrize("name", sorted(E.BASELINES))
def test_every_baseline_tunes_to_an_optimum_inside_its_grid_or_at_its_limit(name):
    """A baseline whose optimum sat on the edge of the values tried would be an unfair
    rival: the tuner must widen past it."""
    make, axes = E.BASELINES[name]
    t = E.tune_widening(name, make, axes, static_views(), rounds=1)
    assert set(t.position) == set(axes)
    assert set(t.position.values()) <= {"inside", "limit"}, t.position


def test_the_sdk_chain_in_the_disparity_domain_smooths_and_keeps_holes():
    views = static_views(n=1, frames=6)
    (v,) = views
    chain = RealSenseDisparityChain(magnitude=2, spatial_alpha=0.5, spatial_delta=8.0)
    temporal = RealSenseDisparityChain(
        magnitude=2, spatial_alpha=0.5, spatial_delta=8.0, temporal_alpha=0.2
    )
    try:
        outs = [chain.denoise(f, 0.001, "c") for f in v.frames]
        touts = [temporal.denoise(f, 0.001, "c") for f in v.frames]
    finally:
        chain.close()
        temporal.close()
    raw = v.frames[-1]
    for out in (outs[-1], touts[-1]):
        assert ((out == 0) == (raw == 0)).all()  # holes stay holes, nothing valid is lost
    m = E.region_masks(raw, v.truth)["interior"]

    def rmse(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean((x[m].astype(float) - v.truth[m]) ** 2)))

    assert rmse(outs[-1]) < 0.7 * rmse(raw)
    assert rmse(touts[-1]) < rmse(outs[-1])  # history helps on a static view
    assert chain.temporal is False and temporal.temporal is True


def test_scoring_a_static_view_gives_regions_and_flicker():
    views = static_views()
    s = E.score(E.Raw(), views)
    summary = s.regions.summary(bootstrap=50)
    assert summary["worlds"] == 2 and summary["all"]["pixels"] > 1000
    assert s.flicker.mean_mm() == s.raw_flicker.mean_mm() > 0  # raw flickers as raw does
