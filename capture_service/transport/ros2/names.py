"""rmw_zenoh's vocabulary: ROS types with their hashes, QoS, the topic names of a camera, key
expressions, liveliness tokens, publisher GIDs and the attachment of every message."""

from __future__ import annotations

import logging
import re
import struct
from dataclasses import dataclass

import xxhash

__all__ = [
    "ADMIN_SPACE",
    "BEST_EFFORT",
    "CAMERA_INFO",
    "IMAGE",
    "IMAGE_QOS",
    "INFO_QOS",
    "KEEP_ALL",
    "KEEP_LAST",
    "NODE_NAME",
    "RELIABLE",
    "TF_MESSAGE",
    "TF_STATIC_QOS",
    "TOPICS",
    "TOPIC_COLOR",
    "TOPIC_COLOR_INFO",
    "TOPIC_DENOISED",
    "TOPIC_DEPTH",
    "TOPIC_INFO",
    "TOPIC_IR",
    "TOPIC_TF_STATIC",
    "TRANSIENT_LOCAL",
    "VOLATILE",
    "Qos",
    "RosType",
    "attachment",
    "gid_of",
    "mangle",
    "node_token",
    "publisher_token",
    "ros_name",
    "topic_keyexpr",
]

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


# names, keys and tokens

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
