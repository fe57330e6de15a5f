"""Wire format v1 and the client library against a real publisher, two sessions on loopback."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import zenoh
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient, ImageMessage, JsonMessage
from capture_service.config import ZenohConfig
from capture_service.frames import CameraInfo, Frame, FrameSet, Intrinsics
from capture_service.transport.keys import Keys
from capture_service.transport.publisher import RigPublisher
from capture_service.transport.session import build_config, open_session
from capture_service.transport.wire import (
    WireFormatError,
    decode_attachment,
    decode_image,
    encode_image,
)

INTR = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)


def camera_info(name: str) -> CameraInfo:
    return CameraInfo(
        name, f"SN-{name}", 64, 48, 30, 0.001, INTR, np.eye(4), "master", "1.0", "mock"
    )


def make_frame(name: str, n: int, rng: np.random.Generator) -> Frame:
    depth = rng.integers(0, 5000, (48, 64), dtype=np.uint16)
    ir = rng.integers(0, 255, (48, 64), dtype=np.uint8)
    t = time.time_ns()
    return Frame(name, f"SN-{name}", depth, ir, 0.001, n, 1000 + n, t, t, INTR)


def wire_meta(stream: str = "depth", **extra: object) -> dict[str, object]:
    """What a publisher adds to an image's own keys (v, format, width, height)."""
    meta: dict[str, object] = {
        "rig": "r", "camera": "c", "serial": "SN-c", "stream": stream, "stage": "raw",
        "set": 1, "frame": 2, "t_device_ns": 3, "t_sync_ns": 4, "t_pub_ns": 5,
    }  # fmt: skip
    if stream == "depth":
        meta["depth_scale"] = 0.001
    return meta | extra


def test_wire_roundtrip_keeps_pixels_and_metadata():
    rng = np.random.default_rng(0)
    for stream, image in (
        ("depth", rng.integers(0, 65535, (3, 5), dtype=np.uint16)),
        ("ir", rng.integers(0, 255, (3, 5), dtype=np.uint8)),
        ("color", rng.integers(0, 255, (3, 5, 3), dtype=np.uint8)),
    ):
        payload, attachment = encode_image(image, wire_meta(stream))
        assert len(payload) == image.nbytes  # pixels only, no header, no padding
        decoded_meta = decode_attachment(attachment)
        assert decoded_meta["v"] == 1 and decoded_meta["width"] == 5 and decoded_meta["height"] == 3
        assert np.array_equal(decode_image(payload, decoded_meta), image)
    # z16 is little-endian on the wire whatever the host
    payload, _ = encode_image(np.array([[0x0102]], np.uint16), wire_meta())
    assert payload == b"\x02\x01"


def test_wire_rejects_malformed_messages():
    meta = decode_attachment(encode_image(np.zeros((2, 2), np.uint16), wire_meta())[1])
    with pytest.raises(WireFormatError, match="needs 8"):
        decode_image(b"\x00" * 7, meta)
    with pytest.raises(WireFormatError, match="not JSON"):
        decode_attachment(b"\xff")
    with pytest.raises(WireFormatError, match="lacks"):
        decode_attachment(json.dumps({"v": 1}).encode())
    with pytest.raises(WireFormatError, match="v2"):
        decode_attachment(json.dumps(dict(meta, v=2)).encode())
    with pytest.raises(WireFormatError, match="no wire format"):
        encode_image(np.zeros((2, 2), np.float32), {})


