"""Recording cost: the capture rate and publish latency with recording off and on.

The built-in mock rig (4 cameras at 30 fps, 640x360 or `--size WxH`) runs in this process for
`--seconds`, back to back in one run: without recording, then recording every set to a folder
on the local disk (`--dir`, a temporary folder by default) once per codec of `--codecs`
(zstd: recording format 2, png: format 1). For each: frames published per camera per second,
sets dropped by the assembler, publish latency (frame arrival to publication) p50 / p99,
process CPU; with recording, the sets written and dropped by the recorder and the data rate;
with `--denoise` (the shipped model, as `capture-service run` has it), the sets the denoiser
finished and skipped. Counts cover the measured seconds only, after two seconds of warm-up.

    python benchmarks/recording.py --seconds 10 --out benchmarks/results/recording.json
    python benchmarks/recording.py --seconds 10 --denoise --out benchmarks/results/recording_denoise.json
    python benchmarks/recording.py --seconds 10 --size 1280x720 --out benchmarks/results/recording_720p.json

`--color WxH[,WxH]` measures colour instead: recording with zstd (the first of `--codecs`)
without colour, then with every camera's RGB camera on at each size, back to back in one run.

    python benchmarks/recording.py --seconds 4 --color 640x360,1280x720 --codecs zstd \
        --out benchmarks/results/recording_color.json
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


def one_run(
    seconds: float,
    folder: Path | None,
    codec: str = "zstd",
    size: tuple[int, int] = (640, 360),
    denoise: bool = False,
    truth: bool = False,
    color: tuple[int, int] | None = None,
) -> dict[str, Any]:
    config = default_mock_config()
    for cam in config.cameras:
        cam.width, cam.height = size
        if color is not None:
            cam.color.rgb = True
            cam.color.width, cam.color.height = color
    config.denoiser.enabled = denoise
    config.mock.truth = truth
    if folder is not None:
        config.recorder.enabled, config.recorder.directory = True, folder
        config.recorder.codec = codec  # type: ignore[assignment]
    service = CaptureService(config, listen=[f"tcp/127.0.0.1:{free_port()}"])
    service.start()
    rec = service.recording.recorder
    try:
        time.sleep(2.0)  # warm-up: clocks settle, render workers fill

        def counts() -> dict[str, Any]:
            den = service.denoise.status() if service.denoise is not None else {}
            return {
                "published": {c: m.published for c, m in service.health.cameras.items()},
                "dropped": service.health.sets_dropped,
                "written": rec.written if rec else 0,
                "rec_dropped": rec.dropped if rec else 0,
                "bytes": rec.bytes if rec else 0,
                "denoised": den.get("sets_done", 0),
                "denoise_skipped": den.get("skipped", 0),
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
    p0, p1 = before["published"], after["published"]
    p50, p99 = percentile(latency, 50), percentile(latency, 99)
    result: dict[str, Any] = {
        "recording": folder is not None,
        "codec": codec if folder is not None else None,
        "fps_per_camera": {c: round((p1[c] - p0[c]) / wall, 2) for c in p0},
        "sets_dropped_by_assembler": after["dropped"] - before["dropped"],
        "publish_latency_ms_p50": None if p50 is None else round(p50, 2),
        "publish_latency_ms_p99": None if p99 is None else round(p99, 2),
        "cores": round((cpu1 - cpu0) / wall, 3),
        "color": f"{color[0]}x{color[1]}" if color else None,
    }
    if rec is not None:
        result.update(
            sets_written_per_s=round((after["written"] - before["written"]) / wall, 2),
            sets_dropped_by_recorder=after["rec_dropped"] - before["rec_dropped"],
            mb_per_s=round((after["bytes"] - before["bytes"]) / wall / 1e6, 1),
            recorder_queue_sets=rec.queue_sets,
            recorder_state=rec.state,
        )
    if denoise:
        result.update(
            denoised_sets_per_s=round((after["denoised"] - before["denoised"]) / wall, 2),
            denoise_skipped=after["denoise_skipped"] - before["denoise_skipped"],
        )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--dir", type=Path, help="where to record (a temporary folder)")
    parser.add_argument("--codecs", default="zstd,png", help="recorder.codec of each recording run")  # fmt: skip
    parser.add_argument("--size", default="640x360", help="every camera's mode, WxH (30 fps)")
    parser.add_argument("--denoise", action="store_true", help="denoise as `run` does by default")  # fmt: skip
    parser.add_argument("--truth", action="store_true", help="also record the mock's clean depth")  # fmt: skip
    parser.add_argument("--color", help="RGB sizes WxH,...: recording without and with colour")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    kw: dict[str, Any] = {"size": (width, height), "denoise": args.denoise, "truth": args.truth}
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        if args.color:
            codec = args.codecs.split(",")[0]
            runs = [one_run(args.seconds, Path(tmp) / "rec-plain", codec, **kw)]
            print(runs[-1], flush=True)
            for i, size in enumerate(args.color.split(",")):
                cw, ch = (int(v) for v in size.split("x"))
                runs.append(one_run(args.seconds, Path(tmp) / f"rec-color-{i}", codec, color=(cw, ch), **kw))  # fmt: skip
                print(runs[-1], flush=True)
        else:
            runs = [one_run(args.seconds, None, **kw)]
            for codec in args.codecs.split(","):
                runs.append(one_run(args.seconds, Path(tmp) / f"rec-{codec}", codec, **kw))
                print(runs[-1], flush=True)
    report = {
        "benchmark": "recording",
        "date": time.strftime("%Y-%m-%d"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "load_average_at_end": os.getloadavg(),
        "python": platform.python_version(),
        "seconds_per_run": args.seconds,
        "size": args.size,
        "denoise": args.denoise,
        "truth": args.truth,
        "runs": runs,
    }
    write_report(report, args.out)


if __name__ == "__main__":
    main()
