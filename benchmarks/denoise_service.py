"""Denoising in the running service: raw publish -> denoised publish latency, and the rates.

For each denoiser the service runs in its own process on the mock rig (4 cameras, 640x360 at
30 fps) for N seconds, and a subscriber in this process receives raw and denoised depth. A
denoised frame's latency is its `t_pub_ns` minus that of the raw frame it came from (same
camera and set); "from capture" adds the time from the set's capture to the raw publish.
Both are host wall-clock times of one machine.

    python benchmarks/denoise_service.py --seconds 20 --out benchmarks/results/denoise_service.json

`--model` runs the network cases with another model (default `models/d415_filtered.onnx`,
what the earlier results were measured with); `--cases` picks cases by name (repeatable); `--record`
records every set too (and reports what the recorder wrote and dropped); `--repeat N` runs the
cases in turns N times and reports each figure's median (each run beside it: on a shared VM
one run can be a fifth off the next). CPU is split by the
service's threads' priority: the denoise workers and their engine's threads run niced
(`WORKER_NICE`), everything else (capture, sets, publishing, recording) does not.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import free_port, write_report  # noqa: E402

from capture_service.client import CaptureClient, ImageMessage  # noqa: E402

MODEL = ROOT / "models" / "d415_filtered.onnx"

CONFIG = """
rig: mock
zenoh: {{listen: ['{listen}'], connect: ['{connect}']}}
cameras:
  - {{name: cam0, serial: MOCK00000000, sync_role: master}}
  - {{name: cam1, serial: MOCK00000001, sync_role: slave}}
  - {{name: cam2, serial: MOCK00000002, sync_role: slave}}
  - {{name: cam3, serial: MOCK00000003, sync_role: slave}}
denoiser: {denoiser}
"""


def cases(model: Path = MODEL) -> dict[str, str]:
    """Every configuration benchmarked, the network ones with `model`."""
    return {
        "defaults (no denoiser settings)": "{enabled: true}",
        "bilateral (OpenCV), 1 worker": "{enabled: true, kind: bilateral, workers: 1}",
        "librealsense spatial + temporal, 1 worker": "{enabled: true, kind: realsense, workers: 1}",
        "network (onnxruntime CPU), 1 worker": (
            f"{{enabled: true, kind: onnx, model: '{model}', engine: onnxruntime, workers: 1}}"
        ),
        "network (onnxruntime CPU), 2 workers": (
            f"{{enabled: true, kind: onnx, model: '{model}', engine: onnxruntime, workers: 2}}"
        ),
        "network (OpenVINO fp32), 1 worker": (
            f"{{enabled: true, kind: onnx, model: '{model}', engine: openvino, workers: 1}}"
        ),
        "network (OpenVINO fp32), 2 workers": (
            f"{{enabled: true, kind: onnx, model: '{model}', engine: openvino, workers: 2}}"
        ),
        "network (OpenVINO fp32), 3 workers": (
            f"{{enabled: true, kind: onnx, model: '{model}', engine: openvino, workers: 3}}"
        ),
        "network (OpenVINO fp32, 2 threads), 1 worker": (
            f"{{enabled: true, kind: onnx, model: '{model}', engine: openvino, threads: 2, workers: 1}}"
        ),
        "network (OpenVINO bf16), 1 worker": (
            f"{{enabled: true, kind: onnx, model: '{model}', engine: openvino, precision: bf16, workers: 1}}"
        ),
        "network (OpenVINO bf16), 2 workers": (
            f"{{enabled: true, kind: onnx, model: '{model}', engine: openvino, precision: bf16,"
            " workers: 2}"
        ),
        "network (OpenVINO bf16, 2 threads), 1 worker": (
            f"{{enabled: true, kind: onnx, model: '{model}', engine: openvino, precision: bf16,"
            " threads: 2, workers: 1}"
        ),
    }


def pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 1) if values else None


def cpu_seconds_by_nice(pid: int) -> dict[str, float]:
    """CPU seconds so far of each thread of `pid`, summed by whether the thread runs niced."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {"niced": 0.0, "not_niced": 0.0}
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:  # the process ended
        return out
    # (a thread that ends between two samples takes its CPU time with it)
    for task in tasks:
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:  # the thread ended
            continue
        # after the name: state is field 3, utime 14, stime 15, nice 19 (1-based)
        cpu = (int(fields[11]) + int(fields[12])) / tick
        out["niced" if int(fields[16]) > 0 else "not_niced"] += cpu
    return out


