"""Garbage on the wire: what the readers do with random bytes, non-JSON and wrong-shape
attachments, every required key missing in turn, wrong types, short, long and huge payloads and
absurd sizes; then a valid message is still read correctly. Finally the whole rig under a flood
of it: the service, a stand-alone worker, `view` and `listen` all go on."""

from __future__ import annotations

import json
import math
import os
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import endpoint, free_port, wait_until

from capture_service.client import CaptureClient, ImageMessage, JsonMessage
from capture_service.config import ViewerConfig
from capture_service.transport.wire import (
    REQUIRED,
    REQUIRED_DENOISED,
    REQUIRED_Z16,
    WireFormatError,
    decode_attachment,
    decode_image,
    encode_image,
)
from capture_service.viewer.rerun_log import RigLogger
from capture_service.viewer.sink import SinkSpec
from capture_service.viewer.subscriber import ZenohRigView

H, W = 6, 8
ODD_VALUES: list[Any] = [
    None, True, False, 0, -1, 1, 2**63, -(2**63), 1e308, -1e-308, math.nan, math.inf, "", "x",
    "1", "z16", [], [1], {}, {"a": 1}, "\u0000", "é" * 50,
]  # fmt: skip


def valid_meta(stream: str = "depth", stage: str = "raw", camera: str = "cam0") -> dict[str, Any]:
    meta: dict[str, Any] = {
        "rig": "mock", "camera": camera, "serial": f"SN-{camera}", "stream": stream,
        "stage": stage, "set": 12, "frame": 34, "t_device_ns": 5, "t_sync_ns": 6, "t_pub_ns": 7,
    }  # fmt: skip
    if stream == "depth":
        meta["depth_scale"] = 0.001
    if stage == "denoised":
        meta |= {"model": "m@0123", "t_denoise_ms": 4.0}
    return meta


def garbage(rng: np.random.Generator, count: int) -> Iterator[tuple[bytes, bytes | None]]:
    """`count` bad (payload, attachment) pairs of every kind, in a seeded random order."""
    image = rng.integers(0, 5000, (H, W), dtype=np.uint16)
    payload, attachment = encode_image(image, valid_meta())
    meta = json.loads(attachment)
    keys = [*REQUIRED, *REQUIRED_Z16]

    def dumped(m: Any) -> bytes:
        return json.dumps(m).encode()

    def pick(options: list[Any]) -> Any:
        return options[int(rng.integers(len(options)))]

    makers = [
        lambda: (os.urandom(int(rng.integers(0, 2000))), None),
        lambda: (payload, os.urandom(int(rng.integers(0, 200)))),
        lambda: (payload, b"not json at all"),
        lambda: (payload, b"[" * 50_000),  # nested deeper than any parser's stack
        lambda: (payload, dumped(pick(ODD_VALUES))),
        lambda: (payload, dumped({k: v for k, v in meta.items() if k != pick(keys)})),
        lambda: (payload, dumped(dict(meta, **{pick(keys): pick(ODD_VALUES)}))),
        lambda: (payload[: int(rng.integers(0, len(payload)))], attachment),
        lambda: (payload + os.urandom(int(rng.integers(1, 64))), attachment),
        lambda: (payload, dumped(dict(meta, width=int(rng.integers(17_000, 2**40)), height=3))),
        lambda: (os.urandom(4 << 20), dumped(dict(meta, width=2048, height=2048))),  # 8 MB needed
        lambda: (payload, dumped(dict(meta, stage="denoised"))),  # no model, no t_denoise_ms
        lambda: (payload, dumped(dict(meta, stream="ir"))),  # a depth format on an IR stream
    ]
    for _ in range(count):
        yield makers[int(rng.integers(len(makers)))]()


def read(payload: bytes, attachment: bytes | None) -> np.ndarray:
    """What every reader of this package does with a sample (`client.decode_sample`)."""
    meta = decode_attachment(attachment)
    return decode_image(payload, meta)


def test_the_wire_readers_raise_nothing_but_wire_format_errors():
    rng = np.random.default_rng(20261216)
    faults: set[str] = set()
    for payload, attachment in garbage(rng, 3000):
        try:
            read(payload, attachment)
        except WireFormatError as exc:
            faults.add(re.sub(r"'[^']*'|\d+", "#", str(exc))[:40])
        # any other exception fails the test here
    assert len(faults) >= 10  # the generator reaches many different checks
    image = rng.integers(0, 5000, (H, W), dtype=np.uint16)
    assert np.array_equal(read(*encode_image(image, valid_meta())), image)


