"""Client library for downstream programs: subscribe to a running service, get numpy arrays.

    from capture_service.client import CaptureClient

    with CaptureClient(connect=["tcp/127.0.0.1:7447"]) as client:
        with client.subscribe("capture/mock/*/depth/raw") as stream:
            msg = stream.get(timeout=1.0)
            depth_m = msg.depth_m          # (H, W) float32 metres
            print(msg.meta["camera"], msg.meta["set"], msg.latency_ms)

Each subscription keeps a small ring buffer: a consumer slower than the stream loses the oldest
messages (counted in `stream.dropped`) and never slows the service or other consumers down.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import zenoh

from capture_service.config import ZenohConfig
from capture_service.health import ServiceStatus
from capture_service.queues import DropOldest
from capture_service.transport.keys import DEFAULT_PREFIX
from capture_service.transport.session import build_config, client_settings, open_session
from capture_service.transport.wire import (
    ImageMessage,
    Rejections,
    WireFormatError,
    decode_attachment,
    decode_image,
)

__all__ = ["CaptureClient", "ImageMessage", "JsonMessage", "Message", "Stream", "WireFormatError"]

log = logging.getLogger(__name__)


class JsonMessage:
    def __init__(self, key: str, data: Any, t_recv_ns: int) -> None:
        self.key, self.data, self.t_recv_ns = key, data, t_recv_ns

    def __repr__(self) -> str:
        return f"JsonMessage({self.key!r})"


Message = ImageMessage | JsonMessage


class Stream:
    """Messages of one subscription, newest last, at most `buffer` kept.

    A message that does not decode (not the wire format, a key of the contract missing or
    out of range, a payload of the wrong length, neither image nor JSON) is skipped: counted
    in `rejected` and `rejections` (by key), and the first of each kind logged once.
    """

    def __init__(self, session: zenoh.Session, key: str, buffer: int) -> None:
        self.key = key
        self.dropped = 0  # messages pushed out of the ring by newer ones
        self.received = 0
        self._rejections = Rejections(log, f"subscription {key}")
        self._ring: DropOldest[zenoh.Sample] = DropOldest(buffer)
        self._cond = threading.Condition()
        self._closed = False
        self._sub = session.declare_subscriber(key, self._on_sample)

    @property
    def rejected(self) -> int:
        """Messages skipped because they did not decode."""
        return self._rejections.total

    @property
    def rejections(self) -> dict[str, int]:
        """Skipped messages by key."""
        return self._rejections.snapshot()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # runs on a Zenoh thread: keep it short, never block
        with self._cond:
            if self._ring.push(sample):
                self.dropped += 1
            self.received += 1
            self._cond.notify()

    def _decode(self, sample: zenoh.Sample) -> Message | None:
        try:
            return decode_sample(sample)
        except WireFormatError as exc:
            self._rejections.add(str(sample.key_expr), exc)
            return None

    def get(self, timeout: float | None = None) -> Message | None:
        """The oldest buffered message that decodes, waiting up to `timeout` s; None if none
        came (messages that do not decode are skipped and counted, see `rejected`)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._cond:
                while not self._ring:
                    if self._closed:
                        return None
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        return None
                    self._cond.wait(left)
                sample = self._ring.pop()
            assert sample is not None
            msg = self._decode(sample)
            if msg is not None:
                return msg

    def latest(self) -> Message | None:
        """The newest buffered message that decodes (dropping older ones), or None."""
        with self._cond:
            samples = self._ring.drain()
        while samples:
            msg = self._decode(samples.pop())
            if msg is not None:
                with self._cond:
                    self.dropped += len(samples)
                return msg
        return None

    def __iter__(self) -> Iterator[Message]:
        while not self._closed:
            msg = self.get(timeout=0.2)
            if msg is not None:
                yield msg

    def close(self) -> None:
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        self._sub.undeclare()

    def __enter__(self) -> Stream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def decode_sample(sample: zenoh.Sample) -> Message:
    """An image (wire format v1, every contract key checked) or a JSON message; raises
    `WireFormatError` for anything else."""
    t_recv = time.time_ns()
    key = str(sample.key_expr)
    attachment = sample.attachment
    if attachment is None:
        try:
            return JsonMessage(key, json.loads(sample.payload.to_bytes()), t_recv)
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            raise WireFormatError(f"neither an image nor JSON ({exc})") from None
    meta = decode_attachment(attachment.to_bytes())
    return ImageMessage(key, decode_image(sample.payload.to_bytes(), meta), meta, t_recv)


