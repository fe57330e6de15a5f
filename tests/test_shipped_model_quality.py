"""The shipped models on held-out views, region by region: beside holes and inside surfaces
they must leave the depth closer to the truth than raw, under the mock D415's held-out
settings and under the simulator written apart from it; and holes stay holes. The fast model
(the default on a CPU) must also keep the edge band no worse than raw; the full model must
put flying pixels back (the fast one only must not make them worse).

The full model's edge band is not asserted: there it is still worse than raw under rough
noise and on the second simulator (benchmarks/results/quality_regions.md), the open part of
the quality work. (The earlier d415_filtered fails the hole-rim check under d415_rough.) Small
(a few views), so it runs in seconds: the full figures are benchmarks/quality_regions.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from capture_service.denoise import FULL_MODEL, SHIPPED_MODEL
from capture_service.denoise.heldout_eval import score, views
from capture_service.denoise.runtime import Denoiser


@pytest.fixture(scope="module", params=[SHIPPED_MODEL, FULL_MODEL], ids=lambda p: p.stem)
def shipped(request):
    return Denoiser(request.param, threads=2)


@pytest.mark.parametrize("setting", ["d415_high_accuracy", "d415_rough", "stereo_plain"])
def test_beside_holes_and_inside_surfaces_the_shipped_model_is_no_worse_than_raw(shipped, setting):
    test = views("test", worlds=1, cameras=1, noise=(setting,), frames=1)
    mine = score(shipped, test).regions.summary(bootstrap=1)
    raw = score(_Raw(), test).regions.summary(bootstrap=1)
    fast = shipped.card.raw.get("form") == "fast"
    for region in ("hole_rim", "interior", *(("edge_band",) if fast else ())):
        assert mine[region]["rmse_mm"] < raw[region]["rmse_mm"], (region, mine, raw)
    flying_bound = 1.0 if fast else 0.6
    assert mine["flying"]["rmse_mm"] < flying_bound * raw["flying"]["rmse_mm"]
    assert mine["all"]["mae_mm"] < 0.8 * raw["all"]["mae_mm"]


def test_holes_stay_holes_and_measured_pixels_stay_measured(shipped):
    view = views("test", worlds=1, cameras=1, noise=("stereo_plain",), frames=1)[0]
    raw = view.frames[-1]
    out = shipped.denoise(raw, 0.001)
    assert np.array_equal(out == 0, raw == 0)


class _Raw:
    temporal = False
    model_id = "raw"

    def denoise(self, depth, depth_scale, camera=""):
        return depth