def test_every_contract_key_is_checked_for_presence_type_and_range():
    good = decode_attachment(encode_image(np.zeros((2, 2), np.uint16), wire_meta())[1])
    denoised = dict(good, stage="denoised", model="m@1", t_denoise_ms=3.5)
    assert decode_attachment(json.dumps(denoised).encode()) == denoised
    for base in (good, denoised):
        for key in base:
            lacking = {k: v for k, v in base.items() if k != key}
            with pytest.raises(WireFormatError, match=f"lacks {key}"):
                decode_attachment(json.dumps(lacking).encode())
    wrong = {
        "v": ["1", 1.0, True], "rig": ["", 3, None], "camera": [[], ""], "serial": [7],
        "stream": ["sound", 0], "stage": ["cooked", None], "format": ["y8", "png", 1],
        "width": [0, -2, 2.0, "2", 10**9, True], "height": [0, 16385, None],
        "set": [-1, 1.5, "1"], "frame": [-3, None], "t_device_ns": [-1, 1e9],
        "t_sync_ns": ["now", -5], "t_pub_ns": [[1]], "depth_scale": [0, -0.001, 2.0, "0.001", None],
    }  # fmt: skip
    for key, values in wrong.items():
        for value in values:
            with pytest.raises(WireFormatError, match=key if key != "v" else "v"):
                decode_attachment(json.dumps(dict(good, **{key: value})).encode())
    for key, value in (("model", ""), ("t_denoise_ms", -1), ("t_denoise_ms", "fast")):
        with pytest.raises(WireFormatError, match=key):
            decode_attachment(json.dumps(dict(denoised, **{key: value})).encode())
    # an IR image needs no depth scale; a depth image without one is refused
    ir = decode_attachment(encode_image(np.zeros((2, 2), np.uint8), wire_meta("ir"))[1])
    assert "depth_scale" not in ir


@pytest.fixture
def rig_session():
    port = free_port()
    settings = ZenohConfig(listen=[endpoint(port)])
    session = open_session(build_config(settings))
    infos = [camera_info("a"), camera_info("b")]
    # block rather than drop under load: the ring buffer's drops are what these tests count
    pub = RigPublisher(
        session, Keys("capture", "test"), infos, truth=False, congestion="block",
        status_provider=lambda: {"ok": True}, config_provider=lambda: {"rig": "test"},
    )  # fmt: skip
    yield pub, port
    pub.close()
    session.close()


def test_client_receives_published_frames_with_metadata(rig_session):
    pub, port = rig_session
    rng = np.random.default_rng(1)
    with CaptureClient(connect=[endpoint(port)]) as client:
        stream = client.subscribe("capture/test/*/depth/raw", buffer=64)
        sets = client.subscribe("capture/test/frameset")
        frames = [make_frame("a", 7, rng), make_frame("b", 9, rng)]
        fs = FrameSet(3, 123, {f.camera: f for f in frames})
        assert wait_until(lambda: pub_and_check(pub, fs, stream, sets), 10)
        got = {}
        while (msg := stream.get(timeout=1.0)) is not None and len(got) < 2:
            assert isinstance(msg, ImageMessage)
            got[msg.meta["camera"]] = msg
        assert np.array_equal(got["a"].image, frames[0].depth)
        assert np.array_equal(got["b"].image, frames[1].depth)
        assert got["a"].meta["set"] == 3 and got["a"].meta["t_sync_ns"] == 123
        assert got["b"].meta["frame"] == 9 and got["b"].meta["serial"] == "SN-b"
        assert got["a"].depth_m.dtype == np.float32
        assert np.allclose(got["a"].depth_m, frames[0].depth * 0.001)
        fs_msg = sets.get(timeout=2.0)
        assert isinstance(fs_msg, JsonMessage) and fs_msg.data["set"] == 3
        assert fs_msg.data["frames"]["b"]["frame"] == 9
        # queryables: camera info and control
        info = client.camera_info("test", "b")
        assert info is not None and info["serial"] == "SN-b" and info["connected"] is False
        pub.publish_info(camera_info("b"), connected=True)
        assert client.camera_info("test", "b")["connected"] is True
        assert client.status("test") == [{"ok": True}]
        assert client.query("capture/test/@control/config") == [{"rig": "test"}]


def pub_and_check(pub: RigPublisher, fs: FrameSet, stream, sets) -> bool:
    """Publish until both subscriptions are matched (Zenoh sets routes up asynchronously)."""
    for frame in fs.frames.values():
        pub.publish_frame(frame, fs.set_id, fs.t_sync_ns)
    pub.publish_frameset(fs)
    time.sleep(0.1)
    return bool(stream.received >= 2 and sets.received >= 1)


