"""`Ros2Publisher`: the rig's ROS 2 topics on the service's Zenoh session, with the node's
and every publisher's liveliness tokens."""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
import zenoh
import zenoh.ext

from capture_service.frames import CameraInfo, Frame, Intrinsics, check_z16
from capture_service.transport.ros2.cdr import (
    CdrWriter,
    Transform,
    camera_info_cdr,
    image_cdr,
    quaternion,
    tf_message_cdr,
)
from capture_service.transport.ros2.names import (
    CAMERA_INFO,
    IMAGE,
    IMAGE_QOS,
    INFO_QOS,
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
    Qos,
    RosType,
    attachment,
    gid_of,
    node_token,
    publisher_token,
    ros_name,
    topic_keyexpr,
)
from capture_service.transport.shm import ShmPayloads

__all__ = [
    "Ros2Publisher",
]

log = logging.getLogger(__name__)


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
        cdr = CdrWriter()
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
