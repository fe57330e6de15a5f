"""`run --ros2`: the running service's ROS 2 images, read by a plain Zenoh subscriber connected
to the service and decoded with rosbags, carry the very pixels and capture times of the
native frames."""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import numpy as np
import pytest
import zenoh
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient, ImageMessage

rosbags = pytest.importorskip("rosbags.typesys")
pytestmark = pytest.mark.slow


def test_the_service_publishes_ros2_images_of_its_native_frames(service_process):
    ts = rosbags.get_typestore(rosbags.Stores.ROS2_JAZZY)
    ep = endpoint(free_port())
    service = service_process("run", "--ros2", "--no-denoise", "--duration", "40", "--listen", ep)
    assert wait_until(lambda: "publishing under" in service.output, 60), service.output[-2000:]
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    ros_images: dict[tuple[str, int], np.ndarray] = {}
    ros_counts: dict[str, int] = {}  # ROS depth images per camera
    infos: list[str] = []
    lock = threading.Lock()

    def on_ros(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if "/depth/image_rect_raw/sensor_msgs::msg::dds_::Image_/RIHS01_" in key:
            msg = ts.deserialize_cdr(sample.payload.to_bytes(), "sensor_msgs/msg/Image")
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            camera = key.split("/")[2]
            assert msg.encoding == "16UC1" and msg.step == 2 * msg.width
            assert msg.header.frame_id == f"mock_{camera}_depth_optical_frame"
            with lock:
                ros_images[(camera, stamp)] = np.frombuffer(bytes(msg.data), "<u2").reshape(msg.height, msg.width)  # fmt: skip
                ros_counts[camera] = ros_counts.get(camera, 0) + 1
        elif "/depth/camera_info/" in key:
            with lock:
                infos.append(key)

    ros = zenoh.open(conf)
    try:
        sub = ros.declare_subscriber("0/**", on_ros)
        native: dict[tuple[str, int], np.ndarray] = {}
        with CaptureClient(connect=[ep]) as client:
            raw = client.subscribe("capture/mock/*/depth/raw", buffer=512)
            assert wait_until(lambda: len(ros_images) >= 40, 30), service.output[-2000:]
            first = client.status("mock")[0]
            with lock:
                ros_first = dict(ros_counts)
            end = 0
            while len(native) < 40 and end < 400:
                end += 1
                msg = raw.get(timeout=0.2)
                if isinstance(msg, ImageMessage):
                    native[(msg.meta["camera"], msg.meta["t_sync_ns"])] = msg.image.copy()
            # a window of a second or more: the status's counters move at its own pace
            latest: dict[str, Any] = {}

            def moved_on() -> bool:
                latest.update(client.status("mock")[0])
                counts = latest["cameras"]
                return all(counts[c]["published"] - first["cameras"][c]["published"] >= 30 for c in counts)  # fmt: skip

            assert wait_until(moved_on, 20), latest
            status = latest
            with lock:
                ros_last = dict(ros_counts)
        sub.undeclare()
    finally:
        ros.close()
    with lock:
        both = set(native) & set(ros_images)
        assert len(both) >= 10, (len(native), len(ros_images))
        for key in both:
            assert np.array_equal(native[key], ros_images[key])
        assert infos
    assert status["ros2"] == {"enabled": True, "errors": 0}
    # publishing ROS 2 beside the native topics costs the service (almost) no set, and the ROS
    # subscriber got what the service says it published meanwhile, camera by camera
    sets = status["sets"]
    assert sets["dropped"] <= 0.01 * sets["published"], sets
    for cam in ("cam0", "cam1", "cam2", "cam3"):
        published = status["cameras"][cam]["published"] - first["cameras"][cam]["published"]
        got = ros_last.get(cam, 0) - ros_first.get(cam, 0)
        assert published > 0 and got >= 0.9 * published - 2, (cam, got, published)


def test_run_color_publishes_ros2_color_images_of_the_native_colour_frames(service_process):
    """`run --ros2 --color rgb`: every camera's color/image_raw decodes as rgb8 with the
    colour optical frame, and carries pixels of the service's own colour frames."""
    import hashlib

    ts = rosbags.get_typestore(rosbags.Stores.ROS2_JAZZY)
    ep = endpoint(free_port())
    service = service_process("run", "--ros2", "--no-denoise", "--color", "rgb", "--duration", "40", "--listen", ep)  # fmt: skip
    assert wait_until(lambda: "publishing under" in service.output, 60), service.output[-2000:]
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    ros_hashes: dict[str, set[str]] = {}
    lock = threading.Lock()

    def on_ros(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if "/color/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_" in key:
            msg = ts.deserialize_cdr(sample.payload.to_bytes(), "sensor_msgs/msg/Image")
            camera = key.split("/")[2]
            assert msg.encoding == "rgb8" and msg.step == 3 * msg.width
            assert msg.header.frame_id == f"mock_{camera}_color_optical_frame"
            with lock:
                ros_hashes.setdefault(camera, set()).add(hashlib.sha1(bytes(msg.data)).hexdigest())

    ros = zenoh.open(conf)
    try:
        sub = ros.declare_subscriber("0/**", on_ros)
        native: dict[str, set[str]] = {}
        with CaptureClient(connect=[ep]) as client:
            colour = client.subscribe("capture/mock/*/color", buffer=256)
            for _ in range(600):
                msg = colour.get(timeout=0.2)
                if isinstance(msg, ImageMessage):
                    assert msg.image.ndim == 3 and msg.image.shape[2] == 3
                    digest = hashlib.sha1(np.ascontiguousarray(msg.image).tobytes()).hexdigest()
                    native.setdefault(msg.meta["camera"], set()).add(digest)
                if len(native) == 4 and min(len(v) for v in native.values()) >= 10:
                    break
            assert wait_until(lambda: len(ros_hashes) == 4, 20), list(ros_hashes)
        sub.undeclare()
    finally:
        ros.close()
    with lock:
        for camera in ("cam0", "cam1", "cam2", "cam3"):
            assert len(native.get(camera, ())) >= 10, {c: len(v) for c, v in native.items()}
            assert native[camera] & ros_hashes[camera], camera  # the same pixels, both ways


def test_ros2_gets_the_denoised_depth_of_a_denoiser_in_its_own_process(service_process, tmp_path):
    """denoiser.isolation process: the supervised worker's denoised frames reach the ROS 2
    depth/denoised topics too, equal to the service's own denoised frames."""
    import hashlib

    ts = rosbags.get_typestore(rosbags.Stores.ROS2_JAZZY)
    config = tmp_path / "isolated.yaml"
    config.write_text("denoiser: {isolation: process}\nros2: {enabled: true}\n")
    ep = endpoint(free_port())
    service = service_process("run", "--config", str(config), "--duration", "120", "--listen", ep)  # fmt: skip
    assert wait_until(lambda: "publishing under" in service.output, 60), service.output[-2000:]
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    ros_hashes: set[str] = set()
    lock = threading.Lock()

    def on_ros(sample: zenoh.Sample) -> None:
        if "/depth/denoised/sensor_msgs::msg::dds_::Image_/RIHS01_" in str(sample.key_expr):
            msg = ts.deserialize_cdr(sample.payload.to_bytes(), "sensor_msgs/msg/Image")
            assert msg.encoding == "16UC1"
            with lock:
                ros_hashes.add(hashlib.sha1(bytes(msg.data)).hexdigest())

    ros = zenoh.open(conf)
    try:
        sub = ros.declare_subscriber("0/**", on_ros)
        native: set[str] = set()
        with CaptureClient(connect=[ep]) as client:
            denoised = client.subscribe("capture/mock/*/depth/denoised", buffer=64)
            deadline = time.monotonic() + 100  # the worker starts and loads its model first
            while time.monotonic() < deadline and not (len(native) >= 4 and native & ros_hashes):
                msg = denoised.get(timeout=0.2)
                if isinstance(msg, ImageMessage):
                    native.add(hashlib.sha1(np.ascontiguousarray(msg.image).tobytes()).hexdigest())
        sub.undeclare()
    finally:
        ros.close()
    with lock:
        assert len(native) >= 4 and native & ros_hashes, (len(native), len(ros_hashes))
