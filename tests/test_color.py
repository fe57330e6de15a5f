"""Colour at its source: the config, the calibration's RGB cameras, the mock rig's RGB camera
(own lens and pose, rolling shutter, free-running) and the left imager's colour mode, and the
registration of colour to depth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from capture_service.calibration import (
    builtin_calibration_text,
    load_rig_calibration,
    parse_rig_calibration,
)
from capture_service.color import ColorPairing, DepthToColor
from capture_service.config import default_mock_config, enable_color, parse_config
from capture_service.errors import ConfigError
from capture_service.sources.mock.render import CameraRenderer, ColorRenderer
from capture_service.sources.mock.rig import MockRig
from capture_service.sources.mock.scene import BALLOON_TINTS, Scene


@pytest.fixture(scope="module")
def colour_rig() -> MockRig:
    config = default_mock_config()
    enable_color(config, "both")
    return MockRig(config)


# --- config and calibration --------------------------------------------------------------------


def test_color_flag_turns_colour_on_for_every_camera_and_keeps_each_cameras_size():
    config = parse_config("cameras:\n" + "".join(
        f"  - {{name: cam{i}, serial: S{i}, color: {{width: 1280, height: 720}}}}\n" for i in range(2)
    ))  # fmt: skip
    enable_color(config, "rgb")
    assert all(c.color.rgb and not c.color.ir_rgb for c in config.cameras)
    assert [(c.color.width, c.color.height) for c in config.cameras] == [(1280, 720)] * 2
    enable_color(config, "ir")
    assert all(c.color.rgb and c.color.ir_rgb for c in config.cameras)


def test_bad_colour_settings_name_the_line_and_the_fix():
    with pytest.raises(ConfigError, match=r"<config>:2: .*color.align registers the RGB camera"):
        parse_config("cameras:\n  - {name: a, serial: S, color: {align: true}}\n")
    with pytest.raises(ConfigError, match=r"unknown key 'rbg'.*allowed in cameras.0.color: rgb"):
        parse_config("cameras:\n  - name: a\n    serial: S\n    color:\n      rbg: true\n")
    text = (
        "cameras:\n  - {name: a, serial: S, backend: realsense, color: {rgb: true, width: 1000}}\n"
    )
    with pytest.raises(
        ConfigError, match=r"not an RGB mode of the D415 .* use one of .*1280x720@30"
    ):
        parse_config(text)
    config = parse_config("cameras:\n  - {name: a, serial: S, backend: realsense, fps: 90, width: 848, height: 480}\n")  # fmt: skip
    with pytest.raises(ValueError, match="color 640x360@90 is not an RGB mode"):
        enable_color(config, "rgb")


def test_the_builtin_rig_has_an_rgb_camera_beside_each_left_imager():
    cal = load_rig_calibration()
    for name, cam in cal.cameras.items():
        color = cam.color
        assert not color.nominal, name
        k = color.intrinsics.scaled(1920, 1080)  # the D415's RGB camera: about 69 x 42 degrees
        hfov = math.degrees(2 * math.atan(k.width / 2 / k.fx))
        vfov = math.degrees(2 * math.atan(k.height / 2 / k.fy))
        assert 68 < hfov < 71 and 41 < vfov < 44, (name, hfov, vfov)
        assert 0.014 < np.linalg.norm(color.T_color_depth[:3, 3]) < 0.016, name
        # its own lens: not the depth camera's
        assert abs(color.intrinsics.fx - cam.intrinsics.fx) > 5


def test_a_calibration_with_a_wrong_colour_pose_is_refused_with_its_line():
    text = builtin_calibration_text().replace(
        "0.014760000000]", "0.514760000000]", 1
    )  # 51 cm: metres taken for centimetres
    with pytest.raises(
        ConfigError, match=r"<calibration>:\d+: camera cam0: T_color_depth's translation"
    ):
        parse_rig_calibration(text)
    # without a colour entry, a camera gets the nominal D415 RGB camera
    plain = "cameras:\n  c:\n    intrinsics: {width: 640, height: 360, fx: 470, fy: 470, cx: 320, cy: 180}\n    T_rig_camera: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n"  # fmt: skip
    assert parse_rig_calibration(plain).camera("c").color.nominal


# --- the mock's colour ---------------------------------------------------------------------


def test_colour_leaves_depth_and_ir_alone(colour_rig):
    plain = MockRig(default_mock_config())
    for j in (3, 40):
        a, b = plain.cameras[1].capture(j), colour_rig.cameras[1].capture(j)
        assert np.array_equal(a.depth, b.depth) and np.array_equal(a.truth, b.truth)


def test_the_rgb_camera_has_its_own_lens_size_and_timing(colour_rig):
    offsets = []
    for cam in colour_rig.cameras:
        info = cam.info
        assert info.color is not None and not info.color.genlocked
        assert info.color.intrinsics != info.intrinsics
        assert info.color.readout_ms > 0  # rolling shutter
        shot = cam.capture(30)
        assert shot.color is not None and shot.color.image.shape == (360, 640, 3)
        offset = shot.color.t_capture_ns - shot.t_capture_ns
        assert abs(offset) <= colour_rig.period_ns / 2
        offsets.append(offset)
    # not genlocked: every camera's RGB camera has a phase of its own
    assert len({round(o / 1e5) for o in offsets}) == len(offsets)


def test_each_rgb_frame_goes_to_one_depth_frame_at_most(colour_rig):
    cam = colour_rig.cameras[2]
    seen = [cam._capture_color(j, np.zeros((360, 640), np.uint16)) for j in range(60)]
    ks = [c.k for c in seen if c is not None]
    assert len(ks) >= 58 and ks == sorted(set(ks))


def test_the_left_imagers_colour_is_its_ir_view_in_colour(colour_rig):
    cam = colour_rig.cameras[0]
    shot = cam.capture(12)
    assert shot.ir.shape == (360, 640, 3) and cam.info.ir_format == "rgb8"
    # the same lens, pose and exposure as the IR image: its luminance is the IR image
    grey = CameraRenderer(colour_rig.scene, cam.info.intrinsics, cam.info.T_rig_camera)
    _, ir = grey.render(colour_rig.scene_time_s(cam.trigger_time_ns(12)))
    luminance = shot.ir.astype(np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    close = np.abs(luminance - ir) < 12
    assert close.mean() > 0.9
    # and it is in colour: the walls are not grey everywhere
    assert np.abs(shot.ir[..., 0].astype(int) - shot.ir[..., 2]).mean() > 3


def test_rolling_shutter_rows_are_seen_at_their_own_time(colour_rig):
    cam = colour_rig.cameras[0]
    k = cam.info.color.intrinsics
    rolling = cam._color_renderer
    t = 4.0
    image = rolling.render(t)
    shutter = ColorRenderer(colour_rig.scene, k, _pose(rolling), readout_s=0.0)
    for y0, y1 in (rolling.bands[0], rolling.bands[-1]):
        at = t + rolling.readout_s * (y0 + y1) / (2 * k.height)
        assert np.array_equal(image[y0:y1], shutter.render(at)[y0:y1])
    # the person walks: rows at the bottom were seen 14 ms after the top
    assert not np.array_equal(image, shutter.render(t))


def _pose(r: ColorRenderer) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = r.R, r.origin
    return T


def test_colour_registered_to_depth_is_what_the_depth_camera_would_see_in_colour(colour_rig):
    """The RGB camera's pose from the calibration and DepthToColor agree: its image, registered
    to the clean depth, is the colour seen from the left imager itself (no projector dots)."""
    cam = colour_rig.cameras[3]
    depth_k, color = cam.info.intrinsics, cam.info.color
    scene = Scene(0)
    T_rig_color = cam.info.T_rig_camera @ np.linalg.inv(color.T_color_depth)
    rgb = ColorRenderer(scene, color.intrinsics, T_rig_color).render(2.0)
    from_depth_camera = ColorRenderer(scene, depth_k, cam.info.T_rig_camera).render(2.0)
    clean, _ = CameraRenderer(scene, depth_k, cam.info.T_rig_camera).render(2.0)
    aligned = DepthToColor(depth_k, color.intrinsics, color.T_color_depth).align(clean, 0.001, rgb)
    seen = (clean > 0) & (aligned.max(axis=-1) > 0)
    assert seen.mean() > 0.9
    diff = np.abs(aligned.astype(int) - from_depth_camera).max(axis=-1)[seen]
    assert np.median(diff) <= 3 and (diff < 20).mean() > 0.97
    # without the 15 mm and the rotation it would not agree as well
    wrong = DepthToColor(depth_k, color.intrinsics, np.eye(4)).align(clean, 0.001, rgb)
    assert (np.abs(wrong.astype(int) - from_depth_camera).max(axis=-1)[seen] < 20).mean() < (
        diff < 20
    ).mean() - 0.01


def test_aligned_colour_comes_at_the_depths_size_and_is_black_where_depth_is_invalid():
    config = default_mock_config(1)
    config.cameras[0].color.rgb = config.cameras[0].color.align = True
    config.cameras[0].color.width, config.cameras[0].color.height = 1280, 720
    rig = MockRig(config)
    shot = rig.cameras[0].capture(20)
    assert shot.color is not None and shot.color.image.shape == (360, 640, 3)
    assert not shot.color.image[shot.depth == 0].any()
    assert shot.color.image[shot.depth > 0].any(axis=-1).mean() > 0.95


def test_the_balloons_are_in_their_colours(colour_rig):
    """Where a balloon is in the RGB image, the colour is the balloon's."""
    cam = colour_rig.cameras[0]
    color = cam.info.color
    t = 1.0
    T_rig_color = cam.info.T_rig_camera @ np.linalg.inv(color.T_color_depth)
    image = ColorRenderer(colour_rig.scene, color.intrinsics, T_rig_color).render(t)
    K, T_color_rig = color.intrinsics, np.linalg.inv(T_rig_color)
    checked = 0
    for prim, tint in zip(colour_rig.scene.primitives(t)[:3], BALLOON_TINTS, strict=True):
        p = T_color_rig @ np.append(prim.center, 1.0)
        u, v = K.fx * p[0] / p[2] + K.cx, K.fy * p[1] / p[2] + K.cy
        if not (10 <= u < K.width - 10 and 10 <= v < K.height - 10):
            continue
        pixel = image[int(v), int(u)].astype(float)
        if np.argmax(pixel) == np.argmax(tint):  # another shape may be in front
            checked += 1
    assert checked >= 2