def test_each_required_key_missing_in_turn_is_named():
    for stream, stage, required in (
        ("depth", "raw", {**REQUIRED, **REQUIRED_Z16}),
        ("depth", "denoised", {**REQUIRED, **REQUIRED_Z16, **REQUIRED_DENOISED}),
        ("ir", "raw", REQUIRED),
    ):
        dtype = np.uint16 if stream == "depth" else np.uint8
        _, attachment = encode_image(np.zeros((H, W), dtype), valid_meta(stream, stage))
        meta = json.loads(attachment)
        assert set(meta) == set(required)
        for key in required:
            lacking = json.dumps({k: v for k, v in meta.items() if k != key}).encode()
            with pytest.raises(WireFormatError, match=rf"lacks {key}\b"):
                decode_attachment(lacking)


# --- the viewer ---------------------------------------------------------------------------


def _info(camera: str) -> dict[str, Any]:
    return {
        "name": camera, "serial": f"SN-{camera}", "width": W, "height": H, "fps": 30,
        "depth_scale": 0.001, "intrinsics": {"fx": 5.0, "fy": 5.0, "cx": 3.5, "cy": 2.5},
        "extrinsics": {"T_rig_camera": np.eye(4).ravel().tolist()},
    }  # fmt: skip


def _wrong_shapes(rng: np.random.Generator) -> Iterator[Any]:
    good = {"set": 3, "t_sync_ns": 10, "skew_ns": 0, "frames": {"cam0": {"t_sync_ns": 10}}}
    info, status = _info("cam0"), {"t_ns": 1, "cameras": {"cam0": {"fps": 30}}, "sets": {}}
    for base in (good, info, status):
        yield from ODD_VALUES
        for key in base:
            yield {k: v for k, v in base.items() if k != key}
            for _ in range(3):
                yield dict(base, **{key: ODD_VALUES[int(rng.integers(len(ODD_VALUES)))]})
    yield dict(good, frames={"cam0": 5})
    yield dict(good, frames={"cam9": {"t_sync_ns": 1}})  # not a camera of this rig
    yield dict(info, name="cam9")
    yield dict(info, intrinsics={"fx": 0, "fy": 5, "cx": 1, "cy": 1})
    yield dict(info, extrinsics={"T_rig_camera": [1, 2, 3]})
    yield dict(status, cameras={"cam0": {"latency_ms": 3}})


def test_the_viewer_skips_wrong_shapes_and_still_logs_a_valid_set(tmp_path: Path):
    rng = np.random.default_rng(7)
    logger = RigLogger("mock", SinkSpec("save", str(tmp_path / "v.rrd")), ViewerConfig(), ["cam0"])
    view = ZenohRigView(logger, ["cam0"])
    rejected = 0
    try:
        for data in _wrong_shapes(rng):
            for key in ("capture/mock/frameset", "capture/mock/cam0/info", "capture/mock/status"):
                try:
                    view.handle(JsonMessage(key, data, 0))
                except ValueError:
                    rejected += 1
        # images that pass the wire checks but name a camera the rig does not have
        for stream in ("depth", "ir"):
            dtype = np.uint16 if stream == "depth" else np.uint8
            meta = json.loads(encode_image(np.zeros((H, W), dtype), valid_meta(stream, camera="cam9"))[1])  # fmt: skip
            with pytest.raises(ValueError, match="cam9"):
                view.handle(ImageMessage(f"capture/mock/cam9/{stream}", np.zeros((H, W), dtype), meta, 0))  # fmt: skip
        view.flush(force=True)  # what was taken (odd values, but well-formed) logs cleanly
        # then a valid set of one camera: logged
        view.handle(JsonMessage("capture/mock/cam0/info", _info("cam0"), 0))
        depth = np.full((H, W), 1500, np.uint16)
        ir = np.full((H, W), 90, np.uint8)
        for stream, image in (("depth", depth), ("ir", ir)):
            meta = json.loads(encode_image(image, valid_meta(stream) | {"set": 6})[1])
            view.handle(ImageMessage(f"capture/mock/cam0/{stream}", image, meta, 0))
        frameset = {"set": 6, "t_sync_ns": 6, "skew_ns": 0, "frames": {"cam0": {"t_sync_ns": 6}}}
        view.handle(JsonMessage("capture/mock/frameset", frameset, 0))
        view.flush()
    finally:
        logger.close()
    assert rejected > 100
    status = logger.status()
    assert status["logged"] == 1 and status["errors"] == 0


