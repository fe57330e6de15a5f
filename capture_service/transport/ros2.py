"""The rig's depth streams as ROS 2 topics, published the way rmw_zenoh_cpp publishes them.

A ROS 2 node on rmw_zenoh (``RMW_IMPLEMENTATION=rmw_zenoh_cpp``) whose Zenoh router reaches
the service's session sees these topics as if a ROS 2 camera driver published them: `ros2
topic list/echo`, rviz and image pipelines work without a bridge. What goes on the wire is
rmw_zenoh's own format (rmw_zenoh_cpp >= 0.2.4 on Jazzy, Kilted, Rolling >= 0.6.0;
docs/ros2.md):

- data key ``<domain>/<topic without the leading />/<DDS type name>/<RIHS01 type hash>``;
- payload: the message in CDR (XCDR1, little-endian) after its 4-byte encapsulation header;
- attachment: 33 bytes, int64 LE sequence number (per publisher, from 1), int64 LE source
  timestamp (ns since the epoch), 0x10 (the GID's length), the 16-byte publisher GID;
- liveliness tokens under ``@ros2_lv`` for the node and for every publisher, with its QoS.

Images are serialised here by hand (a header and the pixels in one copy); camera info and
TF messages too, as they are small. The tests check every byte against rosbags.
"""

from __future__ import annotations

import itertools
import logging
import re
import struct
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import xxhash
import zenoh
import zenoh.ext

from capture_service.frames import CameraInfo, Frame, Intrinsics, check_z16
from capture_service.transport.shm import ShmPayloads

log = logging.getLogger(__name__)

NODE_NAME = "capture_service"
ADMIN_SPACE = "@ros2_lv"  # rmw_zenoh's liveliness prefix (a hermetic Zenoh namespace)


@dataclass(frozen=True)
class RosType:
    """A ROS 2 message type as rmw_zenoh names it in keys and tokens."""

    name: str  # sensor_msgs/msg/Image
    type_hash: str  # RIHS01_<sha256 of the type description>, as rosidl computes it

    @property
    def dds_name(self) -> str:
        """sensor_msgs::msg::dds_::Image_ (the name rmw_zenoh puts in keys)."""
        package, kind, name = self.name.split("/")
        return f"{package}::{kind}::dds_::{name}_"


# The hashes are rosidl's (REP-2016), the same for Humble..Rolling for these types; the
# tests recompute them with rosbags.
IMAGE = RosType(
    "sensor_msgs/msg/Image",
    "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
)
CAMERA_INFO = RosType(
    "sensor_msgs/msg/CameraInfo",
    "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275",
)
TF_MESSAGE = RosType(
    "tf2_msgs/msg/TFMessage",
    "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
)

# rmw's QoS enums (rmw/types.h)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2


@dataclass(frozen=True)
class Qos:
    """The QoS of a publisher after rmw_zenoh resolved its system defaults; deadline,
    lifespan and liveliness stay at rmw_zenoh's defaults (infinite, automatic)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 42  # what rmw_zenoh gives a depth of 0 (SYSTEM_DEFAULT)

    def keyexpr(self) -> str:
        """rmw_zenoh's qos_to_keyexpr: each field empty where it equals rmw_zenoh's default
        (reliable, volatile, keep-last 42), so the all-default QoS is ``::,:,:,:,,``."""

        def part(value: int, default: int) -> str:
            return "" if value == default else str(value)

        return (
            f"{part(self.reliability, RELIABLE)}:{part(self.durability, VOLATILE)}:"
            f"{part(self.history, KEEP_LAST)},{part(self.depth, 42)}:,:,:,,"
        )


# realsense-ros's defaults: images SYSTEM_DEFAULT (what rmw_zenoh resolves to reliable,
# volatile, keep-last 42), camera info DEFAULT (keep-last 10); /tf_static as tf2_ros's
# StaticBroadcasterQoS (transient local, depth 1), so late joiners get the poses.
IMAGE_QOS = Qos()
INFO_QOS = Qos(depth=10)
TF_STATIC_QOS = Qos(durability=TRANSIENT_LOCAL, depth=1)

# topic kinds, per camera below /<rig>/<camera>/ (realsense-ros's names), and the rig's
TOPIC_DEPTH = "depth/image_rect_raw"
TOPIC_DENOISED = "depth/denoised"
TOPIC_INFO = "depth/camera_info"
TOPIC_IR = "infra1/image_rect_raw"
TOPIC_TF_STATIC = "tf_static"
TOPIC_COLOR = "color/image_raw"  # the RGB camera, as realsense-ros names it (rgb8)
TOPIC_COLOR_INFO = "color/camera_info"
TOPICS = frozenset({
    TOPIC_DEPTH, TOPIC_DENOISED, TOPIC_INFO, TOPIC_IR, TOPIC_TF_STATIC, TOPIC_COLOR,
    TOPIC_COLOR_INFO,
})  # fmt: skip


# --- names, keys and tokens ------------------------------------------------------------------

_NOT_IN_ROS_NAME = re.compile(r"[^A-Za-z0-9_]")


def ros_name(name: str) -> str:
    """A config name (letters, digits, `_`, `-`) as a ROS name token: `-` becomes `_`, and a
    name that starts with a digit gets a leading `_` (ROS tokens must not)."""
    out = _NOT_IN_ROS_NAME.sub("_", name)
    return f"_{out}" if out[:1].isdigit() else out


def mangle(name: str) -> str:
    """rmw_zenoh's mangle_name: every `/` becomes `%` (a token chunk cannot hold `/`)."""
    return name.replace("/", "%")


