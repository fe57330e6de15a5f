"""The ROS 2 (rmw_zenoh) topics, read back with an independent decoder: plain Zenoh
subscribers and liveliness queries, rosbags' CDR decoder and type hashes, zenoh-ext's own
deserialiser, and for the GIDs the xxHash project's own XXH3-128 test vectors."""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
import zenoh
import zenoh.ext
from conftest import endpoint, free_port, wait_until

from capture_service.calibration import load_rig_calibration
from capture_service.config import ZenohConfig
from capture_service.frames import CameraInfo, Frame, Intrinsics
from capture_service.transport import ros2
from capture_service.transport.ros2 import Qos, Ros2Publisher, RosType
from capture_service.transport.session import build_config, client_settings, open_session

try:  # the independent decoder and type hashes (the test extra installs rosbags)
    from rosbags.typesys import Stores, get_typestore
except ImportError:  # pragma: no cover - an install without it
    TYPESTORES: dict[Any, Any] = {}
else:
    TYPESTORES = {s: get_typestore(s) for s in (Stores.ROS2_JAZZY, Stores.ROS2_KILTED)}
TS: Any = next(iter(TYPESTORES.values()), None)
needs_rosbags = pytest.mark.skipif(TS is None, reason="rosbags is not installed")
W, H = 640, 360

# rmw_zenoh's docs/design.md (ros2/rmw_zenoh@2feea92b), verbatim
DOC_STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
DOC_CHATTER_KEY = f"0/chatter/std_msgs::msg::dds_::String_/{DOC_STRING_HASH}"
DOC_ROBOT1_KEY = f"0/robot1/chatter/std_msgs::msg::dds_::String_/{DOC_STRING_HASH}"
DOC_NODE_TOKEN = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
DOC_TALKER_TOKEN = (
    "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
    f"std_msgs::msg::dds_::String_/{DOC_STRING_HASH}/::,7:,:,:,,"
)

# the design document's token layout, as a reader would parse it
TOKEN = re.compile(
    r"@ros2_lv/(?P<domain>\d+)/(?P<zid>[0-9a-f]+)/(?P<nid>\d+)/(?P<id>\d+)/(?P<kind>NN|MP)/"
    r"(?P<enclave>[^/]+)/(?P<ns>[^/]+)/(?P<node>[^/]+)"
    r"(?:/(?P<topic>[^/]+)/(?P<type>[^/]+)/(?P<hash>[^/]+)/(?P<qos>[^/]+))?"
)


def rihs01(name: str) -> str:
    return str(TS.hash_rihs01(name))


def dds_name(name: str) -> str:
    package, _, msg = name.split("/")
    return f"{package}::msg::dds_::{msg}_"


# --- the rig ---------------------------------------------------------------------------------


def rig_cameras() -> list[CameraInfo]:
    """The built-in rig's cameras at 640x360; cam1 with Brown-Conrady coefficients."""
    calib = load_rig_calibration()
    out = []
    for i, (name, c) in enumerate(calib.cameras.items()):
        intr = c.intrinsics.scaled(W, H)
        if name == "cam1":
            intr = replace(intr, coeffs=(0.11, -0.22, 0.001, -0.002, 0.03))
        out.append(
            CameraInfo(
                name=name, serial=f"80521206{i:04d}", width=W, height=H, fps=30,
                depth_scale=0.001, intrinsics=intr, T_rig_camera=c.T_rig_camera,
                sync_role="slave" if i else "master", firmware=c.firmware, backend="mock",
            )
        )  # fmt: skip
    return out


def make_frame(info: CameraInfo, n: int, rng: np.random.Generator) -> Frame:
    depth = rng.integers(0, 8000, (info.height, info.width), dtype=np.uint16)
    ir = rng.integers(0, 256, (info.height, info.width), dtype=np.uint8)
    t = time.time_ns()
    return Frame(
        info.name, info.serial, depth, ir, 0.001, n, 1000 + n, t, t, info.intrinsics
    )  # fmt: skip