# --- everything running, under a flood ----------------------------------------------------


def _rate(listen_output: str, key: str) -> list[float]:
    return [float(m) for m in re.findall(rf"^{re.escape(key)}\s+([\d.]+)\s", listen_output, re.M)]


@pytest.mark.slow
def test_a_flood_of_garbage_on_every_key_stops_nothing(service_process, tmp_path: Path):
    port = free_port()
    duration = "22"
    service = service_process("run", "--listen", endpoint(port), "--no-denoise", "--duration", duration)  # fmt: skip
    worker = service_process("denoise", "--connect", endpoint(port), "--duration", duration)
    view = service_process(
        "view", "--connect", endpoint(port), "--rerun", f"save={tmp_path / 'v.rrd'}",
        "--duration", "17", "--timeout", "15",
    )  # fmt: skip
    listen = service_process(
        "listen", "--connect", endpoint(port), "--key", "capture/mock/**", "--duration", "17",
        "--interval", "2",
    )  # fmt: skip
    cams = [f"cam{k}" for k in range(4)]
    keys = [f"capture/mock/{c}/{s}" for c in cams for s in ("depth/raw", "ir", "info", "depth/denoised")]  # fmt: skip
    keys += ["capture/mock/frameset", "capture/mock/status", "capture/mock/@control/status",
             "capture/mock/@control/config", "capture/mock/@control/record/start"]  # fmt: skip
    rng = np.random.default_rng(11)
    with CaptureClient(connect=[endpoint(port)]) as client:
        den = client.subscribe("capture/mock/*/depth/denoised", buffer=64)
        assert wait_until(lambda: den.get(timeout=0) is not None, 40), worker.output[-2000:]
        assert wait_until(lambda: "viewing capture/mock" in view.output, 30), view.output[-2000:]
        # a misbehaving program: a client of the service, so it reaches every subscriber
        with CaptureClient(connect=[endpoint(port)], mode="client") as sender:
            sent = 0
            flood_until = time.monotonic() + 5.0
            bad = garbage(rng, 10**9)
            while time.monotonic() < flood_until:
                payload, attachment = next(bad)
                key = keys[int(rng.integers(len(keys)))]
                if len(payload) > 1 << 20 and rng.random() < 0.9:
                    continue  # a few huge ones, not a network saturated by them
                sender.session.put(key, payload, attachment=attachment)
                if "@control" in key:  # and garbage in queries
                    for _ in sender.session.get(key, payload=payload[:256], timeout=0.2):
                        pass
                sent += 1
        assert sent > 500
        # after the flood: every camera still denoised by the worker
        seen: set[str] = set()

        def all_cameras_denoised() -> bool:
            while (m := den.get(timeout=0)) is not None:
                seen.add(m.meta["camera"])
            # the flood's own well-formed frames (a camera "x") may be among them
            return set(cams) <= seen

        assert wait_until(all_cameras_denoised, 20), (seen, worker.output[-2000:])
        assert client.status(rig="mock")  # the control queryable still answers
    for proc in (service, worker, view, listen):
        assert proc.wait(60) == 0, proc.output[-3000:]
        assert "Traceback" not in proc.output, proc.output[-3000:]
    # raw depth kept flowing through the flood, as a listener measured it. Five processes
    # share these two cores here, so the rate itself sags with the machine's load (the
    # service's own rate is benchmarks/transport.py's matter); a flood that stalled the
    # publisher would leave an interval far below it.
    for cam in cams:
        rates = _rate(listen.output, f"capture/mock/{cam}/depth/raw")
        assert len(rates) >= 5 and min(rates[1:-1]) > 18, (cam, rates)
    assert re.search(r"skipped as malformed: [1-9]", listen.output)