class CaptureClient:
    """A Zenoh session to a capture service, with the service's defaults."""

    def __init__(
        self,
        connect: Sequence[str] | None = None,
        listen: Sequence[str] | None = None,
        zenoh_config: str | Path | None = None,
        mode: str = "peer",
        settings: ZenohConfig | None = None,
        prefix: str = DEFAULT_PREFIX,
    ) -> None:
        settings = settings or client_settings(connect=connect, listen=listen, mode=mode)
        conf = build_config(
            settings,
            listen=list(listen) if listen is not None else None,
            connect=list(connect) if connect is not None else None,
            config_file=Path(zenoh_config) if zenoh_config else None,
        )
        self.prefix = prefix
        self.session = open_session(conf)
        self._streams: list[Stream] = []

    def subscribe(self, key: str | None = None, buffer: int = 8) -> Stream:
        """Subscribe to a key expression (default: everything of every rig), keeping at
        most `buffer` (>= 1) messages for a slow reader."""
        if buffer < 1:
            raise ValueError(f"buffer must be at least 1 (got {buffer}): it is how many messages wait for a slow reader")  # fmt: skip
        stream = Stream(self.session, key or f"{self.prefix}/**", buffer)
        self._streams.append(stream)
        return stream

    def query(self, key: str, timeout: float = 2.0) -> list[Any]:
        """JSON answers of the queryables matching `key` (camera info, control)."""
        answers = []
        for reply in self.session.get(key, timeout=timeout):
            if reply.ok is not None:
                answers.append(json.loads(reply.ok.payload.to_bytes()))
        return answers

    def camera_info(self, rig: str, camera: str, timeout: float = 2.0) -> dict[str, Any] | None:
        answers = self.query(f"{self.prefix}/{rig}/{camera}/info", timeout)
        return answers[0] if answers else None

    def status(self, rig: str = "*", timeout: float = 2.0) -> list[dict[str, Any]]:
        """The status JSON of every rig that answers (`docs/wire-format.md`, "Status")."""
        return self.query(f"{self.prefix}/{rig}/@control/status", timeout)

    def health(self, rig: str = "*", timeout: float = 2.0) -> list[ServiceStatus]:
        """`status()` typed: one `ServiceStatus` per rig that answers; an answer that is not
        a status (a service of another major version) is logged and left out."""
        out = []
        for answer in self.status(rig, timeout):
            try:
                out.append(ServiceStatus.from_wire(answer))
            except ValueError as exc:
                name = answer.get("rig") if isinstance(answer, dict) else None
                log.warning("a status answer of rig %r is not one: %s", name, str(exc).splitlines()[0])  # fmt: skip
        return out

    def alive(self, key: str, timeout: float = 2.0) -> list[str]:
        """The liveliness tokens matching `key` that exist now."""
        return sorted(
            str(reply.ok.key_expr)
            for reply in self.session.liveliness().get(key, timeout=timeout)
            if reply.ok is not None
        )

    def cameras_alive(self, rig: str = "*", timeout: float = 2.0) -> list[tuple[str, str]]:
        """(rig, camera) of every camera streaming now, from their liveliness tokens."""
        out = []
        for key in self.alive(f"{self.prefix}/{rig}/*/@alive", timeout):
            parts = key.split("/")
            out.append((parts[-3], parts[-2]))
        return out

    def denoise_workers(self, timeout: float = 2.0) -> list[str]:
        """The Zenoh ids of the stand-alone denoise workers running now."""
        return [key.rsplit("/", 1)[-1] for key in self.alive(f"{self.prefix}/@denoise/*", timeout)]

    def watch_alive(self, key: str, callback: Callable[[str, bool], None]) -> Any:
        """Call `callback(token_key, alive)` whenever a token matching `key` appears (True)
        or vanishes (False), starting with those that exist now. The returned subscriber
        stops it with `.undeclare()` (the session's close stops it too). Cameras:
        `<prefix>/<rig>/*/@alive`; rigs: `<prefix>/*/@alive`; denoise workers:
        `<prefix>/@denoise/*`. The callback runs on a Zenoh thread: keep it short."""

        def on_sample(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        return self.session.liveliness().declare_subscriber(key, on_sample, history=True)

    def start_recording(
        self,
        rig: str,
        path: str,
        duration_s: float | None = None,
        every: int | None = None,
        max_gb: float | None = None,
        timeout: float = 10.0,
    ) -> dict[str, Any]:
        """Ask rig's service to record into `path` (inside its `recorder.allowed_roots`).
        The reply: `ok`, and `folder` and `recorder` (its status), or `error` when refused;
        `{"ok": False, "error": ...}` when no service answers."""
        request = {"path": path, "duration_s": duration_s, "every": every, "max_gb": max_gb}
        payload = json.dumps({k: v for k, v in request.items() if v is not None}).encode()
        return self._request(f"{self.prefix}/{rig}/@control/record/start", payload, timeout)

    def stop_recording(self, rig: str, timeout: float = 30.0) -> dict[str, Any]:
        """Ask rig's service to stop recording (it writes what is queued first)."""
        return self._request(f"{self.prefix}/{rig}/@control/record/stop", b"", timeout)

    def _request(self, key: str, payload: bytes, timeout: float) -> dict[str, Any]:
        answers = []
        for reply in self.session.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                try:
                    answers.append(json.loads(reply.ok.payload.to_bytes()))
                except ValueError:
                    continue
        if not answers:
            return {"ok": False, "error": f"no service answered on {key} within {timeout:g} s"}
        if len(answers) > 1:
            return {"ok": False, "error": f"{len(answers)} services answered on {key}; name the rig"}  # fmt: skip
        answer = answers[0]
        return answer if isinstance(answer, dict) else {"ok": False, "error": "a malformed reply"}

    def close(self) -> None:
        for stream in self._streams:
            stream.close()
        self._streams.clear()
        if not self.session.is_closed():
            self.session.close()

    def __enter__(self) -> CaptureClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