def run_case(denoiser: str, seconds: float, record: bool = False) -> dict[str, object]:
    client_port, service_port = free_port(), free_port()
    ep = lambda p: f"tcp/127.0.0.1:{p}"  # noqa: E731
    raw_pub: dict[tuple[str, int], tuple[int, int]] = {}  # (camera, set) -> (t_pub, t_sync)
    denoised: list[dict] = []
    counts: dict[str, int] = defaultdict(int)
    with (
        tempfile.TemporaryDirectory() as tmp,
        CaptureClient(listen=[ep(client_port)], connect=[]) as client,
    ):
        cfg = Path(tmp) / "rig.yaml"
        cfg.write_text(
            CONFIG.format(listen=ep(service_port), connect=ep(client_port), denoiser=denoiser)
        )
        stream = client.subscribe("capture/mock/*/depth/*", buffer=1024)
        stop = threading.Event()

        def drain() -> None:
            while not stop.is_set():
                msg = stream.get(timeout=0.1)
                if not isinstance(msg, ImageMessage):
                    continue
                m = msg.meta
                if m["stage"] == "raw":
                    raw_pub[(m["camera"], m["set"])] = (m["t_pub_ns"], m["t_sync_ns"])
                    counts["raw"] += 1
                elif m["stage"] == "denoised":
                    denoised.append(m)

        thread = threading.Thread(target=drain, daemon=True)
        thread.start()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        argv = [sys.executable, "-m", "capture_service", "run", "--config", str(cfg)]
        if record:
            argv += ["--record", str(Path(tmp) / "recording")]
        proc = subprocess.Popen(
            argv,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        # measure a steady state: after the first denoised frame, for `seconds`
        deadline = time.monotonic() + 60
        while not denoised and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        if proc.poll() is not None:
            raise RuntimeError(f"service stopped at start: {proc.communicate()[1][-2000:]}")
        start_raw, start_den, t0 = counts["raw"], len(denoised), time.monotonic()
        cpu0 = cpu_seconds_by_nice(proc.pid)
        time.sleep(seconds)
        window = time.monotonic() - t0
        cpu1 = cpu_seconds_by_nice(proc.pid)
        end_raw, end_den = counts["raw"], len(denoised)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        time.sleep(0.5)
        stop.set()
        thread.join(5)
    if proc.returncode != 0:
        raise RuntimeError(f"service failed: {err[-2000:]}")
    steady = denoised[start_den:end_den]
    after_raw, after_capture, inference = [], [], []
    for m in steady:
        raw = raw_pub.get((m["camera"], m["set"]))
        if raw is None:
            continue
        after_raw.append((m["t_pub_ns"] - raw[0]) / 1e6)
        after_capture.append((m["t_pub_ns"] - raw[1]) / 1e6)
        inference.append(float(m["t_denoise_ms"]))
    per_camera = len(steady) / window / 4
    by_camera: dict[str, int] = {camera: 0 for camera, _ in raw_pub}  # none denoised counts
    for m in steady:
        by_camera[m["camera"]] = by_camera.get(m["camera"], 0) + 1
    recorded = [line for line in err.splitlines() if "| recorded " in line]
    return {
        "seconds": round(window, 1),
        "raw_fps_per_camera": round((end_raw - start_raw) / window / 4, 1),
        "denoised_fps_per_camera": round(per_camera, 2),
        "denoised_fps_slowest_camera": round(min(by_camera.values(), default=0) / window, 2),
        "denoised_frames": len(steady),
        "raw_to_denoised_ms": {
            q: pct(after_raw, v) for q, v in (("p50", 50), ("p90", 90), ("p99", 99))
        },
        "capture_to_denoised_ms": {"p50": pct(after_capture, 50), "p90": pct(after_capture, 90)},
        "denoise_call_ms": {"p50": pct(inference, 50), "p90": pct(inference, 90)},
        "cores": {k: round((cpu1[k] - cpu0[k]) / window, 2) for k in cpu0},
        # the service's last stats line names what the recorder wrote and dropped
        "recorder": recorded[-1].split("| recorded ", 1)[1].split(" |")[0] if recorded else None,
    }


def median_figures(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Each numeric figure's median over `runs` (nested dicts alike); the rest of the first."""
    out: dict[str, Any] = {}
    for key, first in runs[0].items():
        values = [r[key] for r in runs]
        if isinstance(first, dict):
            out[key] = median_figures(values)
        elif isinstance(first, (int, float)) and not isinstance(first, bool) and None not in values:
            out[key] = round(float(np.median(values)), 2)
        else:
            out[key] = first
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--out", type=Path)
    ap.add_argument(
        "--cases", action="append", help="only the cases whose names contain this text (repeatable)"
    )
    ap.add_argument("--model", type=Path, default=MODEL, help="the network cases' model")
    ap.add_argument("--record", action="store_true", help="record every set as well")
    ap.add_argument(
        "--repeat", type=int, default=1,
        help="run the cases in turns this many times and report each figure's median",
    )  # fmt: skip
    args = ap.parse_args()
    # the config is written to a temporary folder: a relative path would resolve there
    chosen = {
        name: denoiser
        for name, denoiser in cases(args.model.resolve()).items()
        if not args.cases or any(text in name for text in args.cases)
    }
    runs: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for turn in range(args.repeat):
        for name, denoiser in chosen.items():
            print(f"{name} ({turn + 1}/{args.repeat}) ...", file=sys.stderr, flush=True)
            runs[name].append(run_case(denoiser, args.seconds, args.record))
            print(json.dumps(runs[name][-1]), file=sys.stderr, flush=True)
    results = {
        name: r[0] if len(r) == 1 else {**median_figures(r), "runs": r} for name, r in runs.items()
    }
    report = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}",
        "date": time.strftime("%Y-%m-%d"),
        "rig": "mock, 4 cameras, 640x360 @ 30 fps",
        "model": str(args.model),
        "recording": args.record,
        "cases": results,
    }
    write_report(report, args.out)


if __name__ == "__main__":
    main()
