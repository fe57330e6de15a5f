"""Mock rig cost: CPU per simulated frame, warm and in real time, for 4 D415s at 30 fps.

Two figures per resolution:
- warm: `MockCamera.capture()` back to back on one thread (render + sensor model), median;
- real time: the four cameras read at their trigger times for N seconds, exactly as the
  service's reader threads do, CPU time of the process over wall time (cores used).

The real-time figure is what an operator pays. On a shared 2-core VM it is well above
4 x 30 x warm, because every time a thread sleeps until the next trigger its caches are cold
when it wakes (see the results file).

    python benchmarks/mock_rig.py --seconds 10 --out benchmarks/results/mock_rig.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from capture_service.config import MockCameraConfig, ServiceConfig
from capture_service.sources.base import DeviceLost
from capture_service.sources.mock.rig import MockRig


def rig_config(width: int, height: int) -> ServiceConfig:
    cams = [
        MockCameraConfig(
            name=f"cam{i}",
            serial=f"MOCK{i:08d}",
            width=width,
            height=height,
            sync_role="master" if i == 0 else "slave",
        )
        for i in range(4)
    ]
    return ServiceConfig(cameras=cams)


def warm(rig: MockRig, n: int) -> dict[str, float]:
    times = []
    for j in range(n):
        for cam in rig.cameras:
            t = time.perf_counter()
            cam.capture(j)
            times.append(time.perf_counter() - t)
    return {
        "median_ms": 1000 * float(np.median(times)),
        "p90_ms": 1000 * float(np.percentile(times, 90)),
    }


def real_time(rig: MockRig, seconds: float) -> dict[str, float]:
    for cam in rig.cameras:
        cam.connect()
    n = int(seconds * 30)
    counts = [0] * len(rig.cameras)
    stalls = [0] * len(rig.cameras)

    def run(i: int) -> None:
        cam = rig.cameras[i]
        for _ in range(n):
            try:
                cam.read(2.0)
                counts[i] += 1
            except DeviceLost:  # the renderer fell more than 2 s behind: the rig cannot keep up
                stalls[i] += 1
                cam.connect()

    cpu0, wall0 = time.process_time(), time.perf_counter()
    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(rig.cameras))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    for cam in rig.cameras:
        cam.close()
    frames = sum(counts)
    return {
        "frames": frames,
        "wall_s": wall,
        "fps_per_camera": frames / len(rig.cameras) / wall,
        "cores": cpu / wall,
        "cpu_ms_per_frame": 1000 * cpu / frames,
        "stalls": sum(stalls),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--sizes", default="640x360,1280x720")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    rows = []
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.split("x"))
        rig = MockRig(rig_config(w, h))
        row = {
            "size": size,
            "warm_capture": warm(rig, 30),
            "real_time_4x30fps": real_time(rig, args.seconds),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    result = {
        "benchmark": "mock_rig",
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "python": platform.python_version(),
        "results": rows,
    }
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
