"""Soak: the service with 4 cameras, denoising, recording and a viewer for a long run; its
memory, frame rate, latency, threads and open files over time.

    python benchmarks/soak.py --minutes 30 --out benchmarks/results/soak.json

Targets (from the first minute on, when everything is warm): resident memory grows less than
5 %, the frame rate of the last five minutes is that of the first five (within 3 %), and the
numbers of threads and open file descriptors do not grow. Not part of the test suite: it
takes half an hour. Writes the JSON, a Markdown summary and a plot (`soak.png`) beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import free_port

from capture_service.client import CaptureClient


def _proc(pid: int) -> dict[str, float]:
    status = Path(f"/proc/{pid}/status").read_text()
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return {
        "rss_mb": int(fields["VmRSS"].split()[0]) / 1024,
        "threads": int(fields["Threads"]),
        "fds": len(os.listdir(f"/proc/{pid}/fd")),
    }


def _plot(samples: list[dict], path: Path) -> None:
    """Three panels over time: RSS (MB), per-camera fps (mean), publish latency p99 (ms)."""
    panels = [("service RSS (MB)", "rss_mb"), ("fps (mean of cameras)", "fps"),
              ("publish latency p99 (ms)", "latency_p99_ms")]  # fmt: skip
    w, h, pad = 900, 220, 50
    img = np.full((h * len(panels), w, 3), 255, np.uint8)
    t = np.array([s["t_s"] for s in samples]) / 60
    for i, (title, key) in enumerate(panels):
        y = np.array([s[key] if s[key] is not None else np.nan for s in samples], float)
        top = i * h
        cv2.putText(img, title, (pad, top + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        ok = np.isfinite(y)
        if ok.sum() < 2:
            continue
        lo, hi = float(np.nanmin(y)), float(np.nanmax(y))
        lo, hi = (
            (lo - 1, hi + 1) if hi - lo < 1e-9 else (lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo))
        )
        span = max(t[-1] - t[0], 1e-9)

        def x_of(v: float, span: float = span) -> int:
            return int(pad + (v - t[0]) / span * (w - 2 * pad))

        def y_of(v: float, top: int = top, lo: float = lo, hi: float = hi) -> int:
            return int(top + h - 30 - (v - lo) / (hi - lo) * (h - 60))

        cv2.rectangle(img, (pad, top + 30), (w - pad, top + h - 30), (200, 200, 200), 1)
        pts = np.array([[x_of(a), y_of(b)] for a, b in zip(t[ok], y[ok], strict=True)], np.int32)
        cv2.polylines(img, [pts], False, (180, 60, 20), 1, cv2.LINE_AA)
        for v, pos in ((hi, top + 38), (lo, top + h - 32)):
            cv2.putText(img, f"{v:.1f}", (2, pos), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1)
        cv2.putText(img, f"{t[-1]:.0f} min", (w - pad - 40, top + h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1)  # fmt: skip
    cv2.imwrite(str(path), img)


def markdown(result: dict, command: str) -> str:
    """The summary beside the JSON."""
    met = result["targets_met"]
    yes = {True: "met", False: "**not met**"}
    return f"""# Soak

