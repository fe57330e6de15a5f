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

The package: `names.py` (types, QoS, topics, keys, tokens, GIDs), `cdr.py` (the messages),
`publisher.py` (`Ros2Publisher`). Its public names are importable from here.
"""

from __future__ import annotations

from capture_service.transport.ros2.cdr import (
    CDR_LE,
    CdrWriter,
    Transform,
    camera_info_cdr,
    distortion,
    image_cdr,
    quaternion,
    tf_message_cdr,
)
from capture_service.transport.ros2.names import (
    ADMIN_SPACE,
    BEST_EFFORT,
    CAMERA_INFO,
    IMAGE,
    IMAGE_QOS,
    INFO_QOS,
    KEEP_ALL,
    KEEP_LAST,
    NODE_NAME,
    RELIABLE,
    TF_MESSAGE,
    TF_STATIC_QOS,
    TOPIC_COLOR,
    TOPIC_COLOR_INFO,
    TOPIC_DENOISED,
    TOPIC_DEPTH,
    TOPIC_INFO,
    TOPIC_IR,
    TOPIC_TF_STATIC,
    TOPICS,
    TRANSIENT_LOCAL,
    VOLATILE,
    Qos,
    RosType,
    attachment,
    gid_of,
    mangle,
    node_token,
    publisher_token,
    ros_name,
    topic_keyexpr,
)
from capture_service.transport.ros2.publisher import Ros2Publisher

__all__ = [
    "ADMIN_SPACE", "BEST_EFFORT", "CAMERA_INFO", "CDR_LE", "IMAGE", "IMAGE_QOS", "INFO_QOS",
    "KEEP_ALL", "KEEP_LAST", "NODE_NAME", "RELIABLE", "TF_MESSAGE", "TF_STATIC_QOS",
    "TOPICS", "TOPIC_COLOR", "TOPIC_COLOR_INFO", "TOPIC_DENOISED", "TOPIC_DEPTH", "TOPIC_INFO",
    "TOPIC_IR", "TOPIC_TF_STATIC", "TRANSIENT_LOCAL", "VOLATILE", "CdrWriter", "Qos",
    "Ros2Publisher", "RosType", "Transform", "attachment", "camera_info_cdr", "distortion",
    "gid_of", "image_cdr", "mangle", "node_token", "publisher_token", "quaternion",
    "ros_name", "tf_message_cdr", "topic_keyexpr",
]  # fmt: skip