def test_align_refuses_images_of_other_sizes():
    k = load_rig_calibration().camera("cam0")
    align = DepthToColor(k.intrinsics.scaled(640, 360), k.color.intrinsics, k.color.T_color_depth)
    with pytest.raises(ValueError, match="depth is"):
        align.align(np.zeros((10, 10), np.uint16), 0.001, np.zeros((720, 1280, 3), np.uint8))
    with pytest.raises(ValueError, match="colour is"):
        align.align(np.zeros((360, 640), np.uint16), 0.001, np.zeros((10, 10, 3), np.uint8))


def test_pairing_takes_the_nearest_colour_once_and_none_beyond_the_tolerance():
    ms = 1_000_000
    pairing = ColorPairing(max_offset_ns=10 * ms)
    for t in (0, 33, 66):
        pairing.offer(t * ms, f"c{t}")
    assert pairing.take(31 * ms) == ("c33", 2 * ms)  # c0 is let go, never to be paired
    assert pairing.take(45 * ms) is None  # c66 is 21 ms away
    assert pairing.take(60 * ms) == ("c66", 6 * ms)
    assert pairing.take(70 * ms) is None  # c66 was used
    report = pairing.report()
    assert (report["paired"], report["unpaired"], report["unused"]) == (2, 2, 1)
    assert (report["offset_ms_min"], report["offset_ms_max"]) == (2.0, 6.0)