def test_slow_consumer_drops_oldest_and_never_blocks_the_publisher(rig_session):
    pub, port = rig_session
    rng = np.random.default_rng(2)
    with CaptureClient(connect=[endpoint(port)]) as client:
        stream = client.subscribe("capture/test/a/depth/raw", buffer=4)
        probe = make_frame("a", 0, rng)
        assert wait_until(lambda: (pub.publish_frame(probe, 0, 0), stream.received > 0)[1], 10)
        time.sleep(0.3)  # a second probe may still be on its way
        before = stream.received
        frames = [make_frame("a", n, rng) for n in range(1, 101)]
        t0 = time.perf_counter()
        for f in frames:
            pub.publish_frame(f, f.frame_number, 0)
        publish_s = time.perf_counter() - t0
        assert wait_until(lambda: stream.received >= before + 100, 10)
        assert stream.dropped >= 96  # only the 4 newest are kept
        kept = []
        while (msg := stream.get(timeout=0.2)) is not None:
            kept.append(msg.meta["frame"])
        assert kept == [97, 98, 99, 100]
        assert publish_s < 5.0  # nothing waited for the consumer


def test_a_subscription_keeps_at_least_one_message(rig_session):
    _, port = rig_session
    with CaptureClient(connect=[endpoint(port)]) as client:
        for bad in (0, -3):
            with pytest.raises(ValueError, match="at least 1"):
                client.subscribe("capture/test/a/depth/raw", buffer=bad)


def test_client_skips_and_counts_a_corrupt_message_and_goes_on(rig_session, caplog):
    pub, port = rig_session
    key = "capture/test/x/depth/raw"
    with CaptureClient(connect=[endpoint(port)]) as client:
        stream = client.subscribe(key)
        _, bad = encode_image(np.zeros((4, 4), np.uint16), wire_meta(rig="test", camera="x"))
        put = lambda: pub.session.put(key, b"\x00" * 5, attachment=bad)  # noqa: E731
        assert wait_until(lambda: (put(), stream.received)[1], 10)
        put()
        assert stream.get(timeout=0.5) is None  # skipped, not raised
        assert wait_until(lambda: stream.rejected >= 2, 5)
        assert stream.rejections == {key: stream.rejected}
        # logged once for its kind, however many came
        assert sum("needs 32" in r.getMessage() for r in caplog.records) == 1
        good, attachment = encode_image(np.full((4, 4), 7, np.uint16), wire_meta(rig="test", camera="x"))  # fmt: skip
        pub.session.put(key, good, attachment=attachment)
        msg = stream.get(timeout=5)
        assert isinstance(msg, ImageMessage) and int(msg.image[0, 0]) == 7


def test_default_session_config_is_loopback_without_scouting():
    conf = build_config(ZenohConfig())
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "peer"
    assert isinstance(conf, zenoh.Config)


def test_exposure_beyond_this_host_is_named(tmp_path):
    from capture_service.config import ZenohConfig
    from capture_service.transport.session import build_config, exposure_warnings

    assert exposure_warnings(build_config(ZenohConfig())) == []  # the secure default
    wide = exposure_warnings(build_config(ZenohConfig(), listen=["tcp/0.0.0.0:7447"]))
    assert wide == ["listening on tcp/0.0.0.0:7447: reachable from other hosts"]
    raw = tmp_path / "zenoh.json5"
    raw.write_text('{ mode: "peer" }')  # Zenoh's own defaults: every interface, multicast on
    warnings = exposure_warnings(build_config(ZenohConfig(), config_file=raw))
    # a peer's default: every interface, a random port (not the router's 7447)
    assert "listening on tcp/[::]:0: reachable from other hosts" in warnings
    assert not any("7447" in w for w in warnings)
    assert any("multicast scouting is on" in w for w in warnings)
    # an empty list: no listener at all, so no warning about one
    assert exposure_warnings(build_config(ZenohConfig(listen=[]))) == []
