"""The stand-alone denoise worker with the shipped model (no torch needed): its output reaches
subscribers that connect to the service alone, it waits for a service that is not up yet (for
a bounded time, or for ever with --wait), and nothing on the wire stops it."""

from __future__ import annotations

import json
import os
import re
import time

import numpy as np
import pytest
import zenoh
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient
from capture_service.denoise import SHIPPED_MODEL

pytestmark = pytest.mark.slow


class Denoised:
    """Raw and denoised depth as a subscriber connected to the service alone receives them."""

    def __init__(self, client: CaptureClient) -> None:
        self.raw = client.subscribe("capture/mock/*/depth/raw", buffer=256)
        self.den = client.subscribe("capture/mock/*/depth/denoised", buffer=64)
        self.raw_meta: dict[tuple[str, int], dict] = {}
        self.raw_zero: dict[tuple[str, int], np.ndarray] = {}
        self.den_meta: list[dict] = []
        self.zero_matches: list[bool] = []

    def drain(self) -> None:
        while (m := self.raw.get(timeout=0)) is not None:
            key = (m.meta["camera"], m.meta["frame"])
            self.raw_meta[key] = m.meta
            self.raw_zero[key] = m.image == 0
            if len(self.raw_zero) > 400:
                self.raw_zero.pop(next(iter(self.raw_zero)))
        while (m := self.den.get(timeout=0)) is not None:
            self.den_meta.append(m.meta)
            key = (m.meta["camera"], m.meta["frame"])
            if key in self.raw_zero:
                self.zero_matches.append(bool(np.array_equal(m.image == 0, self.raw_zero[key])))

    def enough(self, frames: int = 8, cameras: int = 4) -> bool:
        self.drain()
        cams = {m["camera"] for m in self.den_meta}
        return len(self.den_meta) >= frames and len(cams) >= cameras and len(self.zero_matches) >= 2


