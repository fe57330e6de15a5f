"""Procedural worlds: geometry, reproducibility, view-independent IR, noise settings."""

from __future__ import annotations

import numpy as np
import pytest

from capture_service.calibration import CameraCalibration, RigCalibration
from capture_service.frames import Intrinsics
from capture_service.sources.mock.worlds import (
    BOX,
    CYLINDER,
    FAMILIES,
    HELD_OUT_FAMILIES,
    HELD_OUT_NOISE,
    NOISE,
    SPHERE,
    TRAIN_FAMILIES,
    TRAIN_NOISE,
    VALIDATION_NOISE,
    WorldBuilder,
    WorldRenderer,
)

# camera x right, y down, z forward -> rig x right, y forward, z up
LOOK_FORWARD = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 1.0], [0, 0, 0, 1]])


def one_camera(T: np.ndarray = LOOK_FORWARD) -> WorldRenderer:
    k = Intrinsics(width=160, height=120, fx=120.0, fy=120.0, cx=79.5, cy=59.5)
    rig = RigCalibration("test", "test", {"cam": CameraCalibration("cam", k, T)})
    return WorldRenderer(160, 120, rig)


@pytest.fixture(scope="module")
def renderer() -> WorldRenderer:
    return WorldRenderer()


def test_the_splits_are_disjoint_and_cover_every_family():
    assert not set(TRAIN_FAMILIES) & set(HELD_OUT_FAMILIES)
    assert set(TRAIN_FAMILIES) | set(HELD_OUT_FAMILIES) == set(FAMILIES)
    splits = [set(TRAIN_NOISE), set(VALIDATION_NOISE), set(HELD_OUT_NOISE)]
    assert sum(len(s) for s in splits) == len(set.union(*splits))  # disjoint
    assert set.union(*splits) == set(NOISE)


@pytest.mark.parametrize(
    ("kind", "centre", "half", "expected_mm"),
    [
        (BOX, (0.0, 2.5, 1.0), (0.3, 0.5, 0.3), 2000),  # its near face at y = 2.0
        (SPHERE, (0.0, 1.8, 1.0), (0.4, 0.4, 0.4), 1400),
        (CYLINDER, (0.0, 3.0, 1.0), (0.25, 0.25, 0.5), 2750),  # upright: its side
    ],
)
def test_primitives_are_hit_where_geometry_says(kind, centre, half, expected_mm):
    b = WorldBuilder(np.random.default_rng(0))
    b.room(6.0, 6.0, 3.0, 1.0)
    b.add(kind, centre, half)
    (view,) = one_camera().clean_table(b.table())
    assert abs(int(view.depth[59:61, 79:81].mean()) - expected_mm) <= 2
    # beside the object: the side wall at x = -3 m, seen 77.5 pixels off the axis
    assert abs(int(view.depth[60, 2]) - 3000 * 120 / 77.5) <= 2


def test_a_tilted_box_is_tilted():
    b = WorldBuilder(np.random.default_rng(0))
    b.room(6.0, 6.0, 3.0, 1.0)
    b.box((0.0, 2.0, 1.0), (1.0, 0.01, 1.0), yaw=np.radians(30))  # a board turned by 30°
    (view,) = one_camera().clean_table(b.table())
    row = view.depth[60, 40:120].astype(float) / 1000
    x = (np.arange(40, 120) - 79.5) / 120 * row  # lateral position of each hit
    slope = np.polyfit(x, row, 1)[0]
    assert slope == pytest.approx(np.tan(np.radians(30)), abs=0.02)


def test_worlds_are_reproducible_and_differ_by_seed(renderer):
    a = renderer.sample("clutter_room", "d415_random", 5)
    b = renderer.sample("clutter_room", "d415_random", 5)
    c = renderer.sample("clutter_room", "d415_random", 6)
    assert all(np.array_equal(x.depth, y.depth) and np.array_equal(x.ir, y.ir) for x, y in zip(a.views, b.views, strict=True))  # fmt: skip
    assert not np.array_equal(a.views[0].truth, c.views[0].truth)


@pytest.mark.parametrize("family", list(FAMILIES))
def test_every_family_renders_a_plausible_scene(renderer, family):
    world = renderer.sample(family, "d415_high_accuracy", 11)
    assert len(world.views) == 4
    for view in world.views:
        valid = view.depth > 0
        assert 0.1 < valid.mean() < 0.99
        assert view.truth[valid].min() >= 300 and view.truth.max() <= 10000
        assert view.ir.std() > 3  # texture and dots, not a flat image
    truth = np.concatenate([v.truth[v.truth > 0] for v in world.views])
    if family == "tabletop":
        assert np.percentile(truth, 10) < 1200  # things at arm's length
    if family == "corridor":
        assert truth.max() > 6000  # a long way down the corridor


def test_a_surface_point_looks_alike_from_every_camera(renderer):
    """The photometric loss compares cameras: the clean IR of a point seen by two cameras
    must agree (Lambertian shading, light positions only)."""
    (a, b, *_) = renderer.clean("structures", 3)
    ka, kb = a.intrinsics, b.intrinsics
    ys, xs = np.mgrid[0 : ka.height : 4, 0 : ka.width : 4]
    z = a.depth[ys, xs].astype(float) / 1000
    ok = z > 0
    cam = np.stack([(xs - ka.cx) / ka.fx * z, (ys - ka.cy) / ka.fy * z, z, np.ones_like(z)], -1)
    pts = cam[ok] @ (np.linalg.inv(b.T_rig_camera) @ a.T_rig_camera).T  # (N, 4) in camera b
    u = np.rint(pts[:, 0] / pts[:, 2] * kb.fx + kb.cx).astype(int)
    v = np.rint(pts[:, 1] / pts[:, 2] * kb.fy + kb.cy).astype(int)
    inside = (pts[:, 2] > 0.3) & (u >= 0) & (u < kb.width) & (v >= 0) & (v < kb.height)
    u, v, zb = u[inside], v[inside], pts[inside, 2]
    seen = np.abs(b.depth[v, u] / 1000 - zb) < 0.01  # not hidden from camera b
    assert seen.sum() > 500
    ir_a = (a.radiance + a.dots)[ys[ok][inside][seen], xs[ok][inside][seen]]
    ir_b = (b.radiance + b.dots)[v[seen], u[seen]]
    assert np.median(np.abs(ir_a - ir_b)) < 0.05 * np.median(ir_a)


def test_training_noise_is_drawn_per_sample_and_held_out_settings_are_fixed(renderer):
    clean = renderer.clean("clutter_room", 2)
    rng = np.random.default_rng(0)
    zeros = [float((renderer.noisy(clean, "d415_random", rng).views[0].depth == 0).mean()) for _ in range(6)]  # fmt: skip
    assert max(zeros) - min(zeros) > 0.05  # different dropout levels, not one
    coarse = renderer.noisy(clean, "wide_baseline_coarse", rng).views[0]
    fine = renderer.noisy(clean, "d415_high_accuracy", rng).views[0]

    def steps(view) -> float:
        """Disparity values in units of the quantisation of the D415 (1/32 px)."""
        fb = view.intrinsics.fx * 0.075
        d = fb / (view.depth[view.depth > 0].astype(float) / 1000) * 32
        return float(np.mean(np.abs(d - np.rint(d / 4) * 4) < 0.3))

    assert steps(coarse) > 0.9  # 1/8-pixel disparity steps on a 75 mm baseline
    assert steps(fine) < 0.6
