"""Colour on the RealSense backend, through librealsense's software devices: the RGB camera
opened by its RGB8 profile with the device's intrinsics and extrinsics, paired with depth by
the device's clock (it is not triggered by the sync cable), registered to depth on request;
the left imager's RGB8 mode; the sync report of the service."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import endpoint, free_port, wait_until
from realsense_fakes import T_COLOR_DEPTH, FakeD415, FakeDirectory, FakeRig, color_pattern
from test_realsense import SERIALS, rig_config, run_readers

from capture_service.color import DepthToColor
from capture_service.errors import DeviceError
from capture_service.sources import create_sources


@pytest.fixture
def colour_fakes():
    made = [
        FakeD415(SERIALS[0], clock_offset_ms=1e5, color=(1280, 720)),
        FakeD415(SERIALS[1], clock_offset_ms=2e5, color=(640, 360), ir_rgb=True),
    ]
    yield made
    for fake in made:
        fake.close()


def test_the_rgb_camera_streams_by_its_profile_paired_by_the_devices_clock(colour_fakes):
    config = rig_config(2)
    config.cameras[0].color.rgb = True
    config.cameras[0].color.width, config.cameras[0].color.height = 1280, 720
    cam1 = config.cameras[1].color
    cam1.rgb = cam1.align = cam1.ir_rgb = True
    sources, sets = run_readers(config, colour_fakes)
    for source, (w, h) in zip(sources, [(1280, 720), (640, 360)], strict=True):
        info = source.info.color
        assert info is not None and (info.width, info.height) == (w, h) and not info.genlocked
        # the device's own lens and depth-to-colour extrinsics
        assert info.intrinsics.fx == pytest.approx(0.7225 * w)
        np.testing.assert_allclose(info.T_color_depth, T_COLOR_DEPTH, atol=1e-6)
    assert sources[1].info.ir_format == "rgb8"
    coloured = 0
    for s in sets[5:]:
        for i, fake in enumerate(colour_fakes):
            frame = s.frames[f"cam{i}"]
            n = frame.frame_number
            c = frame.color
            if c is None:
                continue
            coloured += 1
            # its own counter and timestamp: 7 ms after its depth capture, on the same clock
            assert c.frame_number == n + 100
            assert c.t_device_ns - frame.t_device_ns == c.offset_ns == 7_000_000
            raw = color_pattern(fake.serial, n + 100, *fake.color)  # type: ignore[misc]
            if i == 0:
                assert not c.aligned and np.array_equal(c.image, raw)
            else:  # registered to depth with the device's calibration
                k = sources[1].info
                expected = DepthToColor(k.intrinsics, k.color.intrinsics, k.color.T_color_depth)
                assert c.aligned and c.image.shape == (360, 640, 3)
                assert np.array_equal(c.image, expected.align(frame.depth, frame.depth_scale, raw))
                assert frame.ir.shape == (360, 640, 3)
                assert np.array_equal(frame.ir, fake.pixels(n)[1])
    assert coloured >= 2 * (len(sets) - 5) - 2


def test_a_colour_frame_too_far_from_depth_is_not_paired_and_depth_goes_on(colour_fakes):
    """The RGB camera 20 ms after depth at 30 fps: the nearest colour frame is the previous
    capture's, 13.3 ms before; with color.max_offset_ms 10 no frame gets colour, and the
    depth frames still come at their rate."""
    fake = FakeD415(SERIALS[2], color=(640, 360), color_phase_ms=20.0)
    try:
        config = rig_config(1)
        config.cameras[0].serial = SERIALS[2]
        config.cameras[0].color.rgb = True
        config.cameras[0].color.max_offset_ms = 10.0
        sources, sets = run_readers(config, [fake], sets=30)
        assert all(s.frames["cam0"].color is None for s in sets)
        report = sources[0].color_pairing.report()
        assert report["paired"] == 0 and report["unpaired"] >= 30
        # the default tolerance, half a period: the previous capture's colour, 13.3 ms early
        config.cameras[0].color.max_offset_ms = None
        _, sets = run_readers(config, [fake], sets=30)
        offsets = {s.frames["cam0"].color.offset_ns for s in sets[3:] if s.frames["cam0"].color}
        assert offsets and all(o == pytest.approx(-13_333_333, abs=1500) for o in offsets)
    finally:
        fake.close()


def test_a_colour_mode_the_device_lacks_lists_what_it_offers(colour_fakes):
    config = rig_config(1)
    config.cameras[0].color.rgb = True
    config.cameras[0].color.width, config.cameras[0].color.height = 1920, 1080
    with pytest.raises(DeviceError, match=r"offers no RGB8 1920x1080@30 \(it offers: 1280x720@30, 640x360@30, 640x480@30\)"):  # fmt: skip
        create_sources(config, FakeDirectory(colour_fakes))
    plain = FakeD415(SERIALS[3])
    try:
        config.cameras[0].serial = SERIALS[3]
        config.cameras[0].color.width, config.cameras[0].color.height = 640, 360
        with pytest.raises(DeviceError, match=r"offers: none"):
            create_sources(config, FakeDirectory([plain]))
    finally:
        plain.close()


def test_the_service_reports_how_far_the_rgb_camera_is_from_the_sync(colour_fakes):
    from capture_service.client import CaptureClient, ImageMessage
    from capture_service.service import CaptureService

    config = rig_config(2)
    config.rig = "lab"
    config.denoiser.enabled = False
    config.cameras[0].color.rgb = True
    config.cameras[0].color.width, config.cameras[0].color.height = 1280, 720
    config.cameras[1].color.rgb = config.cameras[1].color.ir_rgb = True
    port = free_port()
    service = CaptureService(config, listen=[endpoint(port)], connect=[], devices=FakeDirectory(colour_fakes))  # fmt: skip
    rig = FakeRig(colour_fakes)
    with CaptureClient(connect=[endpoint(port)]) as client:
        service.start()
        try:
            stream = client.subscribe("capture/lab/cam0/color", buffer=64)
            rig.start()
            got: list[ImageMessage] = []
            deadline = time.monotonic() + 10
            while len(got) < 10 and time.monotonic() < deadline:
                msg = stream.get(timeout=0.5)
                if isinstance(msg, ImageMessage):
                    got.append(msg)
            assert wait_until(lambda: service.status().to_wire()["cameras"]["cam1"]["color"]["published"] > 20, 10)  # fmt: skip
            status = service.status().to_wire()
        finally:
            rig.close()
            service.close()
    assert len(got) >= 10 and got[0].rgb.shape == (720, 1280, 3)
    assert all(m.meta["t_offset_ns"] == 7_000_000 for m in got)
    for cam in ("cam0", "cam1"):
        color = status["cameras"][cam]["color"]
        assert color["genlocked"] is False
        assert color["offset_ms"]["p50"] == pytest.approx(7.0) == color["offset_ms"]["max"]
