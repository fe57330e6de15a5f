"""Per-frame time of denoiser models through the service's runtime (`denoise.runtime.Denoiser`),
side by side: each engine (OpenVINO, onnxruntime) at one and two threads, one 640x360 frame
per call and the rig's four frames in one call. The configurations are timed in turns, call
after call, so a busy host slows them alike; medians, and each model's ratio to the first
model's time in the same configuration.

    python benchmarks/model_speed.py models/d415_guarded.onnx models/d415_fast.onnx \
        --out benchmarks/results/model_speed

The frame is a mock D415 view of a validation world (about a third of it invalid).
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

from common import write_results

from capture_service.denoise.heldout_eval import views
from capture_service.denoise.runtime import Denoiser
from capture_service.sources.mock.worlds import VALIDATION_FAMILIES


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", type=Path, nargs="+", help="the first is the baseline of the ratios")
    p.add_argument("--engines", default="openvino,onnxruntime")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--batches", default="1,4")
    p.add_argument("--calls", type=int, default=20, help="timed calls per configuration")
    p.add_argument("--out", type=Path, help="write OUT.json and OUT.md")
    args = p.parse_args(argv)
    view = views("tuning", 1, 1, ("d415_random",), VALIDATION_FAMILIES, 1)[0]
    frame = view.frames[-1].astype(np.float32) / 1000  # (H, W) metres
    h, w = frame.shape
    configs = []
    for engine in args.engines.split(","):
        for threads in (int(t) for t in args.threads.split(",")):
            for path in args.models:
                den = Denoiser(path, engine=engine, threads=threads, warmup_shape=(h, w))
                for batch in (int(b) for b in args.batches.split(",")):
                    x = np.repeat(frame[None, None], batch, axis=0)
                    den.denoise_metres(x)  # compile and warm this shape
                    configs.append(
                        {"model": path.stem, "engine": engine, "threads": threads,
                         "batch": batch, "den": den, "x": x, "ms": []}
                    )  # fmt: skip
    for _ in range(args.calls):
        for c in configs:
            t0 = time.perf_counter()
            c["den"].denoise_metres(c["x"])
            c["ms"].append(1000 * (time.perf_counter() - t0))
    rows = []
    for c in configs:
        per_frame = float(np.median(c["ms"])) / c["batch"]
        rows.append(
            {k: c[k] for k in ("model", "engine", "threads", "batch")}
            | {"ms_per_frame_p50": round(per_frame, 2),
               "ms_per_call_p90": round(float(np.percentile(c["ms"], 90)), 2)}
        )  # fmt: skip
    base = args.models[0].stem
    for r in rows:
        ref = next(
            x for x in rows
            if x["model"] == base and all(x[k] == r[k] for k in ("engine", "threads", "batch"))
        )  # fmt: skip
        r["ratio_to_" + base] = round(r["ms_per_frame_p50"] / ref["ms_per_frame_p50"], 3)
    cards = {path.stem: json.loads(path.with_suffix(".json").read_text()) for path in args.models}
    report = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "date": time.strftime("%Y-%m-%d"),
        "frame": f"{w}x{h}, {100 * float((frame == 0).mean()):.0f} % invalid",
        "gmac_640x360": {name: card.get("gmac_640x360") for name, card in cards.items()},
        "command": " ".join(["python", "benchmarks/model_speed.py", *(argv or sys.argv[1:])]),
        "calls": args.calls,
        "rows": rows,
    }
    write_results(report, markdown(report, base), args.out)
    return report


def markdown(report: dict[str, Any], base: str) -> str:
    lines = [
        "# Denoiser models: time per frame",
        "",
        f"{report['date']}, {report['machine']}, one {report['frame']} frame; `{report['command']}`. "
        f"Medians of {report['calls']} calls per configuration, the configurations timed in "
        "turns. GMAC per 640x360 frame: "
        + ", ".join(f"{k} {v}" for k, v in report["gmac_640x360"].items())
        + ".",
        "",
        f"| model | engine | threads | frames per call | ms per frame | call p90 ms | / {base} |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in report["rows"]:
        lines.append(
            f"| {r['model']} | {r['engine']} | {r['threads']} | {r['batch']} | "
            f"{r['ms_per_frame_p50']:.2f} | {r['ms_per_call_p90']:.2f} | {r['ratio_to_' + base]:.3f} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