def topic_keyexpr(domain_id: int, topic: str, ros_type: RosType) -> str:
    """The key rmw_zenoh publishes a topic's samples on."""
    return f"{domain_id}/{topic.strip('/')}/{ros_type.dds_name}/{ros_type.type_hash}"


def node_token(
    domain_id: int, zid: str, node_id: int, namespace: str, node: str, enclave: str = "/"
) -> str:
    """``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>``."""
    return (
        f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{node_id}/NN/"
        f"{mangle(enclave)}/{mangle(namespace)}/{mangle(node)}"
    )


def publisher_token(
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    namespace: str,
    node: str,
    topic: str,
    ros_type: RosType,
    qos: Qos,
    enclave: str = "/",
) -> str:
    """A publisher's token: the node's chunks, then topic, type, type hash and QoS."""
    return (
        f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{entity_id}/MP/"
        f"{mangle(enclave)}/{mangle(namespace)}/{mangle(node)}/"
        f"{mangle(topic)}/{mangle(ros_type.dds_name)}/{mangle(ros_type.type_hash)}/{qos.keyexpr()}"
    )


def gid_of(token: str | bytes) -> bytes:
    """An entity's GID as rmw_zenoh derives it: XXH3-128 (seed 0) of its liveliness token, the
    low 64 bits then the high 64 bits, little-endian (rmw_zenoh copies the hash's `low64` and
    `high64` in that order on a little-endian host). Graph queries (`ros2 topic info -v`)
    show this GID, and the attachment carries the same.

    `xxh3_128_intdigest` is `high64 << 64 | low64`, so its 16 little-endian bytes are that;
    `xxh3_128_digest` would be the canonical, big-endian form (high64 first), reversed."""
    data = token.encode() if isinstance(token, str) else token
    return xxhash.xxh3_128_intdigest(data).to_bytes(16, "little")


_ATTACHMENT = struct.Struct("<qqB")


def attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's AttachmentData as zenoh-ext serialises it: two int64 and a 16-byte array
    (a sequence, so with its LEB128 length, one byte 0x10, in front)."""
    return _ATTACHMENT.pack(sequence_number, source_timestamp_ns, len(gid)) + gid


# --- CDR -------------------------------------------------------------------------------------

CDR_LE = b"\x00\x01\x00\x00"  # encapsulation: CDR, little-endian, no options


class _Cdr:
    """A little-endian XCDR1 writer: every primitive aligned to its size, counted from the
    end of the encapsulation header (what Fast-CDR and rosbags do)."""

    def __init__(self) -> None:
        self.buf = bytearray(CDR_LE)

    def _align(self, n: int) -> None:
        pad = -(len(self.buf) - 4) % n
        if pad:
            self.buf += b"\x00" * pad

    def u8(self, v: int) -> None:
        self.buf.append(v)

    def u32(self, v: int) -> None:
        self._align(4)
        self.buf += struct.pack("<I", v)

    def i32(self, v: int) -> None:
        self._align(4)
        self.buf += struct.pack("<i", v)

    def f64s(self, values: Iterable[float]) -> None:
        vals = [float(v) for v in values]
        if vals:
            self._align(8)
            self.buf += struct.pack(f"<{len(vals)}d", *vals)

    def string(self, s: str) -> None:
        raw = s.encode()
        self.u32(len(raw) + 1)
        self.buf += raw + b"\x00"

    def header(self, stamp_ns: int, frame_id: str) -> None:
        """std_msgs/Header: builtin_interfaces/Time (int32 sec, uint32 nanosec), frame_id."""
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        self.i32(sec)
        self.u32(nanosec)
        self.string(frame_id)


def image_cdr(stamp_ns: int, frame_id: str, image: npt.NDArray[Any], encoding: str) -> bytes:
    """sensor_msgs/msg/Image for a (H, W) uint16 (16UC1) or uint8 (mono8) image, or a
    (H, W, 3) uint8 one (rgb8), with its encapsulation header. The pixels are copied once, straight into the message."""
    pixels = np.ascontiguousarray(image, dtype=image.dtype.newbyteorder("<"))
    height, width = pixels.shape[:2]
    cdr = _Cdr()
    cdr.header(stamp_ns, frame_id)
    cdr.u32(height)
    cdr.u32(width)
    cdr.string(encoding)
    cdr.u8(0)  # is_bigendian
    cdr.u32(pixels.nbytes // height if height else 0)  # step: a row, no padding
    cdr.u32(pixels.nbytes)  # data: uint8[], its length then the bytes
    return b"".join((cdr.buf, pixels.data))


def distortion(intrinsics: Intrinsics) -> tuple[str, list[float]]:
    """The ROS distortion model and D for librealsense's model, as realsense-ros maps them:
    Kannala-Brandt to `equidistant` (4 coefficients), every other model to `plumb_bob`
    (k1, k2, p1, p2, k3: librealsense's Brown-Conrady order)."""
    coeffs = [float(c) for c in intrinsics.coeffs]
    if intrinsics.model == "kannala_brandt4":
        return "equidistant", (coeffs + [0.0] * 4)[:4]
    return "plumb_bob", (coeffs + [0.0] * 5)[:5]


def camera_info_cdr(stamp_ns: int, frame_id: str, intrinsics: Intrinsics) -> bytes:
    """sensor_msgs/msg/CameraInfo of a rectified stream (depth and IR of a D415 are):
    K from fx, fy, cx, cy; R identity; P = [K | 0]; no binning, no ROI."""
    k = intrinsics
    model, d = distortion(k)
    cdr = _Cdr()
    cdr.header(stamp_ns, frame_id)
    cdr.u32(k.height)
    cdr.u32(k.width)
    cdr.string(model)
    cdr.u32(len(d))
    cdr.f64s(d)
    cdr.f64s([k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0])  # K
    cdr.f64s([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])  # R
    cdr.f64s([k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0])  # P
    cdr.u32(0)  # binning_x
    cdr.u32(0)  # binning_y
    for _ in range(4):  # roi: x_offset, y_offset, height, width
        cdr.u32(0)
    cdr.u8(0)  # roi.do_rectify
    return bytes(cdr.buf)


@dataclass(frozen=True)
class Transform:
    """One geometry_msgs/TransformStamped: the pose of `child` in `parent`."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # x, y, z, w


def quaternion(rotation: npt.NDArray[np.float64]) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a 3x3 rotation matrix, w >= 0 (Shepperd's method: stable near 180°)."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    arr = np.array(q) / np.linalg.norm(q)
    if arr[3] < 0:
        arr = -arr
    return (float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3]))


def tf_message_cdr(stamp_ns: int, transforms: list[Transform]) -> bytes:
    """tf2_msgs/msg/TFMessage: every transform with the same stamp."""
    cdr = _Cdr()
    cdr.u32(len(transforms))
    for t in transforms:
        cdr.header(stamp_ns, t.parent)
        cdr.string(t.child)
        cdr.f64s(t.translation)
        cdr.f64s(t.rotation)
    return bytes(cdr.buf)


# --- publishing ------------------------------------------------------------------------------

# rmw_zenoh numbers a context's nodes and entities from one counter; one per session here,
# so two publishers on one session never share an id
_entity_ids: dict[str, itertools.count[int]] = {}
_entity_ids_lock = threading.Lock()


def _next_entity_id(zid: str) -> int:
    with _entity_ids_lock:
        return next(_entity_ids.setdefault(zid, itertools.count()))


class _Topic:
    """One ROS 2 publisher: its Zenoh publisher, token, GID and sequence numbers."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        token_key: str,
        qos: Qos,
    ) -> None:
        self.key = key
        self.token_key = token_key
        self.gid = gid_of(token_key)
        self._seq = 1  # rmw_zenoh's first message is 1
        self._lock = threading.Lock()  # sequence numbers in the order the samples leave
        # rmw_zenoh: drop under congestion unless keep-all; transient local through an
        # advanced publisher with a cache of `depth` samples that late subscribers query
        self._pub: Any
        if qos.durability == TRANSIENT_LOCAL:
            self._pub = zenoh.ext.declare_advanced_publisher(
                session,
                key,
                congestion_control=zenoh.CongestionControl.DROP,
                reliability=zenoh.Reliability.RELIABLE,
                cache=zenoh.ext.CacheConfig(qos.depth),
                # rmw_zenoh's reliable + transient local: 500 ms sporadic heartbeats
                sample_miss_detection=zenoh.ext.MissDetectionConfig(
                    heartbeat=None, sporadic_heartbeat=0.5
                ),
                publisher_detection=True,
            )
        else:
            self._pub = session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.DROP,
                reliability=zenoh.Reliability.RELIABLE
                if qos.reliability == RELIABLE
                else zenoh.Reliability.BEST_EFFORT,
            )
        # the token last: the graph announces a publisher that can already publish
        self._token = session.liveliness().declare_token(token_key)

    def put(self, payload_of: Callable[[], bytes], shm: ShmPayloads | None = None) -> None:
        """Serialise and send, unless nobody subscribes: the CDR of a frame and its put cost
        milliseconds that a rig without ROS 2 consumers should not pay. (An advanced publisher
        always sends: its cache serves late joiners.)"""
        status = getattr(self._pub, "matching_status", None)
        if status is not None and not status.matching:
            return
        payload = payload_of()
        with self._lock:
            seq = self._seq
            self._seq += 1
            data = shm.wrap(payload) if shm is not None else payload
            self._pub.put(data, attachment=attachment(seq, time.time_ns(), self.gid))

    def close(self) -> None:
        for entity in (self._token, self._pub):
            try:
                entity.undeclare()
            except Exception:  # already gone with the session
                log.debug("undeclare failed", exc_info=True)


