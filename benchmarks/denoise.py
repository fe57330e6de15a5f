"""Denoiser speed: median and p90 latency per frame at 640x360 and 1280x720.

Configurations, all on the same exported model and the same sparse depth (60 % invalid):
- torch eager (fp32), the reference;
- onnxruntime CPU with default session options (the baseline of the ratios);
- onnxruntime CPU, all graph optimisations, 2 intra-op threads, sequential execution;
- torch bf16 autocast + channels-last (uses AMX where the CPU has it);
- the same compiled by torch.compile (inductor, weights frozen): the mask arithmetic and the
  ELUs fuse into the convolutions;
- the service's OpenVINO engine (`denoiser.engine: openvino`), fp32 and bf16: the OpenVINO
  runtime with the input shape fixed, all cores, one stream;
- on a GPU host, the service's onnxruntime engine with each GPU provider that this
  onnxruntime build has (TensorRT, CUDA; the `onnxruntime-gpu` wheel), host copies included.
Also the fraction of the CPU's FP32 peak: 2 cores x 2 FMA x 16 lanes x 2 FLOP x clock, and how
far each configuration's output lies from onnxruntime's (mean and max over valid pixels, mm):
bf16 keeps 8 bits of mantissa, about 1 cm at 3 m.

    python benchmarks/denoise.py --model models/d415_filtered.onnx \\
        --out benchmarks/results/denoise.json

(`--checkpoint` defaults to the model itself: the weights are read from the .onnx.)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import onnxruntime as ort
import torch

from capture_service.denoise.runtime import PROVIDERS, Denoiser
from capture_service.training.export import load_checkpoint
from capture_service.training.network import count_macs

GPU_PROVIDERS = {k: PROVIDERS[k] for k in ("tensorrt", "cuda")}


def cpu_peak_gflops() -> float:
    mhz = 0.0
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("cpu MHz"):
                    mhz = max(mhz, float(line.split(":")[1]))
    except OSError:
        pass
    return (os.cpu_count() or 1) * 2 * 16 * 2 * (mhz or 2100.0) / 1000.0


def timed(fn: Any, repeats: int) -> dict[str, float]:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return {
        "median_ms": 1000 * float(np.median(times)),
        "p90_ms": 1000 * float(np.percentile(times, 90)),
    }


def bench(
    net: Any,
    compile_net: bool,
    openvino: bool,
    gpu_providers: list[str],
    model: Path,
    w: int,
    h: int,
    repeats: int,
    peak: float,
) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    depth = (rng.random((1, 1, h, w)) * 4 + 0.5).astype(np.float32)
    mask = (rng.random((1, 1, h, w)) > 0.6).astype(np.float32)
    depth *= mask
    feeds = {"depth": depth, "mask": mask}
    gmac = count_macs(net.net, h, w) / 1e9
    results: dict[str, dict[str, float]] = {}
    outputs: dict[str, np.ndarray] = {}

    def measure(name: str, fn: Any) -> None:
        out = fn()
        if isinstance(out, torch.Tensor):
            out = out.float().numpy()
        outputs[name] = np.asarray(out[0] if isinstance(out, list) else out)
        results[name] = timed(fn, repeats)

    d_t, m_t = torch.from_numpy(depth), torch.from_numpy(mask)
    with torch.inference_mode():
        measure("torch eager fp32", lambda: net(d_t, m_t))
    default = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    measure("onnxruntime default", lambda: default.run(None, feeds))
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.intra_op_num_threads = os.cpu_count() or 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    tuned = ort.InferenceSession(str(model), sess_options=opts, providers=["CPUExecutionProvider"])
    measure("onnxruntime all optimisations", lambda: tuned.run(None, feeds))
    net_cl = net.to(memory_format=torch.channels_last)
    d_cl, m_cl = (
        d_t.to(memory_format=torch.channels_last),
        m_t.to(memory_format=torch.channels_last),
    )
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        measure("torch bf16 channels-last", lambda: net_cl(d_cl, m_cl))
    if compile_net:
        torch._dynamo.reset()  # one static-shape compilation per size
        compiled = torch.compile(net_cl, dynamic=False)
        started = time.perf_counter()
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            compiled(d_cl, m_cl)  # compiles for this size
            compile_s = time.perf_counter() - started
            measure("torch bf16 channels-last, compiled", lambda: compiled(d_cl, m_cl))
        results["torch bf16 channels-last, compiled"]["compile_s"] = compile_s
    net.to(memory_format=torch.contiguous_format)
    if openvino:
        for precision in ("fp32", "bf16"):
            engine = Denoiser(
                model, engine="openvino", precision=precision, threads=os.cpu_count() or 1,
                warmup_shape=(h, w),
            )._engine  # fmt: skip
            measure(f"openvino {precision}", lambda e=engine: e.run(depth, mask))
    for provider in gpu_providers:
        engine = Denoiser(model, providers=[provider], warmup_shape=(h, w))._engine
        measure(f"onnxruntime {provider}", lambda e=engine: e.run(depth, mask))
    valid = mask > 0
    for name, out in outputs.items():
        error_mm = 1000 * np.abs(out - outputs["onnxruntime default"])[valid]
        results[name]["deviation_mean_mm"] = float(error_mm.mean())
        results[name]["deviation_max_mm"] = float(error_mm.max())
    base = results["onnxruntime default"]["median_ms"]
    for r in results.values():
        r["ratio_to_ort_default"] = r["median_ms"] / base
        r["fraction_of_fp32_peak"] = (2 * gmac / (r["median_ms"] / 1000)) / peak
    return {"size": f"{w}x{h}", "gmac": gmac, "results": results}


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--checkpoint", type=Path, help="weights for torch (default: --model)")
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile config")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--sizes", default="640x360,1280x720")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    net, _ = load_checkpoint(args.checkpoint or args.model)
    if not args.no_compile:
        import torch._inductor.config as inductor_config

        inductor_config.freezing = True  # weights become constants: conv + ELU fusion, prepacking
    try:
        import openvino

        openvino_version: str | None = openvino.__version__
    except ImportError:
        openvino_version = None
        print("openvino is not installed: leaving out its configurations", file=sys.stderr)
    available = set(ort.get_available_providers())
    gpu_providers = [p for p, name in GPU_PROVIDERS.items() if name in available]
    if not gpu_providers:
        print("no GPU provider in this onnxruntime: leaving out the GPU rows", file=sys.stderr)
    peak = cpu_peak_gflops()
    rows = []
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.split("x"))
        row = bench(
            net, not args.no_compile, openvino_version is not None, gpu_providers,
            args.model, w, h, args.repeats, peak,
        )  # fmt: skip
        rows.append(row)
        print(json.dumps(row, indent=2), flush=True)
    out = {
        "benchmark": "denoise",
        "date": time.strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, CPU",
        "cpu_fp32_peak_gflops": peak,
        "onnxruntime": ort.__version__,
        "torch": torch.__version__,
        "openvino": openvino_version,
        "onnxruntime_providers": sorted(available),
        "repeats": args.repeats,
        "rows": rows,
    }
    if args.out:
        args.out.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
