"""The `guarded` form's edge rule on validation views, region by region: one model's weights
in the `chain` form (no rule) and in the `guarded` form, beside raw depth, the smoother the
forms start from and a masked 3x3 median. Validation family (`VALIDATION_FAMILIES`) under the
training noise and `VALIDATION_NOISE`: what the rule's constants were chosen on; the test
families and settings stay for `benchmarks/quality_regions.py`.

    python benchmarks/edge_guard.py models/d415_guarded.onnx --out benchmarks/results/edge_guard

writes `edge_guard.json` and `edge_guard.md`. About 3 minutes on 2 cores with the defaults.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import add_view_arguments, region_tables, write_results
from validation_regions import score_setting

from capture_service.denoise.heldout_eval import TUNING_SEED_BASE
from capture_service.sources.mock.worlds import VALIDATION_FAMILIES
from capture_service.training.export import load_checkpoint
from capture_service.training.network import DenoiserNet


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", type=Path, help="an exported chain or guarded model (.onnx + card)")
    add_view_arguments(p, worlds=5)
    args = p.parse_args()
    torch.set_num_threads(2)
    trained, _ = load_checkpoint(args.model)
    forms = {}
    for form in ("chain", "guarded"):
        forms[form] = DenoiserNet(trained.net.ndf, form).eval()
        forms[form].load_state_dict(trained.state_dict())
    started = time.time()
    results: dict[str, dict[str, Any]] = {}
    nets = {"chain form": forms["chain"], "guarded form": forms["guarded"]}
    for setting in args.noise:
        results[setting] = score_setting(nets, setting, args.worlds, args.cameras)
        print(
            setting, {m: round(r["edge_band"]["rmse_mm"], 2) for m, r in results[setting].items()}
        )
    meta = {
        "model": str(args.model),
        "families": list(VALIDATION_FAMILIES),
        "views": f"{args.worlds} worlds x {args.cameras} cameras per setting, seeds from "
        f"{TUNING_SEED_BASE}, one frame each",
        "machine": f"{platform.machine()}, {platform.processor() or 'CPU'}",
        "command": " ".join(["python", *sys.argv]),
        "date": time.strftime("%Y-%m-%d"),
        "seconds": round(time.time() - started, 1),
    }
    write_results({"meta": meta, "results": results}, markdown(results, meta), args.out)


def markdown(results: dict[str, dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        "# The edge rule on validation views",
        "",
        f"{meta['model']}; family {', '.join(meta['families'])}; {meta['views']}. RMSE in mm "
        "by region (`denoise/regions.py`: flying pixels, raw over 100 mm off, scored apart), "
        f"95 % bootstrap intervals over worlds. {meta['seconds']} s, {meta['date']}, "
        f"`{meta['command']}`.",
    ]
    lines += region_tables(results)
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
