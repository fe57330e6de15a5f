"""RealSense read path: CPU per frame from the SDK's frame queue to a paired Frame.

A librealsense software device stands in for a D415 (as in the tests): depth Z16 and IR Y8
captures are injected one at a time and read back through `RealSenseCamera.read()`, which
copies both halves out of the SDK's buffers, pairs them by frame counter and maps the time.
Only the reading thread's CPU time is counted (`time.thread_time`), median over captures.

    python benchmarks/realsense.py --frames 300 --out benchmarks/results/realsense.json
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from common import write_report  # noqa: E402
from realsense_fakes import FakeD415, FakeDirectory  # noqa: E402

from capture_service.config import RealSenseCameraConfig, ServiceConfig  # noqa: E402
from capture_service.sources import create_sources  # noqa: E402


def measure(width: int, height: int, frames: int) -> dict[str, float]:
    fake = FakeD415("817612079999", width=width, height=height, fps=30)
    cam = RealSenseCameraConfig(
        name="cam0", serial=fake.serial, backend="realsense", width=width, height=height
    )
    camera = create_sources(ServiceConfig(cameras=[cam]), FakeDirectory([fake]))[0]
    pixels = [fake.pixels(n) for n in range(1, frames + 2)]
    fake.start(own_thread=False)
    import threading

    threading.Timer(0.2, lambda: fake.inject(1, pixels[0])).start()
    camera.connect()
    camera.read(1.0)
    cpu, wall = [], []
    for n in range(2, frames + 2):
        fake.inject(n, pixels[n - 1])
        t0, c0 = time.perf_counter(), time.thread_time()
        frame = camera.read(1.0)
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - t0)
        assert frame.frame_number == n
    camera.disconnect()
    fake.close()
    return {
        "cpu_ms_p50": round(1000 * float(np.median(cpu)), 3),
        "cpu_ms_p90": round(1000 * float(np.percentile(cpu, 90)), 3),
        "wall_ms_p50": round(1000 * float(np.median(wall)), 3),
        "cores_for_4_cameras_at_30_fps": round(4 * 30 * float(np.median(cpu)), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    report = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "date": time.strftime("%Y-%m-%d"),
        "frames": args.frames,
        "results": {f"{w}x{h}": measure(w, h, args.frames) for w, h in ((640, 360), (1280, 720))},
    }
    write_report(report, args.out)


if __name__ == "__main__":
    main()
