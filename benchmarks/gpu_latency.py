"""Denoiser latency on a GPU host: each model run by torch (CUDA when there is one), per frame
with the host copies, one frame at a time and the rig's four frames in one batch.

The runtime's engines have no GPU provider on every host (onnxruntime-gpu, TensorRT), while a
GPU host with torch always runs this: the model is rebuilt in torch from the exported ONNX
and its card (`training.export.load_checkpoint`), checked against onnxruntime on the CPU on
one frame, then timed. Timing per call: copy depth and mask to the device, the forward pass,
copy the result back, synchronise; medians and 99th percentiles over `--repeats` calls after
warm-up. fp16 and bf16 run under autocast (the chain and filtered forms keep their filters in
float32).

    python benchmarks/gpu_latency.py models/d415_guarded.onnx models/d415_fast.onnx \
        --out benchmarks/results/gpu_latency

Runs on a CPU too (`--device cpu`), which is how the tests keep it working.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch

from capture_service.training.export import load_checkpoint

PRECISIONS = {"fp32": None, "fp16": torch.float16, "bf16": torch.bfloat16}


def frames(batch: int, height: int, width: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """`batch` depth maps like a D415's (a slanted wall with a box in front, noise, 40 %
    holes) and their masks, `(batch, 1, H, W)` float32 metres."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width]
    wall = 2.0 + 0.5 * x / width + 0.2 * y / height
    wall[height // 4 : height // 2, width // 3 : width // 2] = 1.1
    depth = wall[None, None] + rng.normal(0, 0.005, (batch, 1, height, width))
    mask = (rng.random((batch, 1, height, width)) > 0.4).astype(np.float32)
    return (depth * mask).astype(np.float32), mask


def parity(model: torch.nn.Module, path: Path, depth: np.ndarray, mask: np.ndarray) -> float:
    """Largest difference (m) between torch on the CPU and onnxruntime on one frame."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (ref,) = session.run(None, {"depth": depth[:1], "mask": mask[:1]})
    with torch.no_grad():
        out = model(torch.from_numpy(depth[:1]), torch.from_numpy(mask[:1])).numpy()
    return float(np.abs((out - ref) * mask[:1]).max())


def time_model(
    model: torch.nn.Module,
    device: torch.device,
    precision: str,
    depth: np.ndarray,
    mask: np.ndarray,
    repeats: int,
    warmup: int = 3,
) -> dict[str, Any]:
    """Per-call and per-frame latency, host copies included."""
    dtype = PRECISIONS[precision]
    pinned = device.type == "cuda"
    d_host, m_host = torch.from_numpy(depth), torch.from_numpy(mask)
    if pinned:
        d_host, m_host = d_host.pin_memory(), m_host.pin_memory()

    def call() -> np.ndarray:
        d = d_host.to(device, non_blocking=pinned)
        m = m_host.to(device, non_blocking=pinned)
        with torch.no_grad(), torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):  # fmt: skip
            out = model(d, m)
        result = out.float().cpu().numpy()
        if device.type == "cuda":
            torch.cuda.synchronize()
        return result

    for _ in range(warmup):
        call()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append(1000 * (time.perf_counter() - t0))
    batch = depth.shape[0]
    times.sort()
    p99 = times[min(len(times) - 1, round(0.99 * (len(times) - 1)))]
    return {
        "batch": batch,
        "precision": precision,
        "ms_per_call_p50": round(statistics.median(times), 3),
        "ms_per_call_p99": round(p99, 3),
        "ms_per_frame_p50": round(statistics.median(times) / batch, 3),
        "frames_per_s": round(1000 * batch / statistics.median(times), 1),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs="+", type=Path, help="exported models (.onnx with cards)")
    p.add_argument("--device", default="auto", help="cuda, cpu, or auto (cuda when there is one)")
    p.add_argument("--size", default="640x360", help="W x H of a frame")
    p.add_argument("--batches", default="1,4", help="frames per call, comma-separated")
    p.add_argument("--precisions", default="fp32,fp16", help="fp32, fp16, bf16")
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--out", type=Path, help="write OUT.json and OUT.md")
    args = p.parse_args(argv)
    device = torch.device(
        ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    )
    width, height = (int(v) for v in args.size.lower().split("x"))
    batches = [int(b) for b in args.batches.split(",")]
    precisions = [q for q in args.precisions.split(",") if q]
    if device.type == "cpu":  # fp16 convolutions are not a CPU path worth timing
        precisions = [q for q in precisions if q != "fp16"] or ["fp32"]
    report: dict[str, Any] = {
        "device": torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else platform.processor() or "CPU",
        "torch": torch.__version__,
        "size": f"{width}x{height}",
        "date": time.strftime("%Y-%m-%d"),
        "models": {},
    }
    for path in args.models:
        model, _ = load_checkpoint(path)
        model = model.eval()
        depth, mask = frames(max(batches), height, width)
        entry: dict[str, Any] = {"parity_max_abs_m": parity(model, path, depth, mask), "runs": []}
        model = model.to(device)
        for batch in batches:
            for precision in precisions:
                entry["runs"].append(
                    time_model(model, device, precision, depth[:batch], mask[:batch], args.repeats)
                )
        report["models"][path.stem] = entry
    text = markdown(report)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
        args.out.with_suffix(".md").write_text(text)
    return report


def markdown(report: dict[str, Any]) -> str:
    lines = [
        f"# Denoiser latency with torch on {report['device']} ({report['size']}, torch {report['torch']}, {report['date']})",
        "",
        "Per call: host-to-device copies of depth and mask, the forward pass, the copy back.",
        "",
        "| model | batch | precision | ms per call p50 | p99 | ms per frame | frames/s | parity vs onnxruntime (m) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, entry in report["models"].items():
        for r in entry["runs"]:
            lines.append(
                f"| {name} | {r['batch']} | {r['precision']} | {r['ms_per_call_p50']} | {r['ms_per_call_p99']} | {r['ms_per_frame_p50']} | {r['frames_per_s']} | {entry['parity_max_abs_m']:.1e} |"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
