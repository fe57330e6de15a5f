"""Recording cost: the capture rate and publish latency with recording off and on.

The built-in mock rig (4 x 640x360 at 30 fps) runs in this process for `--seconds`, twice
back to back in one run: without recording, then recording every set to a folder on the
local disk (`--dir`, a temporary folder by default). For each: frames published per camera
per second, sets dropped by the assembler, publish latency (frame arrival to publication)
p50 / p99, process CPU; with recording, the sets written and dropped by the recorder and the
data rate. Counts cover the measured seconds only, after two seconds of warm-up.

    python benchmarks/recording.py --seconds 10 --out benchmarks/results/recording.json
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import free_port, write_report

from capture_service.config import default_mock_config
from capture_service.service import CaptureService
from capture_service.stats import percentile


def one_run(seconds: float, folder: Path | None) -> dict[str, Any]:
    config = default_mock_config()
    config.denoiser.enabled = False
    if folder is not None:
        config.recorder.enabled, config.recorder.directory = True, folder
    service = CaptureService(config, listen=[f"tcp/127.0.0.1:{free_port()}"])
    service.start()
    rec = service.recorder
    try:
        time.sleep(2.0)  # warm-up: clocks settle, render workers fill

        def counts() -> dict[str, Any]:
            return {
                "published": {c: m.published for c, m in service._metrics.items()},
                "dropped": service._sets_dropped,
                "written": rec.written if rec else 0,
                "rec_dropped": rec.dropped if rec else 0,
                "bytes": rec.bytes if rec else 0,
            }

        before = counts()
        cpu0, t0 = time.process_time(), time.monotonic()
        time.sleep(seconds)
        cpu1, t1 = time.process_time(), time.monotonic()
        after = counts()
        latency = [v for m in service._metrics.values() for v in m.latency_ms]
    finally:
        service.close()
    wall = t1 - t0
    p0, p1 = before["published"], after["published"]
    p50, p99 = percentile(latency, 50), percentile(latency, 99)
    result: dict[str, Any] = {
        "recording": folder is not None,
        "fps_per_camera": {c: round((p1[c] - p0[c]) / wall, 2) for c in p0},
        "sets_dropped_by_assembler": after["dropped"] - before["dropped"],
        "publish_latency_ms_p50": None if p50 is None else round(p50, 2),
        "publish_latency_ms_p99": None if p99 is None else round(p99, 2),
        "cores": round((cpu1 - cpu0) / wall, 3),
    }
    if rec is not None:
        result.update(
            sets_written_per_s=round((after["written"] - before["written"]) / wall, 2),
            sets_dropped_by_recorder=after["rec_dropped"] - before["rec_dropped"],
            mb_per_s=round((after["bytes"] - before["bytes"]) / wall / 1e6, 1),
            recorder_state=rec.state,
        )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--dir", type=Path, help="where to record (a temporary folder)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        runs = [one_run(args.seconds, None), one_run(args.seconds, Path(tmp) / "rec")]
    report = {
        "benchmark": "recording",
        "date": time.strftime("%Y-%m-%d"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "python": platform.python_version(),
        "seconds_per_run": args.seconds,
        "runs": runs,
    }
    write_report(report, args.out)


if __name__ == "__main__":
    main()