@pytest.fixture
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """The service's session (peer, listening on loopback) and a client connected to it."""
    ep = endpoint(free_port())
    service = open_session(build_config(ZenohConfig(listen=[ep], connect=[])))
    client = None
    try:
        client = open_session(build_config(client_settings(connect=[ep])))
        yield service, client
    finally:
        if client is not None:
            client.close()
        service.close()


class Collector:
    """Every sample under `<domain>/**`: key, payload and attachment bytes."""

    def __init__(self, session: zenoh.Session, domain: int = 0) -> None:
        self.samples: list[tuple[str, bytes, bytes | None]] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(f"{domain}/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), att))

    def by_topic(self) -> dict[str, list[tuple[str, bytes, bytes | None]]]:
        out: dict[str, list[tuple[str, bytes, bytes | None]]] = {}
        with self._lock:
            for s in self.samples:
                out.setdefault(key_topic(s[0]), []).append(s)
        return out

    def clear(self) -> None:
        with self._lock:
            self.samples.clear()


def key_topic(key: str) -> str:
    """The ROS topic of an rmw_zenoh data key (domain first, type name and hash last)."""
    return "/" + "/".join(key.split("/")[1:-2])


def tokens(session: zenoh.Session) -> set[str]:
    return {
        str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/**", timeout=2.0) if r.ok
    }


def quat_matrix(q: Any) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


# --- formats, without a network --------------------------------------------------------------


@needs_rosbags
def test_type_names_and_hashes_are_rosidls():
    # rosbags computes rosidl's RIHS01: it reproduces the design document's String hash
    assert rihs01("std_msgs/msg/String") == DOC_STRING_HASH
    for t in (ros2.IMAGE, ros2.CAMERA_INFO, ros2.TF_MESSAGE):
        for store in TYPESTORES.values():  # Jazzy and Kilted define them alike
            assert t.type_hash == store.hash_rihs01(t.name), t.name
        assert t.dds_name == dds_name(t.name)
    assert ros2.IMAGE.dds_name == "sensor_msgs::msg::dds_::Image_"


def test_keys_tokens_and_qos_reproduce_the_design_documents_examples():
    string = RosType("std_msgs/msg/String", DOC_STRING_HASH)
    assert ros2.topic_keyexpr(0, "/chatter", string) == DOC_CHATTER_KEY
    assert ros2.topic_keyexpr(0, "/robot1/chatter", string) == DOC_ROBOT1_KEY
    assert (
        ros2.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/", "listener") == DOC_NODE_TOKEN
    )
    talker = ros2.publisher_token(
        2,
        "8b20917502ee955ac4476e0266340d5c",
        0,
        10,
        "/",
        "talker",
        "/chatter",
        string,
        Qos(depth=7),
    )
    assert talker == DOC_TALKER_TOKEN
    assert Qos(depth=10).keyexpr() == "::,10:,:,:,,"  # the doc's listener
    # every field at rmw_zenoh's default (reliable, volatile, keep-last 42) is left empty
    assert ros2.IMAGE_QOS.keyexpr() == "::,:,:,:,,"
    assert ros2.TF_STATIC_QOS.keyexpr() == ":1:,1:,:,:,,"  # transient local (1), depth 1
    assert (
        Qos(reliability=ros2.BEST_EFFORT, history=ros2.KEEP_ALL, depth=5).keyexpr()
        == "2::2,5:,:,:,,"
    )


# XXH3_128bits, seed 0, as (low64, high64), from the xxHash project itself (Cyan4973/xxHash
# @b2e9dbb, cli/xsum_sanity_check.c, XSUM_XXH128_testdata): inputs of these lengths cut from
# its sanity buffer, one per branch of the algorithm (0, 1-3, 4-8, 9-16, 17-128, 129-240,
# one block, several blocks)
XXH128_SANITY = {
    0: (0x6001C324468D497F, 0x99AA06D3014798D8),
    1: (0xC44BDFF4074EECDB, 0xA6CD5E9392000F6A),
    6: (0x3E7039BDDA43CFC6, 0x082AFE0B8162D12A),
    12: (0x061A192713F69AD9, 0x6E3EFD8FC7802B18),
    24: (0x1E7044D28B1B901D, 0x0CE966E4678D3761),
    48: (0xF942219AED80F67B, 0xA002AC4E5478227E),
    81: (0x5E8BAFB9F95FB803, 0x4952F58181AB0042),
    222: (0xF1AEBD597CEC6B3A, 0x337E09641B948717),
    403: (0xCDEB804D65C6DEA4, 0x1B6DE21E332DD73D),
    512: (0x617E49599013CB6B, 0x18D2D110DCC9BCA1),
    2048: (0xDD59E2C3A5F038E0, 0xF736557FD47073A5),
    2240: (0x6E73A90539CF2948, 0xCCB134FBFA7CE49D),
    2367: (0xCB37AEB9E5D361ED, 0xE89C0F6FF369B427),
}
# short strings, as the reference command line prints them (`printf %s abc | xxhsum -H2`,
# xxHash 0.8.1): the canonical form, high64 then low64, big-endian
XXH128_STRINGS = {
    b"": "99aa06d3014798d86001c324468d497f",
    b"a": "a96faf705af16834e6c632b61e964e1f",
    b"abc": "06b05ab6733a618578af5f94892f3950",
    b"xxhash": "9c8b437c78cac00a376072e24bfdf4d2",
    b"Hello, World!": "531df2844447dd5077db03842cd75395",
}
# the GID of a publisher token as this module made it before it used the xxhash package (its
# own port of XXH3-128), kept so that the GIDs a running system has seen stay the same
REGRESSION_TOKEN = (
    "@ros2_lv/0/f0e1d2c3b4a5968778695a4b3c2d1e0f/0/1/MP/%/%mock/capture_service/"
    "%mock%cam0%depth%image_rect_raw/sensor_msgs::msg::dds_::Image_/"
    "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47/::,:,:,:,,"
)
REGRESSION_GID = bytes.fromhex("fb1866b2403f34ca71cc55ab2578bf1d")


def _sanity_buffer(n: int) -> bytes:
    """xxHash's XSUM_fillTestBuffer: the top byte of PRIME32 * PRIME64**i (mod 2**64)."""
    out, gen = bytearray(), 2654435761
    for _ in range(n):
        out.append(gen >> 56)
        gen = (gen * 11400714785074694797) & (2**64 - 1)
    return bytes(out)


def _le(low: int, high: int) -> bytes:
    return low.to_bytes(8, "little") + high.to_bytes(8, "little")


def test_gid_is_xxh3_128_by_the_xxhash_projects_own_test_vectors():
    buffer = _sanity_buffer(max(XXH128_SANITY))
    for n, (low, high) in XXH128_SANITY.items():
        assert ros2.gid_of(buffer[:n]) == _le(low, high), n
    for text, canonical in XXH128_STRINGS.items():
        digest = bytes.fromhex(canonical)
        low, high = int.from_bytes(digest[8:], "big"), int.from_bytes(digest[:8], "big")
        assert ros2.gid_of(text) == _le(low, high), text
        assert ros2.gid_of(text.decode()) == ros2.gid_of(text)  # a str token: its UTF-8


def test_a_publishers_gid_is_what_it_was():
    token = ros2.publisher_token(
        0, "f0e1d2c3b4a5968778695a4b3c2d1e0f", 0, 1, "/mock", ros2.NODE_NAME,
        "/mock/cam0/depth/image_rect_raw", ros2.IMAGE, ros2.IMAGE_QOS,
    )  # fmt: skip
    assert token == REGRESSION_TOKEN
    assert ros2.gid_of(token) == REGRESSION_GID


def test_attachment_is_zenoh_ext_serialisation_of_seq_timestamp_gid():
    gid = bytes(range(16))
    att = ros2.attachment(5, 1_700_000_000_123_456_789, gid)
    assert len(att) == 33 and att[16] == 0x10
    # zenoh-ext's own serialiser (what zenoh-cpp's Serializer writes) gives the same bytes
    expected = zenoh.ext.z_serialize(
        (zenoh.ext.Int64(5), zenoh.ext.Int64(1_700_000_000_123_456_789), gid)
    )
    assert att == expected.to_bytes()


@needs_rosbags
def test_cdr_is_byte_identical_to_rosbags():
    rng = np.random.default_rng(1)
    stamp = 1_700_000_001_000_000_123
    Header, Time = TS.types["std_msgs/msg/Header"], TS.types["builtin_interfaces/msg/Time"]
    header = Header(stamp=Time(sec=1_700_000_001, nanosec=123), frame_id="r_c_depth_optical_frame")
    for image, encoding in (
        (rng.integers(0, 65535, (5, 7), dtype=np.uint16), "16UC1"),
        (rng.integers(0, 256, (5, 7), dtype=np.uint8), "mono8"),
        (rng.integers(0, 256, (3, 1), dtype=np.uint8), "mono8"),  # odd sizes: padding
    ):
        msg = TS.types["sensor_msgs/msg/Image"](
            header=header,
            height=image.shape[0],
            width=image.shape[1],
            encoding=encoding,
            is_bigendian=0,
            step=image.shape[1] * image.itemsize,
            data=image.astype(image.dtype.newbyteorder("<")).reshape(-1).view(np.uint8),
        )
        assert ros2.image_cdr(stamp, header.frame_id, image, encoding) == bytes(
            TS.serialize_cdr(msg, "sensor_msgs/msg/Image")
        )
    intr = Intrinsics(
        W, H, 471.5, 470.25, 318.3, 176.4, "brown_conrady", (0.1, -0.2, 0.0, 0.01, 0.3)
    )
    roi = TS.types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    info = TS.types["sensor_msgs/msg/CameraInfo"](
        header=header,
        height=H,
        width=W,
        distortion_model="plumb_bob",
        d=np.array(intr.coeffs),
        k=np.array([471.5, 0, 318.3, 0, 470.25, 176.4, 0, 0, 1.0]),
        r=np.eye(3).reshape(-1),
        p=np.array([471.5, 0, 318.3, 0, 0, 470.25, 176.4, 0, 0, 0, 1.0, 0]),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )
    assert ros2.camera_info_cdr(stamp, header.frame_id, intr) == bytes(
        TS.serialize_cdr(info, "sensor_msgs/msg/CameraInfo")
    )
    tf = [
        ros2.Transform("r_link", "r_c_depth_optical_frame", (1.0, -2.0, 0.5), (0.0, 0.6, 0.0, 0.8)),
        ros2.Transform(
            "r_c_depth_optical_frame",
            "r_c_infra1_optical_frame",
            (0.0, 0.0, 0.0),
            (0.0, 0.0, 0.0, 1.0),
        ),
    ]
    ts_types = TS.types
    msg = ts_types["tf2_msgs/msg/TFMessage"](
        transforms=[
            ts_types["geometry_msgs/msg/TransformStamped"](
                header=Header(stamp=Time(sec=1_700_000_001, nanosec=123), frame_id=t.parent),
                child_frame_id=t.child,
                transform=ts_types["geometry_msgs/msg/Transform"](
                    translation=ts_types["geometry_msgs/msg/Vector3"](*t.translation),
                    rotation=ts_types["geometry_msgs/msg/Quaternion"](*t.rotation),
                ),
            )
            for t in tf
        ]
    )
    assert ros2.tf_message_cdr(stamp, tf) == bytes(TS.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"))


def test_names_follow_ros_rules():
    assert ros2.ros_name("cam-0") == "cam_0" and ros2.ros_name("3rig") == "_3rig"
    assert ros2.ros_name("cam0") == "cam0"


# --- on the network --------------------------------------------------------------------------


@needs_rosbags
def test_topics_reach_a_plain_zenoh_subscriber_as_rmw_zenoh_sends_them(sessions):
    service, client = sessions
    cams = rig_cameras()
    rng = np.random.default_rng(2)
    collector = Collector(client)
    pub = Ros2Publisher(service, "mock", cams)
    try:
        # the subscription reaches the service a moment after it is declared
        cam0 = cams[0]
        depth_topic = "/mock/cam0/depth/image_rect_raw"

        def arrived() -> bool:
            pub.publish_frame(make_frame(cam0, 0, rng), time.time_ns())
            return depth_topic in collector.by_topic()

        assert wait_until(arrived, timeout=10, interval=0.1)
        time.sleep(0.2)
        collector.clear()

        t_before = time.time_ns()
        sent: dict[str, list[tuple[Frame, np.ndarray, int]]] = {}
        for n in range(1, 4):
            t_sync = 1_700_000_000_000_000_000 + n * 33_333_333 + 7
            for info in cams:
                frame = make_frame(info, n, rng)
                denoised = np.where(frame.depth > 0, frame.depth // 2 + 1, 0).astype(np.uint16)
                pub.publish_frame(frame, t_sync)
                pub.publish_denoised(frame.camera, denoised, t_sync)
                sent.setdefault(info.name, []).append((frame, denoised, t_sync))
        t_after = time.time_ns()
        kinds = (
            "depth/image_rect_raw",
            "depth/denoised",
            "depth/camera_info",
            "infra1/image_rect_raw",
        )
        expected_topics = {f"/mock/{c.name}/{kind}" for c in cams for kind in kinds}
        assert wait_until(
            lambda: all(len(collector.by_topic().get(t, [])) >= 3 for t in expected_topics),
            timeout=10,
        ), {t: len(v) for t, v in collector.by_topic().items()}
        got = collector.by_topic()
        assert set(got) == expected_topics  # /tf_static went out before we subscribed

        gids = set()
        for topic, samples in got.items():
            camera, kind = topic.split("/")[2], "/".join(topic.split("/")[3:])
            type_name = (
                "sensor_msgs/msg/CameraInfo"
                if kind.endswith("camera_info")
                else "sensor_msgs/msg/Image"
            )
            seqs = []
            for (key, payload, att), (frame, denoised, t_sync) in zip(
                samples, sent[camera], strict=True
            ):
                # the key: domain, topic, DDS type name, rosidl's type hash
                parts = key.split("/")
                assert (
                    parts[0] == "0"
                    and parts[-2] == dds_name(type_name)
                    and parts[-1] == rihs01(type_name)
                )
                assert payload[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation
                msg = TS.deserialize_cdr(payload, type_name)
                assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(t_sync, 10**9)
                frame_kind = "infra1" if kind.startswith("infra1") else "depth"
                assert msg.header.frame_id == f"mock_{camera}_{frame_kind}_optical_frame"
                assert (msg.height, msg.width) == (H, W)
                if type_name.endswith("Image"):
                    pixels = {
                        "depth/image_rect_raw": frame.depth,
                        "depth/denoised": denoised,
                        "infra1/image_rect_raw": frame.ir,
                    }[kind]
                    assert msg.encoding == ("mono8" if kind.startswith("infra1") else "16UC1")
                    assert msg.is_bigendian == 0 and msg.step == W * pixels.itemsize
                    decoded = msg.data.view(pixels.dtype.newbyteorder("<")).reshape(H, W)
                    assert np.array_equal(decoded, pixels)
                else:
                    k = frame.intrinsics
                    assert msg.distortion_model == "plumb_bob"
                    assert np.allclose(msg.d, k.coeffs)
                    assert np.allclose(msg.k.reshape(3, 3), k.matrix())
                    assert np.allclose(msg.r.reshape(3, 3), np.eye(3))
                    assert np.allclose(
                        msg.p.reshape(3, 4), np.hstack([k.matrix(), np.zeros((3, 1))])
                    )
                # the attachment, read as rmw_zenoh's AttachmentData (zenoh-ext format)
                assert att is not None and len(att) == 33
                seq, ts, gid = zenoh.ext.z_deserialize(
                    tuple[zenoh.ext.Int64, zenoh.ext.Int64, bytes], zenoh.ZBytes(att)
                )
                assert int.from_bytes(att[:8], "little") == seq and att[16] == 16
                assert t_before <= ts <= t_after
                assert len(gid) == 16 and gid == pub.gid(topic)
                seqs.append(seq)
                gids.add(gid)
            assert seqs == list(range(seqs[0], seqs[0] + 3)) and seqs[0] >= 1, (topic, seqs)
        assert len(gids) == len(expected_topics)  # one stable GID per publisher
        cam1_info = TS.deserialize_cdr(
            got["/mock/cam1/depth/camera_info"][0][1], "sensor_msgs/msg/CameraInfo"
        )
        assert np.allclose(cam1_info.d, (0.11, -0.22, 0.001, -0.002, 0.03))

        # graph discovery: the node's token and one per publisher, in the design doc's layout
        zid = str(service.info.zid())
        found = tokens(client)
        parsed = [TOKEN.fullmatch(t) for t in found]
        assert all(parsed), found
        node = [m for m in parsed if m and m["kind"] == "NN"]
        assert len(node) == 1 and (node[0]["enclave"], node[0]["ns"], node[0]["node"]) == (
            "%",
            "%mock",
            "capture_service",
        )
        publishers = {m["topic"].replace("%", "/"): m for m in parsed if m and m["kind"] == "MP"}
        assert set(publishers) == expected_topics | {"/tf_static"}
        ids = set()
        for topic, m in publishers.items():
            assert m["domain"] == "0" and m["zid"] == zid and m["nid"] == node[0]["nid"]
            assert (m["enclave"], m["ns"], m["node"]) == ("%", "%mock", "capture_service")
            type_name = (
                "tf2_msgs/msg/TFMessage"
                if topic == "/tf_static"
                else "sensor_msgs/msg/CameraInfo"
                if topic.endswith("camera_info")
                else "sensor_msgs/msg/Image"
            )
            assert m["type"] == dds_name(type_name) and m["hash"] == rihs01(type_name)
            qos = (
                ":1:,1:,:,:,,"  # transient local, depth 1
                if topic == "/tf_static"
                else "::,10:,:,:,,"  # depth 10
                if topic.endswith("camera_info")
                else "::,:,:,:,,"  # all rmw_zenoh's defaults
            )
            assert m["qos"] == qos, topic
            ids.add(m["id"])
            if topic != "/tf_static":
                # the GID in the attachments is XXH3-128 of this token, as rmw_zenoh derives it
                assert pub.gid(topic) == ros2.gid_of(m.group(0))
        assert len(ids) == len(publishers) and node[0]["id"] not in ids
    finally:
        pub.close()
        collector.sub.undeclare()
    # closing withdraws every token: the graph forgets the node and its topics
    assert wait_until(lambda: not tokens(client), timeout=5)


@needs_rosbags
def test_tf_static_reaches_a_late_transient_local_subscriber(sessions):
    service, client = sessions
    cams = rig_cameras()
    pub = Ros2Publisher(service, "mock", cams, topics={"tf_static"})
    received: list[tuple[bytes, bytes | None]] = []

    def on_sample(s: zenoh.Sample) -> None:
        att = s.attachment.to_bytes() if s.attachment is not None else None
        received.append((s.payload.to_bytes(), att))

    sub = None
    try:
        assert set(pub.publisher_keys()) == {"/tf_static"}
        key = pub.publisher_keys()["/tf_static"]
        assert (
            key == f"0/tf_static/tf2_msgs::msg::dds_::TFMessage_/{rihs01('tf2_msgs/msg/TFMessage')}"
        )
        time.sleep(0.3)  # the message is long gone when the subscriber comes
        # what rmw_zenoh declares for a transient-local reliable subscription (tf2's listener)
        sub = zenoh.ext.declare_advanced_subscriber(
            client,
            key,
            on_sample,
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=100),
            recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
            subscriber_detection=True,
        )
        assert wait_until(lambda: received, timeout=10)
        payload, att = received[0]
        # from the publisher's cache, with its attachment (rmw_zenoh drops a sample without):
        # the publisher's first message
        assert att is not None and att[:8] == (1).to_bytes(8, "little")
        assert att[17:] == pub.gid("/tf_static")
        msg = TS.deserialize_cdr(payload, "tf2_msgs/msg/TFMessage")
        by_child = {t.child_frame_id: t for t in msg.transforms}
        assert len(by_child) == 2 * len(cams)
        for info in cams:
            depth = by_child[f"mock_{info.name}_depth_optical_frame"]
            assert depth.header.frame_id == "mock_link"
            tr = depth.transform
            assert np.allclose(
                [tr.translation.x, tr.translation.y, tr.translation.z], info.T_rig_camera[:3, 3]
            )
            assert np.allclose(quat_matrix(tr.rotation), info.T_rig_camera[:3, :3], atol=1e-9)
            ir = by_child[f"mock_{info.name}_infra1_optical_frame"]
            assert ir.header.frame_id == f"mock_{info.name}_depth_optical_frame"
            assert ir.transform.rotation.w == 1.0 and ir.transform.translation.x == 0.0

        # a camera that moved: its new pose replaces the cached message
        moved = replace(cams[2], T_rig_camera=np.eye(4))
        pub.publish_info(moved, time.time_ns())
        assert wait_until(lambda: len(received) >= 2, timeout=5)
        payload, att = received[-1]
        assert att is not None and att[:8] == (2).to_bytes(8, "little")
        msg = TS.deserialize_cdr(payload, "tf2_msgs/msg/TFMessage")
        tr = {t.child_frame_id: t for t in msg.transforms}[
            "mock_cam2_depth_optical_frame"
        ].transform
        assert tr.rotation.w == 1.0 and tr.translation.x == 0.0
    finally:
        if sub is not None:
            sub.undeclare()
        pub.close()


def test_topic_selection_names_and_refusals(sessions):
    service, _ = sessions
    info = replace(rig_cameras()[0], name="cam-0")
    pub = Ros2Publisher(service, "lab-1", [info], domain_id=7, denoised=False)
    try:
        keys = pub.publisher_keys()
        assert set(keys) == {
            "/lab_1/cam_0/depth/image_rect_raw",
            "/lab_1/cam_0/depth/camera_info",
            "/lab_1/cam_0/infra1/image_rect_raw",
            "/tf_static",
        }
        assert all(k.startswith("7/") for k in keys.values())
        assert pub.node_token in tokens(service) and pub.node_token.startswith("@ros2_lv/7/")
        assert pub.depth_frame("cam-0") == "lab_1_cam_0_depth_optical_frame"
        # nothing declared for the denoised stream: publishing it is a no-op
        frame = make_frame(info, 1, np.random.default_rng(3))
        pub.publish_denoised(frame.camera, frame.depth, 1)
        with pytest.raises(KeyError, match="cam9"):
            pub.publish_frame(replace(frame, camera="cam9"), 1)
    finally:
        pub.close()
    with pytest.raises(ValueError, match="unknown ROS 2 topic kinds"):
        Ros2Publisher(service, "r", [info], topics={"depth/raw"})
    with pytest.raises(ValueError, match="collide"):
        Ros2Publisher(service, "r", [info, replace(info, name="cam_0")])
    # the refused publishers left no token behind
    assert not [t for t in tokens(service) if "/NN/" in t]
