"""Publishes a rig's streams under the contract's keys, in wire format v1."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from capture_service.frames import CameraInfo, Frame, FrameSet
from capture_service.transport.keys import Keys
from capture_service.transport.shm import ShmPayloads
from capture_service.transport.wire import encode_image

__all__ = [
    "RequestHandler",
    "RigPublisher",
]

log = logging.getLogger(__name__)

RequestHandler = Callable[[bytes], dict[str, Any]]  # a control request's payload -> its reply


def _json(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


class RigPublisher:
    """Declares every publisher and queryable of one rig on a Zenoh session."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        cameras: list[CameraInfo],
        congestion: str = "drop",
        truth: bool = False,
        denoised: bool = False,
        status_provider: Callable[[], dict[str, Any]] | None = None,
        config_provider: Callable[[], dict[str, Any]] | None = None,
        record_control: tuple[RequestHandler, RequestHandler] | None = None,
        shm_pool_bytes: int | None = None,
    ) -> None:
        self.session = session
        self.shm = ShmPayloads(shm_pool_bytes)
        self.keys = keys
        self.truth = truth
        cc = (
            zenoh.CongestionControl.BLOCK if congestion == "block" else zenoh.CongestionControl.DROP
        )
        self._infos: dict[str, dict[str, Any]] = {
            c.name: c.to_json(connected=False) for c in cameras
        }
        self._rig = keys.rig
        self._depth: dict[str, zenoh.Publisher] = {}
        self._ir: dict[str, zenoh.Publisher] = {}
        self._color: dict[str, zenoh.Publisher] = {}
        self._has_color = {c.name: c.color is not None for c in cameras}
        self._truth: dict[str, zenoh.Publisher] = {}
        self._denoised: dict[str, zenoh.Publisher] = {}
        self._info: dict[str, zenoh.Publisher] = {}
        self._camera_tokens: dict[str, Any] = {}  # a camera's liveliness token while it streams
        self._tokens_lock = threading.Lock()
        self._declared: list[Any] = []
        for cam in cameras:
            self._depth[cam.name] = self._publisher(keys.depth(cam.name, "raw"), cc)
            self._ir[cam.name] = self._publisher(keys.ir(cam.name), cc)
            if cam.color is not None:
                self._color[cam.name] = self._publisher(keys.color(cam.name), cc)
            if truth:
                self._truth[cam.name] = self._publisher(keys.depth(cam.name, "truth"), cc)
            if denoised:
                self._denoised[cam.name] = self._publisher(keys.depth(cam.name, "denoised"), cc)
            # never BLOCK here: a put that blocks waits for the slowest subscriber's link, and
            # one subscriber that stops reading would stop the dispatcher, so every stream.
            # Info is also a queryable, status repeats every second: dropping them on a
            # congested link loses nothing for good.
            self._info[cam.name] = self._publisher(keys.info(cam.name), zenoh.CongestionControl.DROP)  # fmt: skip
            self._declared.append(
                session.declare_queryable(keys.info(cam.name), self._answer_info(cam.name))
            )
        self._frameset = self._publisher(keys.frameset, cc)
        self._status = self._publisher(keys.status, zenoh.CongestionControl.DROP)
        if status_provider is not None:
            self._declared.append(
                session.declare_queryable(
                    keys.control("status"), self._answer(keys.control("status"), status_provider)
                )
            )
        if config_provider is not None:
            self._declared.append(
                session.declare_queryable(
                    keys.control("config"), self._answer(keys.control("config"), config_provider)
                )
            )
        if record_control is not None:
            start, stop = record_control
            for name, handler in (("record/start", start), ("record/stop", stop)):
                self._declared.append(
                    session.declare_queryable(
                        keys.control(name), self._answer_request(keys.control(name), handler)
                    )
                )
        self._declared.append(session.liveliness().declare_token(keys.alive))

    def _publisher(self, key: str, cc: zenoh.CongestionControl) -> zenoh.Publisher:
        pub = self.session.declare_publisher(key, congestion_control=cc)
        self._declared.append(pub)
        return pub

    def _answer_info(self, camera: str) -> Callable[[zenoh.Query], None]:
        def reply(query: zenoh.Query) -> None:
            query.reply(self.keys.info(camera), _json(self._infos[camera]))

        return reply

    # Replies go out under the queryable's own key, never the query's: a query for
    # capture/*/@control/status must be answered as capture/<rig>/..., which is what an
    # access-control list lets this rig's host reply on.
    @staticmethod
    def _answer(key: str, provider: Callable[[], dict[str, Any]]) -> Callable[[zenoh.Query], None]:
        def reply(query: zenoh.Query) -> None:
            try:
                query.reply(key, _json(provider()))
            except Exception:  # a failing answer must not take a Zenoh thread down
                log.exception("answering %s failed", query.key_expr)

        return reply

    @staticmethod
    def _answer_request(key: str, handler: RequestHandler) -> Callable[[zenoh.Query], None]:
        """A request's handler runs on its own thread (stopping a recording waits for the
        disk), one at a time; every request gets a JSON reply."""
        lock = threading.Lock()

        def work(query: zenoh.Query, payload: bytes) -> None:
            with lock:
                try:
                    answer = handler(payload)
                except Exception as exc:  # a bug must still answer, and not end the service
                    log.exception("answering %s failed", query.key_expr)
                    answer = {"ok": False, "error": f"internal error: {exc}"}
            try:
                query.reply(key, _json(answer))
            except Exception:
                log.debug("the caller of %s is gone", query.key_expr, exc_info=True)
            finally:
                # the caller's get() ends when the query is finalised: at once, not whenever
                # Python collects this object
                query.drop()

        def reply(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            threading.Thread(target=work, args=(query, payload), name="control", daemon=True).start()  # fmt: skip

        return reply

    # --- publishing ------------------------------------------------------------------------

    def publish_info(self, info: CameraInfo, connected: bool) -> None:
        self._infos[info.name] = info.to_json(connected=connected)
        self._info[info.name].put(_json(self._infos[info.name]))
        # the token follows the camera, so a consumer sees it vanish at once (the info
        # message may be lost or late; a token is withdrawn by the router if we die)
        with self._tokens_lock:
            token = self._camera_tokens.get(info.name)
            if connected and token is None:
                key = self.keys.camera_alive(info.name)
                self._camera_tokens[info.name] = self.session.liveliness().declare_token(key)
            elif not connected and token is not None:
                del self._camera_tokens[info.name]
                token.undeclare()

    def _frame_meta(self, frame: Frame, set_id: int, t_sync_ns: int) -> dict[str, Any]:
        """The attachment keys every copy of a frame shares (raw, IR, truth, denoised)."""
        return {
            "rig": self._rig,
            "camera": frame.camera,
            "serial": frame.serial,
            "set": set_id,
            "frame": frame.frame_number,
            "t_device_ns": frame.t_device_ns,
            "t_sync_ns": t_sync_ns,
            "t_host_ns": frame.t_host_ns,
        }

    def publish_frame(self, frame: Frame, set_id: int, t_sync_ns: int) -> int:
        """Publish one camera's raw depth and IR (and truth). Returns t_pub_ns."""
        base = self._frame_meta(frame, set_id, t_sync_ns)
        t_pub = time.time_ns()
        depth_meta = dict(
            base, stream="depth", stage="raw", depth_scale=frame.depth_scale, t_pub_ns=t_pub
        )
        payload, attachment = encode_image(frame.depth, depth_meta)
        self._depth[frame.camera].put(self.shm.wrap(payload), attachment=attachment)
        payload, attachment = encode_image(
            frame.ir, dict(base, stream="ir", stage="raw", t_pub_ns=time.time_ns())
        )
        self._ir[frame.camera].put(self.shm.wrap(payload), attachment=attachment)
        color = frame.color
        publisher = self._color.get(frame.camera)
        if color is not None and publisher is not None:
            # the RGB camera's own counter and timestamp; the set, and the depth frame it was
            # paired with, of the depth
            meta = dict(
                base, stream="color", stage="raw", frame=color.frame_number,
                t_device_ns=color.t_device_ns, depth_frame=frame.frame_number,
                t_offset_ns=color.offset_ns, aligned=color.aligned,
                t_pub_ns=time.time_ns(),
            )  # fmt: skip
            payload, attachment = encode_image(color.image, meta)
            publisher.put(self.shm.wrap(payload), attachment=attachment)
        if self.truth and frame.truth is not None:
            meta = dict(
                base,
                stream="depth",
                stage="truth",
                depth_scale=frame.depth_scale,
                t_pub_ns=time.time_ns(),
            )
            payload, attachment = encode_image(frame.truth, meta)
            self._truth[frame.camera].put(self.shm.wrap(payload), attachment=attachment)
        return t_pub

    def publish_denoised(
        self, frame: Frame, depth: Any, set_id: int, t_sync_ns: int, model: str, t_denoise_ms: float
    ) -> None:
        """The denoised copy of a raw frame: same set, frame and t_sync_ns, plus the model."""
        meta = dict(
            self._frame_meta(frame, set_id, t_sync_ns),
            stream="depth",
            stage="denoised",
            depth_scale=frame.depth_scale,
            model=model,
            t_denoise_ms=round(t_denoise_ms, 3),
            t_pub_ns=time.time_ns(),
        )
        payload, attachment = encode_image(depth, meta)
        self._denoised[frame.camera].put(self.shm.wrap(payload), attachment=attachment)

    def publish_frameset(self, fs: FrameSet) -> None:
        self._frameset.put(
            _json(
                {
                    "v": 1,
                    "rig": self._rig,
                    "set": fs.set_id,
                    "t_sync_ns": fs.t_sync_ns,
                    "skew_ns": fs.skew_ns,
                    "complete": fs.complete,
                    "missing": fs.missing,
                    "frames": {
                        name: self._frameset_entry(name, f) for name, f in fs.frames.items()
                    },
                }
            )
        )

    def _frameset_entry(self, name: str, f: Frame) -> dict[str, Any]:
        entry: dict[str, Any] = {
            "frame": f.frame_number,
            "t_device_ns": f.t_device_ns,
            "t_sync_ns": f.t_global_ns,
        }
        if self._has_color.get(name):
            # the RGB camera's frame in this set, or None: honest about the pairing
            c = f.color
            entry["color"] = (
                None
                if c is None
                else {
                    "frame": c.frame_number,
                    "t_device_ns": c.t_device_ns,
                    "offset_ns": c.offset_ns,
                }
            )
        return entry

    def publish_status(self, status: dict[str, Any]) -> None:
        self._status.put(_json(status))

    def close(self) -> None:
        with self._tokens_lock:
            tokens, self._camera_tokens = list(self._camera_tokens.values()), {}
        for token in tokens:
            try:
                token.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # already gone with the session
                log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