class Ros2Publisher:
    """One ROS 2 node, `/<rig>/capture_service`, publishing each camera's depth, denoised
    depth, IR and camera info, and the rig's poses on /tf_static.

    `topics` picks which kinds to publish (`TOPICS`; default all, and `depth/denoised`
    only with `denoised`). Camera info goes out with every raw frame, stamped like it, as
    realsense-ros does: image pipelines pair an image with the info of the same stamp.
    """

    def __init__(
        self,
        session: zenoh.Session,
        rig: str,
        cameras: list[CameraInfo],
        domain_id: int = 0,
        denoised: bool = True,
        topics: set[str] | None = None,
        shm: ShmPayloads | None = None,
    ) -> None:
        """`shm`: the service's shared-memory payloads, so local subscribers on this Zenoh
        get frames the way native ones do (rmw_zenoh's older Zenoh gets copies: docs/ros2.md)."""
        self.shm = shm
        if not 0 <= domain_id <= 232:
            raise ValueError(f"ROS_DOMAIN_ID must be in 0..232, not {domain_id}")
        wanted = set(TOPICS if topics is None else topics)
        unknown = wanted - TOPICS
        if unknown:
            raise ValueError(
                f"unknown ROS 2 topic kinds {sorted(unknown)}; choose from {sorted(TOPICS)}"
            )
        if not denoised:
            wanted.discard(TOPIC_DENOISED)
        self.topics = frozenset(wanted)
        self.session = session
        self.domain_id = domain_id
        self.rig = ros_name(rig)
        self.namespace = f"/{self.rig}"
        self._ros_cameras = {c.name: ros_name(c.name) for c in cameras}
        if len(set(self._ros_cameras.values())) != len(self._ros_cameras):
            raise ValueError(
                f"camera names {sorted(self._ros_cameras)} collide as ROS names "
                f"{sorted(self._ros_cameras.values())}"
            )
        self._infos = {c.name: c for c in cameras}
        self._info_body: dict[tuple[str, Intrinsics], bytes] = {}  # info less its header, by frame
        self._lock = threading.Lock()
        self._closed = False
        self.zid = str(session.info.zid())
        self.node_id = _next_entity_id(self.zid)
        self.node_token = node_token(domain_id, self.zid, self.node_id, self.namespace, NODE_NAME)
        self._node_token = session.liveliness().declare_token(self.node_token)
        self._topics: dict[tuple[str, str], _Topic] = {}  # (camera or "", kind)
        try:
            for cam in cameras:
                for kind, ros_type, qos in (
                    (TOPIC_DEPTH, IMAGE, IMAGE_QOS),
                    (TOPIC_DENOISED, IMAGE, IMAGE_QOS),
                    (TOPIC_INFO, CAMERA_INFO, INFO_QOS),
                    (TOPIC_IR, IMAGE, IMAGE_QOS),
                    (TOPIC_COLOR, IMAGE, IMAGE_QOS),
                    (TOPIC_COLOR_INFO, CAMERA_INFO, INFO_QOS),
                ):
                    if kind in (TOPIC_COLOR, TOPIC_COLOR_INFO) and cam.color is None:
                        continue  # only cameras whose RGB camera streams
                    if kind in self.topics:
                        self._declare(cam.name, kind, self.topic(cam.name, kind), ros_type, qos)
            if TOPIC_TF_STATIC in self.topics:
                self._declare("", TOPIC_TF_STATIC, "/tf_static", TF_MESSAGE, TF_STATIC_QOS)
                self._publish_tf_static(time.time_ns())
        except Exception:
            self.close()
            raise

    # --- names -------------------------------------------------------------------------------

    def topic(self, camera: str, kind: str) -> str:
        """The ROS topic of one of a camera's kinds, e.g. /mock/cam0/depth/image_rect_raw."""
        return f"{self.namespace}/{self._ros_cameras[camera]}/{kind}"

    def depth_frame(self, camera: str) -> str:
        return f"{self.rig}_{self._ros_cameras[camera]}_depth_optical_frame"

    def ir_frame(self, camera: str) -> str:
        return f"{self.rig}_{self._ros_cameras[camera]}_infra1_optical_frame"

    def color_frame(self, camera: str) -> str:
        return f"{self.rig}_{self._ros_cameras[camera]}_color_optical_frame"

    @property
    def rig_frame(self) -> str:
        return f"{self.rig}_link"

    def publisher_keys(self) -> dict[str, str]:
        """ROS topic -> Zenoh key of every declared publisher."""
        return {self._topic_name(c, k): t.key for (c, k), t in self._topics.items()}

    def publisher_tokens(self) -> dict[str, str]:
        """ROS topic -> liveliness token of every declared publisher."""
        return {self._topic_name(c, k): t.token_key for (c, k), t in self._topics.items()}

    def gid(self, topic: str) -> bytes:
        """The GID of the publisher of a ROS topic (what its attachments carry)."""
        for (c, k), t in self._topics.items():
            if self._topic_name(c, k) == topic:
                return t.gid
        raise KeyError(topic)

    def _topic_name(self, camera: str, kind: str) -> str:
        return "/tf_static" if kind == TOPIC_TF_STATIC else self.topic(camera, kind)

    def _declare(self, camera: str, kind: str, topic: str, ros_type: RosType, qos: Qos) -> None:
        token = publisher_token(
            self.domain_id,
            self.zid,
            self.node_id,
            _next_entity_id(self.zid),
            self.namespace,
            NODE_NAME,
            topic,
            ros_type,
            qos,
        )
        key = topic_keyexpr(self.domain_id, topic, ros_type)
        self._topics[(camera, kind)] = _Topic(self.session, key, token, qos)

    def _put(self, camera: str, kind: str, payload_of: Any) -> None:
        topic = self._topics.get((camera, kind))
        if topic is not None and not self._closed:
            topic.put(payload_of, self.shm)

    def _known(self, camera: str) -> None:
        if camera not in self._infos:
            raise KeyError(f"camera {camera!r} is not one of {sorted(self._infos)}")

    # --- publishing --------------------------------------------------------------------------

    def publish_frame(self, frame: Frame, t_sync_ns: int) -> None:
        """A raw frame: depth (16UC1), IR (mono8) and the depth's camera info, all stamped
        with the aligned capture time."""
        cam = frame.camera
        self._known(cam)
        depth_id, ir_id = self.depth_frame(cam), self.ir_frame(cam)
        ir_encoding = "rgb8" if frame.ir.ndim == 3 else "mono8"  # the left imager in colour
        self._put(cam, TOPIC_DEPTH, lambda: image_cdr(t_sync_ns, depth_id, frame.depth, "16UC1"))
        self._put(cam, TOPIC_IR, lambda: image_cdr(t_sync_ns, ir_id, frame.ir, ir_encoding))
        self._put(cam, TOPIC_INFO, lambda: self._camera_info(depth_id, frame.intrinsics, t_sync_ns))  # fmt: skip
        color, info = frame.color, self._infos[cam].color
        if color is not None and info is not None:
            # stamped with its own capture time (it is not triggered with depth), in its own
            # optical frame with its own lens; registered to depth, in the depth's
            stamp = t_sync_ns + color.offset_ns
            color_id = depth_id if color.aligned else self.color_frame(cam)
            intrinsics = frame.intrinsics if color.aligned else info.intrinsics
            self._put(cam, TOPIC_COLOR, lambda: image_cdr(stamp, color_id, color.image, "rgb8"))
            self._put(cam, TOPIC_COLOR_INFO, lambda: self._camera_info(color_id, intrinsics, stamp))  # fmt: skip

    def publish_denoised(
        self, camera: str, depth_u16: npt.NDArray[np.uint16], t_sync_ns: int
    ) -> None:
        """The denoised copy of `camera`'s raw frame of `t_sync_ns`, stamped like the raw one."""
        self._known(camera)
        check_z16(depth_u16)
        self._put(
            camera,
            TOPIC_DENOISED,
            lambda: image_cdr(t_sync_ns, self.depth_frame(camera), depth_u16, "16UC1"),
        )

    def publish_info(self, info: CameraInfo, t_sync_ns: int) -> None:
        """A camera's info on its own (on start or when it changed); a new pose in the rig
        goes out on /tf_static too."""
        self._known(info.name)
        with self._lock:
            old = self._infos[info.name]
            self._infos[info.name] = info
            moved = not np.array_equal(old.T_rig_camera, info.T_rig_camera)
        self._put(
            info.name,
            TOPIC_INFO,
            lambda: self._camera_info(self.depth_frame(info.name), info.intrinsics, t_sync_ns),
        )
        if moved:
            self._publish_tf_static(time.time_ns())

    def _camera_info(self, frame_id: str, intrinsics: Intrinsics, t_sync_ns: int) -> bytes:
        # everything after the header is the same for every frame of one stream mode
        body = self._info_body.get((frame_id, intrinsics))
        if body is None:
            full = camera_info_cdr(0, frame_id, intrinsics)
            body = full[len(self._header_bytes(0, frame_id)) :]
            self._info_body[(frame_id, intrinsics)] = body
        return self._header_bytes(t_sync_ns, frame_id) + body

    @staticmethod
    def _header_bytes(stamp_ns: int, frame_id: str) -> bytes:
        cdr = _Cdr()
        cdr.header(stamp_ns, frame_id)
        return bytes(cdr.buf)

    def transforms(self) -> list[Transform]:
        """What /tf_static carries: each camera's depth optical frame in `<rig>_link` (its
        T_rig_camera), and its IR optical frame on it (the depth is the left imager's)."""
        out = []
        with self._lock:
            infos = list(self._infos.values())
        for info in infos:
            pose = np.asarray(info.T_rig_camera, dtype=np.float64)
            t = pose[:3, 3]
            out.append(
                Transform(
                    self.rig_frame,
                    self.depth_frame(info.name),
                    (float(t[0]), float(t[1]), float(t[2])),
                    quaternion(pose[:3, :3]),
                )
            )
            out.append(
                Transform(
                    self.depth_frame(info.name),
                    self.ir_frame(info.name),
                    (0.0, 0.0, 0.0),
                    (0.0, 0.0, 0.0, 1.0),
                )
            )
            if info.color is not None:  # the RGB camera beside the left imager
                T = np.linalg.inv(np.asarray(info.color.T_color_depth, dtype=np.float64))
                t = T[:3, 3]
                out.append(
                    Transform(
                        self.depth_frame(info.name),
                        self.color_frame(info.name),
                        (float(t[0]), float(t[1]), float(t[2])),
                        quaternion(T[:3, :3]),
                    )
                )
        return out

    def _publish_tf_static(self, stamp_ns: int) -> None:
        # one message with every transform, as tf2_ros's static broadcaster sends: the cache
        # keeps only the latest
        transforms = self.transforms()
        self._put("", TOPIC_TF_STATIC, lambda: tf_message_cdr(stamp_ns, transforms))

    def close(self) -> None:
        """Withdraw the tokens (the graph forgets the node), then the publishers."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for topic in reversed(list(self._topics.values())):
            topic.close()
        self._topics.clear()
        try:
            self._node_token.undeclare()
        except Exception:
            log.debug("undeclare failed", exc_info=True)