`{command}` on {result["date"]}, {result["machine"]} (this project's VM, no GPU).

The service on the built-in mock rig (4 x 640x360 x 30 fps, hardware-synced) for
{result["minutes"]:g} minutes with the shipped denoiser (in the service, OpenVINO fp32), recording one set in
30 to PNG, and `capture-service view --rerun save=...` logging one set in 15 over Zenoh;
sampled every 10 s (`soak.json`, plot `soak.png`: RSS, fps, publish latency p99).

| figure | value | target |
|---|---|---|
| service RSS after 1 min -> at the end | {result["rss_mb_at_1min"]:.1f} -> {result["rss_mb_at_end"]:.1f} MB ({100 * result["rss_growth"]:+.2f} %) | < 5 % growth: {yes[met["rss_growth_below_5_percent"]]} |
| fps, first 5 min -> last 5 min (median of cameras' means) | {result["fps_first_5min"]:.2f} -> {result["fps_last_5min"]:.2f} (x{result["fps_ratio_last_over_first"]:.3f}) | no decay (>= 0.97): {yes[met["no_fps_decay"]]} |
| threads (min, max after 1 min) | {result["threads"][0]}, {result["threads"][1]} | constant: {yes[met["threads_constant"]]} |
| open file descriptors (min, max after 1 min) | {result["fds"][0]}, {result["fds"][1]} | constant: {yes[met["fds_constant"]]} |
| publish latency p99 (median of samples) | {result["latency_p99_ms_median"]:.1f} ms | |
| sets published / dropped | {result["sets_published"]} / {result["sets_dropped"]} | |
| sets denoised / recorded | {result["denoised_sets"]} / {result["recorded_sets"]} | |
| exit status after SIGTERM | {result["exit_code"]} | 0 |

The denoiser keeps up with about one set in {result["sets_published"] / max(result["denoised_sets"] or 1, 1):.0f} on these two cores
(it takes the newest set when it is free, by design); capture, publishing and recording keep
their rates beside it.
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--interval", type=float, default=10.0, help="seconds between samples")
    ap.add_argument("--every", type=int, default=30, help="record one set in N (disk space)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/soak.json"))
    args = ap.parse_args()
    if args.minutes < 2:
        ap.error(f"--minutes {args.minutes:g}: give 2 or more (the first minute is the warm-up)")
    work = Path(tempfile.mkdtemp(prefix="soak-"))
    ep = f"tcp/127.0.0.1:{free_port()}"
    seconds = args.minutes * 60
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cfg = work / "soak.yaml"
    cfg.write_text(f"recorder: {{every: {args.every}}}\n")
    service = subprocess.Popen(
        [sys.executable, "-m", "capture_service", "run", "--config", str(cfg), "--listen", ep,
         "--duration", str(seconds + 120), "--record", str(work / "rec")],
        stdout=subprocess.DEVNULL, stderr=(work / "service.log").open("wb"), env=env,
    )  # fmt: skip
    viewer = None
    samples: list[dict] = []
    try:
        with CaptureClient(connect=[ep]) as client:
            deadline = time.monotonic() + 120
            while not client.status("mock", timeout=1.0) and time.monotonic() < deadline:
                time.sleep(1)
            viewer = subprocess.Popen(
                [sys.executable, "-m", "capture_service", "view", "--connect", ep, "--rerun",
                 f"save={work / 'soak.rrd'}", "--every-nth", "15", "--duration", str(seconds + 60)],
                stdout=subprocess.DEVNULL, stderr=(work / "viewer.log").open("wb"), env=env,
            )  # fmt: skip
            t0 = time.monotonic()
            while (now := time.monotonic() - t0) < seconds:
                status = (client.health("mock", timeout=2.0) or [None])[0]
                if status is not None and service.poll() is None:
                    cams = status.cameras.values()
                    p99 = [c.latency_ms.p99 for c in cams if c.latency_ms.p99 is not None]
                    samples.append({
                        "t_s": round(now, 1), **_proc(service.pid),
                        "viewer_rss_mb": _proc(viewer.pid)["rss_mb"] if viewer.poll() is None else None,
                        "fps": float(np.mean([c.fps for c in cams])),
                        "latency_p99_ms": max(p99) if p99 else None,
                        "sets_published": status.sets.published, "sets_dropped": status.sets.dropped,
                        "denoised_sets": status.denoiser.sets_done,
                        "recorded_sets": status.recorder.sets_written,
                        "recorder_dropped": status.recorder.sets_dropped,
                    })  # fmt: skip
                    print(json.dumps(samples[-1]), flush=True)
                time.sleep(args.interval)
    finally:
        for proc in (viewer, service):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(60)
                except subprocess.TimeoutExpired:
                    proc.kill()
    warm = [s for s in samples if s["t_s"] >= 60]
    first5 = [s["fps"] for s in warm if s["t_s"] < 360]
    last5 = [s["fps"] for s in warm if s["t_s"] >= seconds - 300]
    rss0, rss1 = warm[0]["rss_mb"], float(np.median([s["rss_mb"] for s in warm[-6:]]))
    result = {
        "benchmark": "soak",
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "minutes": args.minutes,
        "exit_code": service.returncode,
        "rss_mb_at_1min": rss0,
        "rss_mb_at_end": rss1,
        "rss_growth": rss1 / rss0 - 1,
        "fps_first_5min": float(np.median(first5)),
        "fps_last_5min": float(np.median(last5)),
        "fps_ratio_last_over_first": float(np.median(last5) / np.median(first5)),
        "threads": [min(s["threads"] for s in warm), max(s["threads"] for s in warm)],
        "fds": [min(s["fds"] for s in warm), max(s["fds"] for s in warm)],
        "latency_p99_ms_median": float(np.median([s["latency_p99_ms"] for s in warm if s["latency_p99_ms"] is not None])),
        "sets_published": samples[-1]["sets_published"], "sets_dropped": samples[-1]["sets_dropped"],
        "denoised_sets": samples[-1]["denoised_sets"], "recorded_sets": samples[-1]["recorded_sets"],
        "service_log_tail": (work / "service.log").read_text(errors="replace").splitlines()[-3:],
        "samples": samples,
    }  # fmt: skip
    result["targets_met"] = {
        "rss_growth_below_5_percent": result["rss_growth"] < 0.05,
        "no_fps_decay": result["fps_ratio_last_over_first"] >= 0.97,
        # short-lived threads (a control request's) may be caught in a sample
        "threads_constant": result["threads"][1] - result["threads"][0] <= 3,
        "fds_constant": result["fds"][1] - result["fds"][0] <= 2,
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    _plot(samples, args.out.with_suffix(".png"))
    command = "python benchmarks/soak.py " + " ".join(sys.argv[1:])
    args.out.with_suffix(".md").write_text(markdown(result, command))
    print(json.dumps({k: v for k, v in result.items() if k != "samples"}, indent=2))
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
