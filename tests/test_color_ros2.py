"""Colour on ROS 2: color/image_raw (rgb8) and color/camera_info as realsense-ros names them,
the left imager's colour on infra1 in rgb8, the RGB camera's optical frame on /tf_static;
decoded with rosbags' own CDR reader from what a plain Zenoh subscriber receives."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from conftest import wait_until
from test_ros2 import TS, Collector, needs_rosbags, rig_cameras, sessions  # noqa: F401

from capture_service.calibration import load_rig_calibration
from capture_service.frames import CameraInfo, ColorFrame, ColorInfo, Frame
from capture_service.transport.ros2 import Ros2Publisher

CW, CH = 1280, 720


def colour_cameras() -> list[CameraInfo]:
    """cam0: the RGB camera at 1280x720; cam1: registered to depth; cam2: none."""
    calib = load_rig_calibration()
    out = []
    for info in rig_cameras()[:3]:
        c = calib.camera(info.name).color
        color = None
        if info.name in ("cam0", "cam1"):
            color = ColorInfo(
                CW, CH, 30, c.intrinsics.scaled(CW, CH), c.T_color_depth,
                aligned=info.name == "cam1",
            )  # fmt: skip
        out.append(replace(info, color=color, ir_format="rgb8" if info.name == "cam2" else "y8"))
    return out


def colour_frame(info: CameraInfo, n: int, rng: np.random.Generator) -> Frame:
    h, w = info.height, info.width
    ir_shape = (h, w, 3) if info.ir_format == "rgb8" else (h, w)
    color = None
    if info.color is not None:
        shape = (h, w, 3) if info.color.aligned else (CH, CW, 3)
        image = rng.integers(0, 256, shape, dtype=np.uint8)
        color = ColorFrame(image, 500 + n, 2000 + n, 0, offset_ns=-4_000_000 - n, aligned=info.color.aligned)  # fmt: skip
    t = time.time_ns()
    return Frame(
        info.name, info.serial, rng.integers(0, 8000, (h, w), dtype=np.uint16),
        rng.integers(0, 256, ir_shape, dtype=np.uint8), 0.001, n, 1000 + n, t, t,
        info.intrinsics, color=color,
    )  # fmt: skip


@needs_rosbags
def test_color_topics_decode_as_rgb8_with_the_rgb_cameras_own_info(sessions):  # noqa: F811
    service, client = sessions
    cams = colour_cameras()
    rng = np.random.default_rng(5)
    collector = Collector(client)
    pub = Ros2Publisher(service, "mock", cams)
    try:
        assert "/mock/cam0/color/image_raw" in pub.publisher_keys()
        assert "/mock/cam2/color/image_raw" not in pub.publisher_keys()  # no RGB camera

        def arrived() -> bool:
            pub.publish_frame(colour_frame(cams[0], 0, rng), time.time_ns())
            return "/mock/cam0/color/image_raw" in collector.by_topic()

        assert wait_until(arrived, timeout=10, interval=0.1)
        time.sleep(0.2)
        collector.clear()
        t_sync = 1_700_000_000_000_000_000 + 7
        frames = {c.name: colour_frame(c, 1, rng) for c in cams}
        for f in frames.values():
            pub.publish_frame(f, t_sync)
        topics = ["/mock/cam0/color/image_raw", "/mock/cam0/color/camera_info",
                  "/mock/cam1/color/image_raw", "/mock/cam2/infra1/image_rect_raw"]  # fmt: skip
        assert wait_until(lambda: all(t in collector.by_topic() for t in topics), timeout=10)
        got = {t: v[0][1] for t, v in collector.by_topic().items()}
    finally:
        pub.close()

    stamp = t_sync + frames["cam0"].color.offset_ns  # type: ignore[union-attr]
    msg = TS.deserialize_cdr(got["/mock/cam0/color/image_raw"], "sensor_msgs/msg/Image")
    assert msg.encoding == "rgb8" and (msg.height, msg.width, msg.step) == (CH, CW, 3 * CW)
    assert np.array_equal(msg.data.reshape(CH, CW, 3), frames["cam0"].color.image)  # type: ignore[union-attr]
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(stamp, 10**9)
    assert msg.header.frame_id == "mock_cam0_color_optical_frame"
    info = TS.deserialize_cdr(got["/mock/cam0/color/camera_info"], "sensor_msgs/msg/CameraInfo")
    assert (info.height, info.width) == (CH, CW) and info.header.frame_id == msg.header.frame_id
    assert np.allclose(info.k.reshape(3, 3), cams[0].color.intrinsics.matrix())  # type: ignore[union-attr]
    # registered to depth: at the depth's size, in the depth's optical frame
    aligned = TS.deserialize_cdr(got["/mock/cam1/color/image_raw"], "sensor_msgs/msg/Image")
    assert (aligned.height, aligned.width) == (360, 640)
    assert aligned.header.frame_id == "mock_cam1_depth_optical_frame"
    # the left imager's colour mode
    ir = TS.deserialize_cdr(got["/mock/cam2/infra1/image_rect_raw"], "sensor_msgs/msg/Image")
    assert ir.encoding == "rgb8" and np.array_equal(ir.data.reshape(360, 640, 3), frames["cam2"].ir)

    # /tf_static: the RGB camera's optical frame on the depth's, ~15 mm away
    by_child = {t.child: t for t in pub.transforms()}
    tf = by_child["mock_cam0_color_optical_frame"]
    assert tf.parent == "mock_cam0_depth_optical_frame"
    T = cams[0].color.T_color_depth  # type: ignore[union-attr]
    assert np.allclose(tf.translation, -T[:3, :3].T @ T[:3, 3])
    assert "mock_cam2_color_optical_frame" not in by_child
