"""A stand-alone denoise worker: subscribes to a running service's raw depth over Zenoh and
publishes the denoised topics, so denoising can run on another (GPU) host.

Per camera only the newest raw frame waits; an older one still waiting is skipped (counted),
so a slow worker never builds a backlog.

A worker joins the service (or the lab's router) in client mode, and a client cannot open its
session before that is up: `open_when_reachable` retries, and gives up after a bounded wait,
because Zenoh reports a router that refuses the worker's credentials exactly like one that is
not up yet.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from typing import Any

import zenoh

from capture_service.denoise.runtime import Denoiser
from capture_service.errors import ConfigError
from capture_service.queues import NewestWins
from capture_service.transport.keys import denoiser_alive
from capture_service.transport.session import (
    ABSENT_OR_REFUSED,
    UnreachableError,
    endpoints,
    init_zenoh_logging,
    open_session,
)
from capture_service.transport.shm import ShmPayloads
from capture_service.transport.wire import (
    Rejections,
    WireFormatError,
    decode_attachment,
    decode_image,
    encode_image,
)

__all__ = ["CONNECT_WAIT_S", "DenoiseWorker", "open_when_reachable", "stop_with_parent"]

log = logging.getLogger(__name__)

# how long `capture-service denoise` keeps trying to reach its service or router by default
# (`--wait S`; `--wait` alone: for ever)
CONNECT_WAIT_S = 30.0
# Zenoh logs each refused handshake as an error, every retry again; the worker says it once
# in its own words (RUST_LOG=warn shows Zenoh's lines)
_RETRY_LOG_FILTER = "error,zenoh_transport::unicast::establishment::open=off"


def stop_with_parent(pid: int, stopped: threading.Event) -> None:
    """Set `stopped` once the process `pid` is no longer this one's parent: a worker the
    service supervises must not outlive it (even a `kill -9` of it)."""

    def watch() -> None:
        while not stopped.wait(1.0):
            if os.getppid() != pid:
                log.info("the service (pid %d) is gone; stopping", pid)
                stopped.set()

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def open_when_reachable(
    conf: zenoh.Config,
    stopped: threading.Event,
    deadline: float | None = None,
    give_up_after_s: float | None = CONNECT_WAIT_S,
    retry_s: float = 1.0,
) -> zenoh.Session | None:
    """A client session, opened once its service or router answers: says once that it
    waits, retries every `retry_s`. After `give_up_after_s` of refusals (None: never) it
    raises one ConfigError naming the endpoints, as a refused identity looks the same as a
    router that is not up. None when `stopped` is set or `deadline` (monotonic) passes first.
    """
    init_zenoh_logging(_RETRY_LOG_FILTER)
    started = time.monotonic()
    waiting = False
    while True:
        try:
            return open_session(conf)
        except UnreachableError as exc:
            if give_up_after_s is not None and time.monotonic() - started >= give_up_after_s:
                raise ConfigError(
                    f"Unable to connect to {exc.where} (tried for {give_up_after_s:g} s): "
                    f"{ABSENT_OR_REFUSED}; `--wait` keeps trying"
                ) from None
            if not waiting:
                bound = "" if give_up_after_s is None else f" for up to {give_up_after_s:g} s"
                where = ", ".join(endpoints(conf, "connect")) or exc.where
                log.info("waiting for a capture service or router at %s%s ...", where, bound)
                waiting = True
        if stopped.wait(retry_s) or (deadline is not None and time.monotonic() >= deadline):
            return None


class DenoiseWorker:
    def __init__(self, session: zenoh.Session, denoiser: Denoiser, prefix: str = "capture", rig: str = "*", *, shm_pool_bytes: int | None) -> None:  # fmt: skip
        """`shm_pool_bytes`: the shared-memory pool for its output, None for none. The
        service's size (`transport.session.shm_pool_bytes`): at 4 x 30 fps a smaller one is
        taken by a reader that queues frames for a fraction of a second, and from then on
        every frame goes as a copy."""
        self.session = session
        self.shm = ShmPayloads(shm_pool_bytes)
        self.denoiser = denoiser
        self.prefix = prefix
        self._newest: NewestWins[str, zenoh.Sample] = NewestWins()  # by raw key
        self._publishers: dict[str, zenoh.Publisher] = {}
        self.done = 0
        self.rejections = Rejections(log, "the denoise worker")
        self._sub = session.declare_subscriber(f"{prefix}/{rig}/*/depth/raw", self._on_sample)
        # consumers (and the service's status) can tell that a worker is there
        self.worker_id = str(session.zid())
        self._token = session.liveliness().declare_token(denoiser_alive(prefix, self.worker_id))
        self._thread = threading.Thread(target=self._run, name="denoise-worker", daemon=True)
        self._thread.start()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._newest.offer(str(sample.key_expr), sample)

    def _run(self) -> None:
        while (taken := self._newest.wait_take()) is not None:
            key, sample = taken
            try:
                self._denoise(key, sample)
            except WireFormatError as exc:
                self.rejections.add(key, exc)
            except Exception as exc:  # a message must never end the worker's thread
                self.rejections.add(key, f"cannot be denoised: {type(exc).__name__}: {exc}")

    def _denoise(self, key: str, sample: zenoh.Sample) -> None:
        if sample.attachment is None:
            raise WireFormatError("no attachment")
        meta = decode_attachment(sample.attachment.to_bytes())
        if meta["stream"] != "depth" or meta["stage"] != "raw":
            raise WireFormatError(f"a {meta['stage']} {meta['stream']} image on a raw depth key")
        depth = decode_image(sample.payload.to_bytes(), meta)
        t0 = time.perf_counter()
        denoised = self.denoiser.denoise(depth, float(meta["depth_scale"]), str(meta["camera"]))
        t_ms = 1000 * (time.perf_counter() - t0)
        out_key = key[: -len("/raw")] + "/denoised"
        pub = self._publishers.get(out_key)
        if pub is None:
            pub = self._publishers[out_key] = self.session.declare_publisher(out_key)
        out_meta = {k: v for k, v in meta.items() if k not in ("v", "format", "width", "height")}
        out_meta.update(
            stage="denoised",
            model=self.denoiser.model_id,
            t_denoise_ms=round(t_ms, 3),
            t_pub_ns=time.time_ns(),
        )
        payload, attachment = encode_image(denoised, out_meta)
        pub.put(self.shm.wrap(payload), attachment=attachment)
        self.done += 1

    def stats(self) -> dict[str, Any]:
        return {
            "received": self._newest.offered,
            "done": self.done,
            "skipped": self._newest.skipped,
            "rejected": self.rejections.total,
        }

    def close(self) -> None:
        self._newest.close()
        self._thread.join(10)
        self._sub.undeclare()
        self._token.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        log.info("denoise worker stopped: %s", json.dumps(self.stats()))
