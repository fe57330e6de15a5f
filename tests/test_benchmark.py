"""The held-out evaluation: its splits and the acceptance verdict."""

from __future__ import annotations

import numpy as np

from capture_service.denoise.benchmark import combined_metrics, held_out_frames, verdict
from capture_service.sources.mock.worlds import HELD_OUT_FAMILIES, HELD_OUT_NOISE


def metrics(mae, rmse, normal=20.0, flying=0.01, violations=0, pixels=1000):
    return {
        "pixels": pixels, "mae_mm": mae, "rmse_mm": rmse, "flying_share": flying,
        "normals": {"mean_deg": normal, "pixels": pixels},
        "invalid_stays_invalid": {"violations": violations},
    }  # fmt: skip


def results(rows_by_group):
    groups = [
        {"family": f, "noise": "n", "methods": [{"name": k, "metrics": v} for k, v in rows.items()]}
        for f, rows in rows_by_group.items()
    ]
    names = list(next(iter(rows_by_group.values())))
    out = {
        "synthetic": groups,
        "kinds": {n: "raw" if n == "raw" else ("model" if n == "net" else "filter") for n in names},
    }
    out["overall"] = {n: combined_metrics(groups, n) for n in names}
    return out


def test_a_model_that_beats_everything_passes_every_check():
    r = results({
        "a": {"raw": metrics(10, 30, 40, 0.02), "f": metrics(6, 25, 25, 0.01), "net": metrics(5, 18, 20, 0.005)},
        "b": {"raw": metrics(20, 60, 50, 0.05), "f": metrics(12, 50, 30, 0.02), "net": metrics(11, 35, 28, 0.02)},
    })  # fmt: skip
    v = verdict(r, "net")
    assert v["all_hold"] is True and v["worse_than_raw_in"] == [] and v["flying_added_in"] == []
    assert v["rmse_ratio_to_best_filter"] < 0.8


def test_each_failure_is_named():
    r = results({
        # worse than raw in a, flying pixels added in b, a filled hole, RMSE only 0.9x
        "a": {"raw": metrics(5, 20), "f": metrics(6, 25), "net": metrics(5.5, 21)},
        "b": {"raw": metrics(20, 60, flying=0.01), "f": metrics(12, 50), "net": metrics(11, 40, flying=0.02, violations=3)},
    })  # fmt: skip
    v = verdict(r, "net")
    assert v["all_hold"] is False
    assert v["worse_than_raw_in"] == ["a/n"] and v["flying_added_in"] == ["b/n"]
    assert not v["checks"]["invalid_stays_invalid"]
    assert not v["checks"]["rmse_at_most_0.8x_best_filter"]
    assert v["checks"]["mae_below_best_filter"]


def test_combined_errors_are_pixel_weighted():
    groups = results({
        "a": {"raw": metrics(10, 10, pixels=3000)},
        "b": {"raw": metrics(20, 20, pixels=1000)},
    })["synthetic"]  # fmt: skip
    c = combined_metrics(groups, "raw")
    assert c["mae_mm"] == 12.5
    assert c["rmse_mm"] == round(float(np.sqrt((3 * 100 + 400) / 4)), 3)


def test_the_splits_hold_out_what_training_never_sees_and_do_not_overlap():
    tuning = held_out_frames("tuning", 1, cameras=1, frames=1)
    test = held_out_frames("test", 1, cameras=1, frames=2)
    assert {f.family for f in test} == set(HELD_OUT_FAMILIES)
    assert {f.noise for f in test} == set(HELD_OUT_NOISE)
    assert len(test) == 2 * len(tuning) == 2 * len(HELD_OUT_FAMILIES) * len(HELD_OUT_NOISE)
    assert not {f.sequence for f in tuning} & {f.sequence for f in test}
    # consecutive frames of a sequence carry fresh noise on the same scene
    first, second = test[0], test[1]
    assert first.sequence == second.sequence and (first.index, second.index) == (0, 1)
    assert not np.array_equal(first.raw, second.raw)
