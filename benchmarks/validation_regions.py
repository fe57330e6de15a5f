"""Models on validation views, region by region, beside raw depth, the chain forms' smoother
and a masked 3x3 median: the figures design choices are made on, so that the test families
and settings stay for `benchmarks/quality_regions.py`. Validation family
(`VALIDATION_FAMILIES`), the training noise and `VALIDATION_NOISE`, one frame per view.

    python benchmarks/validation_regions.py models/d415_fast.onnx models/d415_guarded.onnx \
        --out benchmarks/results/validation_regions

Models are exported ones (.onnx with their card) or checkpoints (.pt), run in torch. About a
minute per model on 2 cores with the defaults.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import add_view_arguments, region_tables, write_results

from capture_service.denoise.heldout_eval import TUNING_SEED_BASE, views
from capture_service.denoise.regions import RegionScores, region_masks
from capture_service.sources.mock.worlds import VALIDATION_FAMILIES
from capture_service.training.export import load_checkpoint
from capture_service.training.network import classical_chain, masked_median3


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", type=Path, nargs="+", help="exported models or checkpoints")
    add_view_arguments(p)
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    nets = {path.stem: load_checkpoint(path)[0].eval() for path in args.models}
    started = time.time()
    results: dict[str, dict[str, Any]] = {}
    for setting in args.noise:
        results[setting] = score_setting(nets, setting, args.worlds, args.cameras)
        print(setting, {m: round(r["all"]["rmse_mm"], 2) for m, r in results[setting].items()})
    meta = {
        "models": [str(m) for m in args.models],
        "families": list(VALIDATION_FAMILIES),
        "views": f"{args.worlds} worlds x {args.cameras} cameras per setting, seeds from "
        f"{TUNING_SEED_BASE}, one frame each",
        "machine": f"{platform.machine()}, {platform.processor() or 'CPU'}",
        "command": " ".join(
            ["python", "benchmarks/validation_regions.py", *(argv or sys.argv[1:])]
        ),
        "date": time.strftime("%Y-%m-%d"),
        "seconds": round(time.time() - started, 1),
    }
    report = {"meta": meta, "results": results}
    write_results(report, markdown(results, meta), args.out)
    return report


def score_setting(
    nets: dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]],
    setting: str,
    worlds: int,
    cameras: int,
) -> dict[str, Any]:
    """Raw depth, the masked 3x3 median, the chain forms' smoother and each of `nets`
    (`(depth, mask)` metres -> depth) on the validation views of one noise setting: each
    method's `RegionScores.summary`, in that order."""
    scores = {m: RegionScores() for m in ("raw", "median", "smoother", *nets)}
    for v in views("tuning", worlds, cameras, (setting,), VALIDATION_FAMILIES, 1):
        raw = v.frames[-1]
        depth = torch.from_numpy(raw.astype(np.float32) / 1000)[None, None]
        mask = (depth > 0).float()
        with torch.no_grad():
            outputs = {
                "raw": depth,
                "median": masked_median3(depth, mask),
                "smoother": classical_chain(depth, mask),
                **{name: net(depth, mask) for name, net in nets.items()},
            }
        masks = region_masks(raw, v.truth)
        for name, out in outputs.items():
            mm = np.round(out[0, 0].numpy() * 1000).clip(0, 65535).astype(np.uint16)
            scores[name].add(v.world, mm, v.truth, masks)
    return {m: s.summary(bootstrap=200) for m, s in scores.items()}


def markdown(results: dict[str, dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        "# Models on validation views",
        "",
        f"Family {', '.join(meta['families'])}; {meta['views']}. RMSE in mm by region "
        "(`denoise/regions.py`: flying pixels, raw over 100 mm off, scored apart; `all` is "
        "every other pixel), 95 % bootstrap intervals over worlds. "
        f"{meta['seconds']} s, {meta['date']}, `{meta['command']}`.",
    ]
    lines += region_tables(results)
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