def _plain_peer(port: int) -> zenoh.Session:
    """A downstream program in plain Zenoh, default (peer) mode, joined to one endpoint."""
    conf = zenoh.Config()
    conf.insert_json5("connect/endpoints", json.dumps([endpoint(port)]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


@pytest.mark.parametrize("engine", ["onnxruntime", "openvino"])
def test_the_workers_output_reaches_subscribers_of_the_service_endpoint(service_process, engine):
    port = free_port()
    service = service_process(
        "run", "--duration", "40", "--listen", endpoint(port), "--no-denoise"
    )  # the worker's output alone
    worker = service_process(
        "denoise", "--engine", engine, "--connect", endpoint(port), "--duration", "40"
    )
    plain_count = 0
    in_shm: dict[str, list[bool]] = {"raw": [], "denoised": []}

    def count(sample: zenoh.Sample) -> None:
        nonlocal plain_count
        stage = str(sample.key_expr).rsplit("/", 1)[-1]
        in_shm[stage].append(sample.payload.as_shm() is not None)
        plain_count += stage == "denoised"

    with CaptureClient(connect=[endpoint(port)]) as client:
        seen = Denoised(client)
        peer = _plain_peer(port)
        try:
            sub = peer.declare_subscriber("capture/mock/*/depth/*", count)
            assert wait_until(seen.enough, 40, interval=0.02), worker.output[-2000:]
            assert wait_until(lambda: plain_count >= 4, 10), "a plain Zenoh peer got nothing"
            sub.undeclare()
        finally:
            peer.close()
        # the worker's liveliness token: there while it runs, gone when it stops
        assert len(client.denoise_workers()) == 1
        worker.stop()
        assert wait_until(lambda: not client.denoise_workers(timeout=0.5), 10)
    worker.stop()
    service.stop()
    # both ends local: Zenoh hands the frames over in shared memory, the worker's too (it
    # published as a client of the service, which forwarded them)
    assert sum(in_shm["raw"]) > 0.9 * len(in_shm["raw"]) and sum(in_shm["denoised"]) >= 2
    assert worker.proc.returncode == 0 and "denoise worker stopped" in worker.output
    ran_on = "on OpenVINO CPU (fp32)" if engine == "openvino" else "on CPUExecutionProvider"
    assert ran_on in worker.output
    matched = [m for m in seen.den_meta if (m["camera"], m["frame"]) in seen.raw_meta]
    assert matched
    assert all(seen.zero_matches)  # zero exactly where the raw frame is zero
    for m in matched:
        twin = seen.raw_meta[(m["camera"], m["frame"])]
        assert (m["set"], m["t_sync_ns"]) == (twin["set"], twin["t_sync_ns"])
        assert m["stage"] == "denoised" and m["model"].startswith(f"{SHIPPED_MODEL.stem}@")
        assert m["t_denoise_ms"] > 0


def test_a_worker_started_first_waits_for_the_service(service_process):
    port = free_port()
    worker = service_process("denoise", "--connect", endpoint(port), "--duration", "40")
    assert wait_until(lambda: "waiting for a capture service" in worker.output, 30)
    assert worker.proc.poll() is None
    service = service_process("run", "--duration", "40", "--listen", endpoint(port), "--no-denoise")
    with CaptureClient(connect=[endpoint(port)]) as client:
        seen = Denoised(client)
        assert wait_until(lambda: seen.enough(4, 1), 40, interval=0.02), worker.output[-2000:]
    worker.stop()
    service.stop()
    assert worker.proc.returncode == 0
    assert worker.output.count("waiting for a capture service") == 1
    assert "Traceback" not in worker.output


def test_a_worker_gives_up_where_nothing_answers_unless_told_to_wait(service_process):
    """Zenoh cannot tell a refused identity from a router that is not up: the worker stops
    after `--wait S` seconds of trying (CONNECT_WAIT_S by default) with one line naming the
    endpoint (exit 2); `--wait` alone keeps trying."""
    ep = endpoint(free_port())  # nothing listens there
    bound = 4.0  # the default's 30 s works the same way, only slower to watch
    bounded = service_process("denoise", "--connect", ep, "--wait", f"{bound:g}")
    forever = service_process("denoise", "--connect", ep, "--wait")
    assert wait_until(lambda: "waiting for a capture service" in bounded.output, 60), bounded.output
    began = time.monotonic()  # the first attempt failed (loading the model came before)
    assert bounded.wait(bound + 30) == 2, bounded.output
    waited = time.monotonic() - began
    # it gave up after the bound, not before, and not much after it (a loaded machine)
    assert bound - 2 <= waited <= bound + 15, waited
    out = bounded.output
    errors = [line for line in out.splitlines() if "error" in line.lower()]
    assert errors == [
        f"capture-service: error: Unable to connect to {ep} (tried for {bound:g} s): "
        "nothing answers there, or it refused this identity; check that the router runs, and "
        "the certificate, user and password in the Zenoh config (docs/security.md); `--wait` "
        "keeps trying"
    ], out
    assert "Traceback" not in out and out.count("waiting for a capture service") == 1
    # --wait: still trying well after the bound, saying so once, no error
    time.sleep(2)
    assert forever.proc.poll() is None, forever.output
    assert forever.output.count("waiting for a capture service") == 1
    assert "Unable to connect" not in forever.output
    forever.stop()  # SIGINT while it waits: a clean stop
    assert forever.proc.returncode == 0, forever.output


def test_wait_takes_seconds_or_nothing(service_process):
    ep = endpoint(free_port())
    short = service_process("denoise", "--connect", ep, "--wait", "1")
    assert short.wait(90) == 2
    assert re.search(rf"Unable to connect to {re.escape(ep)} \(tried for 1 s\)", short.output)
    negative = service_process("denoise", "--connect", ep, "--wait=-1")
    assert negative.wait(60) == 2
    assert "--wait -1: give the seconds to keep trying (0 or more)" in negative.output
    assert "Traceback" not in short.output + negative.output


def test_garbage_on_the_raw_keys_does_not_stop_the_worker(service_process):
    port = free_port()
    service = service_process("run", "--duration", "60", "--listen", endpoint(port), "--no-denoise")
    worker = service_process("denoise", "--connect", endpoint(port), "--duration", "60")
    with CaptureClient(connect=[endpoint(port)]) as client:
        seen = Denoised(client)
        assert wait_until(lambda: seen.enough(4, 1), 40, interval=0.02), worker.output[-2000:]
        meta = dict(next(iter(seen.raw_meta.values())))
        bad = [
            (os.urandom(64), None),
            (os.urandom(64), os.urandom(32)),
            (b"\x00" * 10, json.dumps(dict(meta, depth_scale=None)).encode()),
            (
                b"\x00" * 10,
                json.dumps({k: v for k, v in meta.items() if k != "t_sync_ns"}).encode(),
            ),
            (b"\x00" * 7, json.dumps(meta).encode()),  # too short for width x height
            (b"\x00" * 8, json.dumps(dict(meta, width=2, height=2, stream="ir")).encode()),
            (b"\x00" * 8, json.dumps(dict(meta, width=10**9)).encode()),
            (b"[" * 100_000, None),
        ]
        # as a misbehaving program would send it: a client of the service, routed to the worker
        with CaptureClient(connect=[endpoint(port)], mode="client") as sender:
            # until the routes are known: garbage reaches this test's own subscription too
            probe = lambda: sender.session.put("capture/mock/cam0/depth/raw", b"?")  # noqa: E731
            assert wait_until(lambda: (probe(), seen.drain(), seen.raw.rejected)[2] > 0, 10)
            # on keys of their own: on a camera's key the next frame would replace a message
            # before the worker took it (newest wins), and it would never be decoded
            for k in range(200):
                payload, attachment = bad[k % len(bad)]
                key = f"capture/mock/fuzz{k}/depth/raw"
                # blocking: a burst must not be thinned by Zenoh's drop-when-congested default
                sender.session.put(
                    key, payload, attachment=attachment,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )  # fmt: skip
        before = len(seen.den_meta)
        assert wait_until(lambda: seen.enough(before + 8, 4), 40, interval=0.02), worker.output[-2000:]  # fmt: skip
    worker.stop()
    service.stop()
    assert worker.proc.returncode == 0
    out = worker.output
    assert "Traceback" not in out
    stats = json.loads(out.split("denoise worker stopped: ", 1)[1].splitlines()[0])
    assert stats["rejected"] >= 150 and stats["done"] > 0
    # one line per kind of fault, not one per message
    assert out.count("skipped a message") <= len(bad)
