"""Transport benchmark: the service's publisher and client library against bare Zenoh puts.

Two processes on loopback: a child publishes 4 cameras (depth z16 + IR y8) at 30 Hz, the
parent subscribes. Each size runs twice in the same session of the benchmark: once through
`RigPublisher` + `CaptureClient` (wire format v1, JSON attachments, the client's ring
buffer and decoding to numpy), once as bare `session.put` of the same bytes with an 8-byte
timestamp attachment and a bare callback subscriber. Latency is publish to hand-over to the
consumer, from the sender's `time.time_ns()` (one host, one clock).

    python benchmarks/transport.py --seconds 10 --out benchmarks/results/transport.json

`--color-sizes 640x360,1280x720` measures colour instead: depth + IR at `--sizes` with and
without every camera's RGB image (rgb8) at each colour size, "service" and "service+color"
interleaved in one run, so each colour row has its own baseline.

    python benchmarks/transport.py --sizes 640x360 --color-sizes 640x360,1280x720 --seconds 4 \
        --out benchmarks/results/transport_color.json
"""

from __future__ import annotations

import argparse
import json
import platform
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import free_port

from capture_service.client import CaptureClient, ImageMessage
from capture_service.config import ZenohConfig
from capture_service.frames import CameraInfo, ColorFrame, ColorInfo, Frame, Intrinsics
from capture_service.transport.keys import Keys
from capture_service.transport.publisher import RigPublisher
from capture_service.transport.ros2 import Ros2Publisher
from capture_service.transport.session import build_config, open_session

CAMERAS = ["cam0", "cam1", "cam2", "cam3"]
FPS = 30


# --- publisher (child process) ----------------------------------------------------------------


def publish(
    mode: str,
    connect: str,
    width: int,
    height: int,
    seconds: float,
    congestion: str,
    color_size: tuple[int, int] | None = None,
) -> None:
    conf = build_config(ZenohConfig(listen=[], connect=[connect]))
    if mode == "bare":  # bare Zenoh as it comes: its own shared-memory transport optimisation
        conf.insert_json5("transport/shared_memory/transport_optimization/enabled", "true")
    session = open_session(conf)
    cpu0 = time.process_time()
    rng = np.random.default_rng(0)
    depth = {c: rng.integers(0, 8000, (height, width), dtype=np.uint16) for c in CAMERAS}
    ir = {c: rng.integers(0, 255, (height, width), dtype=np.uint8) for c in CAMERAS}
    intr = Intrinsics(width, height, 500.0, 500.0, width / 2, height / 2)
    time.sleep(1.5)  # let the subscription reach us
    n_frames = int(seconds * FPS)
    color_info, color = None, {}
    if mode == "service+color" and color_size is not None:
        cw, ch = color_size
        color_info = ColorInfo(cw, ch, FPS, Intrinsics(cw, ch, 460.0, 460.0, cw / 2, ch / 2), np.eye(4))  # fmt: skip
        color = {c: rng.integers(0, 255, (ch, cw, 3), dtype=np.uint8) for c in CAMERAS}
    if mode in ("service", "service+ros2", "service+color"):
        infos = [
            CameraInfo(
                c,
                c,
                width,
                height,
                FPS,
                0.001,
                intr,
                np.eye(4),
                "none",
                "-",
                "mock",
                color=color_info,
            )
            for c in CAMERAS
        ]
        # as the service publishes: frames in its own shared-memory pool
        pub = RigPublisher(session, Keys("bench", "rig"), infos, congestion=congestion, shm_pool_bytes=64 << 20)  # fmt: skip
        ros2 = Ros2Publisher(session, "rig", infos, shm=pub.shm) if mode == "service+ros2" else None
        t0 = time.monotonic()
        for k in range(n_frames):
            _sleep_until(t0 + k / FPS)
            for c in CAMERAS:
                t = time.time_ns()
                frame = Frame(c, c, depth[c], ir[c], 0.001, k, t, t, t, intr)
                if color:
                    frame.color = ColorFrame(color[c], k, t, t, 0)
                pub.publish_frame(frame, k, t)
            if ros2 is not None:  # after the native topics, as the service does
                for c in CAMERAS:
                    t = time.time_ns()
                    ros2.publish_frame(Frame(c, c, depth[c], ir[c], 0.001, k, t, t, t, intr), t)
        if ros2 is not None:
            ros2.close()
        pub.close()
    else:
        import zenoh

        cc = (
            zenoh.CongestionControl.BLOCK if congestion == "block" else zenoh.CongestionControl.DROP
        )
        pubs = {
            (c, s): session.declare_publisher(f"bench/rig/{c}/{s}", congestion_control=cc)
            for c in CAMERAS
            for s in ("depth/raw", "ir")
        }
        t0 = time.monotonic()
        for k in range(n_frames):
            _sleep_until(t0 + k / FPS)
            for c in CAMERAS:
                # the same copy of the pixels the service's publisher makes
                pubs[(c, "depth/raw")].put(
                    depth[c].tobytes(), attachment=struct.pack("<qq", time.time_ns(), k)
                )
                pubs[(c, "ir")].put(
                    ir[c].tobytes(), attachment=struct.pack("<qq", time.time_ns(), k)
                )
        for p in pubs.values():
            p.undeclare()
    cpu = time.process_time() - cpu0
    time.sleep(1.0)
    session.close()
    print(json.dumps({"publisher_cpu_s": cpu}), flush=True)


