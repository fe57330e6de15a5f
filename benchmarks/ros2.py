"""ROS 2 serialisation benchmark: what a sensor_msgs/Image costs to build, per frame.

Per size (1280x720, 640x360), interleaved in rounds in one process: the hand-written CDR
writer the ROS 2 publisher uses (`ros2.image_cdr`, 16UC1 depth), rosbags' `serialize_cdr`
of the same message (the alternative; byte-identical, checked here), the wire-format v1
encode of the same depth (`wire.encode_image`, what every native frame costs), a
CameraInfo; then whole frames put on a session with no subscriber: `Ros2Publisher.
publish_frame` (depth + IR + camera info) against the native `RigPublisher.publish_frame`
(depth + IR, wire format v1). Medians of every call, and the ROS 2 / native ratios.

    python benchmarks/ros2.py --out benchmarks/results/ros2.json
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import write_report

from capture_service.config import ZenohConfig
from capture_service.frames import CameraInfo, Frame, Intrinsics
from capture_service.transport import ros2
from capture_service.transport.keys import Keys
from capture_service.transport.publisher import RigPublisher
from capture_service.transport.session import build_config, open_session
from capture_service.transport.wire import encode_image

SIZES = [(1280, 720), (640, 360)]
FRAME_ID = "mock_cam0_depth_optical_frame"
STAMP = 1_700_000_000_123_456_789


def rosbags_image(width: int, height: int) -> Callable[[np.ndarray], bytearray] | None:
    """rosbags' serialisation of the same Image, or None without rosbags: the bytearray
    under the memoryview it returns, which Zenoh takes as a payload without another copy."""
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        return None
    ts = get_typestore(Stores.ROS2_JAZZY)
    image, header = ts.types["sensor_msgs/msg/Image"], ts.types["std_msgs/msg/Header"]
    stamp = ts.types["builtin_interfaces/msg/Time"](*divmod(STAMP, 10**9))

    def serialise(depth: np.ndarray) -> bytearray:
        msg = image(
            header=header(stamp=stamp, frame_id=FRAME_ID), height=height, width=width,
            encoding="16UC1", is_bigendian=0, step=2 * width,
            data=depth.reshape(-1).view(np.uint8),
        )  # fmt: skip
        buf = ts.serialize_cdr(msg, "sensor_msgs/msg/Image").obj
        assert isinstance(buf, bytearray)
        return buf

    return serialise


def _run(cases: dict[str, Callable[[], object]], rounds: int, per_round: int) -> dict[str, float]:
    """Median ms of each case, the cases taking turns in rounds."""
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(rounds):
        for name, fn in cases.items():
            for _ in range(per_round):
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(t) * 1e3 for name, t in times.items()}


class Inputs:
    def __init__(self, width: int, height: int) -> None:
        rng = np.random.default_rng(0)
        self.size = f"{width}x{height}"
        self.width, self.height = width, height
        self.depth = rng.integers(0, 8000, (height, width), dtype=np.uint16)
        self.ir = rng.integers(0, 256, (height, width), dtype=np.uint8)
        self.intr = Intrinsics(1280, 720, 943.57, 943.57, 636.6, 352.95).scaled(width, height)
        self.info = CameraInfo(
            "cam0", "805212060269", width, height, 30, 0.001, self.intr, np.eye(4), "master",
            "-", "mock",
        )  # fmt: skip
        self.meta = {
            "rig": "mock", "camera": "cam0", "serial": "805212060269", "stream": "depth",
            "stage": "raw", "depth_scale": 0.001, "set": 1, "frame": 1, "t_device_ns": 1,
            "t_sync_ns": STAMP, "t_host_ns": STAMP, "t_pub_ns": STAMP,
        }  # fmt: skip
        self.frame = Frame(
            "cam0", "805212060269", self.depth, self.ir, 0.001, 1, 1, STAMP, STAMP, self.intr
        )  # fmt: skip


def serialisation(x: Inputs, rounds: int, per_round: int) -> dict[str, float]:
    """Building the messages alone, before this process has a Zenoh session (and its
    threads, which change how large buffers are allocated and freed)."""
    cases: dict[str, Callable[[], object]] = {
        "ros2_image_cdr": lambda: ros2.image_cdr(STAMP, FRAME_ID, x.depth, "16UC1"),
        "wire_encode_image": lambda: encode_image(x.depth, x.meta),
        "ros2_camera_info_cdr": lambda: ros2.camera_info_cdr(STAMP, FRAME_ID, x.intr),
    }
    by_rosbags = rosbags_image(x.width, x.height)
    if by_rosbags is not None:
        assert bytes(by_rosbags(x.depth)) == ros2.image_cdr(STAMP, FRAME_ID, x.depth, "16UC1")
        cases["rosbags_serialize_cdr"] = lambda: by_rosbags(x.depth)
    return _run(cases, rounds, per_round)


def publishing(x: Inputs, rounds: int, per_round: int) -> dict[str, float]:
    """Whole frames put on a session with no subscriber, ROS 2 and native."""
    session = open_session(build_config(ZenohConfig(listen=[], connect=[])))
    kinds = {"depth/image_rect_raw", "depth/camera_info", "infra1/image_rect_raw"}
    pub = ros2.Ros2Publisher(session, "mock", [x.info], topics=kinds)
    native = RigPublisher(session, Keys("bench", "mock"), [x.info])
    try:
        return _run(
            {
                "ros2_publish_frame": lambda: pub.publish_frame(x.frame, STAMP),
                "native_publish_frame": lambda: native.publish_frame(x.frame, 1, STAMP),
            },
            rounds,
            per_round,
        )
    finally:
        pub.close()
        native.close()
        session.close()


def result(x: Inputs, medians: dict[str, float], calls: int) -> dict[str, Any]:
    return {
        "size": x.size,
        "calls_per_case": calls,
        "median_ms": {k: round(v, 4) for k, v in medians.items()},
        "ros2_image_over_wire": round(medians["ros2_image_cdr"] / medians["wire_encode_image"], 2),
        "ros2_publish_over_native": round(
            medians["ros2_publish_frame"] / medians["native_publish_frame"], 2
        ),
        "rosbags_over_hand": round(medians["rosbags_serialize_cdr"] / medians["ros2_image_cdr"], 2)
        if "rosbags_serialize_cdr" in medians
        else None,
    }


def markdown(report: dict[str, Any]) -> str:
    lines = [
        "# ROS 2 serialisation benchmark",
        "",
        f"`python benchmarks/ros2.py --out benchmarks/results/ros2.json` on {report['date']}, "
        f"{report['machine']}, Python {report['python']}.",
        "",
        "Medians over every call (cases interleaved in rounds). Serialising first, in a process",
        "with no Zenoh session yet; `image_cdr`: the hand-written CDR of a",
        "16UC1 `sensor_msgs/Image` (header + one copy of the pixels) that `Ros2Publisher` sends;",
        "`rosbags`: rosbags' `serialize_cdr` of the same message (byte-identical); `wire`:",
        "`wire.encode_image`, the native wire-format v1 depth frame. Publishing, on a session with",
        "no subscriber: `ROS 2 frame` = `Ros2Publisher.publish_frame` (depth + IR + camera info",
        "serialised and put), `native frame` = `RigPublisher.publish_frame` (depth + IR).",
        "",
        "| size | image_cdr | rosbags | wire | image_cdr / wire | camera_info | ROS 2 frame | native frame | ROS 2 / native |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["results"]:
        m = r["median_ms"]
        rb = f"{m['rosbags_serialize_cdr']:.3f} ms" if "rosbags_serialize_cdr" in m else "-"
        lines.append(
            f"| {r['size']} | {m['ros2_image_cdr']:.3f} ms | {rb} | "
            f"{m['wire_encode_image']:.3f} ms | **{r['ros2_image_over_wire']}** | "
            f"{m['ros2_camera_info_cdr']:.3f} ms | {m['ros2_publish_frame']:.3f} ms | "
            f"{m['native_publish_frame']:.3f} ms | **{r['ros2_publish_over_native']}** |"
        )
    lines += [
        "",
        "Serialising is a small part of publishing a large frame: most of a put's time is the",
        "fresh multi-megabyte buffer each frame needs (allocated and page-faulted here, freed by",
        "Zenoh's threads later), the same for both paths; on this shared 2-core VM it varies",
        "from run to run with the load beside it.",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--per-round", type=int, default=50)
    parser.add_argument("--out", type=Path, help="the JSON report; the .md goes beside it")
    args = parser.parse_args()
    report: dict[str, Any] = {
        "benchmark": "ros2",
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{os.cpu_count()}-core {platform.machine()}",
        "python": platform.python_version(),
    }
    inputs = [Inputs(w, h) for w, h in SIZES]
    built = [serialisation(x, args.rounds, args.per_round) for x in inputs]
    put = [publishing(x, args.rounds, args.per_round) for x in inputs]
    report["results"] = [
        result(x, b | p, args.rounds * args.per_round)
        for x, b, p in zip(inputs, built, put, strict=True)
    ]
    write_report(report, args.out)
    if args.out:
        args.out.with_suffix(".md").write_text(markdown(report))


if __name__ == "__main__":
    main()
