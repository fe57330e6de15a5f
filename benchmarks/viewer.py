"""Viewer cost: Rerun logging time per set, and the capture rate with logging off and on.

The built-in mock rig (4 x 640x360 at 30 fps) runs in this process for `--seconds`, three
times back to back in one run: viewer off, `--rerun save` at every_nth 3 (the default), and
`--rerun save` at every_nth 1 (every set: the worst case). For each: frames published per
camera per second, sets published / partial / dropped, process CPU in cores, and the logging
thread's time per set (median, p90) with its logged / dropped counts, and the publish
latency (frame arrival to publication, last 300 frames per camera). Counts cover the measured
seconds only, after one second of warm-up.

    python benchmarks/viewer.py --seconds 10 --out benchmarks/results/viewer.json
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

os.environ.setdefault("CI", "1")  # no Rerun analytics (docs/viewer.md)

from common import free_port, write_report

from capture_service.config import default_mock_config
from capture_service.service import CaptureService
from capture_service.viewer.sink import SinkSpec


def pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    ordered = sorted(values)
    return round(ordered[min(len(ordered) - 1, int(q * len(ordered)))], 2)


def one_run(seconds: float, every_nth: int | None, folder: Path) -> dict[str, Any]:
    config = default_mock_config()
    spec = SinkSpec("none")
    rrd = folder / f"every{every_nth}.rrd"
    if every_nth is not None:
        config.viewer.every_nth = every_nth
        spec = SinkSpec("save", str(rrd))
    service = CaptureService(config, listen=[f"tcp/127.0.0.1:{free_port()}"], rerun=spec)
    service.start()
    logger = service.viewer
    try:
        time.sleep(1.0)  # warm-up: clocks settle, render workers fill

        def counts() -> dict[str, Any]:
            return {
                "published": {c: m.published for c, m in service.health.cameras.items()},
                "sets": service.health.sets_published,
                "partial": service.assembler.stats.partial,
                "dropped": service.health.sets_dropped,
                "logged": logger.counters.logged if logger is not None else 0,
                "logger_dropped": logger.counters.dropped if logger is not None else 0,
            }

        before = counts()
        cpu0, t0 = time.process_time(), time.monotonic()
        time.sleep(seconds)
        cpu1, t1 = time.process_time(), time.monotonic()
        after = counts()
        latency = [v for m in service.health.cameras.values() for v in m.latency_ms]
    finally:
        service.close()
    wall = t1 - t0
    published0, published1 = before["published"], after["published"]
    result: dict[str, Any] = {
        "viewer": "off" if every_nth is None else f"save, every_nth {every_nth}",
        "fps_per_camera": {c: round((published1[c] - published0[c]) / wall, 2) for c in published0},
        "sets_per_s": round((after["sets"] - before["sets"]) / wall, 2),
        # counted over the measured seconds only, not the warm-up
        "sets_partial": after["partial"] - before["partial"],
        "sets_dropped": after["dropped"] - before["dropped"],
        "cores": round((cpu1 - cpu0) / wall, 3),
        "publish_latency_ms_p50": pct(latency, 0.5),
        "publish_latency_ms_p99": pct(latency, 0.99),
    }
    if logger is not None:
        ms = list(logger.counters.log_ms)
        result.update(
            log_ms_per_set_p50=pct(ms, 0.5),
            log_ms_per_set_p90=pct(ms, 0.9),
            sets_logged=after["logged"] - before["logged"],
            sets_dropped_by_logger=after["logger_dropped"] - before["logger_dropped"],
            logging_errors=logger.counters.errors,
            # the whole file over every set logged into it (warm-up and shutdown included)
            rrd_mb_per_logged_set=round(
                rrd.stat().st_size / 1e6 / max(1, logger.counters.logged), 2
            ),
        )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        runs = [one_run(args.seconds, n, Path(tmp)) for n in (None, 3, 1)]
    report = {
        "benchmark": "viewer",
        "date": time.strftime("%Y-%m-%d"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "python": platform.python_version(),
        "seconds_per_run": args.seconds,
        "runs": runs,
    }
    write_report(report, args.out)


if __name__ == "__main__":
    main()