def _sleep_until(t: float) -> None:
    delay = t - time.monotonic()
    if delay > 0:
        time.sleep(delay)


# --- subscriber (this process) ----------------------------------------------------------------


def run_case(
    mode: str,
    width: int,
    height: int,
    seconds: float,
    congestion: str,
    color_size: tuple[int, int] | None = None,
) -> dict:
    port = free_port()
    listen = f"tcp/127.0.0.1:{port}"
    latencies: list[float] = []
    color_latencies: list[float] = []
    nbytes = 0
    received = 0
    lock = threading.Lock()
    ros_received = [0]
    if mode in ("service", "service+ros2", "service+color"):
        client = CaptureClient(listen=[listen], connect=[], prefix="bench")
        stream = client.subscribe("bench/rig/**", buffer=64)
        if mode == "service+ros2":  # a ROS 2 consumer too: the ROS topics are really sent

            def on_ros(sample) -> None:  # type: ignore[no-untyped-def]
                ros_received[0] += 1

            ros_sub = client.session.declare_subscriber("0/**", on_ros)
        stop = threading.Event()

        def consume() -> None:
            nonlocal nbytes, received
            while not stop.is_set():
                msg = stream.get(timeout=0.1)
                if isinstance(msg, ImageMessage):
                    latencies.append(msg.latency_ms)
                    if msg.meta["stream"] == "color":
                        color_latencies.append(msg.latency_ms)
                    nbytes += msg.image.nbytes
                    received += 1

        consumer = threading.Thread(target=consume, daemon=True)
        consumer.start()
    else:
        session = open_session(build_config(ZenohConfig(listen=[listen], connect=[])))

        def on_sample(sample) -> None:  # type: ignore[no-untyped-def]
            nonlocal nbytes, received
            t_recv = time.time_ns()
            payload = sample.payload.to_bytes()  # the same copy the client library makes
            t_pub, _ = struct.unpack("<qq", sample.attachment.to_bytes())
            with lock:
                latencies.append((t_recv - t_pub) / 1e6)
                nbytes += len(payload)
                received += 1

        sub = session.declare_subscriber("bench/rig/**", on_sample)
    child = subprocess.Popen(
        [
            sys.executable,
            __file__,
            "--role",
            "pub",
            "--mode",
            mode,
            "--connect",
            listen,
            "--width",
            str(width),
            "--height",
            str(height),
            "--seconds",
            str(seconds),
            "--congestion",
            congestion,
            *(["--color-size", f"{color_size[0]}x{color_size[1]}"] if color_size else []),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    out, _ = child.communicate(timeout=seconds + 60)
    cpu_s = json.loads(out.strip().splitlines()[-1])["publisher_cpu_s"]
    time.sleep(0.5)
    if mode in ("service", "service+ros2", "service+color"):
        if mode == "service+ros2":
            ros_sub.undeclare()
        stop.set()
        consumer.join(5)
        dropped_by_ring = stream.dropped
        client.close()
    else:
        sub.undeclare()
        session.close()
        dropped_by_ring = 0
    streams = 3 if mode == "service+color" else 2
    expected = int(seconds * FPS) * len(CAMERAS) * streams
    lat = np.array(latencies)
    clat = np.array(color_latencies)
    return {
        "mode": mode,
        "size": f"{width}x{height}",
        "color_size": f"{color_size[0]}x{color_size[1]}" if color_size else None,
        "color_latency_ms_p99": float(np.percentile(clat, 99)) if clat.size else None,
        "congestion": congestion,
        "expected": expected,
        "received": received,
        "loss": 1 - received / expected,
        "ring_dropped": dropped_by_ring,
        "latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
        "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
        "throughput_MBps": nbytes / seconds / 1e6,
        "publisher_cpu_ms_per_set": 1000 * cpu_s / int(seconds * FPS),
        "ros2_received": ros_received[0],
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--role", default="sub", choices=["sub", "pub"])
    ap.add_argument("--mode", default="service", choices=["service", "bare", "service+ros2", "service+color"])  # fmt: skip
    ap.add_argument("--color-size", help="pub: the RGB images' WxH (service+color)")
    ap.add_argument("--color-sizes", help="measure colour at these RGB sizes (WxH,...) instead")
    ap.add_argument("--connect", default="")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--congestion", default="drop", choices=["drop", "block"])
    ap.add_argument("--sizes", default="640x360,1280x720")
    ap.add_argument("--repeats", type=int, default=2, help="runs per case; the median is reported")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if args.role == "pub":
        cs = tuple(int(v) for v in args.color_size.split("x")) if args.color_size else None
        publish(args.mode, args.connect, args.width, args.height, args.seconds, args.congestion, cs)  # type: ignore[arg-type]
        return
    if args.color_sizes:
        color_main(args)
        return
    rows = []
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.split("x"))
        for _ in range(args.repeats):
            for mode in ("bare", "service", "service+ros2"):  # interleaved: the same machine state
                row = run_case(mode, w, h, args.seconds, args.congestion)
                rows.append(row)
                print(json.dumps(row), flush=True)
    summary = []
    for size in args.sizes.split(","):

        def med(mode: str, key: str, size: str = size) -> float:
            vals = [r[key] for r in rows if r["size"] == size and r["mode"] == mode]
            return float(np.median(vals))

        summary.append({
            "size": size,
            "bare_p50_ms": med("bare", "latency_ms_p50"), "bare_p99_ms": med("bare", "latency_ms_p99"),
            "service_p50_ms": med("service", "latency_ms_p50"), "service_p99_ms": med("service", "latency_ms_p99"),
            "p99_ratio_service_over_bare": med("service", "latency_ms_p99") / med("bare", "latency_ms_p99"),
            "bare_loss": med("bare", "loss"), "service_loss": med("service", "loss"),
            "service_MBps": med("service", "throughput_MBps"),
            "ros2_p99_ms": med("service+ros2", "latency_ms_p99"), "ros2_loss": med("service+ros2", "loss"),
            "p99_ratio_ros2_over_service": med("service+ros2", "latency_ms_p99") / med("service", "latency_ms_p99"),
            "publisher_cpu_ms_per_set": {m: med(m, "publisher_cpu_ms_per_set") for m in ("bare", "service", "service+ros2")},
            "cpu_ratio_ros2_over_service": med("service+ros2", "publisher_cpu_ms_per_set") / med("service", "publisher_cpu_ms_per_set"),
        })  # fmt: skip
    result = {
        "benchmark": "transport",
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()} {platform.processor() or ''} {__import__('os').cpu_count()} cores".strip(),
        "python": platform.python_version(),
        "zenoh": __import__("zenoh").__version__
        if hasattr(__import__("zenoh"), "__version__")
        else "1.x",
        "seconds_per_case": args.seconds,
        "repeats": args.repeats,
        "congestion": args.congestion,
        "summary": summary,
        "runs": rows,
    }
    print(json.dumps(summary, indent=2))
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")


def color_main(args: argparse.Namespace) -> None:
    """Colour's cost: per colour size, the service without and with colour, interleaved."""
    rows = []
    w, h = (int(v) for v in args.sizes.split(",")[0].split("x"))
    for csize in args.color_sizes.split(","):
        cw, ch = (int(v) for v in csize.split("x"))
        for _ in range(args.repeats):
            for mode in ("service", "service+color"):
                row = run_case(mode, w, h, args.seconds, args.congestion, (cw, ch) if mode == "service+color" else None)  # fmt: skip
                row["for_color_size"] = csize
                rows.append(row)
                print(json.dumps(row), flush=True)
    summary = []
    for csize in args.color_sizes.split(","):

        def med(mode: str, key: str, csize: str = csize) -> float:
            vals = [r[key] for r in rows if r["for_color_size"] == csize and r["mode"] == mode]
            return float(np.median(vals))

        summary.append({
            "depth_size": f"{w}x{h}", "color_size": csize,
            "MBps": {"without": med("service", "throughput_MBps"), "with": med("service+color", "throughput_MBps")},
            "bandwidth_ratio": med("service+color", "throughput_MBps") / med("service", "throughput_MBps"),
            "publisher_cpu_ms_per_set": {"without": med("service", "publisher_cpu_ms_per_set"), "with": med("service+color", "publisher_cpu_ms_per_set")},
            "cpu_ratio": med("service+color", "publisher_cpu_ms_per_set") / med("service", "publisher_cpu_ms_per_set"),
            "p50_ms": {"without": med("service", "latency_ms_p50"), "with": med("service+color", "latency_ms_p50")},
            "p99_ms": {"without": med("service", "latency_ms_p99"), "with": med("service+color", "latency_ms_p99")},
            "p99_ratio": med("service+color", "latency_ms_p99") / med("service", "latency_ms_p99"),
            "color_p99_ms": med("service+color", "color_latency_ms_p99"),
            "loss": {"without": med("service", "loss"), "with": med("service+color", "loss")},
        })  # fmt: skip
    result = {
        "benchmark": "transport_color",
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()} {__import__('os').cpu_count()} cores",
        "load_average_at_end": __import__("os").getloadavg(),
        "python": platform.python_version(),
        "seconds_per_case": args.seconds,
        "repeats": args.repeats,
        "summary": summary,
        "runs": rows,
    }
    print(json.dumps(summary, indent=2))
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
